"""The trivial baselines of the perceptual metrics against hand-computed cases; their bootstrap intervals."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from lerobot_tfd.data.baselines import OSCC_BASELINE, SCOD_BASELINE, FHOBaselines, eval_box
from lerobot_tfd.data.fho_dataset import FHODataset, fho_collate
from lerobot_tfd.data.intervals import metric_intervals
from lerobot_tfd.data.metrics import FHOMetrics
from tests.fho_fixtures import write_fixture


@pytest.fixture(scope="module")
def fho(tmp_path_factory) -> tuple:
    root = tmp_path_factory.mktemp("fho")
    rows = write_fixture(root, "train", fmt="jpeg", n_pos=3, n_neg=1, include_real_row=False)
    write_fixture(root, "val", fmt="jpeg", n_pos=1, n_neg=2, include_real_row=False)
    return root, rows


def test_baselines_fitted_on_the_training_split_are_the_hand_computed_ones(fho):
    root, rows = fho
    train = FHODataset(root, "train", num_frames=8, image_size=32, train=False)
    fit = FHOBaselines.fit(train)
    assert fit.oscc_majority == 1 and fit.oscc_positive_share == 0.75  # 3 state changes of 4 clips
    positions = [
        (r["parent_pnr_frame"] - r["parent_start_frame"]) / (r["parent_end_frame"] - r["parent_start_frame"])
        for r in rows["oscc"]
        if r["state_change"]
    ]
    assert fit.pnr_mean_position == pytest.approx(np.mean(positions))
    assert fit.pnr_index(8) == round(np.mean(positions) * 7)
    # the mean box of each class is the mean of the targets the evaluation itself builds for those frames
    targets: dict[int, list] = {}
    for i, (kind, _) in enumerate(train.items):
        if kind == "scod":
            sample = train[i]
            for box, label, keep in zip(
                sample["boxes"], sample["box_labels"], sample["box_mask"], strict=True
            ):
                if keep:
                    targets.setdefault(int(label), []).append(box.numpy())
    assert set(fit.scod_mean_boxes) == set(targets)
    for c, boxes in targets.items():
        assert np.allclose(fit.scod_mean_boxes[c], np.mean(boxes, axis=0), atol=1e-5), c


def test_eval_box_by_hand():
    # 640 x 480 at 112: resized to 149 x 112, crop offset (149 - 112) // 2 = 18 in x
    box = eval_box(100, 50, 200, 100, 640, 480, 112)
    sx, sy = 149 / 640, 112 / 480
    x0, y0, x1, y1 = 100 * sx - 18, 50 * sy, 300 * sx - 18, 150 * sy
    assert np.allclose(box, np.array([(x0 + x1) / 2, (y0 + y1) / 2, x1 - x0, y1 - y0]) / 112)
    assert eval_box(0, 0, 10, 10, 640, 480, 112) is None  # all but 0.3 px of it cut by the crop


def test_baselines_score_what_they_should(fho):
    root, _ = fho
    train = FHODataset(root, "train", num_frames=8, image_size=32, train=False)
    fit = FHOBaselines.fit(train)
    val = FHODataset(root, "val", num_frames=8, image_size=32, train=False)
    batch = fho_collate([val[i] for i in range(len(val))])
    outputs = fit.outputs(batch, num_frames=8)
    assert set(outputs) == {OSCC_BASELINE, "mean keyframe", "centre frame", SCOD_BASELINE}
    metrics = {}
    for name, out in outputs.items():
        metrics[name] = FHOMetrics(val.classes)
        metrics[name].update(out, batch)
    # majority class (1) on 1 state change and 2 without: 1 / 3
    assert metrics[OSCC_BASELINE].compute()["oscc_accuracy"] == pytest.approx(1 / 3)
    # the centre frame's error by hand, Ego4D's mapping: |(end - start) / T * k - (pnr - start)| / fps
    (clip,) = [c for kind, c in val.items if kind == "oscc" and c.state_change]
    fps = (clip.end_frame - clip.start_frame + 1) / (clip.end_sec - clip.start_sec)
    mapped = (clip.end_frame - clip.start_frame) / 8 * 3
    expected = abs(mapped - (clip.pnr_frame - clip.start_frame)) / fps
    assert metrics["centre frame"].compute()["pnr_error_official_s"] == pytest.approx(expected)
    ap50 = metrics[SCOD_BASELINE].compute()["scod_ap50"]
    assert 0.0 <= ap50 <= 1.0


def test_one_oscc_class_in_training_is_said_not_divided_by():
    class Split:
        classes = ("right_hand",)
        image_size = 32
        items = []

    fit = FHOBaselines.fit(Split())
    assert math.isnan(fit.oscc_positive_share) and math.isnan(fit.pnr_mean_position)
    assert "no state-change clip" in " ".join(fit.notes)


def test_intervals_cover_the_value_and_a_paired_difference_of_a_model_with_itself_is_zero():
    rng = np.random.default_rng(0)
    labels = torch.tensor(rng.integers(0, 2, 200))
    batch = {"oscc_mask": torch.ones(200, dtype=torch.bool), "oscc_label": labels}
    right = torch.nn.functional.one_hot(labels, 2).float()
    good = torch.where(torch.rand(200, 1, generator=torch.Generator().manual_seed(0)) < 0.9, right, 1 - right)
    model, same, constant = FHOMetrics(), FHOMetrics(), FHOMetrics()
    model.update({"oscc_logits": good}, batch)
    same.update({"oscc_logits": good}, batch)
    constant.update({"oscc_logits": torch.tensor([[0.0, 1.0]]).repeat(200, 1)}, batch)
    table = metric_intervals({"model": model, "same": same, "constant": constant}, "model", resamples=300)
    acc = table["model"]["oscc_accuracy"]
    assert acc["ci95"][0] < acc["value"] < acc["ci95"][1] and acc["ci95"][1] - acc["ci95"][0] < 0.15
    assert table["differences"]["same"]["oscc_accuracy"] == {"value": 0.0, "ci95": [0.0, 0.0]}
    diff = table["differences"]["constant"]["oscc_accuracy"]
    assert diff["value"] == pytest.approx(acc["value"] - float(labels.float().mean()))
    assert diff["ci95"][0] > 0  # 0.9 against the share of ones, about 0.5: clearly better
    with pytest.raises(ValueError, match="saw different clips"):
        fewer = FHOMetrics()
        fewer.update(
            {"oscc_logits": good[:10]}, {"oscc_mask": batch["oscc_mask"][:10], "oscc_label": labels[:10]}
        )
        metric_intervals({"model": model, "fewer": fewer}, "model")


def test_an_evaluated_split_with_one_oscc_class_is_said():
    from lerobot_tfd.eval_fho import _split_notes

    one = FHOMetrics()
    batch = {"oscc_mask": torch.ones(4, dtype=torch.bool), "oscc_label": torch.zeros(4, dtype=torch.int64)}
    one.update({"oscc_logits": torch.zeros(4, 2)}, batch)
    assert _split_notes(one) == [
        "the evaluated split has one OSCC class only (0): the majority baseline scores 0 or 1 there, and "
        "accuracy cannot tell a model from a constant"
    ]
    assert _split_notes(FHOMetrics()) == []
