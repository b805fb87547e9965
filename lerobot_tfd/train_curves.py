"""The fine-tuning's learning curves, from the run's own history: the training loss of each task (as logged
every `log_freq` steps) and the validation metrics measured every `eval_freq` steps and at the end -- OSCC
accuracy, PNR error (s, Ego4D's mapping) and SCOD AP50 -- drawn into `<output_dir>/learning_curves.png`
(written atomically, again after every validation, so a resumed run's figure holds its whole curve: the
history is part of every checkpoint).

    rows = validation_curve(state.history)   # [{"step": 100, "oscc_accuracy": 0.7, ...}, ...]
    plot_learning_curves(state.history, out / "learning_curves.png")
"""

from __future__ import annotations

import math
from pathlib import Path

from matplotlib.figure import Figure

from lerobot_tfd.rundir import atomic_file

CURVES_FILE = "learning_curves.png"
# (history key of the validation metric, panel title, the better direction)
VALIDATION_PANELS = (
    ("oscc_accuracy", "OSCC accuracy (val)", "higher"),
    ("pnr_error_official_s", "PNR error, s (val)", "lower"),
    ("scod_ap50", "SCOD AP50 (val)", "higher"),
)
TRAIN_TERMS = ("loss", "oscc", "pnr", "scod")


def validation_curve(history: list[dict]) -> list[dict]:
    """The validation rows of a run's history (`val_<metric>` keys), as {"step", <metric>: value}."""
    rows = []
    for entry in history:
        values = {k.removeprefix("val_"): v for k, v in entry.items() if k.startswith("val_")}
        if values:
            rows.append({"step": entry["step"], **values})
    return rows


def _finite(values: list) -> bool:
    return any(isinstance(v, (int, float)) and math.isfinite(v) for v in values)


def plot_learning_curves(history: list[dict], path: str | Path, title: str = "") -> Path:
    """Draw the training loss terms and the validation metrics of `history` against the optimizer step."""
    fig = Figure(figsize=(16, 3.4))
    axes = fig.subplots(1, 1 + len(VALIDATION_PANELS))
    train = [e for e in history if "loss" in e]
    ax = axes[0]
    for term in TRAIN_TERMS:
        points = [(e["step"], e[term]) for e in train if term in e]
        if points:
            ax.plot(*zip(*points, strict=True), label=term, marker="." if len(points) < 30 else None)
    ax.set_title("training loss (mean since the last log)")
    ax.set_yscale("symlog", linthresh=1.0)
    ax.legend(fontsize=7)
    val = validation_curve(history)
    for ax, (key, name, better) in zip(axes[1:], VALIDATION_PANELS, strict=True):
        points = [(r["step"], r[key]) for r in val if key in r]
        if points and _finite([v for _, v in points]):
            ax.plot(*zip(*points, strict=True), marker="o")
        else:
            ax.text(0.5, 0.5, "not measured", ha="center", va="center", transform=ax.transAxes)
        ax.set_title(f"{name}, {better} is better")
    for ax in axes:
        ax.set_xlabel("optimizer step")
        ax.grid(alpha=0.3)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    path = Path(path)
    with atomic_file(path) as tmp:
        fig.savefig(tmp, format="png", dpi=100)
    return path
