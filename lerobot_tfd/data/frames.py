"""Where the frames of an FHO clip come from: either source the Ego4D baselines use.

* `VideoStore`: the video files the Ego4D CLI downloads -- `full_scale/<video_uid>.mp4` (canonical video,
  indexed by `parent_*` frames; the baselines also open `<video_uid>` without extension) or
  `clips/<clip_uid>.mp4` (indexed by clip frames). Decoded with LeRobot's own backend choice
  (`lerobot.utils.import_utils.get_safe_default_video_backend`: torchcodec when it loads, else PyAV); VP9,
  H.264 and AV1 all decode, audio streams are ignored.
* `JpegStore`: pre-extracted frames -- `frames_jpeg/<unique_id>/<frame>.jpeg` for OSCC/PNR windows (EgoVLP /
  Ego4D i3d layout, canonical frame numbers; negatives may sit in `frames_jpeg_neg/`) and
  `pre_pnr_post_frames/<video_uid>/<frame_number>.jpg` for SCOD frames (the detection baselines' layout, which
  holds only the three annotated frames: the other frames of a SCOD clip are filled with the nearest one that
  exists, and the frame numbers returned say which ones were shown).

`read_oscc` / `read_scod` return the frames as uint8 (T, H, W, 3) and the frame numbers they really show. A
missing or unreadable file is a `FrameReadError` that names the clip and the file, and says why a file that
exists was not used; its `reason` ("missing frames", "unreadable frames") is what skip counts group by.
"""

from __future__ import annotations

import functools
import logging
import os
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torchvision.io import decode_jpeg, read_file

from lerobot_tfd.data.annotations import OSCCClip, SCODFrame

logger = logging.getLogger(__name__)


class FrameReadError(RuntimeError):
    """A clip whose frames cannot be read; the message names the clip and the file, `reason` says what kind of
    problem it is (`missing frames` or `unreadable frames`)."""

    def __init__(self, message: str, reason: str = "unreadable frames") -> None:
        super().__init__(message)
        self.reason = reason

    def for_clip(self, clip: str) -> FrameReadError:
        """The same error with the clip named first (once)."""
        text = str(self)
        return self if text.startswith(f"{clip}:") else FrameReadError(f"{clip}: {text}", self.reason)


def video_backend() -> str:
    """LeRobot's choice of video decoder on this machine: 'torchcodec' or 'pyav'."""
    from lerobot.utils.import_utils import get_safe_default_video_backend

    return get_safe_default_video_backend()


_DECODERS: dict[tuple[int, str], Any] = {}


def _torchcodec_decoder(path: str) -> Any:
    """An open torchcodec decoder for `path`, cached per process: a decoder inherited through fork (DataLoader
    workers) shares its parent's demuxer state and must not be reused."""
    from torchcodec.decoders import VideoDecoder

    key = (os.getpid(), path)
    if key not in _DECODERS:
        if len(_DECODERS) >= 8:
            _DECODERS.pop(next(iter(_DECODERS)))
        _DECODERS[key] = VideoDecoder(path, dimension_order="NHWC", seek_mode="approximate")
    return _DECODERS[key]


def decode_video_frames(path: Path, indices: list[int], backend: str | None = None) -> np.ndarray:
    """Frames `indices` (0-based, any order, repeats allowed) of a video file -> uint8 (len, H, W, 3)."""
    backend = backend or video_backend()
    wanted = sorted(set(indices))
    try:
        if backend == "torchcodec":
            frames = _torchcodec_decoder(str(path)).get_frames_at(wanted).data.numpy()
            by_index = dict(zip(wanted, frames, strict=True))
        else:
            by_index = _decode_pyav(path, wanted)
    except FrameReadError:
        raise
    except Exception as e:  # decoder errors of every kind: corrupt, truncated, not a video
        raise FrameReadError(
            f"{path}: cannot decode frames {wanted[:3]}...{wanted[-1:]} ({type(e).__name__}: {e})",
            "unreadable frames",
        ) from e
    return np.stack([by_index[i] for i in indices])


def _decode_pyav(path: Path, wanted: list[int]) -> dict[int, np.ndarray]:
    import av

    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        rate = stream.average_rate or stream.guessed_rate
        tb = stream.time_base
        if rate and tb:  # seek to the keyframe before the first wanted frame
            container.seek(int(wanted[0] / rate / tb), stream=stream, backward=True, any_frame=False)
        out, targets = {}, set(wanted)
        for frame in container.decode(stream):
            index = int(round(frame.pts * tb * rate)) if frame.pts is not None and rate else None
            if index is None:
                raise FrameReadError(f"{path}: frames without timestamps; cannot locate frame {wanted[0]}")
            if index in targets:
                out[index] = frame.to_ndarray(format="rgb24")
                if len(out) == len(targets):
                    break
    missing = sorted(targets - set(out))
    if missing:
        raise FrameReadError(f"{path}: the video ends before frames {missing[:5]}", "missing frames")
    return out


class VideoStore:
    """Frames from `full_scale/` canonical videos, or `clips/` clip videos (see the module docstring)."""

    kind = "video"

    def __init__(self, root: str | Path, backend: str | None = None) -> None:
        self.root = Path(root)
        self.backend = backend or video_backend()

    def _locate(
        self, video_uid: str, clip_uid: str | None, clip_offset: int | None, offset_field: str
    ) -> tuple[Path, int]:
        for name in (f"{video_uid}.mp4", video_uid):
            path = self.root / "full_scale" / name
            if path.is_file():
                return path, 0
        message = f"video {video_uid} not found: looked for {self.root / 'full_scale' / (video_uid + '.mp4')}"
        if clip_uid:
            path = self.root / "clips" / f"{clip_uid}.mp4"
            if path.is_file() and clip_offset is not None:
                return path, clip_offset
            if path.is_file():
                message += (
                    f"; {path} exists but was not used: the annotation row has no `{offset_field}`, so the "
                    "window's frames cannot be placed in the clip"
                )
            else:
                message += f" and {path}"
        raise FrameReadError(message, "missing frames")

    def read_oscc(self, clip: OSCCClip, frames: list[int]) -> tuple[np.ndarray, list[int]]:
        offset = None if clip.clip_start_frame is None else clip.start_frame - clip.clip_start_frame
        try:
            path, shift = self._locate(clip.video_uid, clip.clip_uid, offset, "clip_start_frame")
            return decode_video_frames(path, [f - shift for f in frames], self.backend), list(frames)
        except FrameReadError as e:
            raise e.for_clip(f"clip {clip.unique_id}") from e

    def read_scod(self, frame: SCODFrame, frames: list[int]) -> tuple[np.ndarray, list[int]]:
        try:
            path, shift = self._locate(
                frame.video_uid, frame.clip_uid, frame.clip_parent_start_frame, "clip_parent_start_frame"
            )
            return decode_video_frames(path, [f - shift for f in frames], self.backend), list(frames)
        except FrameReadError as e:
            raise e.for_clip(f"SCOD clip {frame.clip_key}") from e

    def available(self) -> bool:
        return (self.root / "full_scale").is_dir() or (self.root / "clips").is_dir()


class JpegStore:
    """Frames from pre-extracted JPEG folders (see the module docstring)."""

    kind = "jpeg"

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)

    @staticmethod
    def _decode(path: Path, clip: str) -> np.ndarray:
        try:
            return decode_jpeg(read_file(str(path))).permute(1, 2, 0).numpy()
        except Exception as e:
            raise FrameReadError(f"{clip}: {path}: not a readable JPEG ({type(e).__name__}: {e})") from e

    def read_oscc(self, clip: OSCCClip, frames: list[int]) -> tuple[np.ndarray, list[int]]:
        name = f"clip {clip.unique_id}"
        folders = [self.root / "frames_jpeg" / clip.unique_id, self.root / "frames_jpeg_neg" / clip.unique_id]
        folder = next((f for f in folders if f.is_dir()), None)
        if folder is None:
            raise FrameReadError(f"{name}: no frame folder {folders[0]} (nor {folders[1]})", "missing frames")
        out = []
        for f in frames:
            path = folder / f"{f}.jpeg"
            if not path.is_file():
                raise FrameReadError(f"{name}: frame file {path} is missing", "missing frames")
            out.append(self._decode(path, name))
        return np.stack(out), list(frames)

    def read_scod(self, frame: SCODFrame, frames: list[int]) -> tuple[np.ndarray, list[int]]:
        """The annotated frame exactly; every other slot the nearest frame the folder has (the baselines'
        folders hold the pre / PNR / post frames only), and the frame numbers really shown."""
        name = f"SCOD clip {frame.clip_key}"
        folder = self.root / "pre_pnr_post_frames" / frame.video_uid
        have = self._numbers(folder)
        if frame.frame_number not in have:
            raise FrameReadError(
                f"{name}: frame file {folder / f'{frame.frame_number}.jpg'} is missing", "missing frames"
            )
        numbers = np.array(sorted(have))
        nearest = [int(numbers[np.abs(numbers - f).argmin()]) for f in frames]
        cache: dict[int, np.ndarray] = {}
        return np.stack([cache.setdefault(n, self._decode(have[n], name)) for n in nearest]), nearest

    @staticmethod
    @functools.lru_cache(maxsize=4096)
    def _listing(folder: Path) -> tuple[tuple[int, Path], ...]:
        if not folder.is_dir():
            return ()
        items = []
        for p in folder.iterdir():
            if p.suffix in (".jpg", ".jpeg") and p.stem.isdigit():
                items.append((int(p.stem), p))
        return tuple(items)

    def _numbers(self, folder: Path) -> dict[int, Path]:
        return dict(self._listing(folder))

    def available(self) -> bool:
        return (self.root / "frames_jpeg").is_dir() or (self.root / "pre_pnr_post_frames").is_dir()


FRAME_SOURCES = ("auto", "video", "jpeg")


def check_source(source: str) -> None:
    """Refuse a frame source other than `auto`, `video` or `jpeg` (a `ValueError` naming `source`)."""
    if source not in FRAME_SOURCES:
        raise ValueError(f"`source` must be 'auto', 'video' or 'jpeg', got {source!r}")


def open_store(root: str | Path, source: str = "auto") -> VideoStore | JpegStore:
    """`source` = 'video', 'jpeg' or 'auto' (videos when the root has them, else JPEG folders)."""
    root = Path(root)
    check_source(source)
    video, jpeg = VideoStore(root) if source != "jpeg" else None, JpegStore(root)
    if source == "video" or (source == "auto" and video is not None and video.available()):
        return video
    if source == "jpeg" or jpeg.available():
        return jpeg
    raise FrameReadError(
        f"{root}: no frames found -- expected videos in full_scale/ or clips/, or JPEG folders in "
        "frames_jpeg/ or pre_pnr_post_frames/"
    )


def to_tensor(frames: np.ndarray) -> torch.Tensor:
    """(T, H, W, 3) uint8 -> (T, 3, H, W) uint8 tensor."""
    return torch.from_numpy(np.ascontiguousarray(frames)).permute(0, 3, 1, 2)
