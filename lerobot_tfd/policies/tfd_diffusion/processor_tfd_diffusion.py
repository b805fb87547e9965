"""Pre/post-processing of `tfd_diffusion`: Diffusion Policy's own (LeRobot's standard four steps). Images pass
the normaliser untouched (VISUAL is IDENTITY in `TFDDiffusionConfig`): the encoder normalises them itself."""

from __future__ import annotations

from typing import Any

import torch
from lerobot.policies.diffusion.processor_diffusion import make_diffusion_pre_post_processors
from lerobot.processor import PolicyAction, PolicyProcessorPipeline

from lerobot_tfd.policies.tfd_diffusion.configuration_tfd_diffusion import TFDDiffusionConfig


def make_tfd_diffusion_pre_post_processors(
    config: TFDDiffusionConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    """The (preprocessor, postprocessor) pair for a `tfd_diffusion` policy with the dataset's statistics."""
    return make_diffusion_pre_post_processors(config, dataset_stats)
