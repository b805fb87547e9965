"""lerobot_tfd: the Task Fusion Decoder (Huo et al., "Human-oriented Representation Learning for Robotic
Manipulation", arXiv 2310.03023) for LeRobot.

    from lerobot_tfd import TFDEncoder
    encoder = TFDEncoder.from_backbone("r3m-resnet18")
"""

from lerobot_tfd.encoders import ClipFeatures, TFDEncoder, available_backbones
from lerobot_tfd.fusion import FusionConfig, TaskFusionDecoder, TFDModel

__version__ = "0.1.0"

__all__ = [
    "ClipFeatures",
    "FusionConfig",
    "TFDEncoder",
    "TFDModel",
    "TaskFusionDecoder",
    "__version__",
    "available_backbones",
]
