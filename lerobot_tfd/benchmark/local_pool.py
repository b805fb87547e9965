"""The engines that run a plan on this machine: `sequential` (in this process) and `local` (a pool of
`workers` spawned processes, the standard library's `ProcessPoolExecutor`).

A worker that dies -- SIGKILL, the out-of-memory killer -- breaks the pool: the pool is rebuilt and every unit
it had in flight is run again (the dead worker's and those the broken pool stopped beside it), each resuming
from what it saved; a unit is given up, and reported by name, after `max_requeues` runs again. A unit that
raises is run again in the same way (a cell that fails on every attempt is never retried forever).
"""

from __future__ import annotations

import logging
import multiprocessing
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from typing import Any

import torch

from lerobot_tfd.benchmark.cell import run_cell
from lerobot_tfd.benchmark.config import BenchmarkConfig
from lerobot_tfd.benchmark.launchers import LocalLauncherConfig
from lerobot_tfd.benchmark.plan import Plan, run_stage
from lerobot_tfd.cli import LOG_FORMAT

logger = logging.getLogger("lerobot_tfd.benchmark")


def run_sequential(cfg: BenchmarkConfig, plan: Plan) -> dict[str, str]:
    """Every stage, then every cell, in this process; {unit id: why it failed} of the units that failed on
    every attempt."""
    failures: dict[str, str] = {}
    for fn, units in ((run_stage, plan.demos), (run_stage, plan.embeds), (run_cell, plan.cells)):
        for unit in units:
            if _needs_failed(unit, failures):
                failures[unit.id] = "not run: a stage it needs failed"
                continue
            for attempt in range(cfg.launcher.max_requeues + 1):
                try:
                    fn(cfg, unit)
                    break
                except Exception as e:  # noqa: BLE001 -- reported by name with the others at the end
                    logger.error("%s: attempt %d failed: %s", unit.describe(), attempt + 1, e)
                    failures[unit.id] = f"{type(e).__name__}: {e}"
            else:
                continue
            failures.pop(unit.id, None)
    return failures


def _needs_failed(unit: Any, failures: dict[str, str]) -> bool:
    """Whether a stage that `unit` needs (same task and view) failed."""
    return any(
        key.endswith(f"_{unit.task}_{unit.view}")
        and key != unit.id
        and key.startswith(("demos_", "heldout_", "embed_"))
        for key in failures
    )


def _init_worker(threads: int, level: int) -> None:
    logging.basicConfig(level=level, format=LOG_FORMAT, force=True)
    torch.set_num_threads(threads)


def run_local(cfg: BenchmarkConfig, plan: Plan) -> dict[str, str]:
    """Every stage, then every cell, in `cfg.launcher.workers` processes; failures as `run_sequential`."""
    launcher = cfg.launcher
    assert isinstance(launcher, LocalLauncherConfig)
    failures: dict[str, str] = {}
    for fn, units in ((run_stage, plan.demos), (run_stage, plan.embeds), (run_cell, plan.cells)):
        runnable = [u for u in units if not _needs_failed(u, failures)]
        failures.update({u.id: "not run: a stage it needs failed" for u in units if u not in runnable})
        failures.update(_run_wave(cfg, fn, runnable, launcher))
    return failures


def _run_wave(
    cfg: BenchmarkConfig,
    fn: Callable[[BenchmarkConfig, Any], Any],
    units: Sequence[Any],
    launcher: LocalLauncherConfig,
) -> dict[str, str]:
    """Run `fn(cfg, unit)` for every unit in the pool, rebuilding it when a worker dies."""
    runs = {u.id: 0 for u in units}
    pending = list(units)
    failures: dict[str, str] = {}
    threads = launcher.threads(cfg.threads_per_run)
    context = multiprocessing.get_context("spawn")
    while pending:
        workers = min(launcher.workers, len(pending))
        with ProcessPoolExecutor(
            workers, mp_context=context, initializer=_init_worker, initargs=(threads, logging.INFO)
        ) as pool:
            futures = {pool.submit(fn, cfg, unit): unit for unit in pending}
            pending = []
            while futures:
                done, _ = wait(futures, return_when=FIRST_COMPLETED)
                for future in done:
                    unit = futures.pop(future)
                    error = future.exception()
                    if error is None:
                        failures.pop(unit.id, None)
                        continue
                    runs[unit.id] += 1
                    if isinstance(error, BrokenProcessPool):
                        why = "its worker process died (killed, or out of memory)"
                    else:
                        why = f"{type(error).__name__}: {error}"
                    logger.error("%s: run %d failed: %s", unit.describe(), runs[unit.id], why)
                    failures[unit.id] = why
                    if runs[unit.id] <= launcher.max_requeues:
                        pending.append(unit)
        if pending:
            logger.warning("running again: %s", ", ".join(u.describe() for u in pending))
    return failures
