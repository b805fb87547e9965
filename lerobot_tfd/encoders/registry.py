"""The backbone families and names the package knows: a lookup over the family classes.

A family is one `Backbone` subclass in its own module that carries everything about itself (see
`lerobot_tfd.encoders.base`); adding one is that module plus one entry in `FAMILIES`. Each family lists its
public names as `variants`, one `BackboneSpec` per name (`r3m-resnet18`, ..., `egovlp-timesformer`): the
single place that says which architecture a name builds, its embedding width, its native input size and its
evaluation preprocessing (resize, crop, normalisation).
"""

from __future__ import annotations

from lerobot_tfd.encoders.base import IMAGENET_MEAN, IMAGENET_STD, Backbone, BackboneSpec
from lerobot_tfd.encoders.efficientnet import EfficientNetLite
from lerobot_tfd.encoders.resnet import R3MResNet
from lerobot_tfd.encoders.timesformer import SpaceTimeTransformer
from lerobot_tfd.encoders.vit import MVPViT

__all__ = [
    "BACKBONES",
    "FAMILIES",
    "IMAGENET_MEAN",
    "IMAGENET_STD",
    "BackboneSpec",
    "available_backbones",
    "build_backbone",
    "get_backbone_spec",
    "get_family",
]

FAMILIES: tuple[type[Backbone], ...] = (R3MResNet, MVPViT, SpaceTimeTransformer, EfficientNetLite)


def _index(families: tuple[type[Backbone], ...]) -> tuple[dict[str, type[Backbone]], dict[str, BackboneSpec]]:
    """family name -> class and backbone name -> spec, refusing duplicates and strays."""
    by_family: dict[str, type[Backbone]] = {}
    backbones: dict[str, BackboneSpec] = {}
    for cls in families:
        if not cls.family or cls.family in by_family:
            raise ValueError(f"{cls.__name__}: family name {cls.family!r} is empty or taken")
        by_family[cls.family] = cls
        for spec in cls.variants:
            if spec.family != cls.family or spec.name in backbones:
                raise ValueError(f"{cls.__name__}: variant {spec.name!r} is of another family or taken")
            backbones[spec.name] = spec
    return by_family, backbones


_BY_FAMILY, BACKBONES = _index(FAMILIES)


def available_backbones() -> list[str]:
    """The backbone names `TFDEncoder.from_backbone` accepts."""
    return list(BACKBONES)


def get_backbone_spec(name: str) -> BackboneSpec:
    """The spec of a backbone name; a `ValueError` listing the valid names when it is unknown."""
    try:
        return BACKBONES[name]
    except (KeyError, TypeError):
        raise ValueError(f"Unknown backbone {name!r}; expected one of: {', '.join(BACKBONES)}") from None


def get_family(family: str) -> type[Backbone]:
    """The `Backbone` class of a family name (`BackboneSpec.family`, config.json's `family`)."""
    try:
        return _BY_FAMILY[family]
    except (KeyError, TypeError):
        raise ValueError(
            f"Unknown backbone family {family!r}; expected one of: {', '.join(_BY_FAMILY)}"
        ) from None


def build_backbone(spec: BackboneSpec, image_size: int, num_frames: int) -> Backbone:
    """A randomly initialised backbone module for `spec` at `image_size` (no weights are downloaded)."""
    return get_family(spec.family).build(spec, image_size, num_frames)
