"""`tfd_diffusion` through LeRobot's own CLIs, as real subprocesses (`lerobot-tfd-record` ->
`lerobot-train --policy.type=tfd_diffusion` -> `lerobot-eval` on `tfd_metaworld`), and stock `act` beside
it, unchanged by the plugin. Runs on both LeRobot releases (the compatibility job)."""

from __future__ import annotations

import json

import pytest

from lerobot_tfd.compat import offline_train_flags
from tests.host_e2e_helpers import BIN, SIZE, evaluate, record, run

pytestmark = [pytest.mark.slow, pytest.mark.lerobot_compat]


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
