"""Where a `lerobot-tfd-train` run is and what it has seen: the data order fixed by (seed, epoch)
(`EpochSampler`), the clips left out for unreadable frames (`SkipLog`), the run's position (`TrainState`,
saved in every checkpoint's `training_state.json`) and the loss log between two log lines (`RunningLog`)."""

from __future__ import annotations

import logging
import time
from collections import defaultdict
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from accelerate import Accelerator
from accelerate.utils import gather_object
from torch.utils.data import Sampler
from tqdm import tqdm

from lerobot_tfd.fusion import TFDCriterion

logger = logging.getLogger("lerobot_tfd.train")  # the trainer's log lines, under the trainer's name


class EpochSampler(Sampler[int]):
    """A permutation of the dataset fixed by (seed, epoch), so a resumed run replays the same order."""

    def __init__(self, size: int, seed: int) -> None:
        self.size, self.seed, self.epoch = size, seed, 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __iter__(self) -> Iterator[int]:
        gen = torch.Generator().manual_seed(self.seed * 100_003 + self.epoch)
        return iter(torch.randperm(self.size, generator=gen).tolist())

    def __len__(self) -> int:
        return self.size


class SkipLog:
    """Clips left out for unreadable frames (`--data.skip_bad`): unique clip ids by split and reason, merged
    over the processes for the end report and `train_summary.json`. Batches with no readable clip on some
    process are skipped on every process (they cannot make a step) and counted too."""

    def __init__(self, saved: dict | None = None) -> None:
        self.clips: dict[str, dict[str, set[str]]] = defaultdict(lambda: defaultdict(set))
        self.empty_batches = 0
        for split, reasons in (saved or {}).get("clips", {}).items():
            for reason, ids in reasons.items():
                self.clips[split][reason] |= set(ids)
        self.empty_batches = int((saved or {}).get("empty_batches", 0))

    def add(self, skipped: list[dict]) -> None:
        for s in skipped:
            self.clips[s["split"]][s["reason"]].add(s["clip_id"])

    def merged(self, accelerator: Accelerator) -> dict[str, Any]:
        """The union over the processes as JSON (a collective: every process must call it)."""
        union = SkipLog()
        for part in gather_object([self.to_json()]):
            other = SkipLog(part)
            for split, reasons in other.clips.items():
                for reason, ids in reasons.items():
                    union.clips[split][reason] |= ids
            union.empty_batches = max(union.empty_batches, other.empty_batches)
        return union.to_json()

    def to_json(self) -> dict[str, Any]:
        clips = {
            split: {r: sorted(ids) for r, ids in reasons.items()} for split, reasons in self.clips.items()
        }
        return {"clips": clips, "empty_batches": self.empty_batches}

    @staticmethod
    def report(merged: dict[str, Any]) -> dict[str, Any]:
        """What `train_summary.json` says: clips by split and reason (with up to 100 ids each)."""
        return {
            "unreadable_clips": {
                split: {reason: {"clips": len(ids), "ids": ids[:100]} for reason, ids in reasons.items()}
                for split, reasons in merged["clips"].items()
            },
            "batches_without_readable_clips": merged["empty_batches"],
        }


@dataclass
class TrainState:
    """Where a run is: optimizer steps done, the epoch and the batches of it consumed, the log history, the
    clips skipped and the last checkpoint written. A checkpoint's `training_state.json` holds `to_json()`."""

    step: int = 0
    epoch: int = 0
    batch_in_epoch: int = 0
    history: list[dict] = field(default_factory=list)
    last_checkpoint: Path | None = None
    skips: SkipLog = field(default_factory=SkipLog)

    def to_json(self, skipped: dict[str, Any]) -> dict[str, Any]:
        """The position as saved; `skipped` is the skip log merged over the processes (`SkipLog.merged`)."""
        return {
            "step": self.step,
            "epoch": self.epoch,
            "batch_in_epoch": self.batch_in_epoch,
            "history": self.history,
            "skipped": skipped,
        }

    @classmethod
    def from_json(cls, saved: dict[str, Any], checkpoint: Path) -> TrainState:
        """The state of a run resumed from `checkpoint`, whose `training_state.json` is `saved`."""
        return cls(
            step=saved["step"],
            epoch=saved["epoch"],
            batch_in_epoch=saved["batch_in_epoch"],
            history=saved["history"],
            last_checkpoint=checkpoint,
            skips=SkipLog(saved.get("skipped")),
        )


class RunningLog:
    """Loss terms averaged over the batches since the last log line, the clips per second, and the log itself
    (history, console, wandb)."""

    def __init__(self, wandb_run: Any = None, main: bool = True) -> None:
        self.sums: dict[str, float] = defaultdict(float)
        self.batches, self.clips, self.since = 0, 0, time.perf_counter()
        self.wandb_run, self.main = wandb_run, main

    def add(self, terms: dict[str, float], batch: dict, processes: int) -> None:
        for k, v in terms.items():
            self.sums[k] += v
        self.batches += 1
        self.clips += batch["frames"].shape[0] * processes

    def log(self, state: TrainState, criterion: TFDCriterion, lr: float, bar: tqdm) -> None:
        """One log line: the means since the last one, the sigmas, lr and speed; kept in `state.history`."""
        now = time.perf_counter()
        log = {k: v / max(1, self.batches) for k, v in self.sums.items()}
        log |= {f"sigma_{k}": v for k, v in criterion.weighting.sigmas().items()}
        log |= {"lr": lr, "clips_per_s": self.clips / max(now - self.since, 1e-9)}
        self.sums.clear()
        self.batches, self.clips, self.since = 0, 0, now
        state.history.append({"step": state.step, **{k: round(v, 6) for k, v in log.items()}})
        if self.main:
            bar.set_postfix(loss=f"{log['loss']:.3f}")
            logger.info("step %d %s", state.step, " ".join(f"{k}:{v:.4g}" for k, v in log.items()))
            if self.wandb_run:
                self.wandb_run.log(log, step=state.step)
