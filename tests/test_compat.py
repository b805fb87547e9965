"""The supported LeRobot versions: a clear refusal of any other, and the bridges between 0.6.1 and 0.7.1."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from lerobot_tfd import compat

REPO_ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.lerobot_compat


@pytest.mark.parametrize("version", ["0.6.1", "0.7.0", "0.7.1"])
def test_supported_versions_pass(version):
    assert str(compat.check_lerobot_version(version)) == version


@pytest.mark.parametrize("version", ["0.4.4", "0.6.0", "0.8.0", "1.0.0"])
def test_other_versions_are_refused_naming_both(version):
    with pytest.raises(
        ImportError, match=rf"needs LeRobot >=0.6.1,<0.8 .*but LeRobot {version} is installed: pip"
    ):
        compat.check_lerobot_version(version)


def test_the_plugin_import_refuses_an_unsupported_lerobot():
    """What LeRobot's CLIs import (`lerobot_policy_tfd`) fails at once with the versions named -- not with an
    AttributeError somewhere inside -- when the installed LeRobot is outside the range."""
    code = (
        "import importlib.metadata as m\n"
        "real = m.version\n"
        "m.version = lambda dist: '0.9.0' if dist == 'lerobot' else real(dist)\n"
        "import lerobot_policy_tfd\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO_ROOT)
    assert out.returncode == 1
    last = out.stderr.strip().splitlines()[-1]
    assert last.startswith(
        "ImportError: lerobot_tfd needs LeRobot >=0.6.1,<0.8 (tested with 0.6.1 and 0.7.1)"
    )
    assert "but LeRobot 0.9.0 is installed" in last


def test_bridges_match_the_installed_version():
    import lerobot

    assert compat.LEROBOT_07 == lerobot.__version__.startswith("0.7")
    assert compat.offline_train_flags() == (
        ["--trackio.enable=false"] if compat.LEROBOT_07 else ["--wandb.enable=false"]
    )
    module = compat.metaworld_module()
    assert "drawer-open-v3" in module.TASK_DESCRIPTIONS and hasattr(module, "MetaworldEnv")
    assert compat.metaworld_task_names() == sorted(module.TASK_DESCRIPTIONS)
    assert compat.metaworld_env_config_class()(task="drawer-open-v3").type == "metaworld"


def test_lerobot_tfd_imports_torchvision_before_mujoco_loads_osmesa():
    """torchvision 0.29 segfaults when imported after PyOpenGL's OSMesa (MUJOCO_GL=osmesa); every package
    import path must load torchvision first, so a process that imports lerobot_tfd and then renders lives."""
    code = (
        "import lerobot_tfd.envs.metaworld_sim as mw, mujoco, OpenGL.osmesa, torchvision.ops; "
        "print(mw.__name__)"
    )
    env = dict(os.environ, MUJOCO_GL="osmesa", PYOPENGL_PLATFORM="osmesa")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert done.returncode == 0, (done.returncode, done.stderr[-2000:])
    assert done.stdout.strip() == "lerobot_tfd.envs.metaworld_sim"
