"""The FHO clip dataset: Ego4D-layout annotations + frames -> samples of the contract (`data.contract`).

Layout of `root` (what the Ego4D CLI writes, e.g. `<out>/v1`, or what `lerobot-tfd-synth` writes):

    annotations/fho_oscc-pnr_<split>.json   annotations/fho_scod_<split>.json   (or both at the top of root)
    full_scale/<video_uid>.mp4  |  clips/<clip_uid>.mp4  |  frames_jpeg/<unique_id>/<frame>.jpeg
    pre_pnr_post_frames/<video_uid>/<frame>.jpg

Sampling, after EgoVLP / the Ego4D baselines (`_sample_frames_gen_labels`):

* OSCC/PNR windows: T frames spread evenly over the window, frame k at `lo + floor(k * n / T)` for the n
  frames lo..hi. Training uses a random sub-window of 5/8 to 8/8 of the window (EgoVLP: U(5, 8) s of 8 s),
  enlarged to the whole window on the side that would cut the PNR out; validation the whole window. The PNR
  label is the sampled frame nearest the PNR frame; the keyframe for `h_s` is that frame (middle frame for
  negatives).
* SCOD frames (pre, pnr and post of every annotation, one sample each): T frames spread over pre..post, the
  annotated frame put exactly at its nearest slot, which is the keyframe. From the baselines' JPEG folders
  (the three annotated frames only) the other slots show the nearest annotated frame; `meta.sampled_frames`
  always holds the frames really shown.
* With `skip_bad`, a clip whose frames cannot be read is skipped -- left out of its batch and counted by
  reason and split (`fho_collate`'s `skipped`) -- never replaced by another clip.
* Augmentation at training: one random resized crop (scale 0.5-1, ratio 3/4-4/3) for all frames and one
  horizontal flip (p 0.5), with the boxes carried along by torchvision's box transforms; a box less than a
  quarter of which stays in view, or thinner than 2 px, is dropped. Validation: shorter side resized to S,
  centre crop S.

Randomness comes from `(seed, epoch, index)` only (`set_epoch`), so a sample is the same whichever worker
loads it and whenever: resumed runs see the same data.
"""

from __future__ import annotations

import logging
import math
from collections import Counter
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset
from torchvision import tv_tensors
from torchvision.ops import box_convert
from torchvision.transforms import v2

from lerobot_tfd.data import contract
from lerobot_tfd.data.annotations import OSCCClip, ParseReport, SCODFrame, read_oscc_pnr, read_scod
from lerobot_tfd.data.frames import FrameReadError, open_store, to_tensor
from lerobot_tfd.errors import UserInputError

logger = logging.getLogger(__name__)


class EmptySplitError(UserInputError):
    """A split whose annotation files exist but hold no usable sample (every row bad, or no rows)."""


MIN_WINDOW_FRACTION = 5 / 8  # EgoVLP: random clip length U(5, 8) s of the 8-s parent window
MIN_VISIBLE = 0.25  # fraction of a box that must stay inside the crop
MIN_BOX_PX = 2.0


def annotation_path(root: Path, kind: str, split: str) -> Path | None:
    """`fho_<kind>_<split>.json` under `root/annotations/` or `root/`; None when neither exists."""
    for folder in (root / "annotations", root):
        path = folder / f"fho_{kind}_{split}.json"
        if path.is_file():
            return path
    return None


def spread_frames(lo: int, hi: int, num_frames: int) -> list[int]:
    """T frame numbers spread over lo..hi (inclusive): lo + floor(k * n / T), n = hi - lo + 1."""
    n = hi - lo + 1
    return [lo + (k * n) // num_frames for k in range(num_frames)]


def nearest_index(frames: list[int], target: int) -> int:
    return int(np.abs(np.asarray(frames) - target).argmin())


def sample_window(clip: OSCCClip, train: bool, rng: np.random.Generator) -> tuple[int, int]:
    """The frames lo..hi to sample from: the whole window (validation) or a random sub-window with the PNR."""
    lo, hi = clip.start_frame, clip.end_frame
    if not train:
        return lo, hi
    n = hi - lo + 1
    length = max(1, int(round(n * rng.uniform(MIN_WINDOW_FRACTION, 1.0))))
    start = lo + int(rng.integers(0, n - length + 1))
    end = start + length - 1
    if clip.pnr_frame is not None:  # EgoVLP: extend to the window's edge if the PNR would fall outside
        if clip.pnr_frame > end:
            end = hi
        if clip.pnr_frame < start:
            start = lo
    return start, end


def random_resized_crop_params(
    height: int,
    width: int,
    rng: np.random.Generator,
    scale: tuple[float, float] = (0.5, 1.0),
    ratio: tuple[float, float] = (3 / 4, 4 / 3),
) -> tuple[int, int, int, int]:
    """(top, left, h, w) as torchvision's RandomResizedCrop draws them, from `rng` instead of torch's RNG."""
    area = height * width
    log_ratio = (math.log(ratio[0]), math.log(ratio[1]))
    for _ in range(10):
        target = area * rng.uniform(*scale)
        aspect = math.exp(rng.uniform(*log_ratio))
        w = int(round(math.sqrt(target * aspect)))
        h = int(round(math.sqrt(target / aspect)))
        if 0 < w <= width and 0 < h <= height:
            return int(rng.integers(0, height - h + 1)), int(rng.integers(0, width - w + 1)), h, w
    in_ratio = width / height  # fallback: centre crop at the ratio bound (torchvision's rule)
    if in_ratio < ratio[0]:
        w, h = width, int(round(width / ratio[0]))
    elif in_ratio > ratio[1]:
        h, w = height, int(round(height * ratio[1]))
    else:
        w, h = width, height
    return (height - h) // 2, (width - w) // 2, h, w


class FHODataset(Dataset):
    """OSCC/PNR windows and SCOD frames of one split, as contract samples (see the module docstring).

    Args:
        root: the FHO root (layout above).
        split: `train`, `val`, ... (the annotation file suffix).
        num_frames: T.
        image_size: S, the square side of the output frames.
        train: random sub-windows and augmentation (default: split == "train").
        tasks: which annotation files to read -- OSCC/PNR clips when "oscc" or "pnr" is in it, SCOD frames
            when "scod" is.
        source: frames from `video`, `jpeg` or `auto`.
        skip_bad: skip (and count, by reason) clips with bad annotations or unreadable frames instead of
            raising.
        classes: SCOD class names; Ego4D object types map onto them via `contract.EGO4D_OBJECT_TYPES`.
        seed: base of the per-sample randomness.
    """

    def __init__(
        self,
        root: str | Path,
        split: str,
        num_frames: int = 16,
        image_size: int = 224,
        train: bool | None = None,
        tasks: tuple[str, ...] = ("oscc", "pnr", "scod"),
        source: str = "auto",
        skip_bad: bool = False,
        classes: tuple[str, ...] | list[str] = contract.SCOD_CLASSES,
        max_boxes: int = contract.MAX_BOXES,
        seed: int = 0,
        crop_scale: tuple[float, float] = (0.5, 1.0),
        flip: bool = True,
    ) -> None:
        self.root = Path(root).expanduser()
        if not self.root.is_dir():
            raise FileNotFoundError(f"FHO root {self.root} does not exist")
        self.split = split
        self.num_frames = int(num_frames)
        self.image_size = int(image_size)
        self.train = (split == "train") if train is None else bool(train)
        self.skip_bad = skip_bad
        self.classes = tuple(classes)
        self.max_boxes = max_boxes
        self.seed = int(seed)
        self.epoch = 0
        self.crop_scale = tuple(crop_scale)
        self.flip = flip
        self.reports: list[ParseReport] = []
        self.read_failures: Counter = Counter()
        self.items: list[tuple[str, OSCCClip | SCODFrame]] = []
        wanted = []
        if {"oscc", "pnr"} & set(tasks):
            wanted.append("oscc-pnr")
        if "scod" in tasks:
            wanted.append("scod")
        found = {kind: annotation_path(self.root, kind, split) for kind in wanted}
        if not any(found.values()):
            names = " and ".join(f"fho_{k}_{split}.json" for k in wanted)
            raise FileNotFoundError(
                f"{self.root}: split {split!r} has no {names} (looked in annotations/ and the root)"
            )
        if found.get("oscc-pnr"):
            clips, report = read_oscc_pnr(found["oscc-pnr"], skip_bad)
            self.reports.append(report)
            self.items += [("oscc", c) for c in clips]
        if found.get("scod"):
            frames, report = read_scod(found["scod"], skip_bad)
            self.reports.append(report)
            self.items += [("scod", f) for f in frames]
        if not self.items:
            raise EmptySplitError(
                f"{self.root}: split {split!r} is empty ({'; '.join(map(str, self.reports))})"
            )
        for report in self.reports:
            if report.skipped:
                logger.warning("%s", report)
        self.store = open_store(self.root, source)
        unknown = (
            {b.object_type for kind, f in self.items if kind == "scod" for b in f.boxes}
            - set(contract.EGO4D_OBJECT_TYPES)
            - set(self.classes)
        )
        if unknown:
            logger.warning(
                "SCOD object types %s are not among the classes %s and are ignored",
                sorted(unknown),
                self.classes,
            )

    def __len__(self) -> int:
        return len(self.items)

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def counts(self) -> dict[str, int]:
        kinds = Counter(kind for kind, _ in self.items)
        positives = sum(1 for kind, c in self.items if kind == "oscc" and c.state_change)
        return {"oscc_pnr_clips": kinds["oscc"], "positives": positives, "scod_frames": kinds["scod"]}

    # ------------------------------------------------------------------------------------------ samples
    def __getitem__(self, index: int) -> dict:
        """Sample `index` of the contract; with `skip_bad`, a clip whose frames cannot be read comes back as a
        skip marker `{"skipped": {"clip_id", "split", "reason"}}` -- never replaced by another clip --
        which `fho_collate` leaves out of the batch and hands on, so every skip is counted where it
        happens."""
        try:
            return self._load(index)
        except FrameReadError as e:
            if not self.skip_bad:
                raise
            self.read_failures[e.reason] += 1
            logger.warning("skipping (%s split): %s", self.split, e)
            return {"skipped": {"clip_id": self.item_id(index), "split": self.split, "reason": e.reason}}

    def item_id(self, index: int) -> str:
        """The unique id of sample `index`: the OSCC/PNR clip's `unique_id` or the SCOD frame's `clip_key`."""
        kind, item = self.items[index]
        return item.unique_id if kind == "oscc" else item.clip_key

    def _rng(self, index: int) -> np.random.Generator:
        return np.random.default_rng([self.seed, self.epoch, index])

    def _load(self, index: int) -> dict:
        kind, item = self.items[index]
        rng = self._rng(index)
        if kind == "oscc":
            return self._oscc_sample(item, rng)
        return self._scod_sample(item, rng)

    def _oscc_sample(self, clip: OSCCClip, rng: np.random.Generator) -> dict:
        t = self.num_frames
        lo, hi = sample_window(clip, self.train, rng)
        frames = spread_frames(lo, hi, t)
        pixels, frames = self.store.read_oscc(clip, frames)
        video = to_tensor(pixels)
        if clip.state_change:
            pnr = contract.one_hot_pnr(t, nearest_index(frames, clip.pnr_frame))
        else:
            pnr = contract.uniform_pnr(t)
        # The middle frame for every OSCC/PNR clip, with or without a state change, in training as at
        # inference: a keyframe at the labelled PNR frame would hand the decoder both answers (the PNR frame's
        # features beside the clip's, and "keyframe off the middle" = a state change).
        keyframe = contract.default_keyframe(t)
        video, _ = self._transform(video, None, rng)
        return {
            "frames": video,
            "oscc_label": torch.tensor(int(clip.state_change)),
            "oscc_mask": torch.tensor(True),
            "pnr_target": pnr,
            "pnr_mask": torch.tensor(True),
            "keyframe": torch.tensor(keyframe),
            **contract.empty_boxes(self.max_boxes),
            "scod_mask": torch.tensor(False),
            "clip_id": clip.unique_id,
            "meta": self._meta(
                clip.start_frame,
                clip.end_frame,
                clip.start_sec,
                clip.end_sec,
                clip.pnr_frame if clip.state_change else -1,
                frames,
            ),
        }

    def _scod_sample(self, frame: SCODFrame, rng: np.random.Generator) -> dict:
        t = self.num_frames
        frames = spread_frames(frame.window[0], frame.window[1], t)
        k = nearest_index(frames, frame.frame_number)
        frames[k] = frame.frame_number
        pixels, frames = self.store.read_scod(frame, frames)  # JPEG folders: nearest frames, numbers as shown
        video = to_tensor(pixels)
        h, w = video.shape[-2:]
        sx, sy = w / frame.width, h / frame.height  # annotations are in pixels of (width, height)
        labels, xyxy = [], []
        for box in frame.boxes:
            name = contract.EGO4D_OBJECT_TYPES.get(box.object_type, box.object_type)
            if name not in self.classes:
                continue
            labels.append(self.classes.index(name))
            xyxy.append([box.x * sx, box.y * sy, (box.x + box.width) * sx, (box.y + box.height) * sy])
        boxes = tv_tensors.BoundingBoxes(
            torch.tensor(xyxy, dtype=torch.float32).reshape(-1, 4), format="XYXY", canvas_size=(h, w)
        )
        video, (boxes, keep) = self._transform(video, boxes, rng)
        cxcywh = box_convert(boxes.as_subclass(torch.Tensor)[keep], "xyxy", "cxcywh") / self.image_size
        return {
            "frames": video,
            "oscc_label": torch.tensor(0),
            "oscc_mask": torch.tensor(False),
            "pnr_target": contract.uniform_pnr(t),
            "pnr_mask": torch.tensor(False),
            "keyframe": torch.tensor(k),
            **contract.pack_boxes(
                cxcywh.clamp(0, 1),
                torch.tensor(labels, dtype=torch.int64)[keep],
                self.max_boxes,
                frame.clip_key,
            ),
            "scod_mask": torch.tensor(True),
            "clip_id": frame.clip_key,
            "meta": self._meta(frame.window[0], frame.window[1], 0.0, 1.0, -1, frames),
        }

    @staticmethod
    def _meta(start: int, end: int, start_sec: float, end_sec: float, pnr: int, frames: list[int]) -> dict:
        return {
            "parent_start_frame": torch.tensor(start),
            "parent_end_frame": torch.tensor(end),
            "parent_start_sec": torch.tensor(start_sec, dtype=torch.float64),
            "parent_end_sec": torch.tensor(end_sec, dtype=torch.float64),
            "pnr_frame": torch.tensor(pnr),
            "sampled_frames": torch.tensor(frames, dtype=torch.int64),
        }

    def _transform(
        self, video: torch.Tensor, boxes: tv_tensors.BoundingBoxes | None, rng: np.random.Generator
    ):  # noqa: ANN202
        """Crop / resize / flip the (T, 3, H, W) clip and its boxes -> (clip, (boxes, keep mask) | None)."""
        size = self.image_size
        video = tv_tensors.Video(video)
        h, w = video.shape[-2:]
        area_before = None
        if self.train:
            top, left, ch, cw = random_resized_crop_params(h, w, rng, self.crop_scale)
            video = v2.functional.resized_crop(video, top, left, ch, cw, [size, size], antialias=True)
            if boxes is not None:
                sx, sy = size / cw, size / ch
                raw = boxes.as_subclass(torch.Tensor).clone()
                raw[:, [0, 2]] = (raw[:, [0, 2]] - left) * sx
                raw[:, [1, 3]] = (raw[:, [1, 3]] - top) * sy
                area_before = (raw[:, 2] - raw[:, 0]) * (raw[:, 3] - raw[:, 1])
                boxes = v2.functional.resized_crop(boxes, top, left, ch, cw, [size, size])
            if self.flip and rng.uniform() < 0.5:
                video = v2.functional.horizontal_flip(video)
                if boxes is not None:
                    boxes = v2.functional.horizontal_flip(boxes)
        else:
            video = v2.functional.center_crop(v2.functional.resize(video, [size], antialias=True), [size])
            if boxes is not None:
                scaled = v2.functional.resize(boxes, [size])
                raw = scaled.as_subclass(torch.Tensor).clone()
                nh, nw = scaled.canvas_size
                raw[:, [0, 2]] -= (nw - size) // 2  # the centre crop's offset, as torchvision computes it
                raw[:, [1, 3]] -= (nh - size) // 2
                area_before = (raw[:, 2] - raw[:, 0]) * (raw[:, 3] - raw[:, 1])
                boxes = v2.functional.center_crop(scaled, [size])
        video = video.as_subclass(torch.Tensor)
        if boxes is None:
            return video, None
        boxes = v2.functional.clamp_bounding_boxes(boxes)
        b = boxes.as_subclass(torch.Tensor)
        bw, bh = b[:, 2] - b[:, 0], b[:, 3] - b[:, 1]
        keep = (bw >= MIN_BOX_PX) & (bh >= MIN_BOX_PX)
        if area_before is not None:
            keep &= (bw * bh) >= MIN_VISIBLE * area_before.clamp_min(1e-6)
        return video, (boxes, keep)


def fho_collate(samples: list[dict]) -> dict:
    """PyTorch's default collate (strings become lists, `meta` a dict of batched tensors), after checking the
    boxes of the batch (`contract.check_boxes`, naming the clips with a bad box): the data contract, not the
    loss, keeps invalid boxes out of training. Runs in the DataLoader workers, on CPU.

    Skip markers (`FHODataset` with `skip_bad`) are left out of the batch and listed in `batch["skipped"]`
    (always present); a batch of skipped clips only has no `frames`."""
    skipped = [s["skipped"] for s in samples if "skipped" in s]
    kept = [s for s in samples if "skipped" not in s]
    if not kept:
        return {"skipped": skipped}
    batch = torch.utils.data.default_collate(kept)
    if "boxes" in batch and "box_mask" in batch:
        contract.check_boxes(batch["boxes"], batch["box_mask"], list(batch.get("clip_id", ["?"] * len(kept))))
    batch["skipped"] = skipped
    return batch
