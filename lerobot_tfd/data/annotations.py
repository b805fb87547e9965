"""Ego4D Forecasting-Hands-Objects (FHO) annotation files, parsed and checked.

`fho_oscc-pnr_{train,val}.json` (v1 and v2): top level `{"version", "date", "description", "split",
"clips": [...]}`; per clip `unique_id`, `video_uid`, `clip_id`, `clip_uid` (may be null), `parent_start_sec`,
`parent_end_sec`, `parent_start_frame`, `parent_end_frame`, `parent_pnr_frame` (older files: `pnr_frame`;
negatives: null or absent), `state_change` (bool), and usually `clip_start_frame` etc. `parent_*` frames
index the canonical 30 fps video (`full_scale/<video_uid>.mp4`), `clip_*` the 5-minute clip
(`clips/<clip_uid>.mp4`).

`fho_scod_{train,val}.json` (v1): per clip `video_uid`, `clip_id`, `clip_uid`, `clip_parent_start_sec`,
`clip_parent_end_sec`, `clip_parent_start_frame`, `clip_parent_end_frame`, and `pre_frame` / `pnr_frame` /
`post_frame`, each `{frame_number, clip_frame_number, width, height, bbox: [{object_type, structured_noun,
instance_number, bbox: {x, y, width, height}}]}` with pixel boxes (top-left x, y) and `object_type` in
{left_hand, right_hand, object_of_change}.

Every problem names the file and the clip. With `skip_bad=True` a bad clip is skipped instead, and counted by
reason (`ParseReport`) -- never dropped silently. Unlike EgoVLP's loaders (`anno_json["clips"][:1000]`),
every clip is kept.
"""

from __future__ import annotations

import json
import logging
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

from lerobot_tfd.errors import UserInputError

logger = logging.getLogger(__name__)

OSCC_REQUIRED = (
    "unique_id",
    "video_uid",
    "parent_start_sec",
    "parent_end_sec",
    "parent_start_frame",
    "parent_end_frame",
    "state_change",
)
SCOD_REQUIRED = ("video_uid", "clip_uid", "pre_frame", "pnr_frame", "post_frame")
SCOD_FRAME_REQUIRED = ("frame_number", "width", "height", "bbox")
SCOD_KINDS = ("pre_frame", "pnr_frame", "post_frame")


class AnnotationError(UserInputError):
    """An annotation that breaks the Ego4D FHO schema; the message names the file and the clip."""


@dataclass
class ParseReport:
    """Units read and units skipped (by reason) from one annotation file; `kept` and `skipped` count the same
    unit, `unit` says which (an OSCC/PNR clip, or a SCOD annotation row of 3 frames)."""

    file: str
    kept: int = 0
    skipped: Counter = field(default_factory=Counter)
    unit: str = "clips"

    def __str__(self) -> str:
        reasons = ", ".join(f"{n} {why}" for why, n in self.skipped.most_common()) or "none"
        return f"{self.file}: {self.kept} {self.unit} kept, skipped: {reasons}"


@dataclass(frozen=True)
class OSCCClip:
    """One OSCC/PNR window: canonical-video frames [start_frame, end_frame] over [start_sec, end_sec]."""

    unique_id: str
    video_uid: str
    clip_uid: str | None
    start_sec: float
    end_sec: float
    start_frame: int
    end_frame: int
    pnr_frame: int | None  # canonical frame of the point of no return; None without state change
    clip_start_frame: int | None  # where the window starts in `clips/<clip_uid>.mp4`, when known

    @property
    def state_change(self) -> bool:
        return self.pnr_frame is not None

    @property
    def fps(self) -> float:
        """Ego4D's own: (end_frame - start_frame + 1) / (end_sec - start_sec), ~30.125 for an 8-s window."""
        return (self.end_frame - self.start_frame + 1) / (self.end_sec - self.start_sec)


@dataclass(frozen=True)
class Box:
    object_type: str
    x: float
    y: float
    width: float
    height: float


@dataclass(frozen=True)
class SCODFrame:
    """One annotated frame (pre, pnr or post) of a SCOD clip, its boxes in pixels of (width, height)."""

    clip_key: str  # "<clip_uid>#<row>:<kind>" -- unique in its file even when two rows share a clip
    video_uid: str
    clip_uid: str
    kind: str
    frame_number: int  # canonical video frame
    clip_frame_number: int | None
    width: int
    height: int
    boxes: tuple[Box, ...]
    window: tuple[int, int]  # canonical frames of the pre and post frames: the clip's temporal context
    clip_parent_start_frame: int | None


def _load(path: Path) -> list:
    if not path.is_file():
        raise FileNotFoundError(f"annotation file {path} does not exist")
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise AnnotationError(f"{path}: not valid JSON ({e})") from e
    if not isinstance(data, dict) or not isinstance(data.get("clips"), list):
        raise AnnotationError(f"{path}: expected an object with a `clips` list (Ego4D FHO layout)")
    return data["clips"]


def _fail(report: ParseReport, skip_bad: bool, reason: str, message: str) -> None:
    if not skip_bad:
        raise AnnotationError(message)
    report.skipped[reason] += 1


def read_oscc_pnr(path: str | Path, skip_bad: bool = False) -> tuple[list[OSCCClip], ParseReport]:
    """Every clip of an `fho_oscc-pnr_*.json`, checked (see the module docstring)."""
    path = Path(path)
    report = ParseReport(str(path))
    clips = []
    for i, row in enumerate(_load(path)):
        name = row.get("unique_id", f"#{i}") if isinstance(row, dict) else f"#{i}"
        where = f"{path}: clip {name}"
        if not isinstance(row, dict):
            _fail(report, skip_bad, "not an object", f"{where}: expected an object, got {type(row).__name__}")
            continue
        missing = [k for k in OSCC_REQUIRED if row.get(k) is None]
        if missing:
            _fail(report, skip_bad, "missing fields", f"{where}: missing fields {missing}")
            continue
        start, end = int(row["parent_start_frame"]), int(row["parent_end_frame"])
        start_s, end_s = float(row["parent_start_sec"]), float(row["parent_end_sec"])
        if end <= start or end_s <= start_s:
            _fail(
                report,
                skip_bad,
                "empty window",
                f"{where}: empty window frames {start}..{end}, {start_s}..{end_s} s",
            )
            continue
        pnr = row.get("parent_pnr_frame", row.get("pnr_frame"))
        if bool(row["state_change"]):
            if pnr is None:
                _fail(
                    report,
                    skip_bad,
                    "missing fields",
                    f"{where}: state_change is true but there is no parent_pnr_frame",
                )
                continue
            pnr = int(pnr)
            if not start <= pnr <= end:
                _fail(
                    report,
                    skip_bad,
                    "PNR outside window",
                    f"{where}: PNR frame {pnr} lies outside its window {start}..{end}",
                )
                continue
        else:
            pnr = None
        clip_start = row.get("clip_start_frame")
        clips.append(
            OSCCClip(
                unique_id=str(row["unique_id"]),
                video_uid=str(row["video_uid"]),
                clip_uid=row.get("clip_uid"),
                start_sec=start_s,
                end_sec=end_s,
                start_frame=start,
                end_frame=end,
                pnr_frame=pnr,
                clip_start_frame=int(clip_start) if clip_start is not None else None,
            )
        )
    report.kept = len(clips)
    return clips, report


class Problem(NamedTuple):
    """Why an annotation is bad: the `ParseReport` reason it is counted under, and the message naming it."""

    reason: str
    message: str


def read_scod(path: str | Path, skip_bad: bool = False) -> tuple[list[SCODFrame], ParseReport]:
    """Every annotated frame (pre / pnr / post) of an `fho_scod_*.json`, boxes checked against the image."""
    path = Path(path)
    report = ParseReport(str(path), unit="annotation rows (pre, PNR and post frame each)")
    frames = []
    for i, row in enumerate(_load(path)):
        name = row.get("clip_uid") or row.get("clip_id") or f"#{i}" if isinstance(row, dict) else f"#{i}"
        where = f"{path}: clip {name}"
        clip = (
            scod_clip(row, where, i)
            if isinstance(row, dict)
            else Problem("not an object", f"{where}: expected an object")
        )
        if isinstance(clip, Problem):
            _fail(report, skip_bad, *clip)
            continue
        frames.extend(clip)
        report.kept += 1
    return frames, report


def scod_clip(row: dict, where: str, index: int = 0) -> list[SCODFrame] | Problem:
    """The pre, pnr and post frames of one SCOD clip (`row`, row `index` of its file), or its first problem
    (`where` names the clip)."""
    missing = [k for k in SCOD_REQUIRED if row.get(k) is None]
    missing += [
        f"{kind}.{k}"
        for kind in SCOD_KINDS
        if isinstance(row.get(kind), dict)
        for k in SCOD_FRAME_REQUIRED
        if row[kind].get(k) is None
    ]
    if missing:
        return Problem("missing fields", f"{where}: missing fields {missing}")
    window = (int(row["pre_frame"]["frame_number"]), int(row["post_frame"]["frame_number"]))
    parsed = []
    for kind in SCOD_KINDS:
        f = row[kind]
        boxes = scod_boxes(f, kind, where)
        if isinstance(boxes, Problem):
            return boxes
        parsed.append(
            SCODFrame(
                clip_key=f"{row['clip_uid']}#{index}:{kind}",
                video_uid=str(row["video_uid"]),
                clip_uid=str(row["clip_uid"]),
                kind=kind,
                frame_number=int(f["frame_number"]),
                clip_frame_number=_int_or_none(f.get("clip_frame_number")),
                width=int(f["width"]),
                height=int(f["height"]),
                boxes=boxes,
                window=window,
                clip_parent_start_frame=_int_or_none(row.get("clip_parent_start_frame")),
            )
        )
    pnr = row["pnr_frame"]["frame_number"]
    if not window[0] <= int(pnr) <= window[1]:
        return Problem("PNR outside window", f"{where}: pnr_frame {pnr} lies outside pre..post {window}")
    return parsed


BOX_TOLERANCE = 1.0  # pixels a box may reach past the image (annotators' rounding)


def scod_boxes(frame: dict, kind: str, where: str) -> tuple[Box, ...] | Problem:
    """The boxes of one annotated frame (`kind`: pre_frame, pnr_frame or post_frame), each checked to have a
    type, a size and to lie inside the frame's width x height; or the first problem found."""
    w, h = int(frame["width"]), int(frame["height"])
    boxes = []
    for b in frame["bbox"]:
        bb = b.get("bbox") or {}
        if b.get("object_type") is None or any(bb.get(k) is None for k in ("x", "y", "width", "height")):
            return Problem(
                "missing fields", f"{where}: {kind} has a box without object_type or x/y/width/height"
            )
        box = Box(
            str(b["object_type"]), float(bb["x"]), float(bb["y"]), float(bb["width"]), float(bb["height"])
        )
        if box.width <= 0 or box.height <= 0:
            return Problem(
                "zero-size box",
                f"{where}: {kind} box {box.object_type} has zero size ({box.width}x{box.height})",
            )
        tol = BOX_TOLERANCE
        if box.x < -tol or box.y < -tol or box.x + box.width > w + tol or box.y + box.height > h + tol:
            return Problem(
                "box outside image",
                f"{where}: {kind} box {box.object_type} {bb} lies outside the {w}x{h} image",
            )
        boxes.append(box)
    return tuple(boxes)


def _int_or_none(value: object) -> int | None:
    return int(value) if value is not None else None
