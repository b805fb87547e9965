"""What every backbone yields, whatever its family.

A backbone takes normalised images at its input size and gives, per frame, one global feature and a dense
grid of patch (ViT) or feature-map-cell (ResNet) features:

    forward_frames(x)  x: (N, 3, H, W) normalised  ->  global (N, D), dense (N, P, D)
    forward_clip(x)    x: (B, T, 3, H, W)          ->  ClipFeatures

Image backbones encode the T frames of a clip independently (the paper's appendix: "T encoder networks");
the TimeSformer overrides `forward_clip` to attend across frames.
"""

from __future__ import annotations

from dataclasses import dataclass

from torch import Tensor, nn


@dataclass
class ClipFeatures:
    """Features of a batch of clips.

    Attributes:
        frame_global: (B, T, D) one global feature per frame (ResNet: avg-pooled layer4; ViT: CLS after the
            final norm; TimeSformer: see `SpaceTimeTransformer.forward_clip`).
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
    """Base class of the three backbone families (see the module docstring for the contract)."""

    embed_dim: int
    is_video: bool = False

    @property
    def num_features(self) -> int:
        """timm's name for the width of the pooled feature."""
        return self.embed_dim

    @property
    def feature_info(self) -> list[dict]:
        """timm-style description of the dense map: the module that makes it, channels and reduction."""
        raise NotImplementedError

    def grid_size(self, image_size: int) -> tuple[int, int]:
        """(h, w) of the dense features for a square input of side `image_size`."""
        raise NotImplementedError

    def forward_frames(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """Normalised images (N, 3, H, W) -> global (N, D), dense (N, P, D)."""
        raise NotImplementedError

    def forward_clip(self, x: Tensor) -> ClipFeatures:
        """Normalised clips (B, T, 3, H, W) -> `ClipFeatures`; frames encoded one by one."""
        b, t = x.shape[:2]
        glob, dense = self.forward_frames(x.flatten(0, 1))  # (B*T, D), (B*T, P, D)
        frame_global = glob.unflatten(0, (b, t))  # (B, T, D)
        return ClipFeatures(
            frame_global=frame_global,
            dense=dense.unflatten(0, (b, t)),  # (B, T, P, D)
            clip_global=frame_global.mean(dim=1),  # (B, D)
            grid=self.grid_size(x.shape[-1]),
        )

    def forward(self, x: Tensor) -> Tensor:
        """Normalised images (N, 3, H, W) -> global features (N, D)."""
        return self.forward_frames(x)[0]


def ceil_halvings(size: int, times: int) -> int:
    """`size` after `times` stride-2 layers that pad to keep ceil(size / 2) (ResNet's stem and stages)."""
    for _ in range(times):
        size = (size + 1) // 2
    return size


def trunc_normal_init(module: nn.Module) -> None:
    """ViT-style initialisation: truncated normal (std 0.02) linears, unit LayerNorms."""
    if isinstance(module, nn.Linear):
        nn.init.trunc_normal_(module.weight, std=0.02)
        if module.bias is not None:
            nn.init.zeros_(module.bias)
    elif isinstance(module, nn.LayerNorm):
        nn.init.ones_(module.weight)
        nn.init.zeros_(module.bias)
