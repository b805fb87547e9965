"""Lay a folder out as huggingface_hub's local cache does, so Hub-id loading can be tested offline.

    <cache>/models--<org>--<name>/blobs/<sha256>                    file contents, by hash
    <cache>/models--<org>--<name>/snapshots/<commit>/<file>  ->  ../../blobs/<sha256>   relative symlinks
    <cache>/models--<org>--<name>/refs/main                           the commit the branch points to

With `HF_HUB_OFFLINE=1` and `HF_HUB_CACHE=<cache>`, `hf_hub_download(repo_id, file)` resolves `refs/main`
and returns the snapshot path without any network access.
"""

from __future__ import annotations

import hashlib
import os
import shutil
from pathlib import Path


def add_to_hub_cache(cache_dir: Path, repo_id: str, folder: Path, repo_type: str = "model") -> Path:
    """Copy every file of `folder` into the cache as revision `main` of `repo_id`; returns the snapshot."""
    kind = {"model": "models", "dataset": "datasets", "space": "spaces"}[repo_type]
    repo_dir = Path(cache_dir) / f"{kind}--{repo_id.replace('/', '--')}"
    files = sorted(p for p in Path(folder).rglob("*") if p.is_file())
    commit = hashlib.sha1(
        b"".join(p.relative_to(folder).as_posix().encode() + p.read_bytes() for p in files)
    ).hexdigest()
    snapshot = repo_dir / "snapshots" / commit
    for path in files:
        digest = hashlib.sha256(path.read_bytes()).hexdigest()
        blob = repo_dir / "blobs" / digest
        blob.parent.mkdir(parents=True, exist_ok=True)
        if not blob.exists():
            shutil.copyfile(path, blob)
        link = snapshot / path.relative_to(folder)
        link.parent.mkdir(parents=True, exist_ok=True)
        link.symlink_to(os.path.relpath(blob, link.parent))
    (repo_dir / "refs").mkdir(parents=True, exist_ok=True)
    (repo_dir / "refs" / "main").write_text(commit)
    return snapshot
