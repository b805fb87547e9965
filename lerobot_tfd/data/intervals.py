"""95 % bootstrap intervals of the FHO perceptual metrics, over the evaluated clips (OSCC, PNR) and frames
(SCOD), and of the paired difference between a model and each baseline -- the same resampled clips for both,
so what the clips share cancels.

    table = metric_intervals({"model": m, "majority class": b}, reference="model")
    table["model"]["oscc_accuracy"]                   # {"value": 0.9, "ci95": [0.8, 0.97]}
    table["differences"]["majority class"]["oscc_accuracy"]  # model - baseline, {"value", "ci95"}

Every metrics object must have seen the same clips in the same order (one pass of one loader feeds them all).
SCOD AP is a COCOeval per resample, so it takes `scod_resamples` (default 200) draws; OSCC and PNR
`resamples`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np

from lerobot_tfd.data.metrics import FHOMetrics

CLIP_METRICS = ("oscc_accuracy", "pnr_error_official_s", "pnr_error_exact_s")
FRAME_METRICS = ("scod_ap", "scod_ap50", "scod_ap75")


def _ci(values: list[float]) -> list[float]:
    finite = [v for v in values if not math.isnan(v)]
    if not finite:
        return [math.nan, math.nan]
    lo, hi = np.percentile(finite, [2.5, 97.5])
    return [float(lo), float(hi)]


def metric_intervals(
    metrics: Mapping[str, FHOMetrics],
    reference: str,
    resamples: int = 1000,
    scod_resamples: int = 200,
    seed: int = 0,
) -> dict:
    """{name: {metric: {"value", "ci95"}}} for every metrics object, and under "differences" {name:
    {metric: {"value": reference - name, "ci95"}}} for every other one, on the metrics both measured."""
    sizes = {name: m.sizes() for name, m in metrics.items()}
    clips = {c for c, _ in sizes.values() if c}
    frames = {f for _, f in sizes.values() if f}
    if len(clips) > 1 or len(frames) > 1:
        raise ValueError(f"metric_intervals: the metrics saw different clips or frames: {sizes}")
    n_clips, n_frames = (clips or {0}).pop(), (frames or {0}).pop()
    point = {name: m.compute() for name, m in metrics.items()}
    rng = np.random.default_rng(seed)
    draws: dict[str, dict[str, list[float]]] = {name: {} for name in metrics}
    for units, count, keys, n in (
        ("clips", n_clips, CLIP_METRICS, resamples),
        ("frames", n_frames, FRAME_METRICS, scod_resamples),
    ):
        if not count:
            continue
        for _ in range(n):
            idx = rng.integers(0, count, count)
            for name, m in metrics.items():
                sample = m.select(idx, None) if units == "clips" else m.select(None, idx)
                values = sample.compute()
                for key in keys:
                    if key in values:
                        draws[name].setdefault(key, []).append(float(values[key]))
    table: dict = {}
    for name in metrics:
        table[name] = {
            key: {"value": float(point[name][key]), "ci95": _ci(draws[name][key])}
            for key in (*CLIP_METRICS, *FRAME_METRICS)
            if key in point[name] and key in draws[name]
        }
    table["differences"] = {}
    for name in metrics:
        if name == reference:
            continue
        shared = [k for k in table[name] if k in table[reference]]
        table["differences"][name] = {
            key: {
                "value": table[reference][key]["value"] - table[name][key]["value"],
                "ci95": _ci([a - b for a, b in zip(draws[reference][key], draws[name][key], strict=True)]),
            }
            for key in shared
        }
    return table
