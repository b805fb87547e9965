"""A TFDEncoder as the vision backbone of LeRobot's own policies (`tfd_act`, `tfd_diffusion`).

    backbone = DenseMapBackbone(encoder, freeze=config.freeze_encoder)
    backbone(images)["feature_map"]     # (B, D, h, w): the encoder's dense map, where ACT's ResNet layer4 was

The encoder's dense features (`TFDEncoder.encode_frames`: a ResNet's layer4 cells, an EfficientNet's last
map, a ViT's or TimeSformer's patch tokens, frame by frame) are laid out on their (h, w) grid, so the host
policy sees a (B, D, h, w) map as from its own ResNet; its projection (ACT's 1x1 convolution, Diffusion's
spatial softmax) is sized from D and (h, w). The encoder normalises its input itself (images reach it in
[0, 1]: the host's VISUAL normalisation is IDENTITY).

BatchNorm never trains, as in ACT's `FrozenBatchNorm2d` backbone: every BatchNorm layer of the encoder stays
in eval mode and its affine parameters are frozen, whatever `train()` says. With `freeze` the whole encoder is
fixed (R3M's protocol): no parameter of it reaches the optimiser.

`check_host_features` drops privileged simulator state from the inputs (unless asked) and requires an RGB
camera; `check_host_config` refuses the host's own backbone options (`vision_backbone`, a torchvision weights
name, dilation, GroupNorm, MEAN_STD images), naming `--policy.encoder`.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

from lerobot.configs import FeatureType, NormalizationMode
from torch import Tensor, nn

from lerobot_tfd.encoders import TFDEncoder

logger = logging.getLogger(__name__)


@dataclass
class HostEncoderFields:
    """The fields a host policy's config adds to its parent's (`tfd_act`, `tfd_diffusion`), listed before the
    parent in the bases so that they follow the parent's own fields: `class TFDACTConfig(HostEncoderFields,
    ACTConfig)`. The policy fills the last five in; they are not meant to be set by hand."""

    encoder: str = "imagenet-efficientnet-lite0"
    encoder_weights: str | None = None
    encoder_image_size: int | None = None
    freeze_encoder: bool = False
    use_env_state: bool = False

    resolved_encoder: dict | None = None
    train_suite: str | None = None
    train_views: dict[str, str] | None = None
    train_task: str | None = None
    weights_sha256: str | None = None


class DenseMapBackbone(nn.Module):
    """A TFDEncoder that returns `{"feature_map": (B, D, h, w)}` (see the module docstring)."""

    def __init__(self, encoder: TFDEncoder, freeze: bool = False) -> None:
        super().__init__()
        self.encoder = encoder
        self.freeze = freeze
        self.grid = encoder.grid_size
        for module in self.batchnorms():
            module.requires_grad_(False)
        if freeze:
            encoder.requires_grad_(False)
        self.train(self.training)

    def batchnorms(self) -> list[nn.Module]:
        return [m for m in self.encoder.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)]

    @property
    def channels(self) -> int:
        """D, the map's channel count."""
        return self.encoder.embed_dim

    def train(self, mode: bool = True) -> DenseMapBackbone:
        """As nn.Module.train, but BatchNorm layers (all of a frozen encoder) stay in eval mode."""
        super().train(mode)
        if self.freeze:
            self.encoder.eval()
        for module in self.batchnorms():
            module.eval()
        return self

    def forward(self, images: Tensor) -> dict[str, Tensor]:
        """Images (B, 3, H, W) in [0, 1] -> {"feature_map": (B, D, h, w)}."""
        _, dense = self.encoder.encode_frames(images)  # (B, P, D), row-major over the grid
        h, w = self.grid
        if dense.shape[1] != h * w:
            raise ValueError(
                f"encoder {self.encoder.backbone_name!r} gives {dense.shape[1]} dense features per image, "
                f"not its {h}x{w} grid: it has no map for this policy's backbone"
            )
        return {"feature_map": dense.transpose(1, 2).unflatten(2, (h, w))}


def check_host_config(config: Any, parent: str, stock: dict[str, Any]) -> None:
    """Refuse the host policy's own backbone options where a TFD encoder replaces its backbone: `stock` maps
    each such field to the only value it may keep; VISUAL normalisation must be IDENTITY."""
    for field, allowed in stock.items():
        value = getattr(config, field)
        if value != allowed:
            raise ValueError(
                f"`{field}={value!r}` is {parent}'s own backbone option; tfd_{parent.lower()} takes its "
                "vision backbone from `--policy.encoder` (a backbone name, a saved TFDEncoder or "
                "lerobot-tfd-train output, or a Hub id; `--policy.encoder_weights` for an original "
                f"checkpoint). Leave `{field}` at {allowed!r}"
            )
    visual = config.normalization_mapping.get("VISUAL", NormalizationMode.IDENTITY)
    if visual is not NormalizationMode.IDENTITY:
        raise ValueError(
            "`normalization_mapping['VISUAL']` must be IDENTITY: the encoder of `--policy.encoder` "
            f"normalises images itself, so a normalised image would be normalised twice (got {visual})"
        )
    if config.encoder_image_size is not None and config.encoder_image_size < 32:
        raise ValueError(f"`encoder_image_size` must be >= 32, got {config.encoder_image_size}")


def check_host_features(config: Any) -> None:
    """The inputs of a host policy: privileged simulator state (`observation.environment_state`) dropped
    unless `use_env_state`, and at least one RGB camera (3, H, W)."""
    if not config.use_env_state:
        for key in [k for k, f in (config.input_features or {}).items() if f.type is FeatureType.ENV]:
            del config.input_features[key]
            logger.info("%s: `%s` (simulator state) is not a policy input; left out", config.type, key)
    if not config.image_features:
        raise ValueError(
            f"{config.type} needs at least one camera (a VISUAL input feature such as `observation.image`); "
            f"the inputs are {sorted(config.input_features or {})}"
        )
    for key, feature in config.image_features.items():
        if len(feature.shape) != 3 or feature.shape[0] != 3:
            raise ValueError(f"camera `{key}` has shape {tuple(feature.shape)}; the encoder takes (3, H, W)")
