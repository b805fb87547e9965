"""Shared test set-up: headless MuJoCo, deterministic torch, fixtures that lay files out in real formats.

With several workers (`scripts/test.sh` runs `pytest -n 2`, pytest-xdist), each worker and the commands it
starts get an equal share of the cores (`OMP_NUM_THREADS`, torch's intra-op threads), so two workers on two
cores do not fight over them. Test files go to workers whole (`--dist loadfile`: a module's fixtures are built
once), the longest first (`LONGEST_FILES`), then the other end-to-end (`slow`) ones, so that the longest do
not run last on one worker while the other idles.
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


# The files of the longest tests, longest first (CI's durations, 2026-12-25: the demo 198 s and tfd_act's
# record-train-resume-eval 109 s in the end-to-end set; tfd_act 195 s of the LeRobot 0.6.1 job's 383 s): a
# long test started last keeps one worker busy while the other idles.
LONGEST_FILES = (
    "test_host_policies_e2e.py",
    "test_demo.py",
    "test_benchmark_engines.py",
    "test_host_policies_diffusion_e2e.py",
    "test_cli_metaworld_e2e.py",
)


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """With several workers: the files of `LONGEST_FILES` first, in that order, then the other files that hold
    `slow` end-to-end tests, then the rest; each file's tests together and in their order."""
    if WORKERS > 1:
        slow_files = {item.path for item in items if item.get_closest_marker("slow") is not None}

        def rank(item: pytest.Item) -> tuple[int, int]:
            if item.path.name in LONGEST_FILES:
                return 0, LONGEST_FILES.index(item.path.name)
            return (1 if item.path in slow_files else 2), 0

        items.sort(key=rank)


@pytest.fixture(autouse=True)
def _seed() -> None:
    torch.manual_seed(0)
