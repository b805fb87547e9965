"""The backbone names the package knows, with what each one is and how it wants its input.

One `BackboneSpec` per public name (`r3m-resnet18`, ..., `egovlp-timesformer`). The spec is the single place
that says which architecture a name builds, its embedding width, its native input size and its evaluation
preprocessing (resize, crop, normalisation), and which original-checkpoint layout it imports.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

Family = Literal["r3m", "mvp", "egovlp"]


@dataclass(frozen=True)
class BackboneSpec:
    """What a backbone name means.

    Args:
        name: the public name, e.g. `r3m-resnet18`.
        family: whose checkpoints it imports: `r3m` (R3M's ResNets), `mvp` (MVP's MAE ViTs), `egovlp`
            (EgoVLP's Frozen-in-Time TimeSformer).
        arch: architecture keyword arguments for the family's module.
        embed_dim: width D of the global and dense features.
        input_size: the square side the backbone was trained at (MVP's ViT-L is a 256 model).
        resize_size: evaluation preprocessing, shorter side resized to this ...
        crop_size: ... then a centre crop of this side, then (if it differs) a resize to `input_size`.
        mean, std: normalisation applied to [0, 1] images.
        is_video: whether the backbone attends across frames (TimeSformer) or encodes frames one by one.
        reference: where the architecture and the preprocessing come from.
    """

    name: str
    family: Family
    arch: dict = field(default_factory=dict)
    embed_dim: int = 0
    input_size: int = 224
    resize_size: int = 256
    crop_size: int = 224
    mean: tuple[float, float, float] = IMAGENET_MEAN
    std: tuple[float, float, float] = IMAGENET_STD
    is_video: bool = False
    reference: str = ""

    def preprocessing_for(self, image_size: int) -> tuple[int, int]:
        """The (resize, crop) sides for a model run at `image_size` instead of its native size.

        The ratio of the native recipe is kept (R3M: 256 -> 224, i.e. crop 87.5 % of the shorter side).
        """
        if image_size == self.input_size:
            return self.resize_size, self.crop_size
        scale = image_size / self.input_size
        return max(1, round(self.resize_size * scale)), max(1, round(self.crop_size * scale))


_R3M_REF = "facebookresearch/r3m r3m/models/models_r3m.py (Resize(256), CenterCrop(224), ImageNet Normalize)"
_MVP_REF = "ir413/mvp mvp/backbones/vit.py + model_zoo.py (ViT-L is the 256-pixel `vitl-256-mae-egosoup`)"
_EGOVLP_REF = (
    "showlab/EgoVLP model/video_transformer.py; val transform Resize(256), CenterCrop(256), Resize(224)"
)

BACKBONES: dict[str, BackboneSpec] = {
    spec.name: spec
    for spec in [
        BackboneSpec("r3m-resnet18", "r3m", {"depth": 18}, 512, reference=_R3M_REF),
        BackboneSpec("r3m-resnet34", "r3m", {"depth": 34}, 512, reference=_R3M_REF),
        BackboneSpec("r3m-resnet50", "r3m", {"depth": 50}, 2048, reference=_R3M_REF),
        # MVP's ViT-S uses 12 heads of width 32 (timm's vit_small uses 6): mvp/backbones/vit.py::vit_s16.
        BackboneSpec(
            "mvp-vits16", "mvp", {"embed_dim": 384, "depth": 12, "num_heads": 12}, 384, reference=_MVP_REF
        ),
        BackboneSpec(
            "mvp-vitb16", "mvp", {"embed_dim": 768, "depth": 12, "num_heads": 12}, 768, reference=_MVP_REF
        ),
        BackboneSpec(
            "mvp-vitl16",
            "mvp",
            {"embed_dim": 1024, "depth": 24, "num_heads": 16},
            1024,
            input_size=256,
            resize_size=292,
            crop_size=256,
            reference=_MVP_REF,
        ),
        BackboneSpec(
            "egovlp-timesformer",
            "egovlp",
            {"embed_dim": 768, "depth": 12, "num_heads": 12},
            768,
            resize_size=256,
            crop_size=256,
            is_video=True,
            reference=_EGOVLP_REF,
        ),
    ]
}


def available_backbones() -> list[str]:
    """The backbone names `TFDEncoder.from_backbone` accepts."""
    return list(BACKBONES)


def get_backbone_spec(name: str) -> BackboneSpec:
    """The spec of a backbone name; a `ValueError` listing the valid names when it is unknown."""
    try:
        return BACKBONES[name]
    except (KeyError, TypeError):
        raise ValueError(f"Unknown backbone {name!r}; expected one of: {', '.join(BACKBONES)}") from None
