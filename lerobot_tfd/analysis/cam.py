"""Class-activation maps of an encoder, through the `grad-cam` package (pytorch_grad_cam).

An encoder has no class logits, so the CAM explains a stated scalar of the embedding `e(x)`:

* `norm` (default): `|e(x)|`, the size of the embedding -- "where the embedding comes from". For a ResNet
  (ReLU activations, avg-pooled) every weight and activation is >= 0, so a map is never empty;
* `before_after`: the projection `(e(x) - c) . u` onto the before/after direction of the frames being
  analysed, `u = (mean_after - mean_before) / |mean_after - mean_before|`, `c` the midpoint of the two means
  -- "what in the image makes this frame look like after the state change". Grad-CAM only sees the gradient,
  so `c` drops out: a frame whose every cell projects negatively onto `u` gets an empty map (counted as
  uniform by the CAM-mass metric, and reported as `zero_maps`).

Where the map is taken: the encoder's last spatial layer, as its backbone family names it
(`Backbone.cam_layer`, in `lerobot_tfd.encoders`). For a ResNet (R3M) it is the output of the last block of
layer4, the layer the paper's Grad-CAM used, whose grid is the input side / 32 (7x7 at 224, 4x4 at 112); for a
ViT (MVP) or the TimeSformer (EgoVLP, each frame encoded as a one-frame clip) the patch tokens entering the
last block's attention, prefix tokens dropped and the rest reshaped to the patch grid (side / 16).

Methods: `gradcam` (Selvaraju et al.), `gradcam++` (Chattopadhay et al.) and `eigencam` (gradient-free:
the first principal component of the activations; the target is then unused). Maps are made at the encoder's
input (after its resize and centre crop), ReLU-ed and scaled to [0, 1] per frame by the package, as Grad-CAM
is usually shown; `InputGeometry` maps boxes and maps between the original frame and the encoder's input.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor, nn

from lerobot_tfd.analysis.sources import AnalysisInputError
from lerobot_tfd.encoders.registry import FAMILIES
from lerobot_tfd.encoders.tfd_encoder import TFDEncoder

CAM_TARGETS = ("before_after", "norm")


def cam_methods() -> dict[str, type]:
    from pytorch_grad_cam import EigenCAM, GradCAM, GradCAMPlusPlus

    return {"gradcam": GradCAM, "gradcam++": GradCAMPlusPlus, "eigencam": EigenCAM}


# -------------------------------------------------------------------------------------------- targets
class EmbeddingNorm:
    """CAM target: the L2 norm of the embedding."""

    def __call__(self, embedding: Tensor) -> Tensor:
        return embedding.norm(dim=-1)


class EmbeddingProjection:
    """CAM target: `(e - center) . direction`."""

    def __init__(self, direction: Tensor, center: Tensor) -> None:
        self.direction = direction
        self.center = center

    def __call__(self, embedding: Tensor) -> Tensor:
        return ((embedding - self.center.to(embedding)) * self.direction.to(embedding)).sum(dim=-1)


def before_after_direction(embeddings: np.ndarray, after: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit direction from the mean before- to the mean after-state-change embedding, and their midpoint."""
    after = np.asarray(after, dtype=bool)
    if after.all() or not after.any():
        raise AnalysisInputError(
            "the `before_after` CAM target needs frames both before and after the state change; use "
            "`--cam.target=norm` otherwise"
        )
    mean_b, mean_a = embeddings[~after].mean(0), embeddings[after].mean(0)
    diff = mean_a - mean_b
    norm = float(np.linalg.norm(diff))
    if norm == 0:
        raise AnalysisInputError(
            "before and after frames have the same mean embedding: no direction to explain"
        )
    return diff / norm, (mean_a + mean_b) / 2


# ---------------------------------------------------------------------------------------------- layer
class _EmbeddingModel(nn.Module):
    """Normalised input (N, 3, S, S) -> embedding (N, D); the input is made to require grad so the maps exist
    even for a frozen encoder."""

    def __init__(self, encoder: TFDEncoder) -> None:
        super().__init__()
        self.backbone = encoder.backbone

    def forward(self, x: Tensor) -> Tensor:
        if not x.requires_grad:
            x = x.detach().requires_grad_(True)
        return self.backbone.encode_frames(x)[0]


def _as_input_error(reshape: Callable[[Tensor], Tensor]) -> Callable[[Tensor], Tensor]:
    def checked(tokens: Tensor) -> Tensor:
        try:
            return reshape(tokens)
        except ValueError as e:
            raise AnalysisInputError(str(e)) from e

    return checked


def cam_layer(encoder: TFDEncoder) -> tuple[nn.Module, Callable[[Tensor], Tensor] | None, str]:
    """The layer the maps are taken at, the reshape of its output to (N, C, h, w), and the layer's name."""
    try:
        layer, reshape, name = encoder.backbone.cam_layer(encoder.grid_size)
    except ValueError as e:
        expected = [f"{family.kind}'s `{family.cam_layer_name}`" for family in FAMILIES]
        raise AnalysisInputError(
            f"encoder {encoder.backbone_name!r}: {e}: expected {', '.join(expected[:-1])} or {expected[-1]} "
            "(names under the encoder's `backbone`)"
        ) from e
    return layer, None if reshape is None else _as_input_error(reshape), f"backbone.{name}"


# ------------------------------------------------------------------------------------------- geometry
@dataclass(frozen=True)
class InputGeometry:
    """How an original (H, W) frame becomes the encoder's (S, S) input: resize by (sy, sx), crop at
    (top, left) of size `crop`, resize by S / crop. Identity when the frame is already S x S."""

    height: int
    width: int
    size: int
    sy: float
    sx: float
    top: int
    left: int
    crop: int

    @classmethod
    def of(cls, encoder: TFDEncoder, height: int, width: int) -> InputGeometry:
        pre = encoder.preprocess
        size = pre.image_size
        if (height, width) == (size, size):
            return cls(height, width, size, 1.0, 1.0, 0, 0, size)
        short, long = min(height, width), max(height, width)
        r = pre.resize_size
        new_long = int(r * long / short)  # torchvision's resize of the shorter side
        new_h, new_w = (r, new_long) if height <= width else (new_long, r)
        c = pre.crop_size
        top, left = int(round((new_h - c) / 2.0)), int(round((new_w - c) / 2.0))
        return cls(height, width, size, new_h / height, new_w / width, top, left, c)

    def box_to_input(self, box: tuple[float, float, float, float]) -> tuple[float, float, float, float]:
        """(x, y, w, h) in the original frame -> (x0, y0, x1, y1) in the encoder input, clipped to it."""
        k = self.size / self.crop
        x, y, w, h = box
        x0, x1 = ((x * self.sx - self.left) * k, ((x + w) * self.sx - self.left) * k)
        y0, y1 = ((y * self.sy - self.top) * k, ((y + h) * self.sy - self.top) * k)
        clip = lambda v: float(min(max(v, 0.0), self.size))  # noqa: E731
        return clip(x0), clip(y0), clip(x1), clip(y1)

    def mask(self, boxes: list[tuple[float, float, float, float]]) -> np.ndarray:
        """(S, S) bool: input pixels whose centre lies in the union of `boxes` (original-frame x, y, w, h)."""
        centers = np.arange(self.size) + 0.5
        out = np.zeros((self.size, self.size), dtype=bool)
        for box in boxes:
            x0, y0, x1, y1 = self.box_to_input(box)
            rows = (centers >= y0) & (centers < y1)
            cols = (centers >= x0) & (centers < x1)
            out |= rows[:, None] & cols[None, :]
        return out

    def to_original(self, cam: np.ndarray) -> np.ndarray:
        """An (S, S) map on the encoder input -> (H, W) on the original frame (zero outside the crop)."""
        t = torch.from_numpy(np.ascontiguousarray(cam, dtype=np.float32))[None, None]
        h_c, w_c = self.crop / self.sy, self.crop / self.sx
        y0, x0 = self.top / self.sy, self.left / self.sx
        out = np.zeros((self.height, self.width), dtype=np.float32)
        ys, xs = int(round(y0)), int(round(x0))
        hh = min(self.height - ys, max(1, int(round(h_c))))
        ww = min(self.width - xs, max(1, int(round(w_c))))
        resized = torch.nn.functional.interpolate(t, size=(hh, ww), mode="bilinear", align_corners=False)
        out[ys : ys + hh, xs : xs + ww] = resized[0, 0].numpy()
        return out


# ------------------------------------------------------------------------------------------------ maps
def compute_cams(
    encoder: TFDEncoder,
    images: np.ndarray,
    method: str = "gradcam",
    target: str = "norm",
    direction: tuple[np.ndarray, np.ndarray] | None = None,
    batch_size: int = 16,
) -> np.ndarray:
    """CAMs (N, S, S) in [0, 1] at the encoder's input for uint8 images (N, H, W, 3).

    `direction` is `(u, c)` of `before_after_direction` for `target="before_after"`. A frame whose map is all
    zero (no positive evidence at all) comes back all zero.
    """
    methods = cam_methods()
    if method not in methods:
        raise ValueError(f"`cam.method` must be one of {list(methods)}, got {method!r}")
    if target not in CAM_TARGETS:
        raise ValueError(f"`cam.target` must be one of {list(CAM_TARGETS)}, got {target!r}")
    if target == "before_after":
        if direction is None:
            raise ValueError("the `before_after` target needs `direction` (see `before_after_direction`)")
        u, c = (torch.as_tensor(np.asarray(v), dtype=torch.float32) for v in direction)
        scalar: Callable[[Tensor], Tensor] = EmbeddingProjection(u, c)
    else:
        scalar = EmbeddingNorm()
    layer, reshape, _ = cam_layer(encoder)
    model = _EmbeddingModel(encoder)
    was_training = encoder.training
    encoder.eval()
    out = []
    try:
        with methods[method](model=model, target_layers=[layer], reshape_transform=reshape) as cam:
            for start in range(0, len(images), batch_size):
                chunk = torch.from_numpy(np.ascontiguousarray(images[start : start + batch_size]))
                x = encoder.preprocess(chunk)
                maps = cam(input_tensor=x, targets=[scalar] * len(x))
                out.append(np.nan_to_num(np.asarray(maps, dtype=np.float32), nan=0.0))
    finally:
        encoder.train(was_training)
        model.zero_grad(set_to_none=True)
    return np.concatenate(out) if out else np.zeros((0, encoder.image_size, encoder.image_size), np.float32)


@torch.inference_mode()
def embed_frames(encoder: TFDEncoder, images: np.ndarray, batch_size: int = 32) -> np.ndarray:
    """Embeddings (N, D) of uint8 frames (N, H, W, 3), in eval mode."""
    was_training = encoder.training
    encoder.eval()
    out = []
    try:
        for start in range(0, len(images), batch_size):
            chunk = torch.from_numpy(np.ascontiguousarray(images[start : start + batch_size]))
            out.append(encoder(chunk.to(encoder.device)).float().cpu().numpy())
    finally:
        encoder.train(was_training)
    return np.concatenate(out)
