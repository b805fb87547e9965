"""Configuration of `tfd_bc`: behaviour cloning over a (frozen) TFD / R3M / MVP / EgoVLP encoder.

The downstream protocol of the TFD paper is R3M's (Nair et al. 2022, `evaluation/r3meval`): a frozen visual
encoder, one embedding per camera, proprioception appended, BatchNorm over the whole input, an MLP
(256, 256) with tanh, the last layer scaled by 0.01, an MSE loss, Adam at 1e-3 and batch 32.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

from lerobot.configs import FeatureType, NormalizationMode, PreTrainedConfig
from lerobot.optim import AdamConfig
from lerobot.utils.constants import OBS_STATE

logger = logging.getLogger(__name__)

ACTIVATIONS = ("tanh", "relu", "gelu")
VIEW_MISMATCH = ("warn", "error", "ignore")


@PreTrainedConfig.register_subclass("tfd_bc")
@dataclass
class TFDBCConfig(PreTrainedConfig):
    """Configuration class for the TFD behaviour-cloning policy.

    Args:
        n_obs_steps: observation steps per prediction; R3M's protocol uses the current frame only (1).
        chunk_size: actions predicted per call. 1 is R3M's protocol; more predicts a chunk (masked by
            `action_is_pad` at episode ends).
        n_action_steps: actions of a chunk executed before the next prediction (<= `chunk_size`).
        normalization_mapping: per feature type. VISUAL is IDENTITY on purpose: the encoder applies its own
            preprocessing and normalisation and takes images as LeRobot gives them (float [0, 1]); a
            normalised image would be normalised twice. ACTION is MEAN_STD (R3M regresses raw actions; a
            departure that makes the x0.01 last layer start at the mean action for any action scale).
        encoder: a backbone name (`imagenet-efficientnet-lite0`, `r3m-resnet18`, `mvp-vits16`, ...), a
            directory with a saved TFDEncoder (e.g. the output of `lerobot-tfd-train`), or a Hub repo id. The
            default is the ImageNet EfficientNet-Lite0, whose pretrained weights install with the package: a
            frozen encoder must have learnt something (LeRobot's own policies moved to pretrained backbones by
            default, huggingface/lerobot#3202).
        encoder_weights: an original R3M / MVP / EgoVLP checkpoint file to import when `encoder` is a
            backbone name, or `random` for a randomly initialised encoder, on purpose (ablations; the model
            card says so). A backbone with no weights installed (R3M, MVP, EgoVLP) needs one of the two: the
            policy is refused otherwise. Read once, when the policy is first built; saved policies carry the
            weights.
        encoder_image_size: square side the encoder runs at (default: the backbone's own, 224).
        freeze_encoder: keep the encoder fixed (the protocol); its BatchNorm stays in eval mode.
        encoder_lr: learning rate of the encoder when it is trained (default: `optimizer_lr`).
        image_keys: the cameras to use, in order (default: every VISUAL input). One embedding per camera,
            concatenated.
        use_proprio: append `observation.state` to the embeddings. None: when the data has it; True: require
            it; False: ignore it. The paper uses it on Adroit and the Fanuc arm; R3M's code on every suite.
        hidden_dims: widths of the MLP's hidden layers.
        activation: `tanh` (R3M), `relu` or `gelu`.
        input_batchnorm: BatchNorm1d over [embeddings, proprio] before the MLP (R3M's FCNetwork).
        last_layer_scale: factor on the last layer's initial weights and bias (R3M: 0.01).
        embedding_cache: cache encoder outputs by the batch's frame `index` and camera while training. Used
            only when the encoder is frozen; turns itself off (with a warning) if a frame's pixels change
            between visits, as they do under image augmentation.
        optimizer_lr, optimizer_weight_decay: Adam, as R3M's protocol.
        view_mismatch: what evaluating on another view than the training data's does: `warn` (loudly, once
            per camera), `error` (raise) or `ignore`. The env plugins tag their view; see
            `lerobot_tfd.envs.views`.
        eval_channels_last: run the encoder in channels-last memory layout when selecting actions (~20 %
            faster for convolutional backbones on CPU; the same numbers to float rounding). Training is
            unchanged.
        eval_autocast: `bfloat16` (or `float16` on CUDA) runs the encoder under autocast when selecting
            actions -- about 2x faster on CPUs with AMX / AVX-512-BF16 and on GPUs, at bf16 precision
            (features within ~1e-2 relative of float32's). Its convolution and linear weights are cast once
            an episode, into an evaluation copy of the encoder (autocast's own numbers, without its per-call
            cast).
            Null (default): full precision.
        resolved_encoder: filled in when the policy is first built -- the architecture `encoder` resolved
            to, so a saved policy is rebuilt without the network or the original checkpoint (and `"weights":
            "random"` when `encoder_weights` made it random on purpose).
        train_suite, train_views, train_task: filled in from the training dataset's `meta/tfd_record.json`
            (written by `lerobot-tfd-record`): the suite, the camera of each image key and the task. None for
            other datasets.
        weights_sha256: filled in when the policy is saved -- the content hash of its `model.safetensors`,
            checked when it is loaded (a damaged or truncated file is refused, naming it).
        embedding_keys: filled in from a dataset written by `lerobot-tfd-embed` (`meta/tfd_embeddings.json`):
            {camera key: embedding key}. Training batches then carry each camera's embedding, made by this
            very encoder (checked), and no image; evaluation encodes the env's frames as always.
    """

    # Input / output structure.
    n_obs_steps: int = 1
    chunk_size: int = 1
    n_action_steps: int = 1

    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: {
            "VISUAL": NormalizationMode.IDENTITY,
            "STATE": NormalizationMode.MEAN_STD,
            "ACTION": NormalizationMode.MEAN_STD,
        }
    )

    # Visual encoder.
    encoder: str = "imagenet-efficientnet-lite0"
    encoder_weights: str | None = None
    encoder_image_size: int | None = None
    freeze_encoder: bool = True
    encoder_lr: float | None = None
    image_keys: list[str] | None = None
    use_proprio: bool | None = None

    # Head (R3M's FCNetwork).
    hidden_dims: list[int] = field(default_factory=lambda: [256, 256])
    activation: str = "tanh"
    input_batchnorm: bool = True
    last_layer_scale: float = 0.01

    # Training.
    embedding_cache: bool = True
    optimizer_lr: float = 1e-3
    optimizer_weight_decay: float = 0.0

    # Evaluation.
    view_mismatch: str = "warn"
    eval_channels_last: bool = True
    eval_autocast: str | None = None

    # Filled in by the policy; not meant to be set by hand.
    resolved_encoder: dict | None = None
    train_suite: str | None = None
    train_views: dict[str, str] | None = None
    train_task: str | None = None
    weights_sha256: str | None = None
    embedding_keys: dict[str, str] | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.n_obs_steps != 1:
            raise ValueError(
                f"`n_obs_steps` must be 1 (R3M's protocol uses the current frame); got {self.n_obs_steps=}"
            )
        if self.chunk_size < 1:
            raise ValueError(f"`chunk_size` must be >= 1, got {self.chunk_size=}")
        if not 1 <= self.n_action_steps <= self.chunk_size:
            raise ValueError(
                "`n_action_steps` must be between 1 and `chunk_size`; got "
                f"{self.n_action_steps=}, {self.chunk_size=}"
            )
        if not self.hidden_dims or any(int(d) < 1 for d in self.hidden_dims):
            raise ValueError(
                f"`hidden_dims` must be a non-empty list of positive widths, got {self.hidden_dims=}"
            )
        if self.eval_autocast not in (None, "bfloat16", "float16"):
            raise ValueError(f"`eval_autocast` must be null, bfloat16 or float16, got {self.eval_autocast!r}")
        if self.view_mismatch not in VIEW_MISMATCH:
            raise ValueError(f"`view_mismatch` must be one of {VIEW_MISMATCH}, got {self.view_mismatch=}")
        if self.activation not in ACTIVATIONS:
            raise ValueError(f"`activation` must be one of {ACTIVATIONS}, got {self.activation=}")
        visual = self.normalization_mapping.get("VISUAL", NormalizationMode.IDENTITY)
        if visual is not NormalizationMode.IDENTITY:
            raise ValueError(
                "`normalization_mapping['VISUAL']` must be IDENTITY: the encoder normalises images itself, "
                f"so a normalised image would be normalised twice (got {visual})"
            )

    def get_optimizer_preset(self) -> AdamConfig:
        return AdamConfig(lr=self.optimizer_lr, weight_decay=self.optimizer_weight_decay)

    def get_scheduler_preset(self) -> None:
        return None

    @property
    def camera_keys(self) -> list[str]:
        """The cameras the policy encodes, in order."""
        return list(self.image_keys) if self.image_keys else list(self.image_features)

    @property
    def proprio_enabled(self) -> bool:
        if self.use_proprio is False:
            return False
        return OBS_STATE in (self.input_features or {})

    def validate_features(self) -> None:
        # privileged simulator state (`observation.environment_state`, recorded for readouts such as the state
        # probe) is never an input of this policy: dropped here, so neither the model nor its processors see
        # it
        for key in [k for k, f in (self.input_features or {}).items() if f.type is FeatureType.ENV]:
            del self.input_features[key]
            logger.info("tfd_bc: `%s` (simulator state) is not a policy input; left out", key)
        images = self.image_features
        if not images:
            raise ValueError(
                "tfd_bc needs at least one camera (a VISUAL input feature such as `observation.image`); the "
                f"inputs are {sorted(self.input_features or {})}"
            )
        missing = [key for key in self.camera_keys if key not in images]
        if missing:
            raise ValueError(
                f"`image_keys` names cameras the data does not have: {missing}; the data's cameras are "
                f"{sorted(images)}"
            )
        for key in self.camera_keys:
            shape = tuple(images[key].shape)
            if len(shape) != 3 or shape[0] != 3:
                raise ValueError(
                    f"camera `{key}` has shape {shape}; the encoder takes RGB images (3, H, W) -- 3 channels"
                )
        if self.use_proprio and OBS_STATE not in (self.input_features or {}):
            raise ValueError(
                f"`use_proprio=true` but the data has no `{OBS_STATE}` (inputs: "
                f"{sorted(self.input_features or {})}); set `--policy.use_proprio=false` or use data with "
                "proprioception"
            )
        if self.proprio_enabled and self.input_features[OBS_STATE].type is not FeatureType.STATE:
            raise ValueError(
                f"`{OBS_STATE}` must be a STATE feature, got {self.input_features[OBS_STATE].type}"
            )
        if self.action_feature is None:
            raise ValueError(
                f"tfd_bc needs an `action` output feature; outputs are {sorted(self.output_features or {})}"
            )

    @property
    def observation_delta_indices(self) -> None:
        return None

    @property
    def action_delta_indices(self) -> list[int]:
        return list(range(self.chunk_size))

    @property
    def reward_delta_indices(self) -> None:
        return None
