"""The Task Fusion Decoder, its adapters, Hungarian matcher, losses, and `TFDModel`."""

from lerobot_tfd.fusion.adapters import SpatialAdapter, TemporalAdapter
from lerobot_tfd.fusion.config import TASK_SETS, FusionConfig
from lerobot_tfd.fusion.decoder import TaskFusionDecoder
from lerobot_tfd.fusion.losses import TFDCriterion, UncertaintyWeighting
from lerobot_tfd.fusion.matcher import HungarianMatcher
from lerobot_tfd.fusion.model import TFDModel

__all__ = [
    "TASK_SETS",
    "FusionConfig",
    "HungarianMatcher",
    "SpatialAdapter",
    "TFDCriterion",
    "TFDModel",
    "TaskFusionDecoder",
    "TemporalAdapter",
    "UncertaintyWeighting",
]
