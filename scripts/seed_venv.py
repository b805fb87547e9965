"""Hard-link the heavy torch/CUDA distributions of one virtualenv into another (called by scripts/lib.sh).

    python scripts/seed_venv.py SRC_SITE_PACKAGES DST_SITE_PACKAGES

Run with the source venv's Python.  Every file a distribution's RECORD lists (its code, libraries and its
``.dist-info``) is hard-linked, so pip in the destination finds the distribution installed and complete and
neither downloads nor copies it again; the two venvs share the files' blocks (~5.4 GB for torch 2.14 with
CUDA 13).  pip never edits an installed file in place -- it unlinks and writes anew -- so upgrading or
removing a distribution in either venv leaves the other intact.  Console scripts in bin/ (torchrun,
proton) are copied with their shebang pointed at the destination's Python.
"""

from __future__ import annotations

import os
import re
import sys
from importlib import metadata
from pathlib import Path

# Distributions worth sharing: large, and resolved to the same release by both LeRobot versions' installs.
SHARED = re.compile(r"^(torch|torchvision|triton|nvidia-.*|cuda-.*)$")


def _norm(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def _venv_root(site_packages: Path) -> Path:
    return site_packages.parents[2]  # <venv>/lib/pythonX.Y/site-packages


def _place(src_file: Path, dst_file: Path, src_venv: Path, dst_venv: Path) -> None:
    """Hard-link ``src_file`` to ``dst_file``; a script whose shebang names the source venv is rewritten."""
    dst_file.parent.mkdir(parents=True, exist_ok=True)
    head = src_file.open("rb").read(2)
    if head == b"#!" and src_file.parent == src_venv / "bin":
        first, _, rest = src_file.read_bytes().partition(b"\n")
        first = first.replace(str(src_venv).encode(), str(dst_venv).encode())
        dst_file.write_bytes(first + b"\n" + rest)
        dst_file.chmod(src_file.stat().st_mode)
    else:
        os.link(src_file, dst_file)


def seed(src: Path, dst: Path) -> list[str]:
    """Hard-link the SHARED distributions found in ``src`` into ``dst``; returns the names linked."""
    src_venv, dst_venv = _venv_root(src), _venv_root(dst)
    linked = []
    for dist in metadata.distributions(path=[str(src)]):
        name = _norm(dist.metadata["Name"])
        if not SHARED.match(name) or dist.files is None:
            continue
        pairs = [((src / str(f)).resolve(), (dst / str(f)).resolve()) for f in dist.files]
        if any(not a.is_relative_to(src_venv) or not b.is_relative_to(dst_venv) for a, b in pairs):
            continue  # a file outside the venv: not ours to share
        if any(b.exists() for _, b in pairs):
            continue  # already present there, from pip or an earlier seeding
        if any(not a.exists() and a.suffix != ".pyc" for a, _ in pairs):
            continue  # an incomplete install in the source; let pip install it properly
        done: list[Path] = []
        try:
            for a, b in pairs:
                if a.exists():
                    _place(a, b, src_venv, dst_venv)
                    done.append(b)
        except OSError as err:  # another filesystem, or no hard links there
            for b in done:
                b.unlink(missing_ok=True)
            print(f"seed_venv: cannot hard-link {name} into {dst}: {err}", file=sys.stderr)
            return linked
        linked.append(name)
    return linked


def main() -> None:
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    src, dst = Path(sys.argv[1]), Path(sys.argv[2])
    for p in (src, dst):
        if not p.is_dir():
            sys.exit(f"seed_venv: {p} is not a site-packages folder")
    linked = seed(src, dst)
    print(" ".join(linked) if linked else "nothing")


if __name__ == "__main__":
    main()
