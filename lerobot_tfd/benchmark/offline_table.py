"""The offline readout of the benchmark (`--heldout_demos`): every trained policy's action error on held-out
demonstration frames, beside the mean action of its training demonstrations (what a policy that learned
nothing from its inputs scores), and each encoder's paired difference to the first -- the same held-out
episodes for every encoder, so their difficulty cancels.

Intervals are the success table's: a 95 % percentile bootstrap over the held-out episodes for one training
seed, and for several a hierarchical one -- the seeds, then the episodes within each drawn seed -- so that
both the policy's variation between seeds and the episodes' between one another widen it. (Resampling the
seeds alone gives, with two or three seeds, about the range of their means: not a 95 % interval.)
"""

from __future__ import annotations

import numpy as np

from lerobot_tfd.benchmark.config import BenchmarkConfig
from lerobot_tfd.comparison import hierarchical_bootstrap


def _pooled(runs: list[dict], key: str) -> float:
    values = np.concatenate([r["offline"][key] for r in runs])
    weights = np.concatenate([r["offline"]["frames"] for r in runs])
    return float(np.average(values, weights=weights))


def offline_summary(cfg: BenchmarkConfig, runs: list[dict]) -> dict:
    """{label: {"policy_mse", "mean_action_mse", "episodes", "difference_to_first": {"value", "ci95"}}} over
    the runs that have the readout; empty when none has."""
    with_offline = [r for r in runs if r.get("offline")]
    if not with_offline:
        return {}
    base = cfg.labels[0]
    per_unit = {
        (r["label"], r["task"], r["view"], r["seed"], ep): mse
        for r in with_offline
        for ep, mse in zip(r["offline"]["episodes"], r["offline"]["policy_mse"], strict=True)
    }
    out: dict[str, dict] = {}
    for label in cfg.labels:
        sel = [r for r in with_offline if r["label"] == label]
        if not sel:
            continue
        out[label] = {
            "policy_mse": _pooled(sel, "policy_mse"),
            "mean_action_mse": _pooled(sel, "mean_action_mse"),
            "episodes": sum(len(r["offline"]["episodes"]) for r in sel),
        }
        if label == base:
            continue
        by_seed: dict[int, tuple[list[float], list[float]]] = {}
        for key, mse in per_unit.items():
            if key[0] == label and (base, *key[1:]) in per_unit:
                first, this = by_seed.setdefault(key[3], ([], []))
                first.append(per_unit[(base, *key[1:])])
                this.append(mse)
        if not by_seed:
            continue
        value, lo, hi = hierarchical_bootstrap([by_seed[s] for s in sorted(by_seed)])
        several = len(by_seed) > 1
        out[label]["difference_to_first"] = {
            "value": value,
            "ci95": [lo, hi],
            "pairs": sum(len(this) for _, this in by_seed.values()),
            "resampled": "training seeds, then held-out episodes" if several else "held-out episodes",
        }
    return out


def offline_lines(cfg: BenchmarkConfig, summary: dict) -> list[str]:
    """The markdown of `offline_summary`."""
    if not summary:
        return []
    base = cfg.labels[0]
    lines = [
        "",
        f"**Offline action error on {cfg.heldout_demos} held-out demonstrations per task and view** (mean "
        "squared error of the first predicted action, in action units; lower is better; 95 % intervals of "
        "the paired difference: a bootstrap over the held-out episodes for one training seed, over the seeds "
        "and then their episodes for several):",
        "",
        f"| encoder | policy MSE | mean-action MSE | held-out episodes | policy MSE - {base}'s [95 % CI] |",
        "|---|---|---|---|---|",
    ]
    for label, row in summary.items():
        diff = row.get("difference_to_first")
        cell = f"{diff['value']:+.4g} [{diff['ci95'][0]:+.4g}, {diff['ci95'][1]:+.4g}]" if diff else "-"
        mse = f"{row['policy_mse']:.4g} | {row['mean_action_mse']:.4g}"
        lines.append(f"| {label} | {mse} | {row['episodes']} | {cell} |")
    return lines
