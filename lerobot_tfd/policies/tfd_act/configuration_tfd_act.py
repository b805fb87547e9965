"""Configuration of `tfd_act`: LeRobot's ACT (`ACTConfig`, every field of it) with a TFDEncoder as its vision
backbone.

    lerobot-train --policy.type=tfd_act --policy.encoder=outputs/tfd_lite0 --dataset.repo_id=... \\
        --dataset.root=...

What changes against `act`: the backbone is `--policy.encoder` (a backbone name, a saved `TFDEncoder` or
`lerobot-tfd-train` output, or a Hub id; `--policy.encoder_weights` imports an original R3M / MVP / EgoVLP
checkpoint into a backbone name) instead of a torchvision ResNet; the encoder normalises images itself, so
VISUAL normalisation is IDENTITY and `pretrained_backbone_weights` is null (nothing is downloaded when the
policy is built); ACT's own backbone options (`vision_backbone`, `pretrained_backbone_weights`,
`replace_final_stride_with_dilation`) are refused, naming `--policy.encoder`. As in ACT, the backbone trains
at `optimizer_lr_backbone` with its BatchNorm frozen; `freeze_encoder=true` keeps it fixed (R3M's protocol).
Privileged simulator state (`observation.environment_state`) is no input unless `use_env_state=true`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from lerobot.configs import NormalizationMode, PreTrainedConfig
from lerobot.policies.act.configuration_act import ACTConfig

from lerobot_tfd.policies.backbone_host import HostEncoderFields, check_host_config, check_host_features

# ACT's backbone options and the only values tfd_act accepts for them (the encoder replaces the backbone)
ACT_BACKBONE_OPTIONS = {
    "vision_backbone": "resnet18",
    "pretrained_backbone_weights": None,
    "replace_final_stride_with_dilation": False,
}


@PreTrainedConfig.register_subclass("tfd_act")
@dataclass
class TFDACTConfig(HostEncoderFields, ACTConfig):
    """ACT with a TFD encoder (see the module docstring).

    Args:
        encoder: a backbone name (`imagenet-efficientnet-lite0`, `r3m-resnet18`, `mvp-vits16`, ...), a saved
            TFDEncoder directory (or a `lerobot-tfd-train` output), or a Hub id. A backbone name without
            weights installed needs `encoder_weights`.
        encoder_weights: an original R3M / MVP / EgoVLP checkpoint file to import when `encoder` is a backbone
            name, or `random` for a randomly initialised encoder, on purpose.
        encoder_image_size: square side the encoder runs at (default: the backbone's own, 224).
        freeze_encoder: keep the encoder fixed (no parameter of it is trained); otherwise it trains at
            `optimizer_lr_backbone`, as ACT's ResNet does. BatchNorm never trains either way.
        use_env_state: take `observation.environment_state` (privileged simulator state) as an input.
        resolved_encoder, train_suite, train_views, train_task, weights_sha256: filled in by the policy.
    """

    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: {
            "VISUAL": NormalizationMode.IDENTITY,
            "STATE": NormalizationMode.MEAN_STD,
            "ACTION": NormalizationMode.MEAN_STD,
        }
    )
    pretrained_backbone_weights: str | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        check_host_config(self, "ACT", ACT_BACKBONE_OPTIONS)

    def validate_features(self) -> None:
        check_host_features(self)
        super().validate_features()
