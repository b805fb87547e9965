"""`--launcher.type=slurm`: the plan as SLURM job arrays through submitit (as R3M's evaluation, VC-1's
CortexBench and HRP launch their grids). Imported only for that launcher: `import lerobot_tfd.benchmark`
never needs submitit.

Three arrays, one per wave -- the demonstrations, the embeddings, the cells (`cells_per_job` to an array
task, at most `max_parallel` at once) -- each after the one before (`--dependency=afterok`): with `wait=false`
the driver submits all three and returns. Every submitted job is recorded in `<output_dir>/launch.json`, so a
driver started again (`--resume=true`) waits for the jobs still alive instead of submitting their units
twice. An array task is `Checkpointable`: at its time limit or on preemption submitit requeues it (at most
`max_requeues` times), and its units resume from what they saved; a unit that failed is submitted again, at
most `max_requeues` times, then reported by name with its log. Job states come from `squeue` and submitit's
result files (no accounting database is needed).
"""

from __future__ import annotations

import logging
import os
import signal
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from lerobot_tfd.benchmark.cell import run_cell
from lerobot_tfd.benchmark.config import BenchmarkConfig
from lerobot_tfd.benchmark.launchers import LauncherError, SlurmLauncherConfig
from lerobot_tfd.benchmark.lease import _LIVE_JOB_STATES, job_states
from lerobot_tfd.benchmark.plan import Cell, Plan, Stage, run_stage
from lerobot_tfd.cli import LOG_FORMAT
from lerobot_tfd.integrity import read_json
from lerobot_tfd.rundir import atomic_write_json

try:
    import submitit
    from submitit.helpers import Checkpointable
except ImportError as e:  # pragma: no cover -- the extra is part of the test environment
    raise LauncherError(
        "--launcher.type=slurm needs submitit: pip install 'lerobot_policy_tfd[slurm]' (or: pip install "
        "submitit)"
    ) from e

logger = logging.getLogger("lerobot_tfd.benchmark")

LAUNCH_FILE = "launch.json"


class UnitsJob(Checkpointable):
    """One array task: its units, one after another. Requeued as it is (submitit's `Checkpointable`, at its
    time limit): every unit resumes from what it saved, so nothing needs to travel with the requeue.

    SIGTERM -- what SLURM sends a job it requeues, preempts or cancels, before killing it -- stops the task at
    once (submitit would let it run on until the kill): everything a cell writes is written atomically, so
    stopping anywhere is as safe as the kill that follows, and the rerun continues from what was saved."""

    def __call__(self, cfg: BenchmarkConfig, units: Sequence[Cell | Stage]) -> list[str]:
        logging.basicConfig(level=logging.INFO, format=LOG_FORMAT, force=True)
        signal.signal(signal.SIGTERM, _stop_now)
        for unit in units:
            if isinstance(unit, Cell):
                run_cell(cfg, unit)
            else:
                run_stage(cfg, unit)
        return [u.id for u in units]


def _stop_now(signum: int, frame: Any) -> None:
    logger.warning("SIGTERM (the job is requeued, preempted or cancelled): stopping; a rerun continues")
    for handler in logging.getLogger().handlers:
        handler.flush()
    os._exit(128 + signum)


def executor_for(cfg: BenchmarkConfig, folder: Path) -> Any:
    """submitit's SLURM executor with the launcher's resources; a job that times out or is preempted is
    requeued at most `max_requeues` times (`max_num_timeout`)."""
    launcher = cfg.launcher
    assert isinstance(launcher, SlurmLauncherConfig)
    executor = submitit.SlurmExecutor(folder=folder / "%j", max_num_timeout=launcher.max_requeues)
    threads = launcher.threads(cfg.threads_per_run)
    params: dict[str, Any] = {
        "job_name": launcher.job_name,
        "time": launcher.timeout_min,
        "cpus_per_task": launcher.cpus_per_task,
        "mem": f"{max(1, round(launcher.mem_gb * 1024))}M",
        "ntasks_per_node": 1,
        "nodes": 1,
        "array_parallelism": launcher.max_parallel,
        "setup": [*launcher.setup, f"export OMP_NUM_THREADS={threads}"],
    }
    if launcher.partition:
        params["partition"] = launcher.partition
    if launcher.gpus_per_task:
        params["gpus_per_task"] = launcher.gpus_per_task
    executor.update_parameters(**params)
    return executor


class SlurmRun:
    """The driver's side of a SLURM launch: what it submitted (`launch.json`) and what came of it."""

    def __init__(self, cfg: BenchmarkConfig) -> None:
        self.cfg = cfg
        self.launcher: SlurmLauncherConfig = cfg.launcher  # type: ignore[assignment]
        self.out = Path(cfg.output_dir).expanduser()
        self.folder = Path(self.launcher.logs_dir or self.out / "slurm").expanduser()
        self.path = self.out / LAUNCH_FILE
        self.jobs: list[dict] = read_json(self.path, "launch record")["jobs"] if self.path.is_file() else []

    def save(self) -> None:
        atomic_write_json(self.path, {"jobs": self.jobs})

    def live_units(self) -> dict[str, str]:
        """{unit id: job} of the units held by jobs that SLURM still lists as alive."""
        held, states = {}, self._states(self.jobs)
        for job in self.jobs:
            if states.get(job["job_id"]) in _LIVE_JOB_STATES:
                held.update({unit: job["job_id"] for unit in job["units"]})
        return held

    def submit(self, units: Sequence[Cell | Stage], after: list[str]) -> list[dict]:
        """An array over `units` (chunks of `cells_per_job` cells; one stage per task), after the jobs
        `after`."""
        if not units:
            return []
        size = self.launcher.cells_per_job if isinstance(units[0], Cell) else 1
        chunks = [list(units[i : i + size]) for i in range(0, len(units), size)]
        executor = executor_for(self.cfg, self.folder)
        if after:
            executor.update_parameters(
                dependency="afterok:" + ":".join(sorted({a.split("_")[0] for a in after}))
            )
        jobs = executor.map_array(UnitsJob(), [self.cfg] * len(chunks), chunks)
        submitted = [
            {"job_id": job.job_id, "units": [u.id for u in chunk], "folder": str(self.folder)}
            for job, chunk in zip(jobs, chunks, strict=True)
        ]
        self.jobs += submitted
        self.save()
        logger.info("submitted %d array task(s): %s", len(jobs), ", ".join(j["job_id"] for j in submitted))
        return submitted

    def wait(self, jobs: list[dict]) -> dict[str, str]:
        """Wait for `jobs` to end; {unit id: why} of the units of the jobs that failed."""
        pending, failures = list(jobs), {}
        while pending:
            still, states = [], self._states(pending)
            for job in pending:
                outcome = self._outcome(job, states.get(job["job_id"]))
                if outcome is None:
                    still.append(job)
                elif outcome != "done":
                    failures.update({unit: outcome for unit in job["units"]})
            pending = still
            if pending:
                time.sleep(self.launcher.poll_s)
        return failures

    def _states(self, jobs: list[dict]) -> dict[str, str]:
        """{job id: state} of the `jobs` squeue lists, asking again while squeue does not answer."""
        for wait_s in (5, 15, 30, 60, 120):
            states = job_states([job["job_id"] for job in jobs])
            if states is not None:
                return states
            logger.warning("squeue does not answer; asking again in %d s", wait_s)
            time.sleep(wait_s)
        raise RuntimeError("squeue did not answer for 4 minutes: is the SLURM controller up?")

    def _outcome(self, job: dict, state: str | None) -> str | None:
        """None while `job` runs (`state`: what squeue says of it), "done", or why it failed."""
        sub = submitit.SlurmJob(folder=Path(job["folder"]) / "%j", job_id=job["job_id"])
        if sub.paths.result_pickle.exists():
            try:
                sub.result()
                return "done"
            except Exception as e:  # noqa: BLE001 -- submitit's FailedJobError carries the job's traceback
                return f"failed ({_first_line(e)}); job log {sub.paths.stderr}"
        if state in _LIVE_JOB_STATES:
            return None
        time.sleep(1.0)  # the result file may be a moment behind the job's end
        if sub.paths.result_pickle.exists():
            return self._outcome(job, state)
        state = state or "gone"
        return f"job {job['job_id']} ended without a result (state {state}); job log {sub.paths.stderr}"


def _first_line(error: BaseException) -> str:
    lines = [line for line in str(error).splitlines() if line.strip()]
    return lines[-1] if lines else type(error).__name__


def run_slurm(cfg: BenchmarkConfig, plan: Plan) -> dict[str, str] | None:
    """The plan's waves as job arrays; {unit id: why} of the units that failed on every attempt, or None when
    `wait=false` (submitted, not waited for)."""
    run = SlurmRun(cfg)
    launcher = run.launcher
    held = run.live_units()
    if held:
        logger.info("%d unit(s) held by live jobs of an earlier driver: not submitted again", len(held))
    waves: list[list[Any]] = [
        list(plan.demos),
        list(plan.embeds),
        list(plan.cells),
    ]
    after: list[str] = []
    failures: dict[str, str] = {}
    for units in waves:
        held_jobs = sorted({held[u.id] for u in units if u.id in held})
        todo = [u for u in units if u.id not in held]
        for attempt in range(launcher.max_requeues + 1):
            jobs = run.submit(todo, after) + [j for j in run.jobs if j["job_id"] in held_jobs]
            if not launcher.wait:
                after = [j["job_id"] for j in jobs] or after
                break
            wave_failures = run.wait(jobs)
            held_jobs = []
            todo = [u for u in units if u.id in wave_failures]
            failures.update(wave_failures)
            for u in units:
                if u.id not in wave_failures:
                    failures.pop(u.id, None)
            if not todo:
                break
            if attempt < launcher.max_requeues:
                logger.warning("submitting again: %s", ", ".join(u.describe() for u in todo))
        if launcher.wait and todo:
            break  # a stage failed on every attempt: the waves after it cannot run
    return failures if launcher.wait else None
