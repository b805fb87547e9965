"""The benchmark's report: per (encoder, task) the max over evaluations (R3M's and the paper's number) and the
mean of the last 3 evaluations +- 95 % CI over seeds, the paired differences against the first encoder with
their power, and the success curves."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure
from scipy import stats

from lerobot_tfd.benchmark.config import BenchmarkConfig
from lerobot_tfd.benchmark.offline_table import offline_lines, offline_summary
from lerobot_tfd.comparison import (
    SEED_COUNTS,
    check_comparable,
    compare,
    fewest_seeds,
    pair_by_seed,
    sample_size,
    variance_components,
)
from lerobot_tfd.rundir import atomic_file


def summarize(evals: list[dict]) -> dict:
    successes = [e["success"] for e in evals]
    return {"max": max(successes), "last3": float(np.mean(successes[-3:]))}


def ci95(values: list[float]) -> tuple[float, float | None]:
    """Mean and half-width of the 95 % Student-t interval (None for a single value: no interval exists)."""
    arr = np.asarray(values, dtype=float)
    if arr.size < 2:
        return float(arr.mean()), None
    return float(arr.mean()), float(stats.t.ppf(0.975, arr.size - 1) * arr.std(ddof=1) / math.sqrt(arr.size))


def build_table(cfg: BenchmarkConfig, runs: list[dict]) -> tuple[dict, dict, str]:
    """Per (label, task): max over evaluations (mean over views and seeds) and last-3 mean +- CI over seeds;
    the paired differences against the first encoder (`paired_comparisons`); the markdown of both."""
    table: dict[str, dict[str, dict]] = {}
    for label in cfg.labels:
        table[label] = {}
        for task in cfg.tasks + ["average"]:
            sel = [r for r in runs if r["label"] == label and (task == "average" or r["task"] == task)]
            if not sel:
                continue
            by_seed: dict[int, list[float]] = {}
            for r in sel:
                by_seed.setdefault(r["seed"], []).append(r["summary"]["last3"])
            seed_means = [float(np.mean(v)) for v in by_seed.values()]
            mean, half = ci95(seed_means)
            table[label][task] = {
                "max_over_evals": float(np.mean([r["summary"]["max"] for r in sel])),
                "last3_mean": mean,
                "last3_ci95": half,
                "runs": len(sel),
                "seeds": len(seed_means),
            }
    head = "| encoder | " + " | ".join(cfg.tasks) + " | average |"
    sep = "|---" * (len(cfg.tasks) + 2) + "|"
    lines = [
        f"# {cfg.suite} success rate (%), views {', '.join(cfg.views)}, seeds {cfg.seeds}",
        "",
        f"{cfg.steps} BC steps, evaluation every {cfg.eval_every} on {cfg.eval.n_episodes} episodes "
        f"({cfg.eval.episodes_at(cfg.steps, cfg.steps)} at the last, on env seeds from {cfg.eval_seed}, the "
        "same for every encoder), "
        f"{cfg.demos} demos per task and view, {cfg.image_size}px"
        + (f", evaluation episodes cut to {cfg.episode_length} steps." if cfg.episode_length else "."),
        "",
        "**Max over evaluations** (R3M's and the paper's number; mean over views and seeds):",
        "",
        head,
        sep,
    ]
    for label, row in table.items():
        lines.append(
            f"| {label} | "
            + " | ".join(
                f"{row[t]['max_over_evals']:.1f}" if t in row else "-" for t in cfg.tasks + ["average"]
            )
            + " |"
        )
    n_evals = max((len(r["evals"]) for r in runs), default=0)
    last = "3 evaluations" if n_evals >= 3 else f"{n_evals} evaluations (all a run has)"
    lines += ["", f"**Mean of the last {last}, +- 95 % CI over seeds:**", "", head, sep]
    for label, row in table.items():
        lines.append(
            f"| {label} | "
            + " | ".join(_mean_ci(row[t]) if t in row else "-" for t in cfg.tasks + ["average"])
            + " |"
        )
    paired = paired_comparisons(cfg, runs)
    if paired:
        lines += _paired_lines(cfg, paired)
    lines += offline_lines(cfg, offline_summary(cfg, runs))
    return table, paired, "\n".join(lines) + "\n"


def _mean_ci(cell: dict) -> str:
    if cell["last3_ci95"] is None:
        return f"{cell['last3_mean']:.1f} (1 seed: no interval)"
    return f"{cell['last3_mean']:.1f} +- {cell['last3_ci95']:.1f}"


def paired_comparisons(cfg: BenchmarkConfig, runs: list[dict]) -> dict:
    """Every encoder against the first one (`labels[0]`) on the final evaluation's episodes, matched by
    (task, view, env seed) within each training seed: per task, and over every task (`all`). One training
    seed: paired bootstrap + exact McNemar; several: hierarchical bootstrap (seeds, then episodes). Runs of
    policies trained for other tasks, views or action sizes are refused, as are unpaired episodes."""
    base = cfg.labels[0]
    final = {
        (r["label"], r["task"], r["view"], r["seed"]): r
        for r in runs
        if r["evals"] and "seeds" in r["evals"][-1]
    }
    out: dict[str, dict] = {}
    for label in cfg.labels[1:]:
        for task in [*cfg.tasks, "all"]:
            per_seed = []
            for seed in cfg.seeds:
                arms: dict[str, dict] = {base: {}, label: {}}
                for (lab, t, v, sd), r in final.items():
                    if lab in arms and sd == seed and task in ("all", t):
                        last = r["evals"][-1]
                        arms[lab].update(
                            {(t, v, x): ok for x, ok in zip(last["seeds"], last["successes"], strict=True)}
                        )
                        other = final.get((base if lab == label else label, t, v, sd))
                        if other is not None and r.get("policy_config") and other.get("policy_config"):
                            check_comparable(lab, r["policy_config"], other["label"], other["policy_config"])
                if arms[base] or arms[label]:
                    per_seed.append((arms[base], arms[label]))
            if per_seed:
                out.setdefault(label, {})[task] = compare(base, label, per_seed).to_json()
                if task == "all":
                    out[label]["power"] = power_for([pair_by_seed(a, b) for a, b in per_seed])
    return out


def power_for(paired_runs: list[tuple[list[float], list[float]]], delta: float = 0.03) -> dict:
    """Variance components of measured paired differences and the (seeds, episodes) that would resolve
    `delta`. Where no paired episode differed (every pair solved by both or by neither), the variance that
    sets the sample size is not measured -- it is not zero -- so no sample size is given (an empty
    `episodes_per_seed_needed`, `measured` false)."""
    comps = variance_components(paired_runs)
    measured = comps["episode"] > 0 or comps["seed"] > 0
    least = fewest_seeds(delta, comps["seed"])
    seeds = sorted({*SEED_COUNTS, least, 2 * least})
    return {
        "delta": delta,
        **comps,
        "measured": measured,
        "fewest_seeds": least,
        "episodes_per_seed_needed": (
            sample_size(delta, comps["episode"], comps["seed"], seeds=seeds) if measured else {}
        ),
    }


def _paired_lines(cfg: BenchmarkConfig, paired: dict) -> list[str]:
    base = cfg.labels[0]
    head = "| encoder | " + " | ".join(cfg.tasks) + " | all tasks |"
    lines = [
        "",
        f"**Paired difference against {base}** (success-rate points, final evaluation; every policy on the "
        "same env seeds; 95 % interval: paired bootstrap for one training seed, hierarchical bootstrap over "
        "seeds and episodes for several):",
        "",
        head,
        "|---" * (len(cfg.tasks) + 2) + "|",
    ]
    for label, row in paired.items():
        cells = []
        for t in [*cfg.tasks, "all"]:
            c = row.get(t)
            cells.append(
                f"{100 * c['diff']:+.1f} [{100 * c['ci95'][0]:+.1f}, {100 * c['ci95'][1]:+.1f}]" if c else "-"
            )
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    lines.append("")
    for label, row in paired.items():
        c, pw = row["all"], row["power"]
        mc = c["mcnemar"]
        lines.append(
            f"- {c['sentence']} ({c['seeds']} training seed(s); McNemar on the pooled pairs: {mc['b_only']} "
            f"episodes only {label} solved, {mc['a_only']} only {base}, p = {mc['p_value']:.3g})"
        )
        if not pw.get("measured", True):
            lines.append(
                "  - power: no paired episode differed (each solved by both policies or by neither), so the "
                "variance that sets a sample size is not measured here; no number of episodes follows from it"
            )
            continue
        need = ", ".join(
            f"{s} seeds x {n if n is not None else 'no N'}" for s, n in pw["episodes_per_seed_needed"].items()
        )
        between = (
            f"between seeds {pw['seed']:.4f} (measured over {pw['seeds_measured']} seeds)"
            if pw["seeds_measured"] > 1
            else "between seeds not measurable from 1 seed (taken as 0, so the numbers are lower bounds)"
        )
        lines.append(
            f"  - power: variance of a paired episode difference {pw['episode']:.3f}, {between}; a true "
            f"{100 * pw['delta']:.0f}-point difference needs, at 80 % power and 5 % two-sided, "
            f"episodes per seed: {need}"
            + (
                f" (with fewer than {pw['fewest_seeds']} seeds no number of episodes resolves it)"
                if pw["fewest_seeds"] > 1
                else ""
            )
        )
    return lines


def plot_curves(cfg: BenchmarkConfig, runs: list[dict], path: Path) -> None:
    fig = Figure(figsize=(4.5 * len(cfg.tasks), 3.4))
    axes = fig.subplots(1, len(cfg.tasks), squeeze=False)
    for ax, task in zip(axes[0], cfg.tasks, strict=True):
        for label in cfg.labels:
            sel = [r for r in runs if r["label"] == label and r["task"] == task]
            if not sel:
                continue
            steps = sorted({e["step"] for r in sel for e in r["evals"]})
            curves = np.array(
                [
                    [next((e["success"] for e in r["evals"] if e["step"] == s), np.nan) for s in steps]
                    for r in sel
                ]
            )
            mean = np.nanmean(curves, axis=0)
            ax.plot(steps, mean, marker="o", label=label)
            if len(sel) > 1:
                ax.fill_between(steps, np.nanmin(curves, axis=0), np.nanmax(curves, axis=0), alpha=0.2)
        ax.set_title(task)
        ax.set_xlabel("BC step")
        ax.set_ylabel("success (%)")
        ax.set_ylim(-2, 102)
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=8)
    fig.suptitle(f"{cfg.suite}: success vs. step (line: mean over views and seeds; band: min-max)")
    fig.tight_layout()
    with atomic_file(path) as tmp:
        fig.savefig(tmp, format="png", dpi=110)
