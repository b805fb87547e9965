"""Writing LeRobotDatasets so that an interrupted run never leaves something that looks complete.

A dataset is written into a temporary folder next to its final place (`lerobot_tfd.rundir.atomic_dir`) and
moved to `<root>` only once every episode is saved; a marker file in it says which command is writing it. An
earlier output stays as it was until the new one is complete; a stale temporary folder of an interrupted run
is removed by the next run.
"""

from __future__ import annotations

import os
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from lerobot_tfd.errors import UserInputError
from lerobot_tfd.rundir import atomic_dir, atomic_write_json, unfinished

MARKER = "WRITING_IN_PROGRESS.json"


class UnfinishedDatasetError(UserInputError, RuntimeError):
    """A dataset an interrupted run left unfinished (its marker, or only a temporary folder, is there)."""


@contextmanager
def atomic_dataset_dir(
    root: str | Path, overwrite: bool = False, what: str = "dataset output", hint: str | None = None
) -> Iterator[Path]:
    """Yield a fresh directory path to create the dataset at (it does not exist yet: LeRobotDataset.create
    makes it); on success the result replaces `root`, on failure nothing at `root` changes."""
    root = Path(root).expanduser().resolve()
    with atomic_dir(
        root,
        overwrite=overwrite,
        what=what,
        hint=hint or "choose another --root or pass --overwrite=true",
        create=False,
        allow_empty=False,
    ) as tmp:
        yield tmp
        (tmp / MARKER).unlink(missing_ok=True)


def mark_in_progress(path: Path, command: str) -> None:
    """Write the marker that flags `path` as unfinished (removed when `atomic_dataset_dir` completes)."""
    path.mkdir(parents=True, exist_ok=True)
    atomic_write_json(path / MARKER, {"command": command, "started": time.time(), "pid": os.getpid()})


def check_complete(root: str | Path) -> Path:
    """`root` as a Path if it holds a finished dataset; a clear error if it is missing or unfinished."""
    root = Path(root).expanduser()
    if (root / MARKER).exists() or (not root.exists() and unfinished(root.resolve()) is not None):
        raise UnfinishedDatasetError(
            f"dataset {root} was not finished (an interrupted run); record or convert it again"
        )
    if not (root / "meta" / "info.json").is_file():
        raise FileNotFoundError(f"{root} holds no LeRobotDataset (no meta/info.json)")
    return root


def check_local_root(root: str | Path, option: str = "--root") -> Path:
    """A local dataset root given as `option`, as a Path, checked before LeRobot reads it: a missing folder is
    named as a missing local root (LeRobotDataset would otherwise go to the Hub for it), a folder without a
    finished LeRobotDataset as such (`check_complete`)."""
    path = Path(root).expanduser()
    if not path.is_dir():
        raise FileNotFoundError(
            f"{option} {path} does not exist: a missing local root (give the folder of a LeRobotDataset, or "
            "leave it out to read the dataset by its repo id from LeRobot's cache)"
        )
    return check_complete(path)
