"""Untrained `tfd_bc` policies with identity statistics, for tests that exercise evaluation rather than
learning: one camera `observation.image` (3, size, size), `observation.state` and `action`."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
from lerobot.configs import FeatureType, PolicyFeature

from lerobot_tfd.policies.tfd_bc import TFDBCConfig, TFDBCPolicy, make_tfd_bc_pre_post_processors


def untrained_policy(
    size: int, proprio: int, action: int, camera_key: str = "observation.image", **config: Any
) -> tuple[TFDBCPolicy, Any, Any]:
    """(policy, preprocessor, postprocessor); `config` overrides TFDBCConfig fields. The encoder is a small,
    randomly initialised (on purpose) ResNet-18 unless `config` names another."""
    config = {"encoder": "r3m-resnet18", "encoder_weights": "random"} | config
    cfg = TFDBCConfig(
        device="cpu",
        push_to_hub=False,
        encoder_image_size=size,
        input_features={
            camera_key: PolicyFeature(FeatureType.VISUAL, (3, size, size)),
            "observation.state": PolicyFeature(FeatureType.STATE, (proprio,)),
        },
        output_features={"action": PolicyFeature(FeatureType.ACTION, (action,))},
        **config,
    )
    stats = {
        "observation.state": {"mean": torch.zeros(proprio), "std": torch.ones(proprio)},
        "action": {"mean": torch.zeros(action), "std": torch.ones(action)},
    }
    pre, post = make_tfd_bc_pre_post_processors(cfg, stats)
    return TFDBCPolicy(cfg), pre, post


def save_untrained_policy(path: Path, size: int, proprio: int, action: int, **config: Any) -> Path:
    """An untrained policy saved with its processors as `lerobot-eval --policy.path` loads it."""
    policy, pre, post = untrained_policy(size, proprio, action, **config)
    policy.save_pretrained(path)
    pre.save_pretrained(path)
    post.save_pretrained(path)
    return path
