"""Every command line takes the ImageNet EfficientNet-Lite0 base, and starts from its pretrained weights."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from lerobot_tfd import TFDEncoder
from lerobot_tfd.compat import offline_train_flags
from tests.fho_fixtures import write_fixture

NAME = "imagenet-efficientnet-lite0"
BIN = Path(sys.executable).parent


@pytest.fixture(scope="module")
def pretrained() -> dict[str, torch.Tensor]:
    return TFDEncoder.from_backbone(NAME, image_size=64).state_dict()


def test_lerobot_tfd_train_fine_tunes_the_pretrained_base(tmp_path, pretrained):
    from lerobot_tfd.fusion import FusionConfig
    from lerobot_tfd.train import DataConfig, TrainConfig, run

    write_fixture(tmp_path / "fho", "train", fmt="jpeg", include_real_row=False)
    cfg = TrainConfig(
        encoder=NAME,
        decoder=FusionConfig(num_frames=4, d_model=32, num_heads=4, num_layers=1, dim_feedforward=64),
        data=DataConfig(root=str(tmp_path / "fho"), image_size=64, num_workers=0, val_split=None),
        steps=2,
        batch_size=2,
        save_freq=2,
        lr=1e-3,
        output_dir=str(tmp_path / "run"),
    )
    encoder_dir = run(cfg)
    tuned = TFDEncoder.from_pretrained(encoder_dir)
    assert tuned.backbone_name == NAME and tuned.source_checkpoint.endswith("efficientnet-lite0-57934424.pth")
    start = load_file(str(tmp_path / "run" / "checkpoints" / "last" / "model.safetensors"))
    # a conv map: the adapter's encoder layers
    assert any(k.startswith("model.spatial.encoder") for k in start)
    # fine-tuned from the ImageNet weights, not from scratch: 2 AdamW steps at lr 1e-3 move each weight by
    # about 2e-3 at most (BatchNorm statistics aside)
    weights = [k for k in pretrained if k.endswith(".weight")]
    drift = max(float((tuned.state_dict()[k] - pretrained[k]).abs().max()) for k in weights)
    assert 0 < drift <= 2.5e-3, drift


def test_tfd_bc_over_the_pretrained_base_and_random_for_ablations(pretrained):
    from lerobot.configs import FeatureType, PolicyFeature

    from lerobot_tfd.policies.tfd_bc import TFDBCConfig, TFDBCPolicy

    def policy(weights: str | None) -> TFDBCPolicy:
        return TFDBCPolicy(
            TFDBCConfig(
                device="cpu",
                push_to_hub=False,
                encoder=NAME,
                encoder_weights=weights,
                encoder_image_size=64,
                input_features={"observation.image": PolicyFeature(FeatureType.VISUAL, (3, 64, 64))},
                output_features={"action": PolicyFeature(FeatureType.ACTION, (4,))},
            )
        )

    assert TFDBCConfig().encoder == NAME  # the default: pretrained, installed with the package
    base = policy(None)
    assert all(torch.equal(v, pretrained[k]) for k, v in base.encoder.state_dict().items())
    assert "tfd-encoder-imagenet-efficientnet-lite0" in base.config.tags
    assert "weights" not in base.config.resolved_encoder
    random = policy("random")
    assert not torch.equal(
        random.encoder.backbone.effnet.conv_stem.weight, base.encoder.backbone.effnet.conv_stem.weight
    )
    assert random.config.resolved_encoder["source_checkpoint"] is None
    assert random.config.resolved_encoder["weights"] == "random"
    assert "tfd-encoder-random-weights" in random.config.tags
    actions = base.select_action({"observation.image": torch.rand(2, 3, 64, 64)})
    assert actions.shape == (2, 4) and torch.isfinite(actions).all()


def test_grad_cam_and_the_benchmark_runner_take_it():
    from lerobot_tfd.analysis.cam import cam_layer, compute_cams
    from lerobot_tfd.benchmark import BenchmarkConfig

    encoder = TFDEncoder.from_backbone(NAME, image_size=64)
    layer, reshape, name = cam_layer(encoder)
    assert name == "backbone.effnet.bn2" and reshape is None and layer is encoder.backbone.effnet.bn2
    cams = compute_cams(encoder, np.random.default_rng(0).integers(0, 256, (2, 80, 80, 3), dtype=np.uint8))
    assert cams.shape == (2, 64, 64) and np.isfinite(cams).all() and cams.max() <= 1.0
    cfg = BenchmarkConfig(
        encoders=[NAME], tasks=["drawer-open-v3"], views=["left"], seeds=[0], steps=2, eval_every=2
    )
    assert cfg.labels == [NAME]


@pytest.mark.slow
def test_lerobot_train_with_the_imagenet_encoder(tmp_path):
    from lerobot_tfd.datasets.metaworld_record import RecordConfig, record_metaworld

    root = record_metaworld(
        RecordConfig(
            repo_id="local/lite0", root=str(tmp_path / "demos"), n_episodes=1, image_size=64, render="fast"
        )
    )
    env = dict(os.environ, MUJOCO_GL="osmesa", PYOPENGL_PLATFORM="osmesa", HF_HUB_OFFLINE="1")
    out = subprocess.run(
        [
            str(BIN / "lerobot-train"),
            "--policy.type=tfd_bc",
            f"--policy.encoder={NAME}",
            "--policy.device=cpu",
            "--policy.push_to_hub=false",
            "--policy.encoder_image_size=64",
            "--dataset.repo_id=local/lite0",
            f"--dataset.root={root}",
            "--steps=2",
            "--batch_size=4",
            "--num_workers=0",
            "--save_freq=2",
            f"--output_dir={tmp_path / 'train'}",
            *offline_train_flags(),
        ],
        capture_output=True,
        text=True,
        env=env,
        timeout=600,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    config = json.loads(
        (tmp_path / "train" / "checkpoints" / "last" / "pretrained_model" / "config.json").read_text()
    )
    assert config["resolved_encoder"]["backbone"] == NAME
    assert config["resolved_encoder"]["source_checkpoint"].endswith("efficientnet-lite0-57934424.pth")
