"""Turning whatever images a caller has into what a backbone was trained on.

Accepted: a batch `(N, 3, H, W)` or `(N, H, W, 3)` (clips: one more leading axis), `uint8` in [0, 255] or
floating point in [0, 1], any size. Produced: float `(N, 3, S, S)` at the backbone's input side S,
normalised with its mean and std. Resizing follows the backbone's evaluation recipe (shorter side to
`resize_size`, centre crop `crop_size`, then to S if the crop differs) and is skipped when the input is
already S x S -- the R3M rule (`obs_shape != [3, 224, 224]`), and the common case costs one fused
multiply-add.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn
from torchvision.transforms import v2

FLOAT_RANGE_SLACK = 0.01  # resampling overshoot tolerated around [0, 1]


class ImagePreprocessor(nn.Module):
    """Layout, dtype, size and normalisation checks and conversion for one backbone.

    Args:
        image_size: the square side S the backbone runs at.
        resize_size, crop_size: the evaluation recipe (see the module docstring).
        mean, std: per-channel normalisation of [0, 1] images.
        check_range: raise on float images outside [0, 1] (costs one min/max reduction).
    """

    def __init__(
        self,
        image_size: int,
        resize_size: int,
        crop_size: int,
        mean: tuple[float, float, float],
        std: tuple[float, float, float],
        check_range: bool = True,
    ) -> None:
        super().__init__()
        self.image_size = image_size
        self.resize_size = resize_size
        self.crop_size = crop_size
        self.check_range = check_range
        mean_t = torch.tensor(mean).view(1, 3, 1, 1)
        std_t = torch.tensor(std).view(1, 3, 1, 1)
        # x_norm = x * scale + shift, with x in [0, 1] (float input) or [0, 255] (uint8 input).
        self.register_buffer("scale", 1.0 / std_t, persistent=False)
        self.register_buffer("shift", -mean_t / std_t, persistent=False)
        self.register_buffer("scale_u8", 1.0 / (255.0 * std_t), persistent=False)

    @staticmethod
    def to_channels_first(images: Tensor, name: str = "images", rank: int = 4) -> Tensor:
        """Validate rank, dtype and channels; return a channels-first view (N, 3, H, W) / (B, T, 3, H, W)."""
        if not isinstance(images, Tensor):
            raise TypeError(f"`{name}` must be a torch.Tensor, got {type(images).__name__}")
        if images.ndim != rank:
            layout = "(N, 3, H, W) or (N, H, W, 3)" if rank == 4 else "(B, T, 3, H, W) or (B, T, H, W, 3)"
            extra = " -- add a batch axis with images[None]" if images.ndim == rank - 1 else ""
            raise ValueError(
                f"`{name}` must have rank {rank}, {layout}; got shape {tuple(images.shape)}{extra}"
            )
        if images.dtype != torch.uint8 and not images.dtype.is_floating_point:
            raise TypeError(
                f"`{name}` must be uint8 in [0, 255] or floating point in [0, 1]; got dtype {images.dtype}"
            )
        if images.numel() == 0:
            empty = [i for i, n in enumerate(images.shape) if n == 0]
            what = "is an empty batch" if empty[0] < rank - 3 else "have 0 pixels"
            raise ValueError(f"`{name}` {what} (shape {tuple(images.shape)}); nothing to encode")
        channel_axis = rank - 3
        if images.shape[channel_axis] == 3:
            return images
        if images.shape[-1] == 3:
            return images.movedim(-1, channel_axis)
        raise ValueError(
            f"`{name}` must have 3 (RGB) channels, either at axis {channel_axis} (CHW) or last (HWC); "
            f"got shape {tuple(images.shape)}"
        )

    def forward(self, images: Tensor) -> Tensor:
        """(N, 3, H, W) or (N, H, W, 3), uint8 or float -> normalised float (N, 3, S, S)."""
        x = self.to_channels_first(images)
        x = x.to(self.scale.device, non_blocking=True)
        is_u8 = x.dtype == torch.uint8
        if not is_u8 and self.check_range:
            lo, hi = torch.aminmax(x.detach())
            lo, hi = float(lo), float(hi)
            if math.isnan(lo) or math.isnan(hi):
                raise ValueError("`images` contain NaN values; expected float images in [0, 1]")
            if lo < -FLOAT_RANGE_SLACK:
                raise ValueError(
                    f"`images` are float with values down to {lo:.3g}; expected [0, 1] -- the encoder "
                    "normalises itself, so pass unnormalised images (set LeRobot's VISUAL normalisation to "
                    "IDENTITY)"
                )
            if hi > 1.0 + FLOAT_RANGE_SLACK:
                raise ValueError(
                    f"`images` are float with values up to {hi:.3g}; expected [0, 1] -- pass uint8 for "
                    "[0, 255] images, or divide by 255"
                )
        x = x.to(self.scale.dtype)
        size = self.image_size
        if x.shape[-2:] != (size, size):
            if is_u8:
                x = x / 255.0
                is_u8 = False
            x = v2.functional.resize(x, [self.resize_size], antialias=True)
            x = v2.functional.center_crop(x, [self.crop_size])
            if self.crop_size != size:
                x = v2.functional.resize(x, [size, size], antialias=True)
        if is_u8:
            return torch.addcmul(self.shift, x, self.scale_u8)
        return torch.addcmul(self.shift, x, self.scale)
