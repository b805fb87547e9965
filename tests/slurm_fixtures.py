"""The one-node SLURM cluster of the `slurm` tests (`scripts/slurm_cluster.sh`: Debian's slurm-wlm and munge,
slurmctld + slurmd on this machine).

`slurm_cluster` starts it once per session when it does not answer yet (it needs root and the packages, which
`scripts/setup.sh` installs) and puts its `SLURM_CONF` and `bin/` (sacct without slurmdbd) into this process's
environment, which `sbatch` passes on to the jobs. Where no cluster can be started the tests skip with the
reason in capitals -- except under `LEROBOT_TFD_REQUIRE_SLURM=1` (`.ci/run` sets it), where that is a failure:
in CI the SLURM tests must run. The cluster is left running for the other test workers; `.ci/run` stops it.
"""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "scripts" / "slurm_cluster.sh"


def _start() -> tuple[dict[str, str] | None, str]:
    """(the environment the cluster needs, "") or (None, why it cannot be started here)."""
    missing = [exe for exe in ("slurmctld", "slurmd", "munged", "sbatch") if shutil.which(exe) is None]
    if missing:
        return None, f"{', '.join(missing)} not installed (scripts/setup.sh installs slurm-wlm and munge)"
    done = subprocess.run(["bash", str(SCRIPT), "start"], capture_output=True, text=True, timeout=180)
    if done.returncode != 0:
        return None, f"scripts/slurm_cluster.sh start failed: {done.stderr.strip() or done.stdout.strip()}"
    env = {}
    for line in done.stdout.splitlines():
        if line.startswith("export "):
            key, _, value = line[len("export ") :].split("#")[0].strip().partition("=")
            env[key] = value.replace("$PATH", os.environ.get("PATH", ""))
    if "SLURM_CONF" not in env:
        return None, f"scripts/slurm_cluster.sh start printed no SLURM_CONF: {done.stdout!r}"
    return env, ""


@pytest.fixture(scope="session")
def slurm_cluster() -> dict[str, str]:
    """The running cluster's environment (`SLURM_CONF`, `PATH`), also set in `os.environ`."""
    env, why = _start()
    if env is None:
        message = f"NO SLURM CLUSTER HERE, THE SLURM TESTS DID NOT RUN: {why}"
        if os.environ.get("LEROBOT_TFD_REQUIRE_SLURM") == "1":
            pytest.fail(message)
        pytest.skip(message)
    os.environ.update(env)
    return env
