"""`tfd_act` through LeRobot's own CLIs, as real subprocesses: `lerobot-tfd-record` -> `lerobot-train
--policy.type=tfd_act --policy.encoder=<a lerobot-tfd-train output>` -> `--resume=true` -> `lerobot-eval` on
the package's `tfd_metaworld` and on LeRobot's `metaworld`; the saved policy through `make_policy` too.
Runs on both LeRobot releases (the compatibility job). Episodes are short: `--env.episode_length` of
`tfd_metaworld`, and on LeRobot 0.7 the eval loop's own `--eval.max_episode_steps` (0.6 runs LeRobot's
500-step episode). `tfd_diffusion` and stock `act` are in test_host_policies_diffusion_e2e.py, a file of
their own, so that two workers (`--dist loadfile`) run the two at once."""

from __future__ import annotations

import json
import shutil

import pytest
import torch
from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
from lerobot.policies.factory import make_policy

from lerobot_tfd import TFDEncoder
from lerobot_tfd.compat import LEROBOT_07, offline_train_flags
from lerobot_tfd.policies import TFDACTConfig, TFDACTPolicy
from tests.host_e2e_helpers import BIN, SIZE, evaluate, record, run

pytestmark = [pytest.mark.slow, pytest.mark.lerobot_compat]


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
