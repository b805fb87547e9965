"""Shared test set-up: headless MuJoCo, deterministic torch, fixtures that lay files out in real formats.

With several workers (`scripts/test.sh` runs `pytest -n 2`, pytest-xdist), each worker and the commands it
starts get an equal share of the cores (`OMP_NUM_THREADS`, torch's intra-op threads), so two workers on two
cores do not fight over them. Test files go to workers whole (`--dist loadfile`: a module's fixtures are built
once), those with end-to-end tests (`slow`) first, so the longest do not run last on one worker while the
other idles.
"""

from __future__ import annotations

import os

WORKERS = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))
if WORKERS > 1:
    os.environ["OMP_NUM_THREADS"] = os.environ["MKL_NUM_THREADS"] = str(max(1, os.cpu_count() // WORKERS))
os.environ.setdefault("MUJOCO_GL", "osmesa")
os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")
os.environ.setdefault("HF_HUB_DISABLE_TELEMETRY", "1")

import pytest  # noqa: E402
import torch  # noqa: E402

if WORKERS > 1:
    torch.set_num_threads(int(os.environ["OMP_NUM_THREADS"]))

pytest_plugins = ["tests.slurm_fixtures"]  # `slurm_cluster`: the one-node SLURM cluster of the `slurm` tests


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """With several workers, the files that hold `slow` end-to-end tests first, each file's tests together and
    in their order."""
    if WORKERS > 1:
        slow_files = {item.path for item in items if item.get_closest_marker("slow") is not None}
        items.sort(key=lambda item: item.path not in slow_files)


@pytest.fixture(autouse=True)
def _seed() -> None:
    torch.manual_seed(0)
