"""Leases: a file that says who holds a piece of work (host, pid, start time, attempt, SLURM job), created
exclusively so that two processes -- on one machine or on the nodes of a cluster sharing the filesystem --
never both hold it.

    lease = Lease.acquire(out / "cells" / "hammer-v3_left_seed0.lease", what="cell hammer-v3 left seed 0")
    ...                                     # the work; its effects all live in its own files
    lease.release()

A lease is written whole (to a temporary file, then hard-linked into place: `link` fails if the name exists,
and a reader never sees half a lease). A holder that is gone -- a dead pid on this host, a SLURM job that no
longer runs -- leaves a stale lease, which the next taker moves aside (one rename: of two takers, one wins)
before taking its own; a lease of a live holder is never taken.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import shutil
import subprocess
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from lerobot_tfd.errors import UserInputError
from lerobot_tfd.rundir import host_name, pid_alive

logger = logging.getLogger("lerobot_tfd.benchmark")

# SLURM job states in which a job still holds (or will again hold) its work
_LIVE_JOB_STATES = {"PENDING", "RUNNING", "CONFIGURING", "COMPLETING", "REQUEUED", "RESIZING", "SUSPENDED"}


class LeaseHeld(UserInputError):
    """The work is held by a live holder (named in the message and in `holder`)."""

    def __init__(self, message: str, holder: Holder) -> None:
        super().__init__(message)
        self.holder = holder


@dataclass(frozen=True)
class Holder:
    """Who holds a lease: `host`, `pid`, `start` (Unix time), `attempt` (1 for the first taker, +1 for every
    taker after a stale one), `job` (the SLURM job, `<array job>_<task>` for an array task; None outside
    SLURM) and `what` the work is."""

    host: str
    pid: int
    start: float
    attempt: int
    job: str | None
    what: str

    def describe(self) -> str:
        job = f", SLURM job {self.job}" if self.job else ""
        since = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(self.start))
        return f"host {self.host}, pid {self.pid}{job}, since {since}"


def current_job() -> str | None:
    """This process's SLURM job as `squeue -j` takes it (None outside SLURM)."""
    array, task = os.environ.get("SLURM_ARRAY_JOB_ID"), os.environ.get("SLURM_ARRAY_TASK_ID")
    if array and task:
        return f"{array}_{task}"
    return os.environ.get("SLURM_JOB_ID")


def job_state(job: str) -> str | None:
    """The SLURM state of `job` (`squeue`); None when SLURM does not list it (finished, or no SLURM here)."""
    return (job_states([job]) or {}).get(job)


def job_states(jobs: list[str]) -> dict[str, str] | None:
    """{job: SLURM state} of those of `jobs` that `squeue` lists (one call for all; an array task as
    `<array job>_<task>`); empty when there is no SLURM here; None when squeue did not answer (the controller
    busy or down: nothing can be said of the jobs then)."""
    if not jobs or shutil.which("squeue") is None:
        return {}
    try:
        done = subprocess.run(
            ["squeue", "-h", "-r", "-j", ",".join(jobs), "-o", "%i %T"],
            capture_output=True,
            text=True,
            timeout=60,
        )
    except (OSError, subprocess.TimeoutExpired):
        return None
    if done.returncode != 0 and "Invalid job id" not in done.stderr:  # all of them gone: none listed
        return None
    states = dict(line.split()[:2] for line in done.stdout.splitlines() if len(line.split()) >= 2)
    return {job: states[job] for job in jobs if job in states}


def holder_alive(holder: Holder) -> bool:
    """Whether `holder` still holds its work: this process; a live pid of this host (not a rerun of the same
    SLURM job); a SLURM job in a live state. A holder on another host that SLURM does not vouch for is taken
    as alive (nothing here can see its processes): remove its lease by hand if that host is gone."""
    me = current_job()
    if holder.host == host_name() and holder.pid == os.getpid():
        return True
    if holder.job is not None and holder.job == me:
        return False  # an earlier run of this very job: it was requeued, and this is its rerun
    if holder.host == host_name() and not pid_alive(holder.pid):
        return False
    if holder.job is not None:
        states = job_states([holder.job])
        if states is None:
            return True  # squeue did not answer: nothing says the job is gone
        return states.get(holder.job) in _LIVE_JOB_STATES
    return True


@dataclass
class Lease:
    path: Path
    holder: Holder

    @classmethod
    def read(cls, path: Path) -> Holder | None:
        """The holder of the lease `path`, None if there is none; a lease that is no holder is refused."""
        try:
            data = json.loads(Path(path).read_text())
        except FileNotFoundError:
            return None
        except (OSError, ValueError) as e:
            raise UserInputError(f"{path}: not a lease ({e}); remove it if no process holds this work") from e
        try:
            return Holder(**data)
        except TypeError as e:
            raise UserInputError(f"{path}: not a lease ({e}); remove it if no process holds this work") from e

    @classmethod
    def acquire(cls, path: str | Path, what: str) -> Lease:
        """Take the lease `path` for `what`, after a stale holder if there was one; `LeaseHeld` naming the
        holder when a live one has it."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        attempt = 1
        for _ in range(100):
            holder = Holder(host_name(), os.getpid(), time.time(), attempt, current_job(), what)
            tmp = path.with_name(f".{path.name}.tmp-{holder.host}-{holder.pid}")
            tmp.write_text(json.dumps(dataclasses.asdict(holder)) + "\n")
            try:
                os.link(tmp, path)
                return cls(path, holder)
            except FileExistsError:
                pass
            finally:
                tmp.unlink(missing_ok=True)
            old = cls.read(path)
            if old is None:
                continue  # released in between
            if holder_alive(old):
                raise LeaseHeld(f"{what} is held by {old.describe()} (lease {path})", old)
            logger.warning("%s: taking over from %s, which is gone", what, old.describe())
            try:
                os.replace(path, path.with_name(f".{path.name}.stale-{holder.host}-{holder.pid}"))
            except FileNotFoundError:
                continue  # another taker moved it first
            path.with_name(f".{path.name}.stale-{holder.host}-{holder.pid}").unlink(missing_ok=True)
            attempt = old.attempt + 1
        raise RuntimeError(f"{path}: could not take the lease (it changed hands 100 times)")

    def release(self) -> None:
        """Give the lease up (only its own: a lease taken over in between is left to its new holder)."""
        if Lease.read(self.path) == self.holder:
            self.path.unlink(missing_ok=True)

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self.holder)


@contextmanager
def exclusive(path: str | Path, what: str, poll_s: float = 1.0) -> Iterator[None]:
    """Hold the lease `path` for the body, waiting (polling every `poll_s`) while a live holder has it -- for
    a shared stage that any number of drivers or cells may need at once: the first does it, the others wait
    and then find it done."""
    waited = False
    while True:
        try:
            lease = Lease.acquire(path, what)
            break
        except LeaseHeld as e:
            if not waited:
                logger.info("waiting: %s", e)
                waited = True
            time.sleep(poll_s)
    try:
        yield
    finally:
        lease.release()
