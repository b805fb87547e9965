"""`lerobot-tfd-eval-fho`: the perceptual metrics of a TFD fine-tuning run on an FHO split, beside what a
model that ignores the frames scores and, optionally, beside a decoder trained on the frozen base.

    lerobot-tfd-eval-fho --run=outputs/tfd/<run> [--split=val] [--data_root=...] \
        [--frozen_base_run=outputs/tfd_frozen]      # lerobot-tfd-train --freeze_encoder=true, same settings

Reports OSCC accuracy, the PNR localisation error in seconds twice -- `pnr_error_official_s`, exactly as
Ego4D's `keyframe_distance` computes it (predicted index k mapped to (end - start) / T * k, fps from the
clip's own frames and seconds), comparable with published numbers, and `pnr_error_exact_s`, measured with the
frames that were really sampled -- and SCOD COCO AP / AP50 / AP75 per class. Beside them, on the same clips:
the trivial baselines fitted on the run's training split (`data.baselines`: the majority OSCC class, the mean
and the centre keyframe, the per-class mean box) and the frozen-base decoder; 95 % bootstrap intervals over
clips (SCOD: frames) on every metric and on every difference to the run (`data.intervals`, paired: the same
resampled clips). Writes `<run>/eval_<split>.json`.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch.utils.data import DataLoader

from lerobot_tfd.cli import run_cli
from lerobot_tfd.data.baselines import FHOBaselines
from lerobot_tfd.data.fho_dataset import FHODataset, fho_collate
from lerobot_tfd.data.frames import check_source
from lerobot_tfd.data.intervals import metric_intervals
from lerobot_tfd.data.metrics import FHOMetrics
from lerobot_tfd.fusion import TFDModel
from lerobot_tfd.rundir import atomic_write_json
from lerobot_tfd.train_checkpoints import find_checkpoint, load_model, read_train_config

logger = logging.getLogger(__name__)


@dataclass
class EvalFHOConfig:
    """Args:
    run: a `lerobot-tfd-train` output directory (its last checkpoint is used) or a checkpoint directory.
    split: annotation split to evaluate.
    data_root: FHO root (default: the run's `data.root`).
    source: frames from `video`, `jpeg` or `auto`.
    batch_size, num_workers: DataLoader settings; max_batches: cap (default: the whole split).
    output: where to write the metrics JSON (default `<run>/eval_<split>.json`).
    baselines: also score the trivial baselines, fitted on the run's training split (its annotations, under
        the run's `data.root` also where `data_root` points at other clips).
    frozen_base_run: a run of the same decoder on the frozen base encoder (`--freeze_encoder=true`), scored
        on the same clips: what the decoder learns without the encoder learning.
    resamples, scod_resamples: bootstrap draws for the intervals (0: no intervals).
    """

    run: str = "outputs/tfd"
    split: str = "val"
    data_root: str | None = None
    source: str = "auto"
    batch_size: int = 8
    num_workers: int = 2
    max_batches: int | None = None
    output: str | None = None
    baselines: bool = True
    frozen_base_run: str | None = None
    resamples: int = 1000
    scod_resamples: int = 200

    def __post_init__(self) -> None:
        check_source(self.source)
        if (
            self.batch_size < 1
            or self.num_workers < 0
            or (self.max_batches is not None and self.max_batches < 1)
        ):
            raise ValueError(
                "`batch_size` and `max_batches` must be >= 1 and `num_workers` >= 0, got "
                f"{self.batch_size=}, {self.max_batches=}, {self.num_workers=}"
            )


def load_run(run: str | Path) -> tuple[TFDModel, dict[str, Any], Path]:
    """(model with the checkpoint's weights, the run's settings as saved, checkpoint path) of `run` -- a
    `lerobot-tfd-train` output or one of its checkpoints -- built without touching the original encoder
    checkpoint or the network. The model's decoder settings are `model.config`."""
    ckpt = find_checkpoint(run)
    return load_model(ckpt), read_train_config(ckpt), ckpt


@torch.no_grad()
def evaluate(cfg: EvalFHOConfig) -> dict:
    model, saved, ckpt = load_run(cfg.run)
    decoder = model.config
    data_root = cfg.data_root or saved["data"]["root"]

    def split_of(split: str, root: str = data_root) -> FHODataset:
        return FHODataset(
            root,
            split,
            num_frames=decoder.num_frames,
            image_size=model.encoder.image_size,
            train=False,
            tasks=decoder.active_tasks,
            source=cfg.source,
            classes=tuple(decoder.scod_classes),
            max_boxes=decoder.num_scod_tokens,
        )

    dataset = split_of(cfg.split)
    frozen = _frozen_base(cfg, decoder, saved) if cfg.frozen_base_run else None
    # fitted on the clips the run trained on, wherever the evaluated split lives (`--data_root`: another set)
    train_split = saved["data"]["train_split"]
    baselines = FHOBaselines.fit(split_of(train_split, saved["data"]["root"])) if cfg.baselines else None
    loader = DataLoader(
        dataset, batch_size=cfg.batch_size, num_workers=cfg.num_workers, collate_fn=fho_collate
    )
    metrics = {RUN: FHOMetrics(decoder.scod_classes)}
    for i, batch in enumerate(loader):
        if cfg.max_batches is not None and i >= cfg.max_batches:
            break
        metrics[RUN].update(model(batch["frames"], batch["keyframe"]), batch)
        if frozen is not None:
            metrics.setdefault(FROZEN, FHOMetrics(decoder.scod_classes))
            metrics[FROZEN].update(frozen(batch["frames"], batch["keyframe"]), batch)
        if baselines is not None:
            for name, outputs in baselines.outputs(batch, decoder.num_frames).items():
                metrics.setdefault(name, FHOMetrics(decoder.scod_classes)).update(outputs, batch)
    result = {
        "checkpoint": str(ckpt),
        "split": cfg.split,
        "data_root": str(dataset.root),
        **({"baselines_fitted_on": f"{saved['data']['root']}:{train_split}"} if baselines else {}),
        **metrics[RUN].compute(),
        "compared": {name: m.compute() for name, m in metrics.items() if name != RUN},
        "notes": [*(baselines.notes if baselines else ()), *_split_notes(metrics[RUN])],
    }
    if cfg.frozen_base_run:
        result["frozen_base_run"] = str(cfg.frozen_base_run)
    if cfg.resamples and len(metrics) > 1:
        result["intervals"] = metric_intervals(metrics, RUN, cfg.resamples, cfg.scod_resamples)
    out = Path(cfg.output) if cfg.output else Path(cfg.run) / f"eval_{cfg.split}.json"
    atomic_write_json(out, result)
    return result


RUN, FROZEN = "this run", "frozen-base decoder"


def _frozen_base(cfg: EvalFHOConfig, decoder: Any, run: dict) -> TFDModel:
    """The frozen-base run's model, refused unless it froze the same base and its decoder's settings are the
    run's (`run`: the run's saved settings)."""
    model, saved, _ = load_run(cfg.frozen_base_run)
    base = ("encoder", "encoder_weights")
    if [saved.get(k) for k in base] != [run.get(k) for k in base]:
        raise ValueError(
            f"--frozen_base_run={cfg.frozen_base_run}: its base is {saved.get('encoder')} "
            f"({saved.get('encoder_weights')}), --run's {run.get('encoder')} ({run.get('encoder_weights')})"
        )
    if not saved.get("freeze_encoder"):
        raise ValueError(
            f"--frozen_base_run={cfg.frozen_base_run}: that run fine-tuned its encoder "
            "(train it with --freeze_encoder=true)"
        )
    if model.config != decoder:
        raise ValueError(
            f"--frozen_base_run={cfg.frozen_base_run}: its decoder settings differ from --run's "
            f"({model.config} vs {decoder})"
        )
    return model


def _split_notes(run: FHOMetrics) -> list[str]:
    """What the evaluated split makes of the metrics (one OSCC class: the majority baseline scores 0 or 1)."""
    values = {int(v) for v in run.oscc_labels()}
    if len(values) == 1:
        return [
            f"the evaluated split has one OSCC class only ({values.pop()}): the majority baseline scores "
            "0 or 1 there, and accuracy cannot tell a model from a constant"
        ]
    return []


def _evaluate_and_print(cfg: EvalFHOConfig) -> None:
    result = evaluate(cfg)
    for key, value in result.items():
        if key in ("compared", "intervals", "notes"):
            continue
        note = {
            "pnr_error_official_s": "  (Ego4D keyframe_distance mapping)",
            "pnr_error_exact_s": "  (frames really sampled)",
        }.get(key, "")
        print(f"{key}: {value}{note}")
    if "intervals" in result:
        print(comparison_table(result["intervals"]))
    for note in result["notes"]:
        print(f"note: {note}")


def comparison_table(intervals: dict) -> str:
    """A markdown table: every metric of the run and of what it is compared with, 95 % intervals, and the
    run's difference to each."""

    def cell(entry: dict) -> str:
        lo, hi = entry["ci95"]
        return f"{entry['value']:.3f} [{lo:.3f}, {hi:.3f}]"

    names = [n for n in intervals if n != "differences"]
    rows = ["| metric | " + " | ".join(names) + " |", "|---" * (len(names) + 1) + "|"]
    keys = [k for k in intervals[RUN]]
    for key in keys:
        rows.append(
            f"| {key} | "
            + " | ".join(cell(intervals[n][key]) if key in intervals[n] else "" for n in names)
            + " |"
        )
        diffs = intervals["differences"]
        rows.append(
            f"| {RUN} - it | | "
            + " | ".join(cell(diffs[n][key]) if key in diffs.get(n, {}) else "" for n in names[1:])
            + " |"
        )
    return "\n".join(rows)


def main() -> None:
    """`lerobot-tfd-eval-fho` entry point."""
    run_cli(EvalFHOConfig, _evaluate_and_print, prog="lerobot-tfd-eval-fho")


if __name__ == "__main__":
    main()
