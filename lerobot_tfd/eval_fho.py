"""`lerobot-tfd-eval-fho`: the perceptual metrics of a TFD fine-tuning run on an FHO split.

    lerobot-tfd-eval-fho --run=outputs/tfd/<run> [--split=val] [--data_root=...]

Reports OSCC accuracy, the PNR localisation error in seconds twice -- `pnr_error_official_s`, exactly as
Ego4D's `keyframe_distance` computes it (predicted index k mapped to (end - start) / T * k, fps from the
clip's own frames and seconds), comparable with published numbers, and `pnr_error_exact_s`, measured with the
frames that were really sampled -- and SCOD COCO AP / AP50 / AP75 per class. Writes `<run>/eval_<split>.json`.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch.utils.data import DataLoader

from lerobot_tfd.cli import run_cli
from lerobot_tfd.data.fho_dataset import FHODataset, fho_collate
from lerobot_tfd.data.frames import check_source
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
    """

    run: str = "outputs/tfd"
    split: str = "val"
    data_root: str | None = None
    source: str = "auto"
    batch_size: int = 8
    num_workers: int = 2
    max_batches: int | None = None
    output: str | None = None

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
    dataset = FHODataset(
        cfg.data_root or saved["data"]["root"],
        cfg.split,
        num_frames=decoder.num_frames,
        image_size=model.encoder.image_size,
        train=False,
        tasks=decoder.active_tasks,
        source=cfg.source,
        classes=tuple(decoder.scod_classes),
        max_boxes=decoder.num_scod_tokens,
    )
    loader = DataLoader(
        dataset, batch_size=cfg.batch_size, num_workers=cfg.num_workers, collate_fn=fho_collate
    )
    metrics = FHOMetrics(decoder.scod_classes)
    for i, batch in enumerate(loader):
        if cfg.max_batches is not None and i >= cfg.max_batches:
            break
        metrics.update(model(batch["frames"], batch["keyframe"]), batch)
    result = {
        "checkpoint": str(ckpt),
        "split": cfg.split,
        "data_root": str(dataset.root),
        **metrics.compute(),
    }
    out = Path(cfg.output) if cfg.output else Path(cfg.run) / f"eval_{cfg.split}.json"
    atomic_write_json(out, result)
    return result


def _evaluate_and_print(cfg: EvalFHOConfig) -> None:
    result = evaluate(cfg)
    for key, value in result.items():
        note = {
            "pnr_error_official_s": "  (Ego4D keyframe_distance mapping)",
            "pnr_error_exact_s": "  (frames really sampled)",
        }.get(key, "")
        print(f"{key}: {value}{note}")


def main() -> None:
    """`lerobot-tfd-eval-fho` entry point."""
    run_cli(EvalFHOConfig, _evaluate_and_print, prog="lerobot-tfd-eval-fho")


if __name__ == "__main__":
    main()
