"""The Ego4D FHO reader on data written in the real layout: frames from videos and JPEG folders, sampling,
box-aware augmentation, and named errors."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from lerobot_tfd.data.annotations import AnnotationError, OSCCClip, read_oscc_pnr, read_scod
from lerobot_tfd.data.fho_dataset import FHODataset, fho_collate, nearest_index, sample_window, spread_frames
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
    """Every frame shows the frame `meta.sampled_frames` names -- SCOD samples from the baselines' JPEG
    folders too, whose gaps are filled with the nearest annotated frame (meta says which one was shown)."""
    ds = FHODataset(root, split, num_frames=8, image_size=32, source=source, flip=False)
    assert ds.store.kind == source
    for i in range(len(ds)):
        sample = ds[i]
        frames = sample["frames"]
        assert frames.dtype == torch.uint8 and frames.shape == (8, 3, 32, 32)
        if sample["scod_mask"] and source == "jpeg":
            assert set(_frame_numbers(sample)) <= {20, 30, 31, 40}  # only the annotated frames exist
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
    assert k == nearest_index(frames, 157) and int(sample["keyframe"]) == 16 // 2  # never the label's frame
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


def test_the_keyframe_of_an_oscc_pnr_clip_carries_no_label(root):
    """Positives and negatives get the same (middle) keyframe in training and in validation: a keyframe at the
    labelled PNR frame would give the decoder the PNR's features and, by its position, the OSCC label."""
    for split, train in (("train", True), ("val", False)):
        ds = FHODataset(root, split, num_frames=8, image_size=32, tasks=("oscc", "pnr"), train=train)
        samples = [ds[i] for i in range(len(ds))]
        positives = [s for s in samples if int(s["oscc_label"]) == 1]
        assert positives and len(positives) < len(samples), split  # both kinds present
        assert {int(s["keyframe"]) for s in samples} == {4}, split
        assert {int(s["pnr_target"].argmax()) for s in positives} != {4}, split  # the labels do differ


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
        match=r"split 'train' is empty .*0 annotation rows .* kept, skipped: 1 zero-size box, "
        r"1 box outside image",
    ):
        FHODataset(tmp_path, "train", num_frames=4, image_size=32, tasks=("scod",), skip_bad=True)


@pytest.mark.parametrize(
    "box, why",
    [
        ([1.1, 0.5, 0.1, 0.1], "outside"),
        ([0.5, 0.5, 0.0, 0.2], "zero width"),
        ([0.5, float("nan"), 0.1, 0.1], "nan"),
    ],
)
def test_bad_boxes_are_refused_by_the_contract_naming_the_clip(root, box, why):
    """The data contract, not the loss, refuses invalid boxes: where a sample is made (`pack_boxes`) and where
    a batch is made (`fho_collate`, naming only the clips with a bad box)."""
    from lerobot_tfd.data.contract import pack_boxes
    from lerobot_tfd.data.fho_dataset import fho_collate

    with pytest.raises(
        ValueError, match=r"clip clip7: boxes must be normalised \(cx, cy, w, h\) inside \[0, 1\]"
    ):
        pack_boxes(torch.tensor([[0.5, 0.5, 0.2, 0.2], box]), torch.tensor([0, 1]), clip_id="clip7")
    ds = FHODataset(root, "val", num_frames=4, image_size=32, tasks=("scod",))
    samples = [ds[0], ds[1], ds[2]]
    assert fho_collate(samples)["boxes"].shape[0] == 3  # valid samples pass
    assert samples[1]["box_mask"][0]
    samples[1]["boxes"][0] = torch.tensor(box)  # a sample made without `pack_boxes`
    with pytest.raises(ValueError, match=rf"clip \['{samples[1]['clip_id']}'\]: boxes must be normalised"):
        fho_collate(samples)


def test_missing_or_unreadable_frames_are_named(tmp_path):
    """Errors name the clip and the file; with skip_bad an unreadable clip becomes a skip marker (counted by
    reason), never the next readable clip."""
    write_fixture(tmp_path, "train", fmt="video", n_pos=3, n_neg=0, with_scod=False, include_real_row=False)
    ds = FHODataset(tmp_path, "train", num_frames=4, image_size=32, source="video", tasks=("oscc",))
    (tmp_path / "full_scale" / "video_pos0_train.mp4").unlink()
    with pytest.raises(
        FrameReadError,
        match=r"^clip pos0_train: video video_pos0_train not found: looked for "
        r".*full_scale/video_pos0_train.mp4",
    ):
        ds[0]
    (tmp_path / "full_scale" / "video_pos1_train.mp4").write_bytes(b"\x00" * 100)
    with pytest.raises(
        FrameReadError, match=r"^clip pos1_train: .*video_pos1_train.mp4: cannot decode frames"
    ):
        ds[1]
    skipping = FHODataset(
        tmp_path, "train", num_frames=4, image_size=32, source="video", tasks=("oscc",), skip_bad=True
    )
    assert skipping[0] == {"skipped": {"clip_id": "pos0_train", "split": "train", "reason": "missing frames"}}
    assert skipping[1] == {
        "skipped": {"clip_id": "pos1_train", "split": "train", "reason": "unreadable frames"}
    }
    assert skipping[2]["clip_id"] == "pos2_train"  # a readable clip is itself
    assert skipping.read_failures == {"missing frames": 1, "unreadable frames": 1}
    batch = fho_collate([skipping[0], skipping[2], skipping[1]])
    assert batch["clip_id"] == ["pos2_train"] and batch["frames"].shape[0] == 1
    assert [s["clip_id"] for s in batch["skipped"]] == ["pos0_train", "pos1_train"]
    assert fho_collate([skipping[0]]) == {"skipped": [skipping[0]["skipped"]]}


def test_an_existing_clip_file_that_cannot_be_used_says_why(tmp_path):
    """`clips/<clip_uid>.mp4` exists but the row has no `clip_start_frame`: the error says so, naming it."""
    rows = write_fixture(
        tmp_path, "train", fmt="video", n_pos=1, n_neg=0, with_scod=False, include_real_row=False
    )
    row = rows["oscc"][0]
    (tmp_path / "clips").mkdir()
    (tmp_path / "full_scale" / f"{row['video_uid']}.mp4").rename(tmp_path / "clips" / "theclip.mp4")
    write_annotations(tmp_path, "oscc-pnr", "train", [dict(row, clip_uid="theclip", clip_start_frame=None)])
    ds = FHODataset(tmp_path, "train", num_frames=4, image_size=32, source="video", tasks=("oscc",))
    with pytest.raises(
        FrameReadError,
        match=r"^clip pos0_train: video video_pos0_train not found: .*; .*clips/theclip.mp4 exists but was "
        r"not used: the annotation row has no `clip_start_frame`",
    ):
        ds[0]
    write_annotations(tmp_path, "oscc-pnr", "train", [dict(row, clip_uid="theclip", clip_start_frame=0)])
    ds = FHODataset(tmp_path, "train", num_frames=4, image_size=32, source="video", tasks=("oscc",))
    assert ds[0]["frames"].shape == (4, 3, 32, 32)  # with the offset the clip file is used


def test_scod_sample_ids_are_unique_and_reports_name_their_unit(tmp_path):
    """Two annotation rows of one clip give distinct sample ids; the parse report counts rows, and says so."""
    rows = write_fixture(tmp_path, "train", fmt="jpeg", n_pos=1, n_neg=0, include_real_row=False)
    scod = rows["scod"]
    write_annotations(tmp_path, "scod", "train", [scod[0], dict(scod[1], clip_uid=scod[0]["clip_uid"])])
    frames, report = read_scod(tmp_path / "annotations" / "fho_scod_train.json")
    ids = [f.clip_key for f in frames]
    assert len(ids) == 6 and len(set(ids)) == 6
    assert ids[0] == "scod_clip0_train#0:pre_frame" and ids[3] == "scod_clip0_train#1:pre_frame"
    assert report.kept == 2 and "2 annotation rows (pre, PNR and post frame each) kept" in str(report)
    oscc, report = read_oscc_pnr(tmp_path / "annotations" / "fho_oscc-pnr_train.json")
    assert str(report).endswith("1 clips kept, skipped: none")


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
