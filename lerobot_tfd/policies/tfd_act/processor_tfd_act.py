"""Pre/post-processing of `tfd_act`: ACT's own (LeRobot's standard four steps). Images pass the normaliser
untouched (VISUAL is IDENTITY in `TFDACTConfig`): the encoder normalises them itself."""

from __future__ import annotations

from typing import Any

import torch
from lerobot.policies.act.processor_act import make_act_pre_post_processors
from lerobot.processor import PolicyAction, PolicyProcessorPipeline

from lerobot_tfd.policies.tfd_act.configuration_tfd_act import TFDACTConfig


def make_tfd_act_pre_post_processors(
    config: TFDACTConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    """The (preprocessor, postprocessor) pair for a `tfd_act` policy with the dataset's statistics."""
    return make_act_pre_post_processors(config, dataset_stats)
