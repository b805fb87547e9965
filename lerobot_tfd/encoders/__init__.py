"""Visual encoders: the backbone families (R3M ResNets, MVP ViTs, EgoVLP's TimeSformer, ImageNet
EfficientNet-Lite; one module each, listed in `registry.FAMILIES`), their original-checkpoint import, and
`TFDEncoder`, the Hub-loadable encoder that carries its own preprocessing."""

from lerobot_tfd.encoders.base import Backbone, BackboneSpec, CheckpointLayout, ClipFeatures
from lerobot_tfd.encoders.checkpoints import CheckpointError, ImportReport, load_original_checkpoint
from lerobot_tfd.encoders.efficientnet import EfficientNetLite, imagenet_classifier
from lerobot_tfd.encoders.loading import (
    MissingWeightsError,
    check_weights_given,
    encoder_directory,
    has_installed_weights,
    load_encoder,
    locate_encoder,
)
from lerobot_tfd.encoders.registry import (
    BACKBONES,
    FAMILIES,
    available_backbones,
    build_backbone,
    get_backbone_spec,
    get_family,
)
from lerobot_tfd.encoders.resnet import R3MResNet
from lerobot_tfd.encoders.tfd_encoder import TFDEncoder
from lerobot_tfd.encoders.timesformer import SpaceTimeTransformer
from lerobot_tfd.encoders.vit import MVPViT

__all__ = [
    "BACKBONES",
    "FAMILIES",
    "Backbone",
    "BackboneSpec",
    "CheckpointError",
    "CheckpointLayout",
    "ClipFeatures",
    "EfficientNetLite",
    "ImportReport",
    "MVPViT",
    "MissingWeightsError",
    "R3MResNet",
    "SpaceTimeTransformer",
    "TFDEncoder",
    "available_backbones",
    "build_backbone",
    "check_weights_given",
    "encoder_directory",
    "get_backbone_spec",
    "get_family",
    "has_installed_weights",
    "imagenet_classifier",
    "load_encoder",
    "locate_encoder",
    "load_original_checkpoint",
]
