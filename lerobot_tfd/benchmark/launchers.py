"""Where the benchmark's cells run: `--launcher.type=sequential|local|slurm` (a draccus choice registry, as
LeRobot's `EnvConfig`).

    lerobot-tfd-benchmark ... --launcher.type=local --launcher.workers=2
    lerobot-tfd-benchmark ... --launcher.type=slurm --launcher.partition=cpu --launcher.cpus_per_task=4 \\
        --launcher.timeout_min=120 --launcher.max_parallel=64 --launcher.cells_per_job=2

Every launcher runs the same cells (`benchmark.cell.run_cell`), so the results do not depend on it at equal
thread counts; only where and how many at a time differ. These classes hold settings and their checks; the
engines are `benchmark.local_pool` and `benchmark.slurm` (submitit, an optional extra, imported only there).
"""

from __future__ import annotations

import abc
import os
from dataclasses import dataclass, field

import draccus

from lerobot_tfd.errors import UserInputError


class LauncherError(UserInputError):
    """A launcher config that cannot work, found before anything is submitted."""


@dataclass
class LauncherConfig(draccus.ChoiceRegistry, abc.ABC):
    """Args: max_requeues: how many times a cell that was interrupted (its worker killed, its job timed out or
    preempted) or that failed is run again before it is reported as failed by name."""

    max_requeues: int = 2

    @property
    def type(self) -> str:
        return self.get_choice_name(self.__class__)

    def __post_init__(self) -> None:
        if self.max_requeues < 0:
            raise LauncherError(f"`launcher.max_requeues` must be >= 0, got {self.max_requeues}")

    def threads(self, threads_per_run: int | None) -> int:
        """The torch threads of every cell: `threads_per_run`, or what this launcher gives a cell."""
        return threads_per_run or self.default_threads()

    @abc.abstractmethod
    def default_threads(self) -> int: ...

    def check_threads(self, threads_per_run: int | None) -> None:  # noqa: B027 (a default that refuses nothing)
        """Refuse a thread count this launcher cannot give a cell."""


@LauncherConfig.register_subclass("sequential")
@dataclass
class SequentialLauncherConfig(LauncherConfig):
    """Every cell in this process, one after another (the default)."""

    def default_threads(self) -> int:
        return os.cpu_count() or 1


@LauncherConfig.register_subclass("local")
@dataclass
class LocalLauncherConfig(LauncherConfig):
    """Cells in `workers` processes of this machine (the standard library's process pool, spawned); a
    worker that dies (SIGKILL, out of memory) is detected, the pool rebuilt and its cell run again from what
    it saved.

    Args:
        workers: processes running cells at once (each gets cpu_count / workers threads by default).
    """

    workers: int = 2

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.workers < 1:
            raise LauncherError(f"`launcher.workers` must be >= 1, got {self.workers}")

    def default_threads(self) -> int:
        return max(1, (os.cpu_count() or 1) // self.workers)


@LauncherConfig.register_subclass("slurm")
@dataclass
class SlurmLauncherConfig(LauncherConfig):
    """Cells as SLURM job arrays through submitit (`pip install 'lerobot_policy_tfd[slurm]'`): chunks of
    `cells_per_job` cells per array task, at most `max_parallel` tasks at once. A job that times out or is
    preempted checkpoints and is requeued (at most `max_requeues` times); its cells resume from what they
    saved.

    Args:
        partition: the SLURM partition (None: the cluster's default).
        cpus_per_task, mem_gb, gpus_per_task, timeout_min: each array task's resources (`timeout_min` must
            exceed the measured time of one cell when the output directory has finished cells to measure).
        max_parallel: array tasks running at once (`--array=...%max_parallel`).
        cells_per_job: cells one array task runs, one after another.
        logs_dir: submitit's folder of job scripts and logs (default `<output_dir>/slurm`).
        job_name: the jobs' name in `squeue`.
        setup: shell lines run before each job (`module load cuda`, `export MUJOCO_GL=egl`).
        wait: wait for the jobs and write the table (true), or submit and return (false: a rerun with
            `--resume=true`, or `--table_only=true`, aggregates later).
        poll_s: seconds between two looks at the jobs while waiting.
    """

    partition: str | None = None
    cpus_per_task: int = 2
    mem_gb: float = 8.0
    gpus_per_task: int = 0
    timeout_min: int = 120
    max_parallel: int = 16
    cells_per_job: int = 1
    logs_dir: str | None = None
    job_name: str = "lerobot-tfd-benchmark"
    setup: list[str] = field(default_factory=list)
    wait: bool = True
    poll_s: float = 5.0

    def __post_init__(self) -> None:
        super().__post_init__()
        for name in ("cpus_per_task", "timeout_min", "max_parallel", "cells_per_job"):
            if getattr(self, name) < 1:
                raise LauncherError(f"`launcher.{name}` must be >= 1, got {getattr(self, name)}")
        if self.gpus_per_task < 0 or self.mem_gb <= 0:
            raise LauncherError(
                f"`launcher.gpus_per_task` must be >= 0 and `launcher.mem_gb` > 0, got {self.gpus_per_task}, "
                f"{self.mem_gb}"
            )

    def default_threads(self) -> int:
        return self.cpus_per_task

    def check_threads(self, threads_per_run: int | None) -> None:
        if threads_per_run is not None and threads_per_run > self.cpus_per_task:
            raise LauncherError(
                f"`threads_per_run` {threads_per_run} exceeds `launcher.cpus_per_task` "
                f"{self.cpus_per_task}: a cell would run more threads than its job has cores"
            )

    def check_timeout(self, cell_seconds: float | None) -> None:
        """Refuse a `timeout_min` shorter than the measured time of the cells of one job (`cell_seconds` per
        cell; None: not measured yet)."""
        if cell_seconds is not None and self.timeout_min * 60 < cell_seconds * self.cells_per_job:
            raise LauncherError(
                f"`launcher.timeout_min` {self.timeout_min} is shorter than {self.cells_per_job} cell(s) "
                f"take here ({cell_seconds / 60:.1f} min each, measured on the finished cells of this output "
                "directory): every job would time out; raise it"
            )
