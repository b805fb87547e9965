"""Small Ego4D-FHO-layout data sets built by the tests, in the real format: annotation JSON with Ego4D's
fields (the OSCC/PNR row below is the v2 train sample row of shared/reference), JPEG folders and MP4 videos
whose frames say which frame they are (a grey level per frame number) and show SCOD boxes as white
rectangles."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from lerobot_tfd.data.fho_writer import (
    VideoWriter,
    oscc_row,
    scod_frame,
    scod_row,
    write_annotations,
    write_jpeg,
)

FPS = 30.0
W, H = 64, 48

# The v2 train sample row of the reference (unique_id and video_uid written out in full).
REAL_ROW = {
    "clip_uid": None,
    "clip_id": "1042",
    "unique_id": "c31c6a6f-7e3b-4c0b-9d4c-2b2f6f0f1a11_1_154_9_154",
    "video_uid": "4e3fc1e9-5f9d-4b5e-a2b7-1d6c6f0d8e42",
    "clip_start_sec": 1.154,
    "clip_end_sec": 9.154,
    "clip_start_frame": 34,
    "clip_end_frame": 274,
    "clip_pnr_frame": 157,
    "parent_start_sec": 1.154,
    "parent_end_sec": 9.154,
    "parent_start_frame": 34,
    "parent_end_frame": 274,
    "state_change": True,
    "parent_pnr_frame": 157,
}


def grey(frame_number: int) -> int:
    """The grey level that marks frame `frame_number` (unique over 200 consecutive frames)."""
    return 20 + frame_number % 200


def frame_image(frame_number: int, boxes: list[tuple[float, float, float, float]] = ()) -> np.ndarray:
    img = np.full((H, W, 3), grey(frame_number), dtype=np.uint8)
    for x, y, w, h in boxes:
        img[int(round(y)) : int(round(y + h)), int(round(x)) : int(round(x + w))] = 255
    return img


def write_fixture(
    root: Path,
    split: str = "train",
    fmt: str = "both",
    n_pos: int = 2,
    n_neg: int = 2,
    window: int = 40,
    with_scod: bool = True,
    include_real_row: bool = True,
) -> dict:
    """A small FHO set; returns {'oscc': rows, 'scod': rows}."""
    oscc, scod = [], []
    specs = [(f"pos{i}", 10 + 7 * i) for i in range(n_pos)] + [(f"neg{i}", None) for i in range(n_neg)]
    for i, (name, pnr_offset) in enumerate(specs):
        start = 5 + 3 * i
        end = start + window - 1
        pnr = None if pnr_offset is None else start + pnr_offset
        oscc.append(oscc_row(f"{name}_{split}", f"video_{name}_{split}", start, end, FPS, pnr))
    if include_real_row:
        oscc.append(
            dict(
                REAL_ROW,
                unique_id=REAL_ROW["unique_id"] + f"_{split}",
                video_uid=REAL_ROW["video_uid"] + split,
            )
        )
    for row in oscc:
        frames = range(row["parent_start_frame"], row["parent_end_frame"] + 1)
        if fmt in ("jpeg", "both"):
            for f in frames:
                write_jpeg(root / "frames_jpeg" / row["unique_id"] / f"{f}.jpeg", frame_image(f))
        if fmt in ("video", "both"):
            writer = VideoWriter(root / "full_scale" / f"{row['video_uid']}.mp4", FPS, W, H)
            for f in range(row["parent_end_frame"] + 1):
                writer.write(frame_image(f))
            writer.close()
    if with_scod:
        for j in range(2):
            vid, clip = f"scod_video{j}_{split}", f"scod_clip{j}_{split}"
            pre_n, pnr_n, post_n = 20, 30 + j, 40
            hand = ("right_hand", 4.0 + j, 6.0, 14.0, 12.0)
            obj = ("object_of_change", 36.0, 20.0 + 2 * j, 20.0, 16.0)
            boxes = {pre_n: [hand], pnr_n: [hand, obj], post_n: [obj]}
            frames = {n: scod_frame(n, W, H, b) for n, b in boxes.items()}
            scod.append(scod_row(vid, clip, frames[pre_n], frames[pnr_n], frames[post_n], FPS))
            if fmt in ("jpeg", "both"):
                for n, b in boxes.items():
                    write_jpeg(
                        root / "pre_pnr_post_frames" / vid / f"{n}.jpg", frame_image(n, [x[1:] for x in b])
                    )
            if fmt in ("video", "both"):
                writer = VideoWriter(root / "full_scale" / f"{vid}.mp4", FPS, W, H)
                for f in range(post_n + 5):
                    writer.write(frame_image(f, [x[1:] for x in boxes.get(f, [])]))
                writer.close()
    write_annotations(root, "oscc-pnr", split, oscc)
    if with_scod:
        write_annotations(root, "scod", split, scod)
    return {"oscc": oscc, "scod": scod}
