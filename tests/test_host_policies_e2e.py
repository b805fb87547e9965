"""`tfd_act` through LeRobot's own CLIs, as real subprocesses: `lerobot-tfd-record` -> `lerobot-train
--policy.type=tfd_act --policy.encoder=<a lerobot-tfd-train output>` -> `--resume=true` -> `lerobot-eval` on
the package's `tfd_metaworld` and on LeRobot's `metaworld`; the saved policy through `make_policy` too.
Runs on both LeRobot releases (the compatibility job). Episodes are short: `--env.episode_length` of
`tfd_metaworld`, and on LeRobot 0.7 the eval loop's own `--eval.max_episode_steps`
(0.6 runs LeRobot's 500-step episode)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
from lerobot.policies.factory import make_policy

from lerobot_tfd import TFDEncoder
from lerobot_tfd.compat import LEROBOT_07, offline_train_flags
from lerobot_tfd.policies import TFDACTConfig, TFDACTPolicy

BIN = Path(sys.executable).parent
pytestmark = [pytest.mark.slow, pytest.mark.lerobot_compat]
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


def test_record_train_resume_eval_tfd_act(tmp_path):
    root = record(tmp_path, "local/drawer_act")
    # an encoder as lerobot-tfd-train leaves it: <output_dir>/encoder
    torch.manual_seed(0)
    TFDEncoder.from_backbone("r3m-resnet18", image_size=SIZE).save_pretrained(
        tmp_path / "tfd_run" / "encoder"
    )
    out_dir = tmp_path / "train"
    common = [
        "--policy.type=tfd_act",
        "--policy.device=cpu",
        "--policy.push_to_hub=false",
        f"--policy.encoder={tmp_path / 'tfd_run'}",
        "--policy.dim_model=64",
        "--policy.dim_feedforward=128",
        "--policy.n_encoder_layers=1",
        "--policy.n_vae_encoder_layers=1",
        "--policy.chunk_size=10",
        "--policy.n_action_steps=10",
        "--dataset.repo_id=local/drawer_act",
        f"--dataset.root={root}",
        "--batch_size=4",
        "--num_workers=0",
        "--save_freq=2",
        f"--output_dir={out_dir}",
        *offline_train_flags(),
    ]
    run([str(BIN / "lerobot-train"), *common, "--steps=2"], tmp_path)
    first = out_dir / "checkpoints" / "000002" / "pretrained_model"
    config = json.loads((first / "config.json").read_text())
    assert config["type"] == "tfd_act" and config["resolved_encoder"]["backbone"] == "r3m-resnet18"
    assert config["normalization_mapping"]["VISUAL"] == "IDENTITY"
    assert config["pretrained_backbone_weights"] is None and config["weights_sha256"]

    resumed = run(
        [
            str(BIN / "lerobot-train"),
            f"--config_path={first / 'train_config.json'}",
            "--resume=true",
            "--steps=4",
        ],
        tmp_path,
    )
    ckpt = out_dir / "checkpoints" / "000004" / "pretrained_model"
    assert ckpt.is_dir(), resumed.stderr[-3000:]
    state = json.loads(
        (out_dir / "checkpoints" / "000004" / "training_state" / "training_step.json").read_text()
    )
    assert state["step"] == 4

    # the saved policy rebuilds offline from its own files, without the encoder it was trained on
    shutil.rmtree(tmp_path / "tfd_run")
    direct = TFDACTPolicy.from_pretrained(ckpt).eval()
    cfg = TFDACTConfig.from_pretrained(ckpt)
    cfg.pretrained_path = str(ckpt)
    via_factory = make_policy(cfg, ds_meta=LeRobotDatasetMetadata("local/drawer_act", root=root)).eval()
    obs = {
        "observation.image": torch.rand(1, 3, SIZE, SIZE),
        "observation.state": torch.zeros(1, 4),
    }
    with torch.no_grad():
        assert torch.equal(direct.predict_action_chunk(obs), via_factory.predict_action_chunk(obs))

    for env in (
        [
            "--env.type=tfd_metaworld",
            "--env.task=drawer-open-v3",
            f"--env.image_size={SIZE}",
            "--env.episode_length=20",
        ],
        [
            "--env.type=metaworld",
            "--env.task=drawer-open-v3",
            *(["--eval.max_episode_steps=30"] if LEROBOT_07 else []),
        ],
    ):
        overall = evaluate(ckpt, env, tmp_path / f"eval_{env[0].split('=')[1]}", tmp_path)
        assert overall["n_episodes"] == 1 and 0.0 <= overall["pc_success"] <= 100.0


def test_record_train_eval_tfd_diffusion_and_stock_act_alongside(tmp_path):
    """`tfd_diffusion` through `lerobot-train` and `lerobot-eval`; with the plugin installed, stock `act`
    still trains, saves and evaluates as before (its config is LeRobot's, its backbone a torchvision
    ResNet)."""
    root = record(tmp_path, "local/drawer_diff")
    data = [
        "--dataset.repo_id=local/drawer_diff",
        f"--dataset.root={root}",
        "--batch_size=4",
        "--num_workers=0",
    ]
    small_unet = ["--policy.down_dims=[32, 64]", "--policy.horizon=8", "--policy.n_action_steps=4"]
    policies = {
        "tfd_diffusion": [
            "--policy.type=tfd_diffusion",
            "--policy.encoder=r3m-resnet18",
            "--policy.encoder_weights=random",
            f"--policy.encoder_image_size={SIZE}",
            "--policy.num_inference_steps=4",
            "--policy.noise_scheduler_type=DDIM",
            *small_unet,
        ],
        "act": [
            "--policy.type=act",
            "--policy.pretrained_backbone_weights=null",
            "--policy.dim_model=64",
            "--policy.dim_feedforward=128",
            "--policy.chunk_size=10",
            "--policy.n_action_steps=10",
        ],
    }
    for name, flags in policies.items():
        out_dir = tmp_path / f"train_{name}"
        run(
            [
                str(BIN / "lerobot-train"),
                *flags,
                "--policy.device=cpu",
                "--policy.push_to_hub=false",
                *data,
                "--steps=2",
                "--save_freq=2",
                f"--output_dir={out_dir}",
                *offline_train_flags(),
            ],
            tmp_path,
        )
        ckpt = out_dir / "checkpoints" / "last" / "pretrained_model"
        config = json.loads((ckpt / "config.json").read_text())
        assert config["type"] == name
        if name == "act":
            assert (
                config["vision_backbone"] == "resnet18"
                and config["normalization_mapping"]["VISUAL"] == "MEAN_STD"
            )
        else:
            assert config["resolved_encoder"]["backbone"] == "r3m-resnet18"
        env = [
            "--env.type=tfd_metaworld",
            "--env.task=drawer-open-v3",
            f"--env.image_size={SIZE}",
            "--env.episode_length=12",
        ]
        assert evaluate(ckpt, env, tmp_path / f"eval_{name}", tmp_path)["n_episodes"] == 1, name
