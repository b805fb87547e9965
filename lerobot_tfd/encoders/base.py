"""What every backbone yields and knows about itself, whatever its family.

A backbone family is one `Backbone` subclass in its own module, listed in `registry.FAMILIES`; it carries
everything the package needs to know about it, so nothing outside `lerobot_tfd.encoders` asks which family
it holds. What a backbone computes:

    forward(x)                x: (N, 3, H, W) normalised  ->  global (N, D)
    encode_frames(x)          x: (N, 3, H, W) normalised  ->  global (N, D), dense (N, P, D)
    encode_clips(x, mode)     x: (B, T, 3, H, W)          ->  ClipFeatures
    forward_features(x)       the family's native unpooled features (timm's meaning: a ResNet's layer4 map,
                              a transformer's tokens after the final norm)

Image backbones encode the T frames of a clip independently (the paper's appendix: "T encoder networks");
the TimeSformer overrides `encode_clips` to attend across frames.

What a family declares (class attributes and class methods; the defaults here fit most):

    family                      its name, saved in config.json and used as a model-card tag
    variants                    its public backbones, one `BackboneSpec` each
    build(spec, size, frames)   the randomly initialised module of one variant
    kind, card_description      how error messages and the model card name it
    feature_module              the module whose output is the dense map (timm's `feature_info` module)
    patch_size | stride         the dense map's reduction: a token family's patch side (input sides must be
                                multiples of it; the grid is side / patch), or a convolutional family's total
                                stride (its stride-2 layers pad, so the map is side / stride rounded up);
                                `grid_size` and `feature_info` follow from it
    check_image_size(...)       the input sides it takes (`min_image_size`, `patch_size`)
    dense_is_conv_map           dense features are a conv map (the fusion adapter adds encoder layers)
    cam_layer_name, cam_layer(grid)     where Grad-CAM takes its maps
    checkpoint_layout, checkpoint_evidence(keys), checkpoint_size_hint(sd, spec), adapt_checkpoint(...)
                                how its original checkpoint files hold the weights (`checkpoints.py`)
    default_weights(spec)       the checkpoint `TFDEncoder.from_backbone` imports when given none (default:
                                None, random initialisation; the ImageNet family: its installed wheel's file)
"""

from __future__ import annotations

from collections.abc import Callable, Collection, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar

from timm.layers import resample_abs_pos_embed
from torch import Tensor, nn

from lerobot_tfd.errors import UserInputError

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

CLIP_MODES = ("joint", "frames")

# A Grad-CAM layer: the module, the reshape of its output to (N, C, h, w) (None: already a map), its name
# under the backbone (`convnet.layer4[-1]`).
CamLayer = tuple[nn.Module, Callable[[Tensor], Tensor] | None, str]


@dataclass(frozen=True)
class BackboneSpec:
    """What a backbone name means.

    Args:
        name: the public name, e.g. `r3m-resnet18`.
        family: the `Backbone.family` it belongs to (whose checkpoints it imports): `r3m` (R3M's ResNets),
            `mvp` (MVP's MAE ViTs), `egovlp` (EgoVLP's Frozen-in-Time TimeSformer).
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
    family: str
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


class CheckpointError(UserInputError):
    """A checkpoint file that cannot be imported, with the file and the reason in the message (raised by
    `checkpoints.py` and by a family's `adapt_checkpoint`)."""


@dataclass(frozen=True)
class CheckpointLayout:
    """How a family's original checkpoint files hold its weights (read by `checkpoints.py`).

    Args:
        containers: top-level keys that may hold the state dict, tried in order (none: the file is flat).
        wrappers: key prefixes (after DataParallel's `module.`) under which a bigger model keeps the
            backbone; a file that has one keeps everything else outside it, and that is dropped.
        target_prefix: where the family's module keeps the weights (R3M's ResNet: `convnet.`).
        markers: key fragments that together identify this family's state dicts: each one occurs in some
            key. More markers is more specific evidence (see `Backbone.checkpoint_evidence`).
        own_container: a top-level key that only this family's files have; it identifies them by itself.
        foreign: key prefixes of parts this family's files carry besides the backbone (a language head, a
            mask token), dropped on import in addition to the heads and decoders any file may carry.
    """

    containers: tuple[str, ...] = ("state_dict",)
    wrappers: tuple[str, ...] = ()
    target_prefix: str = ""
    markers: tuple[str, ...] = ()
    own_container: str | None = None
    foreign: tuple[str, ...] = ()


@dataclass
class ClipFeatures:
    """Features of a batch of clips.

    Attributes:
        frame_global: (B, T, D) one global feature per frame (ResNet: avg-pooled layer4; ViT: CLS after the
            final norm; TimeSformer: see `SpaceTimeTransformer.encode_clips`).
        dense: (B, T, P, D) patch tokens / layer4 cells of every frame, P = grid[0] * grid[1], row-major.
        clip_global: (B, D) one feature for the whole clip (TimeSformer: the shared CLS token; image
            backbones: the mean of `frame_global` over time).
        grid: (h, w) of the dense features.
    """

    frame_global: Tensor
    dense: Tensor
    clip_global: Tensor
    grid: tuple[int, int]


class Backbone(nn.Module):
    """Base class of the backbone families (see the module docstring for the contract)."""

    # ------------------------------------------------------------------------------------- what a family is
    family: ClassVar[str] = ""
    variants: ClassVar[tuple[BackboneSpec, ...]] = ()
    kind: ClassVar[str] = "a custom backbone"  # "it looks like {kind} checkpoint"
    card_description: ClassVar[str] = ""  # the model card's "{card_description}, with its preprocessing"
    checkpoint_layout: ClassVar[CheckpointLayout] = CheckpointLayout()
    cam_layer_name: ClassVar[str] = ""  # under the backbone, e.g. `convnet.layer4[-1]`
    dense_is_conv_map: ClassVar[bool] = False  # dense = the cells of a conv feature map, not tokens
    min_image_size: ClassVar[int] = 32
    # The dense map (see the module docstring): the module that makes it and its reduction, one of the two.
    feature_module: ClassVar[str] = ""
    patch_size: ClassVar[int | None] = None  # token families: input sides are multiples of it
    stride: ClassVar[int | None] = None  # convolutional families: the map is ceil(side / stride)

    embed_dim: int
    is_video: bool = False

    @classmethod
    def build(cls, spec: BackboneSpec, image_size: int, num_frames: int) -> Backbone:
        """A randomly initialised module for `spec` at `image_size` (no weights are downloaded)."""
        raise NotImplementedError

    @classmethod
    def check_image_size(cls, image_size: int, name: str) -> None:
        """Refuse an input side this family cannot run at (a `ValueError`); `name` is the backbone's."""
        if image_size < cls.min_image_size:
            raise ValueError(f"`image_size` must be at least {cls.min_image_size}, got {image_size}")
        if cls.patch_size and image_size % cls.patch_size:
            raise ValueError(
                f"`image_size` must be a multiple of the patch size {cls.patch_size} for {name!r}, "
                f"got {image_size}"
            )

    @classmethod
    def default_weights(cls, spec: BackboneSpec) -> Path | None:
        """The original checkpoint `TFDEncoder.from_backbone` imports for `spec` when given no `weights`:
        None (random initialisation) unless the family ships pretrained weights with an installed package --
        then that file, or an `ImportError` naming the package to install."""
        return None

    # -------------------------------------------------------------------------------------------- features
    @property
    def num_features(self) -> int:
        """timm's name for the width of the pooled feature."""
        return self.embed_dim

    @classmethod
    def reduction(cls) -> int:
        """Input pixels per cell of the dense map along each side: `patch_size` or `stride`."""
        reduction = cls.patch_size or cls.stride
        if not reduction:
            raise NotImplementedError(
                f"{cls.__name__} declares neither `patch_size` nor `stride`: declare one, or override "
                "`grid_size` and `feature_info`"
            )
        return reduction

    @property
    def feature_info(self) -> list[dict]:
        """timm-style description of the dense map: the module that makes it, channels and reduction."""
        return [{"module": self.feature_module, "num_chs": self.embed_dim, "reduction": self.reduction()}]

    def grid_size(self, image_size: int) -> tuple[int, int]:
        """(h, w) of the dense features for a square input of side `image_size`: side / patch for a token
        family (whose sides `check_image_size` keeps to multiples), side / stride rounded up for a
        convolutional one."""
        reduction = self.reduction()
        side = image_size // reduction if self.patch_size else -(-image_size // reduction)
        return side, side

    def forward_features(self, x: Tensor) -> Tensor:
        """The family's native unpooled features of normalised input (timm's meaning; shape per family)."""
        raise NotImplementedError

    def encode_frames(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """Normalised images (N, 3, H, W) -> global (N, D), dense (N, P, D)."""
        raise NotImplementedError

    def encode_clips(self, x: Tensor, mode: str = "joint") -> ClipFeatures:
        """Normalised clips (B, T, 3, H, W) -> `ClipFeatures`.

        `mode="joint"` encodes a clip the backbone's own way (a video backbone attends across its frames),
        `mode="frames"` every frame alone. An image backbone encodes frames one by one either way.
        """
        if mode not in CLIP_MODES:
            raise ValueError(f"`mode` must be 'joint' or 'frames', got {mode!r}")
        b, t = x.shape[:2]
        glob, dense = self.encode_frames(x.flatten(0, 1))  # (B*T, D), (B*T, P, D)
        frame_global = glob.unflatten(0, (b, t))  # (B, T, D)
        return ClipFeatures(
            frame_global=frame_global,
            dense=dense.unflatten(0, (b, t)),  # (B, T, P, D)
            clip_global=frame_global.mean(dim=1),  # (B, D)
            grid=self.grid_size(x.shape[-1]),
        )

    def forward(self, x: Tensor) -> Tensor:
        """Normalised images (N, 3, H, W) -> global features (N, D)."""
        return self.encode_frames(x)[0]

    # -------------------------------------------------------------------------------------------- Grad-CAM
    def cam_layer(self, grid: tuple[int, int]) -> CamLayer:
        """Where Grad-CAM takes its maps, for dense features of `grid`: the module, the reshape of its output
        to (N, C, *grid) (None when it is a map already) and its name (`cam_layer_name`). A family without a
        spatial map raises a `ValueError`."""
        raise ValueError(f"{type(self).__name__} has no spatial map for Grad-CAM")

    # ---------------------------------------------------------------------------------- original checkpoints
    @classmethod
    def checkpoint_evidence(cls, keys: Collection[str]) -> int:
        """How specifically state-dict `keys` look like this family's: 0 not at all, else the number of
        `checkpoint_layout.markers` (all of which occur). The family with the strongest evidence wins."""
        markers = cls.checkpoint_layout.markers
        if markers and all(any(marker in key for key in keys) for marker in markers):
            return len(markers)
        return 0

    @classmethod
    def checkpoint_size_hint(cls, state_dict: Mapping[str, Tensor], spec: BackboneSpec) -> str:
        """'; the file holds ...: use backbone ...' when a checkpoint (keys as the module names them) is of
        another size of this family than `spec`; '' when there is nothing to say."""
        return ""

    @classmethod
    def adapt_checkpoint(
        cls, state_dict: dict[str, Tensor], target: Mapping[str, Tensor], temporal_fix: str = "zeros"
    ) -> list[str]:
        """Fit a checkpoint (keys as in the file, prefixes stripped) to the module's `target` state dict in
        place -- position embeddings at another image size or frame count; returns what was adapted.
        `temporal_fix`: how a video backbone extends a shorter temporal embedding (`zeros` or `interp`)."""
        return []


# -------------------------------------------------------------------------------------------------- helpers
def trunc_normal_init(module: nn.Module) -> None:
    """ViT-style initialisation: truncated normal (std 0.02) linears, unit LayerNorms."""
    if isinstance(module, nn.Linear):
        nn.init.trunc_normal_(module.weight, std=0.02)
        if module.bias is not None:
            nn.init.zeros_(module.bias)
    elif isinstance(module, nn.LayerNorm):
        nn.init.ones_(module.weight)
        nn.init.zeros_(module.bias)


def tokens_to_grid(grid: tuple[int, int], prefix: int) -> Callable[[Tensor], Tensor]:
    """Grad-CAM reshape of a token layer's output: (N, prefix + h*w, D) -> (N, D, h, w), prefix dropped."""

    def reshape(tokens: Tensor) -> Tensor:
        patches = tokens[:, prefix:]
        if patches.shape[1] != grid[0] * grid[1]:
            raise ValueError(
                f"the CAM layer gives {patches.shape[1]} patch tokens, expected {grid[0]}x{grid[1]}"
            )
        return patches.reshape(patches.shape[0], grid[0], grid[1], patches.shape[2]).permute(0, 3, 1, 2)

    return reshape


def resample_pos_embed(
    state_dict: dict[str, Tensor], target: Mapping[str, Tensor], key: str, target_key: str
) -> list[str]:
    """Resample a checkpoint's `pos_embed` (one prefix token) to the grid of the module's, in place."""
    if key not in state_dict or target_key not in target:
        return []
    have, want = state_dict[key], target[target_key]
    if have.ndim == 3 and have.shape[1] != want.shape[1] and have.shape[2] == want.shape[2]:
        side = int(round((want.shape[1] - 1) ** 0.5))
        state_dict[key] = resample_abs_pos_embed(have.float(), new_size=[side, side], num_prefix_tokens=1)
        return [f"pos_embed resampled from {have.shape[1] - 1} to {want.shape[1] - 1} patches"]
    return []


def embed_width_hint(
    family: type[Backbone], state_dict: Mapping[str, Tensor], spec: BackboneSpec, key: str
) -> str:
    """The size hint of a transformer family: the file's embedding width (last axis of `key`) against the
    backbone's, naming the family's variant of that width when there is exactly one."""
    pos = state_dict.get(key)
    if pos is None or pos.shape[-1] == spec.embed_dim:
        return ""
    names = [v.name for v in family.variants if v.embed_dim == pos.shape[-1]]
    use = f": use backbone {names[0]!r}" if len(names) == 1 else ""
    return f"; the file's embedding width is {pos.shape[-1]}, the backbone's {spec.embed_dim}{use}"
