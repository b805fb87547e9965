"""The sample contract between FHO datasets and the fusion model (`lerobot_tfd.fusion`).

Every dataset the TFD trainer reads -- Ego4D FHO, the simulated FHO clips, synthetic test data -- yields one
dict per clip with exactly these keys (T frames, K box slots):

    frames       uint8   (T, 3, H, W)  RGB frames of the clip, in time order, all of one size
    oscc_label   int64   ()            1 if the clip contains an object state change, else 0
    oscc_mask    bool    ()            True if `oscc_label` is annotated for this clip
    pnr_target   float32 (T,)          distribution over the T frames: one-hot at the frame nearest the point
                                       of no return of a state-change clip, else uniform 1/T
    pnr_mask     bool    ()            True if `pnr_target` is annotated
    keyframe     int64   ()            index in [0, T) of the frame the SCOD tokens look at (`h_s`): the
                                       labelled PNR / box frame when known, else the middle frame T // 2
    boxes        float32 (K, 4)        keyframe boxes, normalised (cx, cy, w, h) in [0, 1]; padding rows 0
    box_labels   int64   (K,)          class index of each box (see `SCOD_CLASSES`); padding rows 0
    box_mask     bool    (K,)          True for real boxes, False for padding
    scod_mask    bool    ()            True if the keyframe's boxes are annotated (an empty annotated frame is
                                       allowed: scod_mask True, every box_mask False)
    clip_id      str                   the clip's id (Ego4D `unique_id`), for error messages and metrics

plus, for the perceptual metrics, `meta`: a dict of plain numbers -- `parent_start_frame`, `parent_end_frame`,
`parent_start_sec`, `parent_end_sec`, `pnr_frame` (-1 without state change) and `sampled_frames` (T,) int64,
the source frame index of every sampled frame. The default `collate_fn` of PyTorch batches all of it.

Boxes are validated where samples are made (`pack_boxes`) and batched (`fho_dataset.fho_collate`), both with
`check_boxes`, whose error names the clip: the losses take valid boxes for granted.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

# Default SCOD classes. Ego4D labels `left_hand`, `right_hand` and `object_of_change`; left and right hand
# are merged because the horizontal-flip augmentation of the training clips swaps them.
SCOD_CLASSES = ("hand", "object_of_change")
EGO4D_OBJECT_TYPES = {"left_hand": "hand", "right_hand": "hand", "object_of_change": "object_of_change"}
MAX_BOXES = 8  # one slot per SCOD task token

SAMPLE_KEYS = (
    "frames",
    "oscc_label",
    "oscc_mask",
    "pnr_target",
    "pnr_mask",
    "keyframe",
    "boxes",
    "box_labels",
    "box_mask",
    "scod_mask",
    "clip_id",
)


def default_keyframe(num_frames: int) -> int:
    """The keyframe of every OSCC/PNR clip (positive or not, training or inference): the middle frame. Only a
    SCOD sample's keyframe is its annotated frame."""
    return num_frames // 2


def uniform_pnr(num_frames: int) -> Tensor:
    return torch.full((num_frames,), 1.0 / num_frames)


def one_hot_pnr(num_frames: int, index: int) -> Tensor:
    target = torch.zeros(num_frames)
    target[index] = 1.0
    return target


def empty_boxes(max_boxes: int = MAX_BOXES) -> dict[str, Tensor]:
    return {
        "boxes": torch.zeros(max_boxes, 4),
        "box_labels": torch.zeros(max_boxes, dtype=torch.int64),
        "box_mask": torch.zeros(max_boxes, dtype=torch.bool),
    }


def pack_boxes(
    boxes: Tensor, labels: Tensor, max_boxes: int = MAX_BOXES, clip_id: str = "?"
) -> dict[str, Tensor]:
    """(n, 4) cxcywh boxes and (n,) labels -> the padded `boxes`, `box_labels`, `box_mask` of the contract.

    The boxes are validated here (`check_boxes`), where a sample is made, so the loss never sees a bad one.
    """
    n = boxes.shape[0]
    if n > max_boxes:
        raise ValueError(f"clip {clip_id}: {n} boxes but only {max_boxes} SCOD tokens to match them to")
    check_boxes(boxes, torch.ones(n, dtype=torch.bool), clip_id)
    out = empty_boxes(max_boxes)
    out["boxes"][:n] = boxes
    out["box_labels"][:n] = labels
    out["box_mask"][:n] = True
    return out


def validate_sample(
    sample: dict[str, Any], num_frames: int | None = None, num_classes: int | None = None
) -> None:
    """Raise a ValueError naming the clip and the key when `sample` breaks the contract."""
    clip = sample.get("clip_id", "?")
    missing = [k for k in SAMPLE_KEYS if k not in sample]
    if missing:
        raise ValueError(f"clip {clip}: sample lacks keys {missing}")
    frames = sample["frames"]
    if frames.dtype != torch.uint8 or frames.ndim != 4 or frames.shape[1] != 3:
        raise ValueError(
            f"clip {clip}: `frames` must be uint8 (T, 3, H, W), got {frames.dtype} {tuple(frames.shape)}"
        )
    t = frames.shape[0]
    if num_frames is not None and t != num_frames:
        raise ValueError(f"clip {clip}: {t} frames, the model takes T={num_frames}")
    if sample["pnr_target"].shape != (t,):
        raise ValueError(
            f"clip {clip}: `pnr_target` must have shape ({t},), got {tuple(sample['pnr_target'].shape)}"
        )
    if not 0 <= int(sample["keyframe"]) < t:
        raise ValueError(f"clip {clip}: `keyframe` {int(sample['keyframe'])} is outside [0, {t})")
    check_boxes(sample["boxes"], sample["box_mask"], clip)
    if num_classes is not None:
        labels = sample["box_labels"][sample["box_mask"]]
        if labels.numel() and (labels.min() < 0 or labels.max() >= num_classes):
            raise ValueError(f"clip {clip}: box labels {labels.tolist()} outside [0, {num_classes})")


def check_boxes(boxes: Tensor, mask: Tensor, clip: str | list[str] = "?") -> None:
    """Real boxes must be normalised cxcywh inside [0, 1] with positive width and height.

    Args:
        boxes: (K, 4) boxes of one sample, or (B, K, 4) of a batch.
        mask: (K,) or (B, K), True for real boxes (padding rows are not checked).
        clip: the sample's clip id, or the B clip ids of a batch; the error names the clips with a bad box.

    Raises:
        ValueError: `clip <id>: boxes must be normalised ...`, with up to three offending boxes.
    """
    mask = mask.bool()
    if not mask.any():
        return
    cx, cy, w, h = boxes.unbind(-1)
    bad = mask & (
        (w <= 0)
        | (h <= 0)
        | (cx - w / 2 < -1e-4)
        | (cy - h / 2 < -1e-4)
        | (cx + w / 2 > 1 + 1e-4)
        | (cy + h / 2 > 1 + 1e-4)
        | ~torch.isfinite(boxes).all(-1)
    )
    if bad.any():
        if boxes.ndim == 3 and isinstance(clip, list | tuple):
            clip = [clip[i] for i in torch.nonzero(bad.any(-1))[:, 0].tolist()]
        raise ValueError(
            f"clip {clip}: boxes must be normalised (cx, cy, w, h) inside [0, 1] with non-zero area; got "
            f"{boxes[bad][:3].tolist()}"
        )
