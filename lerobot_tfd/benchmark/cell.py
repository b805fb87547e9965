"""A cell -- every encoder's run on one (task, view, training seed) -- as one function that is safe to run
twice, wherever it runs (this process, a worker process, a SLURM job): its effects all live in its run
directories, each run resumes from what it saved, and a finished cell is found finished.

    record = run_cell(cfg, Cell("hammer-v3", "left", 0))

While it runs, the cell holds its lease (`cells/<cell>.lease`: host, pid, start, attempt, SLURM job); it
logs to `logs/<cell>.log`; once every run has finished, its record (`cells/<cell>.json`: who ran it, when,
how long, at how many threads) is written atomically and the lease released.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import torch

from lerobot_tfd.benchmark.bc_run import run_one
from lerobot_tfd.benchmark.config import CONFIG_FILE, RESUME_KEYS, BenchmarkConfig
from lerobot_tfd.benchmark.evaluation import make_eval_envs
from lerobot_tfd.benchmark.lease import Lease
from lerobot_tfd.benchmark.plan import Cell
from lerobot_tfd.benchmark.state import RUN_STATE_FILE, BCRunState
from lerobot_tfd.cli import LOG_FORMAT
from lerobot_tfd.integrity import read_json
from lerobot_tfd.rundir import atomic_write_json, check_same_settings, machine

logger = logging.getLogger("lerobot_tfd.benchmark")

CELLS_DIR = "cells"
LOGS_DIR = "logs"


def run_dir_of(out: Path, label: str, task: str, view: str, seed: int) -> Path:
    """Where one (encoder, task, view, training seed) run keeps its checkpoint and its `state.json`."""
    return out / "runs" / label.replace("/", "_") / task / view / f"seed{seed}"


def record_path(out: Path, cell: Cell) -> Path:
    return out / CELLS_DIR / f"{cell.id}.json"


def log_path(out: Path, cell: Cell) -> Path:
    return out / LOGS_DIR / f"{cell.id}.log"


def cell_finished(cfg: BenchmarkConfig, cell: Cell) -> bool:
    """Whether every run of `cell` has finished (its record written after them). A run state that cannot be
    read counts as unfinished: the cell then runs, and fails naming the file in its log."""
    out = Path(cfg.output_dir).expanduser()
    if not record_path(out, cell).is_file():
        return False
    for arm in cfg.arms():
        state = run_dir_of(out, arm.label, cell.task, cell.view, cell.seed) / RUN_STATE_FILE
        try:
            if not (state.is_file() and BCRunState.read(state).done):
                return False
        except (OSError, ValueError):
            return False
    return True


def check_output_dir(cfg: BenchmarkConfig) -> Path:
    """The benchmark directory a cell writes into: it must hold this benchmark's config (the driver writes it
    before any cell runs) with the same protocol -- a job whose `output_dir` moved, or that would add its runs
    to another plan's, is refused."""
    out = Path(cfg.output_dir).expanduser()
    config_file = out / CONFIG_FILE
    if not config_file.is_file():
        raise FileNotFoundError(
            f"{out}: no benchmark here (no {CONFIG_FILE}); was the output directory moved after the jobs "
            "were submitted? Run lerobot-tfd-benchmark with --resume=true on the directory that holds it"
        )
    saved = read_json(config_file, "benchmark config")
    check_same_settings(saved, dataclasses.asdict(cfg), RESUME_KEYS, what=str(out))
    return out


@contextmanager
def pinned_threads(threads: int) -> Iterator[None]:
    """torch's intra-op threads (and OMP_NUM_THREADS for processes the body starts) at `threads`, put back
    after."""
    before, env = torch.get_num_threads(), os.environ.get("OMP_NUM_THREADS")
    torch.set_num_threads(threads)
    os.environ["OMP_NUM_THREADS"] = str(threads)
    try:
        yield
    finally:
        torch.set_num_threads(before)
        if env is None:
            os.environ.pop("OMP_NUM_THREADS", None)
        else:
            os.environ["OMP_NUM_THREADS"] = env


@contextmanager
def logging_to(path: Path) -> Iterator[None]:
    """Everything logged (this package's and LeRobot's) also goes to `path` while the body runs."""
    path.parent.mkdir(parents=True, exist_ok=True)
    handler = logging.FileHandler(path)
    handler.setFormatter(logging.Formatter(LOG_FORMAT))
    root = logging.getLogger()
    root.addHandler(handler)
    level = root.level
    if root.level > logging.INFO or root.level == logging.NOTSET:
        root.setLevel(logging.INFO)
    try:
        yield
    finally:
        root.removeHandler(handler)
        root.setLevel(level)
        handler.close()


def run_cell(cfg: BenchmarkConfig, cell: Cell) -> dict[str, Any]:
    """Train and evaluate every encoder on `cell` (resuming what an earlier attempt saved); returns its
    record. A cell whose lease a live holder has is refused (`lease.LeaseHeld`), never run twice at once."""
    out = check_output_dir(cfg)
    if cell_finished(cfg, cell):
        return read_json(record_path(out, cell), "cell record")
    record_path(out, cell).unlink(missing_ok=True)  # of an earlier run whose states are no longer finished
    lease = Lease.acquire(out / CELLS_DIR / f"{cell.id}.lease", what=f"cell {cell.describe()}")
    threads = cfg.launcher.threads(cfg.threads_per_run)
    try:
        with logging_to(log_path(out, cell)), pinned_threads(threads):
            logger.info("cell %s: attempt %d, %d threads", cell.describe(), lease.holder.attempt, threads)
            t0 = time.time()
            try:
                _run_arms(cfg, out, cell)
            except BaseException:
                logger.exception("cell %s failed", cell.describe())
                raise
            record = {
                "cell": dataclasses.asdict(cell),
                **lease.to_json(),
                "end": time.time(),
                "seconds": round(time.time() - t0, 2),
                "threads": threads,
                "machine": machine(),
            }
            atomic_write_json(record_path(out, cell), record)
            logger.info("cell %s finished in %.1f s", cell.describe(), record["seconds"])
    finally:
        lease.release()
    return record


def _run_arms(cfg: BenchmarkConfig, out: Path, cell: Cell) -> None:
    env_cfg, envs = make_eval_envs(cfg, cell.task, cell.view)
    try:
        for arm in cfg.arms():
            run_dir = run_dir_of(out, arm.label, cell.task, cell.view, cell.seed)
            run_dir.mkdir(parents=True, exist_ok=True)
            run_one(cfg, arm, cell.task, cell.view, cell.seed, envs, env_cfg, run_dir)
    finally:
        for group in envs.values():
            for vec in group.values():
                vec.close()
