"""One place for run directories: atomic outputs and the settings a resumed run must share.

    with atomic_dir("outputs/sim_fho", overwrite=True) as tmp:   # write everything into `tmp` ...
        write(tmp)                                               # ... then `tmp` replaces the output
    atomic_write_json(run / "state.json", state)                 # a file a reader parses: whole or not at all
    check_same_settings(saved, now, keys, what="outputs/run")    # --resume only with the same settings

Every file that a resumed run or a reader parses is written through `atomic_file` (or `atomic_write_text` /
`atomic_write_json` / `atomic_symlink` over it), or inside an `atomic_dir`; nothing of the kind is written in
place.

`atomic_dir` writes into `.<name>.tmp-<host>-<pid>` next to the final place and swaps it in only once the
body finished: an interrupted run (an exception, Ctrl-C, kill -9) leaves the previous output as it was, never
half of each. The swap is two renames -- the old output to `.<name>.old-<host>-<pid>`, the new one into place
-- and the old one is deleted last; a run killed between the two renames is repaired by the next one (the old
output is put back). Temporary folders of processes that no longer run are removed when the next writer of the
same output starts: their host and pid are in the name, so only a dead process *of this host* is cleaned up --
on a filesystem shared by the nodes of a cluster, one node never deletes what another is writing.
"""

from __future__ import annotations

import errno
import json
import logging
import os
import re
import shutil
import socket
from collections.abc import Iterable, Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from lerobot_tfd.errors import UserInputError

logger = logging.getLogger(__name__)

# `.<name>.<kind>-<host>-<pid>`; names written before the host was in them (`.<name>.<kind>-<pid>`) are this
# host's
_SIDE = re.compile(r"^\.(?P<name>.+)\.(?P<kind>tmp|old)-(?:(?P<host>[A-Za-z0-9_-]+)-)?(?P<pid>\d+)$")


def host_name() -> str:
    """This machine's short host name, as temporary names and leases carry it (letters, digits, `_`, `-`)."""
    return re.sub(r"[^A-Za-z0-9_-]", "_", socket.gethostname().split(".")[0]) or "localhost"


def machine() -> dict[str, Any]:
    """What a run's numbers depend on beyond its settings: host, CPU model and the instruction set torch's
    kernels were picked for, and the versions of the libraries that compute. Fine-tuning and embedding are
    bitwise reproducible on one CPU type, not across them (the kernels picked for a CPU round differently):
    `train_summary.json` and every benchmark cell record carry this, so a result that does not reproduce
    elsewhere says where it was made."""
    import platform
    from importlib import metadata

    import torch

    cpu = platform.processor() or platform.machine()
    try:  # a VM's model name can be as vague as "AMD EPYC": its family / model numbers say which
        info = dict(
            tuple(part.strip() for part in line.split(":", 1))
            for line in Path("/proc/cpuinfo").read_text().split("\n\n")[0].splitlines()
            if ":" in line
        )
        cpu = f"{info.get('model name', cpu)} (family {info.get('cpu family')}, model {info.get('model')})"
    except OSError:
        pass
    versions = {}
    for dist in ("torch", "torchvision", "timm", "numpy", "mujoco", "lerobot"):
        try:
            versions[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            versions[dist] = None
    return {
        "host": host_name(),
        "cpu": cpu,
        "cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "cores": os.cpu_count(),
        "cuda": torch.cuda.get_device_name() if torch.cuda.is_available() else None,
        "python": platform.python_version(),
        **versions,
    }


def _side_name(final: Path, kind: str, pid: int | None) -> Path:
    return final.with_name(f".{final.name}.{kind}-{host_name()}-{os.getpid() if pid is None else pid}")


def tmp_path(final: Path, pid: int | None = None) -> Path:
    """Where `atomic_dir` writes before `final` is replaced: `.<name>.tmp-<host>-<pid>` beside it."""
    return _side_name(final, "tmp", pid)


@contextmanager
def atomic_file(final: str | Path) -> Iterator[Path]:
    """Yield the path to write a file at; when the body finishes, that file replaces `final` in one
    `os.replace`, so a reader (or a resumed run) sees the old file or the new one, never part of one. On an
    exception, or a kill, `final` is untouched; the partial file is removed (a killed writer's, by the next
    `clean_stale`).

        with atomic_file(ckpt / "optimizer.pt") as tmp:
            torch.save(optimizer.state_dict(), tmp)
    """
    final = Path(final)
    tmp = tmp_path(final)
    tmp.unlink(missing_ok=True)
    try:
        yield tmp
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    if not tmp.is_file():
        raise FileNotFoundError(f"{final}: the writer did not create {tmp}")
    os.replace(tmp, final)


def atomic_write_text(final: str | Path, text: str) -> None:
    """Write a text file whole or not at all (`atomic_file`)."""
    with atomic_file(final) as tmp:
        tmp.write_text(text)


def atomic_write_json(final: str | Path, data: Any, *, indent: int | None = 2) -> None:
    """Write `data` as JSON whole or not at all (`atomic_file`); the text ends with a newline."""
    atomic_write_text(final, json.dumps(data, indent=indent) + "\n")


def atomic_symlink(link: str | Path, target: str | Path) -> None:
    """Point the symlink `link` at `target` in one `os.replace` (never a moment without a `link`)."""
    link = Path(link)
    tmp = tmp_path(link)
    tmp.unlink(missing_ok=True)
    tmp.symlink_to(target)
    os.replace(tmp, link)


def _old_path(final: Path, pid: int | None = None) -> Path:
    return _side_name(final, "old", pid)


def pid_alive(pid: int) -> bool:
    """Whether a process `pid` runs on this machine (one of ours or not)."""
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except OSError as e:
        return e.errno == errno.EPERM  # exists, owned by someone else
    return True


def side_folders(final: Path) -> list[tuple[Path, str, int]]:
    """(path, `tmp` | `old`, pid) of every temporary or set-aside folder of `final` made on this host (those
    of other hosts are theirs to clean)."""
    final = Path(final)
    if not final.parent.is_dir():
        return []
    return sorted(side for side in _sides_in(final.parent) if _SIDE.match(side[0].name)["name"] == final.name)


def _sides_in(folder: Path) -> list[tuple[Path, str, int]]:
    host, found = host_name(), []
    for entry in folder.iterdir():
        match = _SIDE.match(entry.name)
        if match and match["host"] in (None, host):
            found.append((entry, match["kind"], int(match["pid"])))
    return found


def atomic_remove(path: str | Path) -> None:
    """Remove the folder `path` so that it is gone under its name at once: one rename to the temporary name
    `atomic_dir` uses, then the removal. A process killed midway leaves a temporary folder, which the next
    `clean_stale` / `clean_stale_in` removes -- never a half-deleted folder under the real name."""
    path = Path(path)
    doomed = tmp_path(path)
    os.replace(path, doomed)
    shutil.rmtree(doomed)


def clean_stale(final: Path) -> list[Path]:
    """Remove the temporary folders of `final` left by dead processes (and this one's own, from an earlier
    attempt); put an old output back where a run died between the two renames of its swap. Returns what was
    removed."""
    return _clean(side_folders(Path(final)))


def clean_stale_in(folder: Path) -> list[Path]:
    """`clean_stale` for every output inside `folder` (e.g. a run's `checkpoints/`)."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    return _clean(sorted(_sides_in(folder)))


def _clean(found: list[tuple[Path, str, int]]) -> list[Path]:
    removed = []
    for path, kind, pid in found:
        final = path.with_name(_SIDE.match(path.name)["name"])
        if pid != os.getpid() and pid_alive(pid):
            continue
        if kind == "old" and not final.exists():
            logger.warning("restoring %s: a run (pid %d) was stopped while replacing it", final, pid)
            os.replace(path, final)
            continue
        logger.warning("removing %s, left by an interrupted run (pid %d)", path, pid)
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path, ignore_errors=True)
        else:
            path.unlink(missing_ok=True)
        removed.append(path)
    return removed


def _replace(tmp: Path, final: Path) -> None:
    """Move `tmp` to `final`; an existing `final` stays until the new one is in place."""
    if final.exists() or final.is_symlink():
        old = _old_path(final)
        if old.exists():
            shutil.rmtree(old)
        os.replace(final, old)
        os.replace(tmp, final)
        if old.is_dir() and not old.is_symlink():
            shutil.rmtree(old)
        else:
            old.unlink()
    else:
        os.replace(tmp, final)


def check_writable(
    final: str | Path,
    *,
    overwrite: bool,
    what: str = "output",
    hint: str | None = None,
    allow_empty: bool = True,
) -> Path:
    """`final` as a Path, or a clear error when it is a file, or an existing folder (non-empty, unless
    `allow_empty=False`) without `overwrite`. `hint` is the remedy the error names (default: `pass
    --overwrite=true`)."""
    final = Path(final).expanduser()
    if final.exists() and not final.is_dir():
        raise NotADirectoryError(f"{what} {final} is an existing file, not a directory; choose another path")
    if final.is_dir() and not overwrite and (not allow_empty or any(final.iterdir())):
        raise FileExistsError(f"{what} {final} already exists; {hint or 'pass --overwrite=true'}")
    return final


def check_not_source(
    output: str | Path, sources: Mapping[str, str | Path | None], *, what: str = "output", option: str
) -> None:
    """Refuse to write `output` where it would replace or sit inside one of its `sources` -- or hold one --,
    whatever `--overwrite` says: `{option: path}` of each source the writer reads (None: not given). A
    `UserInputError` names both paths and the option to change (`option`, e.g. `--out_root`)."""
    out = Path(output).expanduser().resolve()
    for name, source in sources.items():
        if source is None:
            continue
        src = Path(source).expanduser().resolve()
        if out == src:
            relation = "is"
        elif out.is_relative_to(src):
            relation = "is inside"
        elif src.is_relative_to(out):
            relation = "contains"
        else:
            continue
        raise UserInputError(
            f"{what} {out} {relation} the source {src} ({name}): writing it would replace what is being "
            f"read, whatever --overwrite says; choose another {option}"
        )


@contextmanager
def atomic_dir(
    final: str | Path,
    *,
    overwrite: bool = True,
    what: str = "output",
    hint: str | None = None,
    create: bool = True,
    allow_empty: bool = True,
) -> Iterator[Path]:
    """Yield a fresh temporary folder; when the body finishes, it replaces `final` (see the module docstring).

    Args:
        final: the output folder.
        overwrite: replace an existing, non-empty `final`; otherwise that is a `FileExistsError` raised before
            any work is done (an empty folder is always replaced).
        what: how errors and logs name the output ("dataset", "simulated FHO output", ...).
        hint: the remedy a `FileExistsError` names (default `pass --overwrite=true`).
        create: make the temporary folder (False leaves it to the writer, e.g. `LeRobotDataset.create`).
        allow_empty: an existing empty `final` is replaced without `overwrite` (False: that is an error too).

    On an exception the temporary folder is kept for inspection and `final` is untouched; the next writer of
    `final` removes it.
    """
    final = check_writable(final, overwrite=overwrite, what=what, hint=hint, allow_empty=allow_empty)
    final.parent.mkdir(parents=True, exist_ok=True)
    clean_stale(final)
    tmp = tmp_path(final)
    if create:
        tmp.mkdir()
    try:
        yield tmp
    except BaseException:
        if tmp.exists():
            logger.error(
                "%s %s not written: the incomplete output stays in %s for inspection", what, final, tmp
            )
        raise
    if not tmp.exists():
        raise FileNotFoundError(f"{what} {final}: the writer did not create {tmp}")
    _replace(tmp, final)


def unfinished(final: str | Path) -> Path | None:
    """The temporary folder of an unfinished write of `final` (a dead or a running writer), if any."""
    for path, kind, _ in side_folders(Path(final).expanduser()):
        if kind == "tmp":
            return path
    return None


# ------------------------------------------------------------------------------------------ resuming
def check_same_settings(
    saved: Mapping[str, Any], now: Mapping[str, Any], keys: Iterable[str], *, what: str
) -> None:
    """Raise a `UserInputError` naming every key of `keys` whose value differs between the saved settings of a
    run and the current ones:
    `cannot resume <what>: settings differ from the interrupted run (k: saved a, now b)`."""
    differ = [k for k in keys if saved.get(k) != now.get(k)]
    if differ:
        diff = "; ".join(f"{k}: saved {saved.get(k)!r}, now {now.get(k)!r}" for k in differ)
        raise UserInputError(f"cannot resume {what}: settings differ from the interrupted run ({diff})")
