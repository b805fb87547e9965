"""Trivial baselines of the FHO perceptual metrics: what a model scores that ignores the frames. Fitted on the
training split's annotations (no frame decoded), they answer every evaluated batch with model-like outputs, so
`FHOMetrics` scores them exactly as it scores the model, on the same clips:

* OSCC -- `majority class`: the training split's more frequent label for every clip;
* PNR -- `mean keyframe`: the frame nearest the training split's mean relative position of the point of no
  return, and `centre frame`: the middle sampled frame;
* SCOD -- `mean box`: one detection per class, at the training split's mean box of that class (normalised
  centre x, centre y, width, height, in the evaluation's resize-and-centre-crop geometry), all at one score.

    baselines = FHOBaselines.fit(train_dataset)
    for name, outputs in baselines.outputs(batch, num_frames=8).items():
        metrics[name].update(outputs, batch)
"""

from __future__ import annotations

import logging
import math
from collections import defaultdict
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from lerobot_tfd.data import contract
from lerobot_tfd.data.fho_dataset import MIN_BOX_PX, MIN_VISIBLE

logger = logging.getLogger(__name__)

OSCC_BASELINE = "majority class"
PNR_BASELINES = ("mean keyframe", "centre frame")
SCOD_BASELINE = "mean box"
_CONFIDENT = 20.0  # logit gap that makes a one-hot prediction


def eval_box(x: float, y: float, w: float, h: float, width: int, height: int, size: int) -> np.ndarray | None:
    """A box in pixels of a (width, height) frame as the evaluation's targets hold it -- shorter side resized
    to `size` (torchvision's rounding), centre crop of `size`, clamped -- as normalised cxcywh; None where the
    evaluation drops it (under `MIN_BOX_PX` on a side, or less than `MIN_VISIBLE` of it inside the crop)."""
    new_w, new_h = (
        (size, int(size * height / width)) if width <= height else (int(size * width / height), size)
    )
    left, top = (new_w - size) // 2, (new_h - size) // 2
    sx, sy = new_w / width, new_h / height
    raw = np.array([x * sx - left, y * sy - top, (x + w) * sx - left, (y + h) * sy - top])
    x0, y0, x1, y1 = np.clip(raw, 0, size)
    area_before = max((raw[2] - raw[0]) * (raw[3] - raw[1]), 1e-6)
    if min(x1 - x0, y1 - y0) < MIN_BOX_PX or (x1 - x0) * (y1 - y0) < MIN_VISIBLE * area_before:
        return None
    return np.array([(x0 + x1) / 2, (y0 + y1) / 2, x1 - x0, y1 - y0]) / size


@dataclass(frozen=True)
class FHOBaselines:
    """The baselines' parameters, from a training split: `oscc_majority` (0/1) and `oscc_positive_share`;
    `pnr_mean_position` in [0, 1] (NaN without state-change clips); `scod_mean_boxes` {class index: normalised
    cxcywh}; `classes` the SCOD classes; `notes` what could not be fitted, said once."""

    oscc_majority: int = 0
    oscc_positive_share: float = math.nan
    pnr_mean_position: float = math.nan
    scod_mean_boxes: dict[int, tuple[float, float, float, float]] = field(default_factory=dict)
    classes: tuple[str, ...] = contract.SCOD_CLASSES
    notes: tuple[str, ...] = ()

    @classmethod
    def fit(cls, train: Any, image_size: int | None = None) -> FHOBaselines:
        """Fit on an `FHODataset` of the training split (its annotations only)."""
        size = int(image_size or train.image_size)
        labels, positions, boxes = [], [], defaultdict(list)
        for kind, item in train.items:
            if kind == "oscc":
                labels.append(int(item.state_change))
                if item.state_change and item.end_frame > item.start_frame:
                    positions.append(
                        (item.pnr_frame - item.start_frame) / (item.end_frame - item.start_frame)
                    )
                continue
            for box in item.boxes:
                name = contract.EGO4D_OBJECT_TYPES.get(box.object_type, box.object_type)
                if name in train.classes:
                    b = eval_box(box.x, box.y, box.width, box.height, item.width, item.height, size)
                    if b is not None:
                        boxes[train.classes.index(name)].append(b)
        notes = []
        share = float(np.mean(labels)) if labels else math.nan
        if labels and share in (0.0, 1.0):
            notes.append(f"the training split has one OSCC class only ({int(share)}): the majority baseline")
        if not positions:
            notes.append("the training split has no state-change clip: no mean-keyframe baseline")
        means = {c: tuple(float(v) for v in np.mean(b, axis=0)) for c, b in sorted(boxes.items())}
        return cls(
            oscc_majority=int(share > 0.5) if labels else 0,
            oscc_positive_share=share,
            pnr_mean_position=float(np.mean(positions)) if positions else math.nan,
            scod_mean_boxes=means,
            classes=tuple(train.classes),
            notes=tuple(notes),
        )

    def pnr_index(self, num_frames: int) -> int:
        """The mean-keyframe baseline's frame among `num_frames` evenly spread over the window."""
        return int(round(self.pnr_mean_position * (num_frames - 1)))

    def outputs(self, batch: dict, num_frames: int) -> dict[str, dict[str, torch.Tensor]]:
        """{baseline: model-like outputs for `batch`}: the OSCC, PNR and SCOD baselines that were fitted."""
        b = int(batch["oscc_mask"].shape[0])
        found: dict[str, dict[str, torch.Tensor]] = {}
        oscc = torch.full((b, 2), -_CONFIDENT)
        oscc[:, self.oscc_majority] = _CONFIDENT
        found[OSCC_BASELINE] = {"oscc_logits": oscc}
        indices = {"centre frame": (num_frames - 1) // 2}
        if not math.isnan(self.pnr_mean_position):
            indices["mean keyframe"] = self.pnr_index(num_frames)
        for name, k in indices.items():
            pnr = torch.full((b, num_frames), -_CONFIDENT)
            pnr[:, k] = _CONFIDENT
            found[name] = {"pnr_logits": pnr}
        if self.scod_mean_boxes:  # one query per class that has a mean box
            c, q = len(self.classes), len(self.scod_mean_boxes)
            logits, boxes = torch.full((b, q, c + 1), -_CONFIDENT), torch.zeros(b, q, 4)
            for i, (cls_index, box) in enumerate(sorted(self.scod_mean_boxes.items())):
                logits[:, i, cls_index] = _CONFIDENT
                boxes[:, i] = torch.tensor(box)
            found[SCOD_BASELINE] = {"scod_logits": logits, "scod_boxes": boxes}
        return found
