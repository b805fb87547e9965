"""Pre/post-processing of `tfd_bc`: LeRobot's standard four steps, nothing else.

    pre:  rename_observations_processor -> to_batch_processor -> device_processor -> normalizer_processor
    post: unnormalizer_processor -> device_processor (cpu)

The registered names are the ones `lerobot-eval` and fine-tuning override by name. Images pass the
normaliser untouched (VISUAL is IDENTITY in `TFDBCConfig`): the encoder normalises them itself.
"""

from __future__ import annotations

from typing import Any

import torch
from lerobot.processor import PolicyAction, PolicyProcessorPipeline, make_default_pre_post_processors

from lerobot_tfd.policies.tfd_bc.configuration_tfd_bc import TFDBCConfig


def make_tfd_bc_pre_post_processors(
    config: TFDBCConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    """The (preprocessor, postprocessor) pair for a `tfd_bc` policy with the dataset's statistics."""
    return make_default_pre_post_processors(config, dataset_stats, normalizer_device=config.device)
