"""Hand-computed checks of the Ego4D FHO perceptual metrics in `lerobot_tfd.data.metrics`."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from lerobot_tfd.data.metrics import FHOMetrics, oscc_accuracy, pnr_keyframe_distance, scod_average_precision

# A hand-made 8-second window: frames 34..274 over 1.154..9.154 s, T = 16 sampled frames, PNR at frame 157.
START, END, START_S, END_S, PNR, T = 34, 274, 1.154, 9.154, 157, 16
FPS = (END - START + 1) / (END_S - START_S)  # 241 frames / 8 s


def _clip(pred, pnr=PNR, sampled=None):
    return dict(
        pred_index=np.array(pred),
        parent_start_frame=np.full(len(pred), START),
        parent_end_frame=np.full(len(pred), END),
        parent_start_sec=np.full(len(pred), START_S),
        parent_end_sec=np.full(len(pred), END_S),
        pnr_frame=np.atleast_1d(pnr),
        sampled_frames=sampled,
        num_frames=T,
    )


# --- OSCC ---------------------------------------------------------------------------------------------------


def test_oscc_accuracy_from_logits_and_labels():
    logits = torch.tensor([[2.0, 1.0], [0.0, 3.0], [1.0, 0.0], [0.2, 0.1]])  # argmax 0, 1, 0, 0
    labels = torch.tensor([0, 1, 1, 0])
    assert oscc_accuracy(logits, labels) == pytest.approx(0.75)
    assert oscc_accuracy(np.array([0, 1, 1, 1]), labels.numpy()) == pytest.approx(0.75)
    assert math.isnan(oscc_accuracy(torch.zeros(0, 2), torch.zeros(0)))


def test_oscc_accuracy_rejects_mismatched_lengths():
    with pytest.raises(ValueError, match="3 predictions but 2 labels"):
        oscc_accuracy(torch.zeros(3, 2), torch.zeros(2))


# --- PNR ----------------------------------------------------------------------------------------------------


def test_pnr_official_error_by_hand():
    assert FPS == pytest.approx(30.125)
    k = 8
    mapped = (END - START) / T * k  # 240 / 16 * 8 = 120 frames after the window start
    expected = abs(mapped - (PNR - START)) / FPS  # |120 - 123| / 30.125 s
    assert expected == pytest.approx(3 / 30.125)
    out = pnr_keyframe_distance(**_clip([k]))
    assert out["pnr_error_official_s"] == pytest.approx(expected)
    assert out["pnr_positives"] == 1
    assert math.isnan(out["pnr_error_exact_s"])  # no sampled_frames given


def test_pnr_accepts_logits():
    logits = torch.zeros(1, T)
    logits[0, 10] = 5.0
    out = pnr_keyframe_distance(**(_clip([0]) | {"pred_index": logits, "num_frames": None}))
    assert out["pnr_error_official_s"] == pytest.approx(abs(15 * 10 - 123) / FPS)


def test_pnr_exact_differs_from_official_on_offset_window():
    # The sampled frames start 3 frames into the window (a random sub-window): frame k is 37 + 15 k,
    # so k = 8 really is frame 157, the PNR. The official mapping still assumes frame 34 + 15 k = 154.
    sampled = (37 + 15 * np.arange(T))[None]
    out = pnr_keyframe_distance(**_clip([8], sampled=sampled))
    assert out["pnr_error_exact_s"] == pytest.approx(0.0)
    assert out["pnr_error_official_s"] == pytest.approx(3 / FPS)
    out = pnr_keyframe_distance(**_clip([9], sampled=sampled))  # frame 172: 15 frames late
    assert out["pnr_error_exact_s"] == pytest.approx(15 / FPS)
    assert out["pnr_error_official_s"] == pytest.approx(12 / FPS)


def test_pnr_excludes_negatives_and_averages_over_positives():
    # clip 0: error 3 frames; clip 1: negative with a wild prediction; clip 2: k = 0 -> error 123 frames.
    out = pnr_keyframe_distance(**_clip([8, 15, 0], pnr=np.array([PNR, -1, PNR])))
    assert out["pnr_positives"] == 2
    assert out["pnr_error_official_s"] == pytest.approx((3 + 123) / 2 / FPS)


def test_pnr_nan_without_positives():
    out = pnr_keyframe_distance(**_clip([3, 4], pnr=np.array([-1, -1])))
    assert out["pnr_positives"] == 0
    assert math.isnan(out["pnr_error_official_s"]) and math.isnan(out["pnr_error_exact_s"])


def test_pnr_rejects_bad_shapes():
    with pytest.raises(ValueError, match="2 predictions but 1 `pnr_frame`"):
        pnr_keyframe_distance(**(_clip([1, 2]) | {"pnr_frame": np.array([PNR])}))
    with pytest.raises(ValueError, match="sampled_frames"):
        pnr_keyframe_distance(**_clip([1], sampled=np.zeros((1, T - 1))))
    with pytest.raises(ValueError, match=r"\[0, 16\)"):
        pnr_keyframe_distance(**_clip([16]))


# --- SCOD ---------------------------------------------------------------------------------------------------

HAND, OBJECT = 0, 1
BOX = [0.5, 0.5, 0.4, 0.4]  # x 0.3..0.7, y 0.3..0.7


def _pred(boxes, labels, scores):
    return {"boxes": torch.tensor(boxes), "labels": torch.tensor(labels), "scores": torch.tensor(scores)}


def _target(boxes, labels):
    return {"boxes": torch.tensor(boxes).reshape(-1, 4), "labels": torch.tensor(labels, dtype=torch.int64)}


def test_scod_perfect_predictions():
    targets = [_target([BOX, [0.2, 0.3, 0.2, 0.2]], [OBJECT, HAND]), _target([[0.6, 0.6, 0.3, 0.5]], [HAND])]
    preds = [
        _pred([BOX, [0.2, 0.3, 0.2, 0.2]], [OBJECT, HAND], [0.9, 0.8]),
        _pred([[0.6, 0.6, 0.3, 0.5]], [HAND], [0.7]),
    ]
    out = scod_average_precision(preds, targets)
    for key in ("scod_ap", "scod_ap50", "scod_ap75", "scod_ap_hand", "scod_ap_object_of_change"):
        assert out[key] == pytest.approx(1.0), key
    # per-image sizes in pixels give the same answer
    assert scod_average_precision(preds, targets, image_size=[(480, 640), (224, 224)])[
        "scod_ap"
    ] == pytest.approx(1.0)


def test_scod_displaced_box():
    # Shifted right by 0.09: intersection 0.31 * 0.4 = 0.124, union 0.32 - 0.124 = 0.196, IoU ~ 0.63 --
    # a match at the IoU thresholds .50, .55 and .60, a miss at .65 ... .95.
    out = scod_average_precision(
        [_pred([[0.59, 0.5, 0.4, 0.4]], [OBJECT], [0.9])], [_target([BOX], [OBJECT])]
    )
    assert out["scod_ap50_object_of_change"] == pytest.approx(1.0)
    assert out["scod_ap75_object_of_change"] == pytest.approx(0.0)
    assert out["scod_ap_object_of_change"] == pytest.approx(0.3)
    assert math.isnan(out["scod_ap_hand"])  # no hand ground truth
    assert out["scod_ap"] == pytest.approx(0.3)  # averaged over classes with ground truth only


def test_scod_wrong_class_scores_zero():
    out = scod_average_precision([_pred([BOX], [HAND], [0.9])], [_target([BOX], [OBJECT])])
    assert out["scod_ap_object_of_change"] == pytest.approx(0.0)
    assert out["scod_ap50"] == pytest.approx(0.0)
    assert math.isnan(out["scod_ap_hand"])


def test_scod_image_without_ground_truth_counts_false_positives():
    preds = [_pred([BOX], [OBJECT], [0.5]), _pred([BOX], [OBJECT], [0.9])]
    targets = [_target([BOX], [OBJECT]), _target([], [])]
    # ranked: the false positive (0.9) first, then the true positive -> precision 0.5 at recall 1.
    assert scod_average_precision(preds, targets)["scod_ap50"] == pytest.approx(0.5)


def test_scod_no_ground_truth_at_all_is_nan():
    out = scod_average_precision([_pred([BOX], [OBJECT], [0.5])], [_target([], [])])
    assert all(math.isnan(v) for v in out.values())
    assert {"scod_ap", "scod_ap50", "scod_ap75_hand"} <= set(out)


def test_scod_rejects_mismatches():
    with pytest.raises(ValueError, match="1 predictions but 2 targets"):
        scod_average_precision([_pred([BOX], [OBJECT], [0.5])], [_target([BOX], [OBJECT])] * 2)
    with pytest.raises(ValueError, match="1 predicted boxes, 1 labels, 2 scores"):
        scod_average_precision([_pred([BOX], [OBJECT], [0.5, 0.4])], [_target([BOX], [OBJECT])])
    with pytest.raises(ValueError, match="labels outside"):
        scod_average_precision([_pred([BOX], [2], [0.5])], [_target([BOX], [OBJECT])])


# --- FHOMetrics ---------------------------------------------------------------------------------------------


def _batch_and_outputs():
    b, q, k = 3, 3, 4
    no_obj = [-5.0, -5.0, 5.0]
    hand_box, obj_box = [0.25, 0.25, 0.2, 0.2], [0.6, 0.6, 0.3, 0.3]
    boxes, box_labels, box_mask = (
        torch.zeros(b, k, 4),
        torch.zeros(b, k, dtype=torch.int64),
        torch.zeros(b, k, dtype=torch.bool),
    )
    boxes[0, :2] = torch.tensor([hand_box, obj_box])
    box_labels[0, :2] = torch.tensor([HAND, OBJECT])
    box_mask[0, :2] = True
    # sample 1: scod_mask False
    boxes[1, 0], box_labels[1, 0], box_mask[1, 0] = torch.tensor(BOX), OBJECT, True
    # sample 2: an annotated frame with no boxes
    scod_logits = torch.tensor(
        [
            [[5.0, -5.0, -5.0], [-5.0, 5.0, -5.0], no_obj],  # sample 0: hand and object found
            [no_obj, no_obj, no_obj],  # sample 1 misses its box -- but is masked out
            [no_obj, no_obj, no_obj],  # sample 2: only low-score false positives
        ]
    )
    scod_boxes = torch.tensor([[hand_box, obj_box, BOX], [hand_box] * q, [obj_box] * q])
    pnr_logits = torch.zeros(b, T)
    pnr_logits[0, 8] = 1.0  # positive: error 3 frames
    pnr_logits[1, 0] = 1.0  # negative
    pnr_logits[2, 0] = 1.0  # positive with a large error -- but pnr_mask is False
    sampled = torch.arange(T) * 15 + START
    batch = {
        "frames": torch.zeros(b, T, 3, 32, 48, dtype=torch.uint8),
        "oscc_label": torch.tensor([1, 1, 0]),
        "oscc_mask": torch.tensor([True, True, False]),
        "pnr_mask": torch.tensor([True, True, False]),
        "boxes": boxes,
        "box_labels": box_labels,
        "box_mask": box_mask,
        "scod_mask": torch.tensor([True, False, True]),
        "meta": {
            "parent_start_frame": torch.full((b,), START),
            "parent_end_frame": torch.full((b,), END),
            "parent_start_sec": torch.full((b,), START_S, dtype=torch.float64),
            "parent_end_sec": torch.full((b,), END_S, dtype=torch.float64),
            "pnr_frame": torch.tensor([PNR, -1, PNR]),
            "sampled_frames": sampled.expand(b, T),
        },
    }
    outputs = {
        "oscc_logits": torch.tensor([[0.0, 2.0], [2.0, 0.0], [0.0, 2.0]]),  # right, wrong, (masked) wrong
        "pnr_logits": pnr_logits,
        "scod_logits": scod_logits,
        "scod_boxes": scod_boxes,
    }
    return outputs, batch


def test_fho_metrics_end_to_end_respects_masks():
    outputs, batch = _batch_and_outputs()
    metrics = FHOMetrics()
    metrics.update(outputs, batch)
    out = metrics.compute()
    assert out["oscc_accuracy"] == pytest.approx(0.5)
    assert out["oscc_clips"] == 2
    assert out["pnr_positives"] == 1
    assert out["pnr_error_official_s"] == pytest.approx(3 / FPS)
    assert out["pnr_error_exact_s"] == pytest.approx(3 / FPS)  # sampled frames = 34 + 15 k
    assert out["scod_frames"] == 2
    assert out["scod_ap_hand"] == pytest.approx(1.0)
    assert out["scod_ap_object_of_change"] == pytest.approx(1.0)
    # A second batch accumulates; reset clears.
    metrics.update(outputs, batch)
    assert metrics.compute()["oscc_clips"] == 4
    metrics.reset()
    assert metrics.compute() == {}


def test_fho_metrics_counts_masked_in_samples_when_unmasked():
    outputs, batch = _batch_and_outputs()
    batch["scod_mask"] = torch.ones(3, dtype=torch.bool)  # now sample 1's missed box counts
    out = FHOMetrics()
    out.update(outputs, batch)
    assert out.compute()["scod_ap_object_of_change"] < 1.0


def test_fho_metrics_scod_score_is_softmax_over_all_classes_including_no_object():
    # The true positive has hand probability ~1; the false positive (on a frame without boxes) splits its mass
    # between hand and no-object (~0.5). Renormalising over the real classes only would rank the false
    # positive first (1/(1+e^-8) > 1/(1+e^-7)) and halve the AP.
    outputs, batch = _batch_and_outputs()
    batch["box_mask"][0, 1] = False  # sample 0 keeps only its hand box
    outputs["scod_logits"][0, 1] = torch.tensor([-5.0, -5.0, 5.0])
    outputs["scod_logits"][0, 0] = torch.tensor([2.0, -5.0, -5.0])
    outputs["scod_logits"][2, 0] = torch.tensor([3.0, -5.0, 3.0])
    metrics = FHOMetrics()
    metrics.update(outputs, batch)
    assert metrics.compute()["scod_ap50_hand"] == pytest.approx(1.0)


def test_fho_metrics_missing_tasks_are_absent():
    outputs, batch = _batch_and_outputs()
    metrics = FHOMetrics()
    metrics.update({"oscc_logits": outputs["oscc_logits"]}, batch)
    out = metrics.compute()
    assert set(out) == {"oscc_accuracy", "oscc_clips"}


def test_fho_metrics_rejects_wrong_number_of_classes():
    outputs, batch = _batch_and_outputs()
    with pytest.raises(ValueError, match=r"\(B, Q, 4\)"):
        FHOMetrics(classes=("hand",)).update(
            {"scod_logits": outputs["scod_logits"], "scod_boxes": outputs["scod_boxes"]}, batch
        )
