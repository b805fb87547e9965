"""Configuration of `tfd_diffusion`: LeRobot's Diffusion Policy (`DiffusionConfig`, every field of it) with a
TFDEncoder as its vision backbone.

    lerobot-train --policy.type=tfd_diffusion --policy.encoder=outputs/tfd_lite0 --dataset.repo_id=... \\
        --dataset.root=...

What changes against `diffusion`: the backbone is `--policy.encoder` (as for `tfd_act`: a backbone name, a
saved `TFDEncoder` or `lerobot-tfd-train` output, or a Hub id; `--policy.encoder_weights` imports an original
checkpoint into a backbone name); its dense map feeds Diffusion's spatial softmax, sized from the map. The
encoder normalises images itself (VISUAL is IDENTITY), `pretrained_backbone_weights` is null, and the stock
backbone options (`vision_backbone`, `pretrained_backbone_weights`, `use_group_norm`) are refused, naming
`--policy.encoder`. The backbone trains at `optimizer_lr_backbone` (a learning-rate group stock Diffusion does
not have; default: `optimizer_lr`) with its BatchNorm frozen; `freeze_encoder=true` keeps it fixed and shares
one encoder across the cameras. No crop by default: a crop (or resize) must be at least the encoder's input
side, as the encoder would otherwise upsample it. Privileged simulator state (`observation.environment_state`)
is no input unless `use_env_state=true`.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

from lerobot.configs import NormalizationMode, PreTrainedConfig
from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig

from lerobot_tfd.compat import diffusion_resize_shape
from lerobot_tfd.policies.backbone_host import HostEncoderFields, check_host_config, check_host_features

logger = logging.getLogger(__name__)

DIFFUSION_BACKBONE_OPTIONS = {
    "vision_backbone": "resnet18",
    "pretrained_backbone_weights": None,
    "use_group_norm": False,
}


@PreTrainedConfig.register_subclass("tfd_diffusion")
@dataclass
class TFDDiffusionConfig(HostEncoderFields, DiffusionConfig):
    """Diffusion Policy with a TFD encoder (see the module docstring).

    Args:
        encoder, encoder_weights, encoder_image_size, use_env_state: as `tfd_act`'s.
        freeze_encoder: keep the encoder fixed (and one encoder for every camera); otherwise it trains at
            `optimizer_lr_backbone`. BatchNorm never trains either way.
        optimizer_lr_backbone: the encoder's learning rate (default: `optimizer_lr`).
        resolved_encoder, train_suite, train_views, train_task, weights_sha256: filled in by the policy.
    """

    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: {
            "VISUAL": NormalizationMode.IDENTITY,
            "STATE": NormalizationMode.MIN_MAX,
            "ACTION": NormalizationMode.MIN_MAX,
        }
    )
    pretrained_backbone_weights: str | None = None
    use_group_norm: bool = False
    crop_shape: tuple[int, int] | None = None

    optimizer_lr_backbone: float | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        check_host_config(self, "Diffusion", DIFFUSION_BACKBONE_OPTIONS)
        if self.freeze_encoder and self.use_separate_rgb_encoder_per_camera:
            logger.info(
                "tfd_diffusion: a frozen encoder is one for every camera "
                "(use_separate_rgb_encoder_per_camera=false)"
            )
            self.use_separate_rgb_encoder_per_camera = False

    @property
    def backbone_lr(self) -> float:
        return self.optimizer_lr if self.optimizer_lr_backbone is None else self.optimizer_lr_backbone

    def validate_features(self) -> None:
        check_host_features(self)
        super().validate_features()

    def check_crop_fits(self, encoder_side: int) -> None:
        """Refuse images that reach the encoder smaller than its input side (it would upsample them), naming
        the camera and both sizes."""
        for key, feature in self.image_features.items():
            seen = self.crop_shape or diffusion_resize_shape(self) or tuple(feature.shape[1:])
            if min(seen) < encoder_side:
                what = "crop_shape" if self.crop_shape else "image"
                raise ValueError(
                    f"camera `{key}`: the {what} is {tuple(seen)}, smaller than the encoder's input side "
                    f"{encoder_side}: choose `--policy.crop_shape` of at least [{encoder_side}, "
                    f"{encoder_side}] (or null), or a smaller `--policy.encoder_image_size`"
                )
