"""Writing data in the Ego4D FHO on-disk layout (what `FHODataset` reads): annotation JSON files with Ego4D's
fields, canonical videos under `full_scale/`, and the baselines' JPEG folders. Used by the simulated FHO
writer (`lerobot-tfd-synth`) and by tests that build small fixtures in the real format."""

from __future__ import annotations

import json
from contextlib import ExitStack
from pathlib import Path

import numpy as np
import torch
from torchvision.io import encode_jpeg

from lerobot_tfd.rundir import atomic_file, atomic_write_text

ANNOTATION_VERSION = "v1"


def oscc_row(
    unique_id: str,
    video_uid: str,
    start_frame: int,
    end_frame: int,
    fps: float,
    pnr_frame: int | None,
    clip_uid: str | None = None,
    clip_id: str = "0",
) -> dict:
    """One `fho_oscc-pnr_*.json` clip with Ego4D's fields; seconds follow from frames at `fps`, the window's
    frames being [start_frame, end_frame] over [start_frame / fps, (end_frame + 1) / fps]."""
    start_sec, end_sec = start_frame / fps, (end_frame + 1) / fps
    row = {
        "clip_uid": clip_uid,
        "clip_id": clip_id,
        "unique_id": unique_id,
        "video_uid": video_uid,
        "clip_start_sec": start_sec,
        "clip_end_sec": end_sec,
        "clip_start_frame": start_frame,
        "clip_end_frame": end_frame,
        "parent_start_sec": start_sec,
        "parent_end_sec": end_sec,
        "parent_start_frame": start_frame,
        "parent_end_frame": end_frame,
        "state_change": pnr_frame is not None,
        "parent_pnr_frame": pnr_frame,
        "clip_pnr_frame": pnr_frame,
    }
    if pnr_frame is None:
        row["pnr_frame"] = None  # negatives carry `pnr_frame: null` in the real files
    return row


def scod_frame(
    frame_number: int, width: int, height: int, boxes: list[tuple[str, float, float, float, float]]
) -> dict:
    """One `pre_frame` / `pnr_frame` / `post_frame` entry; boxes as (object_type, x, y, width, height) in
    pixels."""
    return {
        "frame_number": int(frame_number),
        "clip_frame_number": int(frame_number),
        "width": int(width),
        "height": int(height),
        "bbox": [
            {
                "object_type": t,
                "structured_noun": None,
                "instance_number": 1,
                "bbox": {"x": round(x, 2), "y": round(y, 2), "width": round(w, 2), "height": round(h, 2)},
            }
            for t, x, y, w, h in boxes
        ],
    }


def scod_row(
    video_uid: str, clip_uid: str, pre: dict, pnr: dict, post: dict, fps: float, clip_id: str = "0"
) -> dict:
    return {
        "video_uid": video_uid,
        "clip_id": clip_id,
        "clip_uid": clip_uid,
        "clip_parent_start_sec": 0.0,
        "clip_parent_end_sec": (post["frame_number"] + 1) / fps,
        "clip_parent_start_frame": 0,
        "clip_parent_end_frame": int(post["frame_number"]),
        "pre_frame": pre,
        "pnr_frame": pnr,
        "post_frame": post,
    }


def write_annotations(root: Path, kind: str, split: str, rows: list[dict], description: str = "") -> Path:
    """`root/annotations/fho_<kind>_<split>.json` with Ego4D's top-level fields."""
    path = Path(root) / "annotations" / f"fho_{kind}_{split}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "version": ANNOTATION_VERSION,
        "date": "",
        "description": description,
        "split": split,
        "clips": rows,
    }
    atomic_write_text(path, json.dumps(payload, indent=1))
    return path


def write_jpeg(path: Path, frame: np.ndarray, quality: int = 95) -> None:
    """(H, W, 3) uint8 -> JPEG file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    data = encode_jpeg(torch.from_numpy(np.ascontiguousarray(frame)).permute(2, 0, 1), quality=quality)
    path.write_bytes(data.numpy().tobytes())


class VideoWriter:
    """MP4 writer (PyAV). `codec` libx264 (default, fast) or libvpx-vp9 (what Ego4D ships); every `gop` frames
    a keyframe so that random access stays cheap. The video is written beside `path` and appears there whole
    at `close()` (`rundir.atomic_file`), never as a truncated file."""

    def __init__(
        self,
        path: Path,
        fps: float,
        width: int,
        height: int,
        codec: str = "libx264",
        gop: int = 12,
        crf: int = 18,
    ) -> None:
        import av  # PyAV, an optional library here (LeRobot's `av-dep` extra): only writing videos needs it

        path.parent.mkdir(parents=True, exist_ok=True)
        self.path = path
        self._finish = ExitStack()  # closing it moves the finished video into place
        tmp = self._finish.enter_context(atomic_file(path))
        self._container = av.open(str(tmp), mode="w", format="mp4")
        self._stream = self._container.add_stream(codec, rate=round(fps))
        self._stream.width, self._stream.height = width, height
        self._stream.pix_fmt = "yuv420p"
        self._stream.gop_size = gop
        self._stream.options = {"crf": str(crf)} if codec == "libx264" else {"crf": str(crf + 12), "b": "0"}
        self.frames = 0
        self._video_frame = av.VideoFrame

    def write(self, frame: np.ndarray) -> None:
        image = self._video_frame.from_ndarray(np.ascontiguousarray(frame), format="rgb24")
        packet = self._stream.encode(image)
        self._container.mux(packet)
        self.frames += 1

    def close(self) -> None:
        self._container.mux(self._stream.encode())
        self._container.close()
        self._finish.close()
