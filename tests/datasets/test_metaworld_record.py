"""The MetaWorld recorder writes real LeRobotDatasets in the conventions of LeRobot's own MetaWorld env."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from lerobot_tfd.datasets import metaworld_record as rec
from lerobot_tfd.datasets.metaworld_record import RecordConfig, record_metaworld
from lerobot_tfd.datasets.writing import MARKER, check_complete
from lerobot_tfd.envs import metaworld_sim as mw
from lerobot_tfd.rundir import unfinished

REPO_ROOT = Path(__file__).resolve().parents[2]

_COMPARE_WITH_LEROBOT = r"""
import json, sys, numpy as np
from lerobot_tfd.compat import metaworld_module
from lerobot_tfd.envs import metaworld_sim as mw
MetaworldEnv = metaworld_module().MetaworldEnv  # LeRobot's own env, wherever this LeRobot keeps it

seed, actions = 7, np.random.default_rng(0).uniform(-1, 1, size=(3, 4)).astype(np.float32)
env = MetaworldEnv("drawer-open-v3", obs_type="pixels_agent_pos")
obs, _ = env.reset(seed=seed)
ref = [(obs["pixels"].copy(), obs["agent_pos"].copy())]
for a in actions:
    obs, *_ = env.step(a)
    ref.append((obs["pixels"].copy(), obs["agent_pos"].copy()))
# ours, after LeRobot's renderer is done (see CameraRenderer's docstring)
sim = mw.make_metaworld_env("drawer-open-v3")
raw = mw.reset_env(sim, seed)
exact = mw.CameraRenderer(sim, ["corner2"], 480, 480, quality="lerobot")
fast = mw.CameraRenderer(sim, ["corner2"], 480, 480, quality="fast")
out = []
for t in range(len(ref)):
    if t:
        raw, *_ = sim.step(actions[t - 1])
    img, pos = ref[t]
    out.append({
        "exact_equal": bool(np.array_equal(exact.render(), img)),
        "fast_mad": float(np.abs(fast.render().astype(int) - img.astype(int)).mean()),
        "unflipped_mad": float(np.abs(exact.render()[::-1, ::-1].astype(int) - img.astype(int)).mean()),
        "state_equal": bool(np.allclose(mw.agent_pos(raw), pos, atol=1e-6)),
    })
print(json.dumps(out))
"""


@pytest.mark.lerobot_compat
def test_renderer_and_states_match_lerobots_env():
    env = dict(os.environ, PYTHONPATH=str(REPO_ROOT), MUJOCO_GL="osmesa", PYOPENGL_PLATFORM="osmesa")
    out = subprocess.run(
        [sys.executable, "-c", _COMPARE_WITH_LEROBOT], capture_output=True, text=True, env=env, timeout=600
    )
    assert out.returncode == 0, out.stderr[-3000:]
    frames = json.loads(out.stdout.strip().splitlines()[-1])
    assert len(frames) == 4
    for frame in frames:
        assert frame["exact_equal"]  # 'lerobot' quality: pixel for pixel LeRobot's image, same orientation
        assert frame["state_equal"]  # same seeding, same physics, same agent_pos
        # 'fast' only loses shadows; a wrong flip shows
        assert frame["fast_mad"] < 15 < frame["unflipped_mad"]


@pytest.fixture(scope="module")
def two_demos(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("rec") / "drawer"
    cfg = RecordConfig(
        repo_id="local/drawer", root=str(root), n_episodes=2, image_size=64, render="fast", seed=3
    )
    assert record_metaworld(cfg) == root.resolve()
    return root


@pytest.mark.lerobot_compat
def test_recorded_dataset_is_a_lerobot_dataset(two_demos):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset("local/drawer", root=two_demos)
    assert ds.meta.total_episodes == 2 and ds.meta.fps == 80 and ds.meta.robot_type == "sawyer"
    assert ds.meta.camera_keys == ["observation.image"]
    assert ds.meta.features["observation.image"]["shape"] == (64, 64, 3)
    assert list(ds.meta.tasks.index) == ["Open a drawer"]
    item = ds[0]
    assert item["observation.image"].shape == (3, 64, 64) and item["observation.image"].dtype == torch.float32
    assert item["observation.state"].shape == (4,) and item["action"].shape == (4,)
    assert item["task"] == "Open a drawer"
    meta = json.loads((two_demos / "meta" / "tfd_record.json").read_text())
    assert [e["seed"] for e in meta["episodes"]] == [3, 4] and meta["expert"] == "SawyerDrawerOpenV3Policy"
    assert not (two_demos / MARKER).exists() and unfinished(two_demos.resolve()) is None
    check_complete(two_demos)


@pytest.mark.lerobot_compat
def test_episodes_replay_to_success_from_their_seeds(two_demos):
    """The stored seed, states and actions are the ones that happened: replaying them reproduces the run."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset("local/drawer", root=two_demos)
    columns = ["episode_index", "episode_seed", "observation.state", "action", "next.success"]
    frames = ds.hf_dataset.select_columns(columns).with_format("numpy")[:]
    episode = frames["episode_index"]
    env = mw.make_metaworld_env("drawer-open-v3")
    for ep in range(2):
        rows = np.flatnonzero(episode == ep)
        seeds = frames["episode_seed"][rows].reshape(-1)
        assert (seeds == seeds[0]).all()
        states, actions = frames["observation.state"][rows], frames["action"][rows]
        success = frames["next.success"][rows].reshape(-1)
        assert success[-1] and not success[:-1].any()  # an episode ends at its first successful step
        assert np.all(np.abs(actions) <= 1.0)
        raw = mw.reset_env(env, int(seeds[0]))
        for t, action in enumerate(actions):
            np.testing.assert_allclose(mw.agent_pos(raw), states[t], atol=1e-6)
            raw, _, _, _, info = env.step(action)
        assert info["success"]


def test_bad_inputs_are_named(tmp_path):
    with pytest.raises(
        ValueError, match=r"Unknown MetaWorld task 'drawer-opn-v3'\. Did you mean drawer-open-v3"
    ):
        RecordConfig(task="drawer-opn-v3")
    with pytest.raises(ValueError, match=r"`suite` must be metaworld, kitchen or adroit"):
        RecordConfig(suite="libero")
    with pytest.raises(ValueError, match=r"the kitchen suite records from a Minari dataset"):
        RecordConfig(suite="kitchen", task="sdoor_open")
    with pytest.raises(
        ValueError, match=r"Unknown MetaWorld view 'left_cap2'.* Valid: left, right, top, corner"
    ):
        RecordConfig(cameras=["left_cap2"])
    env = mw.make_metaworld_env("drawer-open-v3")
    with pytest.raises(
        ValueError, match=r"Unknown MetaWorld camera 'left_cap2'; valid cameras: topview, corner"
    ):
        mw.CameraRenderer(env, ["left_cap2"], 32, 32)
    (tmp_path / "exists").mkdir()
    with pytest.raises(FileExistsError, match=r"exists.*--overwrite=true"):
        record_metaworld(
            RecordConfig(root=str(tmp_path / "exists"), n_episodes=1, image_size=32, render="fast")
        )


def test_interrupted_recording_leaves_no_dataset(tmp_path, monkeypatch):
    real = rec.rollout_expert
    calls = []

    def flaky(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(rec, "rollout_expert", flaky)
    root = tmp_path / "demos"
    cfg = RecordConfig(root=str(root), n_episodes=2, image_size=32, render="fast", max_steps=200)
    with pytest.raises(KeyboardInterrupt):
        record_metaworld(cfg)
    assert not root.exists() and (unfinished(root.resolve()) / MARKER).exists()
    with pytest.raises(RuntimeError, match="was not finished"):
        check_complete(root)
    monkeypatch.setattr(rec, "rollout_expert", real)
    record_metaworld(cfg)  # a new run replaces the stale partial output
    assert check_complete(root) and unfinished(root.resolve()) is None
