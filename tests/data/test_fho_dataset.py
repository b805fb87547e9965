"""The Ego4D FHO reader on data written in the real layout: frames from videos and JPEG folders, sampling,
box-aware augmentation, and named errors."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from lerobot_tfd.data.annotations import AnnotationError, OSCCClip, read_oscc_pnr
from lerobot_tfd.data.fho_dataset import FHODataset, nearest_index, sample_window, spread_frames
from lerobot_tfd.data.fho_writer import oscc_row, write_annotations
from lerobot_tfd.data.frames import FrameReadError
from tests.fho_fixtures import FPS, REAL_ROW, grey, write_fixture


@pytest.fixture(scope="module")
def root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("fho")
    write_fixture(root, "train", fmt="both")
    write_fixture(root, "val", fmt="both")
    return root


def _frame_numbers(sample: dict) -> list[int]:
    return sample["meta"]["sampled_frames"].tolist()


@pytest.mark.parametrize("source", ["jpeg", "video"])
@pytest.mark.parametrize("split", ["train", "val"])
def test_frames_come_from_the_right_source_frames(root, source, split):
    ds = FHODataset(root, split, num_frames=8, image_size=32, source=source, flip=False)
    assert ds.store.kind == source
    for i in range(len(ds)):
        sample = ds[i]
        frames = sample["frames"]
        assert frames.dtype == torch.uint8 and frames.shape == (8, 3, 32, 32)
        if sample["scod_mask"]:
            continue
        tol = 1 if source == "jpeg" else 3  # lossy video
        levels = [float(np.median(f.numpy())) for f in frames]
        expected = [grey(n) for n in _frame_numbers(sample)]
        assert np.allclose(levels, expected, atol=tol), (sample["clip_id"], levels, expected)


def test_reads_the_real_sample_row(root):
    ds = FHODataset(root, "val", num_frames=16, image_size=32, source="video", tasks=("oscc", "pnr"))
    index = next(i for i, (_, c) in enumerate(ds.items) if c.unique_id.startswith(REAL_ROW["unique_id"]))
    clip = ds.items[index][1]
    assert (clip.start_frame, clip.end_frame, clip.pnr_frame) == (34, 274, 157)
    assert clip.fps == pytest.approx(241 / 8.0)  # 30.125, not 30
    sample = ds[index]
    frames = _frame_numbers(sample)
    assert frames[0] == 34 and frames == spread_frames(34, 274, 16)  # validation: the whole window
    k = int(sample["pnr_target"].argmax())
    assert k == nearest_index(frames, 157) and int(sample["keyframe"]) == k
    assert abs(frames[k] - 157) <= (274 - 34) / 16 / 2 + 1
    assert sample["oscc_label"] == 1 and sample["pnr_target"].sum() == pytest.approx(1.0)


def test_training_windows_always_contain_the_pnr():
    clip = OSCCClip("u", "v", None, 0.0, 8.0, 0, 239, 200, None)
    rng = np.random.default_rng(0)
    lengths = set()
    for _ in range(500):
        lo, hi = sample_window(clip, True, rng)
        assert 0 <= lo <= 200 <= hi <= 239
        lengths.add(hi - lo)
        frames = spread_frames(lo, hi, 16)
        assert abs(frames[nearest_index(frames, 200)] - 200) <= (hi - lo + 1) / 16
    assert len(lengths) > 20  # random sub-windows, not always the whole window
    assert sample_window(clip, False, rng) == (0, 239)


def test_negatives_get_uniform_pnr_and_the_middle_keyframe(root):
    ds = FHODataset(root, "val", num_frames=8, image_size=32, tasks=("oscc",))
    neg = next(ds[i] for i in range(len(ds)) if ds.items[i][1].pnr_frame is None)
    assert neg["oscc_label"] == 0 and torch.allclose(neg["pnr_target"], torch.full((8,), 1 / 8))
    assert int(neg["keyframe"]) == 4 and int(neg["meta"]["pnr_frame"]) == -1


def _box_pixels(sample: dict) -> list[float]:
    key = sample["frames"][int(sample["keyframe"])].float().mean(0)  # (S, S)
    s = key.shape[-1]
    means = []
    for cx, cy, w, h in sample["boxes"][sample["box_mask"]].tolist():
        x0, x1 = int(round((cx - w / 2) * s)) + 1, int(round((cx + w / 2) * s)) - 1
        y0, y1 = int(round((cy - h / 2) * s)) + 1, int(round((cy + h / 2) * s)) - 1
        if x1 > x0 and y1 > y0:
            means.append(float(key[y0:y1, x0:x1].mean()))
    return means


@pytest.mark.parametrize("source", ["jpeg", "video"])
def test_boxes_survive_crop_and_flip(root, source):
    """The fixture paints every box white: after random crops and flips the boxes must still sit on white."""
    ds = FHODataset(root, "train", num_frames=8, image_size=48, source=source, tasks=("scod",), seed=3)
    checked, flipped_labels = 0, set()
    for epoch in range(6):
        ds.set_epoch(epoch)
        for i in range(len(ds)):
            sample = ds[i]
            assert (
                sample["scod_mask"]
                and int(sample["meta"]["sampled_frames"][int(sample["keyframe"])])
                == ds.items[i][1].frame_number
            )  # the annotated frame is the keyframe, exactly
            boxes = sample["boxes"][sample["box_mask"]]
            assert ((boxes >= 0) & (boxes <= 1)).all() and (boxes[:, 2:] > 0).all()
            for mean in _box_pixels(sample):
                assert mean > 200, (sample["clip_id"], epoch, mean)
                checked += 1
            flipped_labels.update(sample["box_labels"][sample["box_mask"]].tolist())
    assert checked > 20 and flipped_labels == {0, 1}  # hand and object of change


def test_validation_boxes_are_exact(root):
    ds = FHODataset(root, "val", num_frames=8, image_size=48, tasks=("scod",))
    sample = next(ds[i] for i in range(len(ds)) if ds.items[i][1].kind == "pnr_frame")
    # 64x48 frames: resize shorter side 48 -> 64x48 stays, centre crop 48 cuts 8 px on each side
    hand, obj = sample["boxes"][0].tolist(), sample["boxes"][1].tolist()
    # clip 0's hand spans x 4..18, y 6..18: shifted by -8 and clipped at the crop's edge -> x 0..10
    assert hand == pytest.approx([5 / 48, 12 / 48, 10 / 48, 12 / 48], abs=1e-4)
    # its object spans x 36..56, y 20..36 -> x 28..48, inside the crop
    assert obj == pytest.approx([38 / 48, 28 / 48, 20 / 48, 16 / 48], abs=1e-4)
    assert sample["box_labels"][:2].tolist() == [0, 1]


def test_all_clips_are_kept(tmp_path):
    rows = [oscc_row(f"u{i}", f"v{i}", 0, 99, FPS, 50 if i % 2 else None) for i in range(1203)]
    write_annotations(tmp_path, "oscc-pnr", "train", rows)
    clips, report = read_oscc_pnr(tmp_path / "annotations" / "fho_oscc-pnr_train.json")
    assert len(clips) == 1203 and report.kept == 1203  # EgoVLP's loaders stop at 1000


def _write_rows(tmp_path: Path, rows: list) -> Path:
    return write_annotations(tmp_path, "oscc-pnr", "train", rows)


def test_bad_annotations_are_named(tmp_path):
    good = oscc_row("ok", "v", 0, 99, FPS, 50)
    no_video = {k: v for k, v in good.items() if k != "video_uid"} | {"unique_id": "no-video"}
    outside = oscc_row("pnr-out", "v", 0, 99, FPS, 150)
    path = _write_rows(tmp_path, [good, no_video])
    with pytest.raises(
        AnnotationError, match=r"fho_oscc-pnr_train.json: clip no-video: missing fields \['video_uid'\]"
    ):
        read_oscc_pnr(path)
    path = _write_rows(tmp_path, [good, outside])
    with pytest.raises(AnnotationError, match=r"clip pnr-out: PNR frame 150 lies outside its window 0..99"):
        read_oscc_pnr(path)
    path = _write_rows(tmp_path, [good, no_video, outside, outside])
    clips, report = read_oscc_pnr(path, skip_bad=True)
    assert [c.unique_id for c in clips] == ["ok"]
    assert report.skipped == {"missing fields": 1, "PNR outside window": 2}
    assert "1 clips kept, skipped: 2 PNR outside window, 1 missing fields" in str(report)
    (tmp_path / "annotations" / "fho_oscc-pnr_train.json").write_text("{not json")
    with pytest.raises(AnnotationError, match="not valid JSON"):
        read_oscc_pnr(path)


def test_bad_scod_boxes_are_named(tmp_path):
    write_fixture(tmp_path, "train", fmt="jpeg", n_pos=1, n_neg=0, include_real_row=False)
    path = tmp_path / "annotations" / "fho_scod_train.json"
    data = json.loads(path.read_text())
    data["clips"][0]["pnr_frame"]["bbox"][0]["bbox"]["width"] = 0
    data["clips"][1]["post_frame"]["bbox"][0]["bbox"]["x"] = 60.0  # 60 + 20 > 64 pixels
    path.write_text(json.dumps(data))
    with pytest.raises(
        AnnotationError, match=r"clip scod_clip0_train: pnr_frame box right_hand has zero size"
    ):
        FHODataset(tmp_path, "train", num_frames=4, image_size=32, tasks=("scod",))
    # with skip_bad both clips are skipped and counted; an empty split is still an error, with the counts
    with pytest.raises(
        ValueError,
        match=r"split 'train' is empty .*0 clips kept, skipped: 1 zero-size box, 1 box outside image",
    ):
        FHODataset(tmp_path, "train", num_frames=4, image_size=32, tasks=("scod",), skip_bad=True)


def test_missing_or_unreadable_frames_are_named(tmp_path):
    write_fixture(tmp_path, "train", fmt="video", n_pos=2, n_neg=0, with_scod=False, include_real_row=False)
    ds = FHODataset(tmp_path, "train", num_frames=4, image_size=32, source="video", tasks=("oscc",))
    (tmp_path / "full_scale" / "video_pos0_train.mp4").unlink()
    with pytest.raises(
        FrameReadError,
        match=r"video video_pos0_train not found: looked for .*full_scale/video_pos0_train.mp4",
    ):
        ds[0]
    (tmp_path / "full_scale" / "video_pos1_train.mp4").write_bytes(b"\x00" * 100)
    with pytest.raises(FrameReadError, match=r"video_pos1_train.mp4: cannot decode frames"):
        ds[1]
    skipping = FHODataset(
        tmp_path, "train", num_frames=4, image_size=32, source="video", tasks=("oscc",), skip_bad=True
    )
    with pytest.raises(FrameReadError, match="no clip of split 'train' could be read"):
        skipping[0]
    assert skipping.read_failures["unreadable frames"] == 2


def test_empty_or_absent_splits(tmp_path):
    with pytest.raises(
        FileNotFoundError, match=r"split 'val' has no fho_oscc-pnr_val.json and fho_scod_val.json"
    ):
        FHODataset(tmp_path, "val")
    write_annotations(tmp_path, "oscc-pnr", "val", [])
    (tmp_path / "frames_jpeg").mkdir()
    with pytest.raises(ValueError, match=r"split 'val' is empty"):
        FHODataset(tmp_path, "val", tasks=("oscc",))


def test_video_reading_in_dataloader_workers_after_the_parent_read(root):
    """A decoder the parent opened must not be reused by forked workers (their demuxer state is shared)."""
    from torch.utils.data import DataLoader

    from lerobot_tfd.data.fho_dataset import fho_collate

    ds = FHODataset(root, "train", num_frames=8, image_size=32, source="video", tasks=("oscc",))
    ds[0]  # the parent opens (and caches) a decoder
    loader = DataLoader(ds, batch_size=2, num_workers=2, collate_fn=fho_collate)
    batches = list(loader)
    assert sum(b["frames"].shape[0] for b in batches) == len(ds)


def test_pyav_and_torchcodec_decode_the_same_frames(root):
    from lerobot_tfd.data.frames import decode_video_frames

    path = root / "full_scale" / f"{REAL_ROW['video_uid']}train.mp4"
    wanted = [34, 100, 50, 157, 274, 34]
    a = decode_video_frames(path, wanted, backend="torchcodec")
    b = decode_video_frames(path, wanted, backend="pyav")
    assert a.shape == (6, 48, 64, 3) and np.array_equal(a, b)
    assert np.allclose([np.median(f) for f in a], [grey(n) for n in wanted], atol=3)
