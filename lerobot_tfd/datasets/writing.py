"""Writing LeRobotDatasets so that an interrupted run never leaves something that looks complete.

A dataset is written into `<root>.partial` next to its final place and moved to `<root>` (one rename) only
after `finalize()`; a marker file says which command is writing it. A stale `.partial` directory from an
interrupted run is reported and replaced.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

logger = logging.getLogger(__name__)

PARTIAL_SUFFIX = ".partial"
MARKER = "WRITING_IN_PROGRESS.json"


def partial_path(root: Path) -> Path:
    return root.with_name(root.name + PARTIAL_SUFFIX)


@contextmanager
def atomic_dataset_dir(root: str | Path, overwrite: bool = False, what: str = "dataset") -> Iterator[Path]:
    """Yield a fresh directory path to create the dataset at (it does not exist yet: LeRobotDataset.create
    makes it); on success the result replaces `root`, on failure nothing at `root` changes."""
    root = Path(root).expanduser().resolve()
    if root.exists() and not overwrite:
        raise FileExistsError(
            f"{what} output {root} already exists; choose another --root or pass --overwrite=true"
        )
    tmp = partial_path(root)
    if tmp.exists():
        logger.warning("removing %s left by an interrupted run", tmp)
        shutil.rmtree(tmp)
    tmp.parent.mkdir(parents=True, exist_ok=True)
    try:
        yield tmp
    except BaseException:
        logger.error("%s not written: the incomplete output stays in %s for inspection", what, tmp)
        raise
    (tmp / MARKER).unlink(missing_ok=True)
    if root.exists():
        shutil.rmtree(root)
    os.replace(tmp, root)


def mark_in_progress(path: Path, command: str) -> None:
    """Write the marker that flags `path` as unfinished (removed when `atomic_dataset_dir` completes)."""
    path.mkdir(parents=True, exist_ok=True)
    (path / MARKER).write_text(json.dumps({"command": command, "started": time.time(), "pid": os.getpid()}))


def check_complete(root: str | Path) -> Path:
    """`root` as a Path if it holds a finished dataset; a clear error if it is missing or unfinished."""
    root = Path(root).expanduser()
    if (root / MARKER).exists() or (not root.exists() and partial_path(root).exists()):
        raise RuntimeError(
            f"dataset {root} was not finished (an interrupted run); record or convert it again"
        )
    if not (root / "meta" / "info.json").is_file():
        raise FileNotFoundError(f"{root} holds no LeRobotDataset (no meta/info.json)")
    return root
