"""The CLI sequence users run, as real subprocesses: record demos, `lerobot-train --policy.type=tfd_bc`,
reload the checkpoint, `lerobot-eval --env.type=metaworld` for one episode. LeRobot's MetaWorld env runs 500
steps at 480x480 (about 1.5-2.5 minutes here); on LeRobot 0.7 the episode is capped with the eval loop's own
`--eval.max_episode_steps` (meant for such checks), on 0.6 it runs whole. The policy's encoder is a small
ResNet-18, randomly initialised on purpose (`--policy.encoder_weights=random`); reloading it needs no
weights."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from lerobot_tfd.compat import LEROBOT_07, offline_train_flags

BIN = Path(sys.executable).parent
pytestmark = pytest.mark.slow


def run(cmd: list[str], cwd: Path, timeout: int) -> subprocess.CompletedProcess:
    env = dict(os.environ, MUJOCO_GL="osmesa", PYOPENGL_PLATFORM="osmesa", HF_HUB_OFFLINE="1")
    out = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, env=env, timeout=timeout)
    assert out.returncode == 0, f"{' '.join(cmd)} failed:\n{out.stdout[-2000:]}\n{out.stderr[-4000:]}"
    return out


def test_record_train_reload_eval(tmp_path):
    root = tmp_path / "demos"
    run(
        [
            str(BIN / "lerobot-tfd-record"),
            "--task=drawer-open-v3",
            "--n_episodes=2",
            "--image_size=64",
            "--render=fast",
            f"--root={root}",
            "--repo_id=local/drawer_e2e",
        ],
        tmp_path,
        600,
    )
    assert (root / "meta" / "info.json").is_file()

    out_dir = tmp_path / "train"
    run(
        [
            str(BIN / "lerobot-train"),
            "--policy.type=tfd_bc",
            "--policy.device=cpu",
            "--policy.push_to_hub=false",
            "--policy.encoder=r3m-resnet18",
            "--policy.encoder_weights=random",
            "--policy.encoder_image_size=64",
            "--dataset.repo_id=local/drawer_e2e",
            f"--dataset.root={root}",
            "--steps=6",
            "--batch_size=8",
            "--num_workers=0",
            "--save_freq=6",
            f"--output_dir={out_dir}",
            *offline_train_flags(),
        ],
        tmp_path,
        900,
    )
    ckpt = out_dir / "checkpoints" / "last" / "pretrained_model"
    files = sorted(p.name for p in ckpt.iterdir())
    assert {
        "config.json",
        "model.safetensors",
        "policy_preprocessor.json",
        "policy_postprocessor.json",
        "train_config.json",
    } <= set(files)
    config = json.loads((ckpt / "config.json").read_text())
    assert (
        config["resolved_encoder"]["weights"] == "random" and "tfd-encoder-random-weights" in config["tags"]
    )

    from lerobot_tfd.policies.tfd_bc.offline_eval import load_policy_and_processors

    policy, pre, post = load_policy_and_processors(ckpt)
    obs = {"observation.image": torch.rand(3, 64, 64), "observation.state": torch.zeros(4)}
    action = post(policy.select_action(pre(obs)))
    assert action.shape == (1, 4) and torch.isfinite(action).all()

    eval_dir = tmp_path / "eval"
    run(
        [
            str(BIN / "lerobot-eval"),
            f"--policy.path={ckpt}",
            "--policy.device=cpu",
            "--env.type=metaworld",
            "--env.task=drawer-open-v3",
            "--eval.n_episodes=1",
            "--eval.batch_size=1",
            "--eval.use_async_envs=false",
            *(["--eval.max_episode_steps=100"] if LEROBOT_07 else []),
            f"--output_dir={eval_dir}",
        ],
        tmp_path,
        900,
    )
    info = json.loads((eval_dir / "eval_info.json").read_text())
    assert info["overall"]["n_episodes"] == 1
    assert 0.0 <= info["overall"]["pc_success"] <= 100.0
    assert info["per_task"][0]["task_group"] == "drawer-open-v3"
