"""What the host-policy end-to-end tests share: LeRobot's CLIs as real subprocesses, offline, headless."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

BIN = Path(sys.executable).parent
SIZE = 64


def run(cmd: list[str], cwd: Path, timeout: int = 900) -> subprocess.CompletedProcess:
    env = dict(os.environ, MUJOCO_GL="osmesa", PYOPENGL_PLATFORM="osmesa", HF_HUB_OFFLINE="1")
    out = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, env=env, timeout=timeout)
    assert out.returncode == 0, f"{' '.join(cmd)} failed:\n{out.stdout[-2000:]}\n{out.stderr[-4000:]}"
    return out


def record(tmp_path: Path, repo_id: str) -> Path:
    """Two drawer-open demonstrations at SIZE px, by `lerobot-tfd-record`; returns their root."""
    root = tmp_path / "demos"
    run(
        [
            str(BIN / "lerobot-tfd-record"),
            "--task=drawer-open-v3",
            "--n_episodes=2",
            f"--image_size={SIZE}",
            "--render=fast",
            f"--root={root}",
            f"--repo_id={repo_id}",
        ],
        tmp_path,
    )
    return root


def evaluate(ckpt: Path, env: list[str], eval_dir: Path, cwd: Path) -> dict:
    """One episode of `lerobot-eval` of the saved policy `ckpt` on `env`; its overall results."""
    run(
        [
            str(BIN / "lerobot-eval"),
            f"--policy.path={ckpt}",
            "--policy.device=cpu",
            *env,
            "--eval.n_episodes=1",
            "--eval.batch_size=1",
            "--eval.use_async_envs=false",
            f"--output_dir={eval_dir}",
        ],
        cwd,
    )
    return json.loads((eval_dir / "eval_info.json").read_text())["overall"]
