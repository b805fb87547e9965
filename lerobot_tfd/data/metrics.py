"""Ego4D Forecasting-Hands-Objects (FHO) perceptual metrics, computed the way the official Ego4D code does.

* OSCC (object state change classification): accuracy, as `state_change_accuracy` in EGO4D/hands-and-objects
  `state-change-localization-classification/i3d-resnet50/evaluation/metrics.py`.
* PNR (point-of-no-return temporal localisation): mean absolute error in seconds over the state-change clips,
  as `keyframe_distance` in the same file (and `pnr_metrics` / `keyframe_distance` of EgoVLP), plus an "exact"
  variant that uses the source frame that was really sampled.
* SCOD (state-change object detection): COCO box AP per class with `pycocotools.cocoeval.COCOeval`.

`FHOMetrics` accumulates all three over the batches of the sample contract (`lerobot_tfd.data.contract`).
"""

from __future__ import annotations

import contextlib
import io
import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch
from pycocotools.coco import COCO
from pycocotools.cocoeval import COCOeval

from lerobot_tfd.data.contract import SCOD_CLASSES

_PNR_META = ("parent_start_frame", "parent_end_frame", "parent_start_sec", "parent_end_sec", "pnr_frame")


def _np(x: Any, dtype: Any = None) -> np.ndarray:
    """Tensor / array / list / number -> numpy array (detached, on the CPU)."""
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu()
        x = x.float() if x.dtype in (torch.bfloat16, torch.float16) else x
        x = x.numpy()
    return np.asarray(x, dtype=dtype)


def oscc_accuracy(logits_or_preds: Any, labels: Any) -> float:
    """OSCC accuracy: the fraction of clips whose predicted state-change label equals the ground truth.

    `logits_or_preds` is (N, 2) logits (the prediction is their argmax, as in Ego4D `state_change_accuracy`)
    or (N,) predicted labels; `labels` is (N,) in {0, 1}. Torch tensors or numpy arrays. NaN for N = 0.
    """
    preds, labels = _np(logits_or_preds), _np(labels).reshape(-1)
    if preds.ndim == 2:
        preds = preds.argmax(axis=1)
    elif preds.ndim != 1:
        raise ValueError(f"oscc_accuracy: expected (N, 2) logits or (N,) labels, got shape {preds.shape}")
    if preds.shape[0] != labels.shape[0]:
        raise ValueError(f"oscc_accuracy: {preds.shape[0]} predictions but {labels.shape[0]} labels")
    if labels.size == 0:
        return math.nan
    return float((preds.astype(np.int64) == labels.astype(np.int64)).mean())


def pnr_keyframe_distance(
    pred_index: Any,
    parent_start_frame: Any,
    parent_end_frame: Any,
    parent_start_sec: Any,
    parent_end_sec: Any,
    pnr_frame: Any,
    sampled_frames: Any = None,
    num_frames: int | None = None,
) -> dict[str, float | int]:
    """PNR localisation error in seconds, averaged over the positive clips (`pnr_frame >= 0`).

    `pred_index` is (N,) predicted frame indices k in [0, T) or (N, T) PNR logits (k = argmax); the other
    arguments are (N,) per clip, `sampled_frames` (N, T) the source frame index of every sampled frame.
    T comes from `num_frames`, else from the logits or `sampled_frames`.

    * "pnr_error_official_s" -- Ego4D `keyframe_distance` (hands-and-objects
      `state-change-localization-classification/i3d-resnet50/evaluation/metrics.py`, EgoVLP `pnr_metrics`):
      ``mapped = (parent_end_frame - parent_start_frame) / T * k``,
      ``err = |mapped - (pnr_frame - parent_start_frame)| / fps`` with
      ``fps = (parent_end_frame - parent_start_frame + 1) / (parent_end_sec - parent_start_sec)``
      (about 30.125 for an 8 s window, not 30). Ego4D hard-codes T = 16. This mapping assumes the T frames
      are spread evenly from the window's first frame and ignores where they really fall, so a perfect
      predictor still scores > 0 on randomly placed sub-windows. Use it to compare with published numbers.
    * "pnr_error_exact_s" -- ``|sampled_frames[k] - pnr_frame| / fps``: the error of the frame that was
      really sampled (NaN when `sampled_frames` is not given).
    * "pnr_positives" -- the number of positive clips averaged over; both errors are NaN when it is 0.
    """
    pred = _np(pred_index)
    if pred.ndim == 2:
        num_frames = pred.shape[1] if num_frames is None else num_frames
        pred = pred.argmax(axis=1)
    elif pred.ndim != 1:
        raise ValueError(f"pnr_keyframe_distance: expected (N,) indices or (N, T) logits, got {pred.shape}")
    pred = pred.astype(np.int64)
    n = pred.shape[0]
    meta = {}
    for name, value in zip(
        _PNR_META,
        (parent_start_frame, parent_end_frame, parent_start_sec, parent_end_sec, pnr_frame),
        strict=True,
    ):
        meta[name] = _np(value, np.float64).reshape(-1)
        if meta[name].shape[0] != n:
            raise ValueError(
                f"pnr_keyframe_distance: {n} predictions but {meta[name].shape[0]} `{name}` values"
            )
    if sampled_frames is not None:
        sampled_frames = _np(sampled_frames, np.float64)
        if sampled_frames.ndim != 2 or sampled_frames.shape[0] != n:
            raise ValueError(
                f"pnr_keyframe_distance: `sampled_frames` must be ({n}, T), got {sampled_frames.shape}"
            )
        t = sampled_frames.shape[1]
        if num_frames not in (None, t):
            raise ValueError(f"pnr_keyframe_distance: `sampled_frames` has {t} columns, not T={num_frames}")
        num_frames = t
    if num_frames is None:
        raise ValueError("pnr_keyframe_distance: give `num_frames` (T), (N, T) logits or `sampled_frames`")
    if n and (pred.min() < 0 or pred.max() >= num_frames):
        raise ValueError(f"pnr_keyframe_distance: predicted indices must lie in [0, {num_frames})")

    pos = meta["pnr_frame"] >= 0
    count = int(pos.sum())
    result: dict[str, float | int] = {
        "pnr_error_official_s": math.nan,
        "pnr_error_exact_s": math.nan,
        "pnr_positives": count,
    }
    if count == 0:
        return result
    start, end, pnr = meta["parent_start_frame"][pos], meta["parent_end_frame"][pos], meta["pnr_frame"][pos]
    fps = (end - start + 1) / (meta["parent_end_sec"][pos] - meta["parent_start_sec"][pos])
    k = pred[pos]
    mapped = (end - start) / num_frames * k
    result["pnr_error_official_s"] = float(np.mean(np.abs(mapped - (pnr - start)) / fps))
    if sampled_frames is not None:
        really = sampled_frames[pos][np.arange(count), k]
        result["pnr_error_exact_s"] = float(np.mean(np.abs(really - pnr) / fps))
    return result


def _image_size(image_size: Any, i: int) -> tuple[float, float]:
    """(height, width) of image i from one (H, W) pair or a sequence of them."""
    size = image_size[i] if isinstance(image_size[0], Sequence | np.ndarray | torch.Tensor) else image_size
    if len(size) != 2:
        raise ValueError(
            f"scod_average_precision: image_size must be (H, W) or a list of them, got {image_size}"
        )
    return float(size[0]), float(size[1])


def _coco_boxes(boxes: Any, height: float, width: float, what: str) -> np.ndarray:
    """(n, 4) normalised cxcywh -> (n, 4) COCO xywh in pixels."""
    boxes = _np(boxes, np.float64)
    boxes = boxes.reshape(0, 4) if boxes.size == 0 else boxes
    if boxes.ndim != 2 or boxes.shape[1] != 4:
        raise ValueError(f"scod_average_precision: {what} boxes must be (n, 4) cxcywh, got {boxes.shape}")
    cx, cy, w, h = boxes.T
    return np.stack([(cx - w / 2) * width, (cy - h / 2) * height, w * width, h * height], axis=1)


def scod_average_precision(
    predictions: Sequence[Mapping[str, Any]],
    targets: Sequence[Mapping[str, Any]],
    classes: Sequence[str] = SCOD_CLASSES,
    image_size: Any = (1, 1),
) -> dict[str, float]:
    """COCO box AP of the state-change object detections, per class, with `pycocotools.cocoeval.COCOeval`.

    `predictions[i]` = {"boxes": (Q, 4) normalised cxcywh, "scores": (Q,), "labels": (Q,)} and `targets[i]` =
    {"boxes": (n, 4) normalised cxcywh, "labels": (n,)} for image i; labels index `classes`. Boxes become COCO
    xywh in pixels of `image_size` -- (H, W), or one (H, W) per image. Images without ground truth still count
    (their detections are false positives). Standard COCO settings: at most 100 detections per image, area
    range "all".

    Returns "scod_ap_<class>" (IoU .50:.95), "scod_ap50_<class>", "scod_ap75_<class>" -- NaN for a class
    without any ground-truth box -- and "scod_ap", "scod_ap50", "scod_ap75" averaged over the classes that
    have ground truth (NaN when none has).
    """
    if len(predictions) != len(targets):
        raise ValueError(f"scod_average_precision: {len(predictions)} predictions but {len(targets)} targets")
    num_classes = len(classes)
    images, gts, dets = [], [], []
    for i, (pred, target) in enumerate(zip(predictions, targets, strict=True)):
        height, width = _image_size(image_size, i)
        images.append({"id": i + 1, "height": height, "width": width})
        for kind, item, out in (("ground-truth", target, gts), ("predicted", pred, dets)):
            boxes = _coco_boxes(item["boxes"], height, width, kind)
            labels = _np(item["labels"], np.int64).reshape(-1)
            scores = (
                _np(item["scores"], np.float64).reshape(-1) if kind == "predicted" else np.ones(len(labels))
            )
            if not len(boxes) == len(labels) == len(scores):
                raise ValueError(
                    f"scod_average_precision: image {i}: {len(boxes)} {kind} boxes, {len(labels)} labels"
                    + (f", {len(scores)} scores" if kind == "predicted" else "")
                )
            if len(labels) and (labels.min() < 0 or labels.max() >= num_classes):
                raise ValueError(
                    f"scod_average_precision: image {i}: {kind} labels outside [0, {num_classes})"
                )
            for box, label, score in zip(boxes, labels, scores, strict=True):
                # Annotation ids start at 1: COCOeval uses 0 for "not matched".
                ann = {
                    "id": len(out) + 1,
                    "image_id": i + 1,
                    "category_id": int(label) + 1,
                    "bbox": box.tolist(),
                }
                out.append(ann | {"area": float(box[2] * box[3]), "iscrowd": 0, "score": float(score)})

    categories = [{"id": c + 1, "name": name} for c, name in enumerate(classes)]
    result: dict[str, float] = {}
    with contextlib.redirect_stdout(io.StringIO()):
        coco = []
        for anns in (gts, dets):
            c = COCO()
            c.dataset = {"images": images, "categories": categories, "annotations": anns}
            c.createIndex()
            coco.append(c)
        evaluator = COCOeval(coco[0], coco[1], iouType="bbox")
        evaluator.params.imgIds = [img["id"] for img in images]
        evaluator.evaluate()
        evaluator.accumulate()
    # precision: [IoU threshold (.50:.05:.95), recall threshold, class, area range, max dets]; -1 = no GT.
    precision = evaluator.eval["precision"][:, :, :, 0, -1]
    for c, name in enumerate(classes):
        for key, iou in (("ap", slice(None)), ("ap50", slice(0, 1)), ("ap75", slice(5, 6))):
            p = precision[iou, :, c]
            result[f"scod_{key}_{name}"] = float(p[p > -1].mean()) if (p > -1).any() else math.nan
    for key in ("ap", "ap50", "ap75"):
        values = [result[f"scod_{key}_{name}"] for name in classes]
        values = [v for v in values if not math.isnan(v)]
        result[f"scod_{key}"] = float(np.mean(values)) if values else math.nan
    return result


class FHOMetrics:
    """Accumulates the FHO perceptual metrics over batches of the sample contract.

    `update(outputs, batch)` takes the model outputs -- "oscc_logits" (B, 2), "pnr_logits" (B, T),
    "scod_logits" (B, Q, C+1) with the last class = no object, "scod_boxes" (B, Q, 4) sigmoid cxcywh; any may
    be missing -- and the collated batch (`oscc_label`, `oscc_mask`, `pnr_mask`, `boxes`, `box_labels`,
    `box_mask`, `scod_mask`, `meta`). A sample counts for a task only where that task's mask is True. A SCOD
    query's score is its largest softmax probability over the C real classes, its label that class.
    `compute()` returns the metrics of the tasks that were seen (see `oscc_accuracy`, `pnr_keyframe_distance`,
    `scod_average_precision`) plus the counts "oscc_clips" and "scod_frames".
    """

    def __init__(self, classes: Sequence[str] = SCOD_CLASSES) -> None:
        self.classes = tuple(classes)
        self.reset()

    def reset(self) -> None:
        self._oscc: list[tuple[np.ndarray, np.ndarray]] = []
        self._pnr: list[dict[str, np.ndarray]] = []
        self._scod_pred: list[dict[str, np.ndarray]] = []
        self._scod_target: list[dict[str, np.ndarray]] = []
        self._scod_size: list[tuple[int, int]] = []
        self._seen: set[str] = set()

    def merge(self, other: FHOMetrics) -> FHOMetrics:
        """Add the samples `other` has seen (another process's shard of a split); returns self."""
        if other.classes != self.classes:
            raise ValueError(f"FHOMetrics: cannot merge classes {other.classes} into {self.classes}")
        self._oscc += other._oscc
        self._pnr += other._pnr
        self._scod_pred += other._scod_pred
        self._scod_target += other._scod_target
        self._scod_size += other._scod_size
        self._seen |= other._seen
        return self

    def oscc_labels(self) -> np.ndarray:
        """The ground-truth OSCC labels of the clips seen so far, in order."""
        return np.concatenate([lab for _, lab in self._oscc]) if self._oscc else np.zeros(0, np.int64)

    def sizes(self) -> tuple[int, int]:
        """(OSCC/PNR clips, SCOD frames) seen so far: the units a bootstrap resamples."""
        clips = sum(len(p) for p, _ in self._oscc) if self._oscc else sum(len(e["pred"]) for e in self._pnr)
        return clips, len(self._scod_target)

    def select(self, clips: Sequence[int] | None, frames: Sequence[int] | None) -> FHOMetrics:
        """A new `FHOMetrics` holding the OSCC/PNR clips `clips` and the SCOD frames `frames` (indices in the
        order seen, repeats allowed: a bootstrap sample); None leaves that task out."""
        chosen = FHOMetrics(self.classes)
        if clips is not None and {"oscc", "pnr"} & self._seen:
            idx = np.asarray(clips, dtype=np.int64)
            if "oscc" in self._seen:
                preds = np.concatenate([p for p, _ in self._oscc])
                labels = np.concatenate([lab for _, lab in self._oscc])
                chosen._oscc, chosen._seen = [(preds[idx], labels[idx])], chosen._seen | {"oscc"}
            if "pnr" in self._seen:
                keys = set.intersection(*(set(e) for e in self._pnr)) - {"num_frames"}
                entry = {k: np.concatenate([e[k] for e in self._pnr])[idx] for k in keys}
                chosen._pnr = [entry | {"num_frames": self._pnr[0]["num_frames"]}]
                chosen._seen |= {"pnr"}
        if frames is not None and "scod" in self._seen:
            chosen._scod_pred = [self._scod_pred[i] for i in frames]
            chosen._scod_target = [self._scod_target[i] for i in frames]
            chosen._scod_size = [self._scod_size[i] for i in frames]
            chosen._seen |= {"scod"}
        return chosen

    @torch.no_grad()
    def update(self, outputs: Mapping[str, Any], batch: Mapping[str, Any]) -> None:
        if "oscc_logits" in outputs:
            self._seen.add("oscc")
            mask = _np(batch["oscc_mask"], bool).reshape(-1)
            preds = _np(outputs["oscc_logits"]).argmax(axis=-1).reshape(-1)
            if preds.shape != mask.shape:
                raise ValueError(
                    f"FHOMetrics: oscc_logits for {preds.shape[0]} clips, oscc_mask for {mask.shape[0]}"
                )
            self._oscc.append((preds[mask], _np(batch["oscc_label"], np.int64).reshape(-1)[mask]))
        if "pnr_logits" in outputs:
            self._seen.add("pnr")
            logits = _np(outputs["pnr_logits"])
            mask = _np(batch["pnr_mask"], bool).reshape(-1)
            if logits.ndim != 2 or logits.shape[0] != mask.shape[0]:
                raise ValueError(f"FHOMetrics: pnr_logits must be (B={mask.shape[0]}, T), got {logits.shape}")
            meta = batch["meta"]
            entry = {"pred": logits.argmax(axis=1)[mask], "num_frames": np.array([logits.shape[1]])}
            for name in _PNR_META + ("sampled_frames",):
                if name in meta:
                    entry[name] = _np(meta[name], np.float64)[mask]
            self._pnr.append(entry)
        if "scod_logits" in outputs and "scod_boxes" in outputs:
            self._seen.add("scod")
            self._update_scod(outputs["scod_logits"], outputs["scod_boxes"], batch)

    def _update_scod(self, logits: Any, boxes: Any, batch: Mapping[str, Any]) -> None:
        logits = torch.as_tensor(logits).detach().float().cpu()
        boxes = _np(boxes, np.float64)
        num_classes = len(self.classes)
        if logits.ndim != 3 or logits.shape[-1] != num_classes + 1 or boxes.shape != (*logits.shape[:2], 4):
            raise ValueError(
                f"FHOMetrics: scod_logits must be (B, Q, {num_classes + 1}) and scod_boxes (B, Q, 4), got "
                f"{tuple(logits.shape)} and {boxes.shape}"
            )
        scores, labels = logits.softmax(-1)[..., :num_classes].max(-1)
        mask = _np(batch["scod_mask"], bool).reshape(-1)
        gt_boxes, gt_labels = _np(batch["boxes"], np.float64), _np(batch["box_labels"], np.int64)
        gt_mask = _np(batch["box_mask"], bool)
        size = tuple(batch["frames"].shape[-2:]) if "frames" in batch else (1, 1)
        for b in np.flatnonzero(mask):
            self._scod_pred.append(
                {"boxes": boxes[b], "scores": scores[b].numpy(), "labels": labels[b].numpy()}
            )
            self._scod_target.append({"boxes": gt_boxes[b][gt_mask[b]], "labels": gt_labels[b][gt_mask[b]]})
            self._scod_size.append(size)

    def compute(self) -> dict[str, float | int]:
        result: dict[str, float | int] = {}
        if "oscc" in self._seen:
            preds = np.concatenate([p for p, _ in self._oscc])
            labels = np.concatenate([lab for _, lab in self._oscc])
            result["oscc_accuracy"] = oscc_accuracy(preds, labels)
            result["oscc_clips"] = int(labels.size)
        if "pnr" in self._seen:
            num_frames = int(self._pnr[0]["num_frames"][0])
            if any(int(e["num_frames"][0]) != num_frames for e in self._pnr):
                raise ValueError("FHOMetrics: pnr_logits changed their number of frames T between batches")
            keys = set.intersection(*(set(e) for e in self._pnr)) - {"num_frames"}
            cat = {k: np.concatenate([e[k] for e in self._pnr]) for k in keys}
            missing = [k for k in _PNR_META if k not in cat]
            if missing:
                raise ValueError(f"FHOMetrics: batch['meta'] lacks {missing}, needed for the PNR error")
            meta = [cat[k] for k in _PNR_META]
            result |= pnr_keyframe_distance(cat["pred"], *meta, cat.get("sampled_frames"), num_frames)
        if "scod" in self._seen:
            result |= scod_average_precision(
                self._scod_pred, self._scod_target, self.classes, self._scod_size
            )
            result["scod_frames"] = len(self._scod_target)
        return result
