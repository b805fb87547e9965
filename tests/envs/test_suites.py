"""The env plugins: gymnasium's checker, R3M's success rules, named errors, Minari demos and real
lerobot-eval runs."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

from lerobot_tfd.envs import suites
from lerobot_tfd.envs.configs import AdroitEnvConfig, FrankaKitchenEnvConfig, TFDMetaworldEnvConfig
from tests.minari_fixtures import write_minari
from tests.policy_fixtures import save_untrained_policy

BIN = Path(sys.executable).parent
REPO_ROOT = Path(__file__).resolve().parents[2]

ENVS = {
    "metaworld": lambda: suites.TFDMetaworldEnv("drawer-open-v3", "left", 48),
    "kitchen": lambda: suites.FrankaKitchenEnv("ldoor_open", "right", 48),
    "pen": lambda: suites.AdroitEnv("pen", "top", 48),
    "relocate": lambda: suites.AdroitEnv("relocate", "view_4", 48),
}


@pytest.mark.parametrize("name", list(ENVS))
def test_gymnasium_env_checker_and_lerobot_contract(name):
    env = ENVS[name]()
    try:
        check_env(env)
        obs, info = env.reset(seed=3)
        assert obs["pixels"].shape == (48, 48, 3) and obs["pixels"].dtype == np.uint8
        assert obs["agent_pos"].shape == (env.proprio_dim,) and info == {"is_success": False}
        assert env._max_episode_steps == {"metaworld": 500, "kitchen": 50, "pen": 100, "relocate": 200}[name]
        assert isinstance(env.task_description, str) and env.task_description
        assert np.array_equal(env.render(), obs["pixels"])
        stepped, _, terminated, truncated, info = env.step(env.action_space.sample())
        assert "is_success" in info and not terminated and not truncated
        renders = []
        real_render = env._renderer.render
        env._renderer.render = lambda *a: renders.append(a) or real_render(*a)
        frame = env.render()  # the step's own frame, not a second render
        assert renders == [] and np.array_equal(frame, stepped["pixels"]) and frame is not stepped["pixels"]
        env._renderer.render = real_render
        again, _ = env.reset(seed=3)
        assert np.array_equal(again["pixels"], obs["pixels"])  # seeded resets are reproducible
    finally:
        env.close()


def test_success_rules():
    pen = suites.AdroitEnv("pen", "view_1", 32)
    pen._ensure()
    hits = iter([True] * 21)
    pen._step = lambda action: (np.zeros(45), 0.0, next(hits, False))  # goal reached on the first 21 steps
    pen.reset(seed=0)
    flags = [pen.step(np.zeros(24, dtype=np.float32))[4]["is_success"] for _ in range(22)]
    assert flags[:20] == [False] * 20 and flags[20]  # R3M: achieved for more than 20 steps
    pen.close()

    mw_env = suites.TFDMetaworldEnv("drawer-open-v3", "top", 32)
    mw_env.reset(seed=0)
    mw_env._step = lambda action: (np.zeros(39), 0.0, True)  # "successful" at every step
    flags = []
    for _ in range(500):
        flags.append(mw_env.step(np.zeros(4, dtype=np.float32))[4]["is_success"])
    assert not any(flags[:-1]) and flags[-1]  # R3M: the success flag at the final step only
    mw_env.close()

    short = suites.TFDMetaworldEnv("drawer-open-v3", "top", 32, episode_length=3)
    short.reset(seed=0)
    short._step = lambda action: (np.zeros(39), 0.0, True)
    steps = [short.step(np.zeros(4, dtype=np.float32)) for _ in range(3)]
    assert short._max_episode_steps == 3
    assert [s[3] for s in steps] == [False, False, True] and [s[4]["is_success"] for s in steps] == [
        False,
        False,
        True,
    ]
    short.close()
    with pytest.raises(ValueError, match="episode_length"):
        suites.TFDMetaworldEnv("drawer-open-v3", "top", 32, episode_length=501)

    kitchen = suites.FrankaKitchenEnv("micro_open", "left", 32)
    kitchen.reset(seed=0)
    sim = kitchen._sim
    sim.data.qpos[kitchen._qpos_adr] = -1.25  # the microwave at R3M's goal
    _, _, achieved = kitchen._step(np.zeros(9, dtype=np.float32))
    assert achieved
    assert kitchen.goal == -1.25 and kitchen.joint == "microwave"
    kitchen.close()


def test_unknown_names_list_the_valid_ones():
    with pytest.raises(ValueError, match=r"Unknown Franka Kitchen task 'sdoor'.*Did you mean sdoor_open"):
        FrankaKitchenEnvConfig(task="sdoor")
    with pytest.raises(
        ValueError, match=r"Unknown MetaWorld view 'left_cap2'.*Valid: left, right, top, corner"
    ):
        TFDMetaworldEnvConfig(camera="left_cap2")
    with pytest.raises(
        ValueError, match=r"Unknown Adroit relocate view 'view_2'.*Valid: view_1, view_4, top"
    ):
        suites.AdroitEnv("relocate", "view_2")
    with pytest.raises(ValueError, match=r"Unknown MetaWorld task 'hamer-v3'"):
        TFDMetaworldEnvConfig(task="hamer-v3")
    with pytest.raises(ValueError, match=r"env type 'adroit' runs one task, got --env.task='pen,relocate'"):
        AdroitEnvConfig(task="pen,relocate")


@pytest.mark.lerobot_compat
@pytest.mark.parametrize("n_envs", [1, 2])
def test_lerobots_make_env_builds_the_registered_gymnasium_env(n_envs):
    """The config classes only name a registered Gymnasium id and its options; LeRobot's own `make_env` (0.6's
    create_envs, 0.7's gym integration) builds it, with the observations and success LeRobot reads."""
    import gymnasium as gym
    from lerobot.envs.factory import make_env

    from lerobot_tfd.compat import LEROBOT_07
    from lerobot_tfd.envs.registration import GYM_NAMESPACE

    cfg = TFDMetaworldEnvConfig(task="drawer-open-v3", camera="top", image_size=48, episode_length=3)
    assert cfg.gym_id == f"{GYM_NAMESPACE}/drawer-open-v3" and cfg.gym_id in gym.registry
    assert type(cfg).create_envs is suites_create_envs()  # nothing overridden but what both versions allow
    envs = make_env(cfg, n_envs=n_envs)
    [(group, by_id)] = envs.items()
    assert group == ("drawer-open-v3" if LEROBOT_07 else "tfd_metaworld")
    vec = by_id[0]
    try:
        obs, _ = vec.reset(seed=[5 + i for i in range(n_envs)])
        pixels = obs["observation.image"] if LEROBOT_07 else obs["pixels"]
        assert pixels.shape == (n_envs, 48, 48, 3) and pixels.dtype == np.uint8
        assert tuple(vec.call("_max_episode_steps")) == (3,) * n_envs
        for _ in range(3):
            _, _, _, truncated, info = vec.step(np.zeros((n_envs, 4), dtype=np.float32))
        assert truncated.all() and "is_success" in info or "final_info" in info
    finally:
        vec.close()


def suites_create_envs():
    from lerobot.envs.configs import EnvConfig

    return EnvConfig.create_envs


def test_public_check_validates_a_task_and_a_view_of_each_suite():
    for suite, task, view in (
        ("metaworld", "drawer-open-v3", "top"),
        ("kitchen", "light_on", "right"),
        ("adroit", "pen", "view_4"),
    ):
        suites.check(suite, task, view)
    with pytest.raises(ValueError, match=r"Unknown Franka Kitchen task 'light_of'.*Did you mean light_on"):
        suites.check("kitchen", "light_of", "left")
    with pytest.raises(ValueError, match=r"Unknown Franka Kitchen view 'top'"):
        suites.check("kitchen", "light_on", "top")
    with pytest.raises(ValueError, match=r"Unknown Adroit pen view 'view_2'"):
        suites.check("adroit", "pen", "view_2")
    with pytest.raises(ValueError, match=r"Unknown MetaWorld view 'left_cap2'"):
        suites.check("metaworld", "drawer-open-v3", "left_cap2")
    with pytest.raises(ValueError, match=r"Unknown suite 'libero'"):
        suites.check("libero", "x", "y")


# ----------------------------------------------------------------------------------------------- Minari demos
@pytest.fixture(scope="module")
def minari_root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("minari")
    write_minari(root, "test/kitchen/tiny-v0", "FrankaKitchen-v1", tasks_to_complete=["microwave"])
    write_minari(root, "test/pen/tiny-v0", "AdroitHandPen-v1")
    return root


@pytest.mark.parametrize(
    "suite, task, dataset, cameras, proprio",
    [
        ("kitchen", "micro_open", "test/kitchen/tiny-v0", ["left", "right"], 9),
        ("adroit", "pen", "test/pen/tiny-v0", ["top"], 24),
    ],
)
def test_minari_demos_are_re_rendered(
    minari_root, tmp_path, monkeypatch, suite, task, dataset, cameras, proprio
):
    import minari
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_tfd.datasets.metaworld_record import RecordConfig
    from lerobot_tfd.datasets.minari_record import record_minari

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(minari_root))
    root = record_minari(
        RecordConfig(
            suite=suite,
            task=task,
            minari_dataset=dataset,
            cameras=cameras,
            image_size=48,
            render="fast",
            root=str(tmp_path / "demos"),
            repo_id=f"local/{suite}",
        )
    )
    ds = LeRobotDataset(f"local/{suite}", root=root)
    source = minari.load_dataset(dataset)
    episodes = list(source.iterate_episodes())
    assert ds.num_episodes == 2 and ds.num_frames == sum(len(e) for e in episodes)
    keys = ["observation.image"] if len(cameras) == 1 else [f"observation.images.{c}" for c in cameras]
    assert ds.meta.camera_keys == keys
    first = ds[0]
    assert first["observation.state"].shape == (proprio,)
    obs0 = episodes[0].observations["observation"][0] if suite == "kitchen" else episodes[0].observations[0]
    np.testing.assert_allclose(first["observation.state"].numpy(), obs0[:proprio], rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(first["action"].numpy(), episodes[0].actions[0], rtol=1e-6, atol=1e-6)
    # replayed states: frames follow the recorded motion, so consecutive frames differ
    assert not torch.equal(ds[0][keys[0]], ds[5][keys[0]])
    # the views are recorded for tfd_bc's view check (lerobot_tfd.envs.views)
    from lerobot_tfd.envs.views import dataset_views

    assert dataset_views(root) == (suite, dict(zip(keys, cameras, strict=True)))


def test_minari_errors(minari_root, tmp_path, monkeypatch):
    from lerobot_tfd.datasets.metaworld_record import RecordConfig
    from lerobot_tfd.datasets.minari_record import record_minari

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(minari_root))
    with pytest.raises(ValueError, match=r"recorded in AdroitHandPen-v1, not in FrankaKitchen"):
        record_minari(
            RecordConfig(
                suite="kitchen",
                task="sdoor_open",
                minari_dataset="test/pen/tiny-v0",
                root=str(tmp_path / "a"),
                image_size=32,
            )
        )
    with pytest.raises(FileNotFoundError, match=r"'D4RL/relocate/human-v2' is not available locally"):
        record_minari(
            RecordConfig(
                suite="adroit",
                task="relocate",
                minari_dataset="D4RL/relocate/human-v2",
                root=str(tmp_path / "b"),
                image_size=32,
            )
        )


# ----------------------------------------------------------------------------------------------- lerobot-eval
@pytest.mark.lerobot_compat
@pytest.mark.parametrize(
    "env_type, task, camera, proprio, trained_on, mismatch",
    [
        ("franka_kitchen", "sdoor_open", "left", 9, ("kitchen", "left"), False),
        ("adroit", "pen", "view_4", 24, (None, None), False),  # training view unknown: nothing to compare
        ("tfd_metaworld", "drawer-open-v3", "top", 4, ("metaworld", "corner2"), True),
    ],
)
def test_lerobot_eval_runs_each_env_type(tmp_path, env_type, task, camera, proprio, trained_on, mismatch):
    suite, view = trained_on
    batch = 2 if env_type == "tfd_metaworld" else 1
    policy = save_untrained_policy(
        tmp_path / "policy",
        48,
        proprio,
        proprio if env_type != "tfd_metaworld" else 4,
        train_suite=suite,
        train_views={"observation.image": view} if view else None,
    )
    env = dict(os.environ, MUJOCO_GL="osmesa", PYOPENGL_PLATFORM="osmesa", HF_HUB_OFFLINE="1")
    out = subprocess.run(
        [
            str(BIN / "lerobot-eval"),
            f"--policy.path={policy}",
            "--policy.device=cpu",
            f"--env.type={env_type}",
            f"--env.task={task}",
            f"--env.camera={camera}",
            "--env.image_size=48",
            # batch 1, and 2 parallel envs for MetaWorld (0.7.1's checkpoint validation takes both)
            f"--eval.n_episodes={batch}",
            f"--eval.batch_size={batch}",
            # MetaWorld's full 500-step horizon runs in test_benchmark; a short episode is enough here
            *(["--env.episode_length=100"] if env_type == "tfd_metaworld" else []),
            "--eval.use_async_envs=false",  # no env worker processes to start: this checks the loop, not them
            f"--output_dir={tmp_path / 'eval'}",
        ],
        capture_output=True,
        text=True,
        env=env,
        timeout=900,
    )
    assert out.returncode == 0, out.stderr[-4000:]
    info = json.loads((tmp_path / "eval" / "eval_info.json").read_text())
    from lerobot_tfd.compat import LEROBOT_07

    group = task if LEROBOT_07 else env_type  # LeRobot 0.6 names a Gymnasium env's results by its env type
    assert info["overall"]["n_episodes"] == batch and info["per_task"][0]["task_group"] == group
    assert 0.0 <= info["overall"]["pc_success"] <= 100.0
    # a policy trained on another view warns loudly through lerobot-eval's log, once; the same view is quiet
    warned = out.stderr.count("VIEW MISMATCH") + out.stdout.count("VIEW MISMATCH")
    assert warned == (1 if mismatch else 0), out.stderr[-4000:]
    if mismatch:
        assert "trained on MetaWorld camera `corner2` for `observation.image`" in out.stderr + out.stdout
        assert "evaluated on MetaWorld camera `top` (topview)" in out.stderr + out.stdout


@pytest.mark.lerobot_compat
def test_a_policy_whose_camera_the_env_lacks_gets_lerobots_message_and_the_packages_hint(tmp_path):
    """A policy trained on `observation.images.main` (e.g. the Fanuc data) evaluated on `tfd_metaworld`, which
    gives `observation.image`: LeRobot 0.7 refuses it in its checkpoint check, with the package's hint on what
    the env gives and the --rename_map that maps it; LeRobot 0.6's make_policy refuses it naming --rename_map.
    With the rename map it runs."""
    from lerobot_tfd.compat import LEROBOT_07

    policy = save_untrained_policy(tmp_path / "policy", 48, 4, 4, camera_key="observation.images.main")
    env = dict(os.environ, MUJOCO_GL="osmesa", PYOPENGL_PLATFORM="osmesa", HF_HUB_OFFLINE="1")
    args = [
        str(BIN / "lerobot-eval"),
        f"--policy.path={policy}",
        "--policy.device=cpu",
        "--env.type=tfd_metaworld",
        "--env.camera=top",
        "--env.image_size=48",
        "--env.episode_length=5",
        "--eval.n_episodes=1",
        "--eval.batch_size=1",
        "--eval.use_async_envs=false",
    ]
    out = subprocess.run([*args, f"--output_dir={tmp_path / 'a'}"], capture_output=True, text=True, env=env)
    assert out.returncode != 0
    log = out.stdout + out.stderr
    if LEROBOT_07:
        assert (
            "Checkpoint feature missing from the simulator (check --rename_map): observation.images.main"
            in log
        )
        assert (
            "MetaWorld env: camera `observation.image` is view `top` (--env.camera picks another view)" in log
        )
        assert '--rename_map=\'{"observation.image": ' in log
    else:  # LeRobot 0.6's make_policy compares the cameras itself, and names --rename_map
        assert "Missing features: ['observation.images.main']" in log and "--rename_map" in log
    renamed = '--rename_map={"observation.image": "observation.images.main"}'
    ok = subprocess.run(
        [*args, renamed, f"--output_dir={tmp_path / 'b'}"], capture_output=True, text=True, env=env
    )
    assert ok.returncode == 0, ok.stderr[-3000:]
