"""Visual encoders: R3M ResNets, MVP ViTs and EgoVLP's TimeSformer, their original-checkpoint import, and
`TFDEncoder`, the Hub-loadable encoder that carries its own preprocessing."""

from lerobot_tfd.encoders.base import Backbone, ClipFeatures
from lerobot_tfd.encoders.checkpoints import CheckpointError, ImportReport, load_original_checkpoint
from lerobot_tfd.encoders.loading import encoder_directory, load_encoder
from lerobot_tfd.encoders.registry import BACKBONES, BackboneSpec, available_backbones, get_backbone_spec
from lerobot_tfd.encoders.resnet import R3MResNet
from lerobot_tfd.encoders.tfd_encoder import TFDEncoder, build_backbone
from lerobot_tfd.encoders.timesformer import SpaceTimeTransformer
from lerobot_tfd.encoders.vit import MVPViT

__all__ = [
    "BACKBONES",
    "Backbone",
    "BackboneSpec",
    "CheckpointError",
    "ClipFeatures",
    "ImportReport",
    "MVPViT",
    "R3MResNet",
    "SpaceTimeTransformer",
    "TFDEncoder",
    "available_backbones",
    "build_backbone",
    "encoder_directory",
    "get_backbone_spec",
    "load_encoder",
    "load_original_checkpoint",
]
