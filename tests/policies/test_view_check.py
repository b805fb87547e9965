"""A tfd_bc policy knows the view it was trained on and warns loudly when evaluated on another one."""

from __future__ import annotations

import logging
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from lerobot_tfd.envs import views
from lerobot_tfd.envs.configs import AdroitEnvConfig, FrankaKitchenEnvConfig, TFDMetaworldEnvConfig
from lerobot_tfd.policies.tfd_bc import TFDBCConfig, TFDBCPolicy
from tests.policy_fixtures import save_untrained_policy, untrained_policy

SIZE = 32


@pytest.fixture(scope="module")
def top_demos(tmp_path_factory) -> Path:
    """One real drawer-open-v3 expert episode seen from the `top` view."""
    from lerobot_tfd.datasets.metaworld_record import RecordConfig, record_metaworld

    root = tmp_path_factory.mktemp("views") / "top"
    record_metaworld(
        RecordConfig(
            repo_id="local/top", root=str(root), n_episodes=1, image_size=SIZE, render="fast", cameras=["top"]
        )
    )
    return root


def _policy(proprio: int = 4, **overrides) -> tuple[TFDBCPolicy, object]:
    policy, pre, _ = untrained_policy(SIZE, proprio, proprio, **overrides)
    return policy, pre


def _act(policy: TFDBCPolicy, pre, env_cfg, proprio: int = 4) -> torch.Tensor:
    """One step as lerobot-eval's rollout does it: env processor, policy processor, select_action."""
    env_pre, _ = env_cfg.get_env_processors()
    obs = {
        "observation.image": torch.rand(1, 3, SIZE, SIZE),
        "observation.state": torch.zeros(1, proprio),
        "task": ["t"],
    }
    policy.reset()
    return policy.select_action(pre(env_pre(obs)))


def _mismatch_warnings(caplog) -> list[str]:
    return [r.getMessage() for r in caplog.records if "VIEW MISMATCH" in r.getMessage()]


@pytest.mark.lerobot_compat
def test_policy_reads_its_view_from_the_recorded_dataset_and_keeps_it(top_demos, tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
    from lerobot.policies.factory import make_policy

    meta = LeRobotDatasetMetadata("local/top", root=top_demos)
    assert views.dataset_views(top_demos) == ("metaworld", {"observation.image": "top"})
    cfg = TFDBCConfig(
        device="cpu",
        push_to_hub=False,
        encoder="r3m-resnet18",
        encoder_weights="random",
        encoder_image_size=SIZE,
    )
    policy = make_policy(cfg, ds_meta=meta)
    assert policy.config.train_suite == "metaworld"
    assert policy.config.train_views == {"observation.image": "top"}
    policy.save_pretrained(tmp_path / "p")
    loaded = TFDBCPolicy.from_pretrained(str(tmp_path / "p"))
    assert loaded.config.train_suite == "metaworld"
    assert loaded.config.train_views == {"observation.image": "top"}


def test_another_view_warns_loudly_once_and_the_same_view_does_not(caplog):
    policy, pre = _policy(train_suite="metaworld", train_views={"observation.image": "corner2"})
    with caplog.at_level(logging.WARNING):
        _act(policy, pre, TFDMetaworldEnvConfig(camera="left", image_size=SIZE))  # left is corner2
        _act(policy, pre, TFDMetaworldEnvConfig(camera="corner2", image_size=SIZE))
        assert _mismatch_warnings(caplog) == []
        for _ in range(3):
            action = _act(policy, pre, TFDMetaworldEnvConfig(camera="top", image_size=SIZE))
    assert action.shape == (1, 4)  # a warning, not a failure: the episode still runs
    (message,) = _mismatch_warnings(caplog)  # once, not once per step
    assert "trained on MetaWorld camera `corner2` for `observation.image`" in message
    assert "evaluated on MetaWorld camera `top` (topview)" in message
    assert "--env.camera=left" in message  # the paper's name of the trained camera


def test_view_mismatch_error_and_ignore():
    policy, pre = _policy(
        train_suite="metaworld", train_views={"observation.image": "top"}, view_mismatch="error"
    )
    for _ in range(2):  # every call, not only the first: the episode must not go on
        with pytest.raises(ValueError, match=r"VIEW MISMATCH.*trained on MetaWorld camera `top` \(topview\)"):
            _act(policy, pre, TFDMetaworldEnvConfig(camera="right", image_size=SIZE))
    policy, pre = _policy(
        train_suite="metaworld", train_views={"observation.image": "top"}, view_mismatch="ignore"
    )
    _act(policy, pre, TFDMetaworldEnvConfig(camera="right", image_size=SIZE))
    with pytest.raises(ValueError, match=r"`view_mismatch` must be one of \('warn', 'error', 'ignore'\)"):
        TFDBCConfig(view_mismatch="loud")


def test_other_suites_and_unknown_training_views(caplog):
    kitchen, pre = _policy(9, train_suite="kitchen", train_views={"observation.image": "left"})
    with caplog.at_level(logging.WARNING):
        _act(kitchen, pre, FrankaKitchenEnvConfig(camera="left", image_size=SIZE), 9)
        assert _mismatch_warnings(caplog) == []
        _act(kitchen, pre, FrankaKitchenEnvConfig(camera="right", image_size=SIZE), 9)
        assert len(_mismatch_warnings(caplog)) == 1
        # trained on MetaWorld, evaluated on Adroit: a suite change is a view change too
        adroit, pre = _policy(24, train_suite="metaworld", train_views={"observation.image": "left"})
        _act(adroit, pre, AdroitEnvConfig(task="pen", camera="view_1", image_size=SIZE), 24)
        assert "evaluated on Adroit camera `view_1`" in _mismatch_warnings(caplog)[-1]
        # no record of the training view (a dataset not written by lerobot-tfd-record): nothing to compare
        plain, pre = _policy()
        _act(plain, pre, TFDMetaworldEnvConfig(camera="top", image_size=SIZE))
    assert len(_mismatch_warnings(caplog)) == 2


def test_dataset_views_names_a_bad_record_file(tmp_path):
    assert views.dataset_views(tmp_path) == (None, {})  # not a lerobot-tfd-record dataset
    (tmp_path / "meta").mkdir()
    record = tmp_path / "meta" / "tfd_record.json"
    record.write_text("{not json")
    with pytest.raises(ValueError, match=r"tfd_record\.json: not a readable lerobot-tfd-record file"):
        views.dataset_views(tmp_path)
    record.write_text('{"recorder": "lerobot-tfd-record", "suite": "libero", "cameras": {"a": "b"}}')
    with pytest.raises(ValueError, match=r"tfd_record\.json: expected a `suite`.*got suite='libero'"):
        views.dataset_views(tmp_path)


@pytest.mark.lerobot_compat
def test_lerobot_eval_stops_on_another_view_with_view_mismatch_error(tmp_path):
    """The setting is a policy flag: `--policy.view_mismatch=error` on a saved policy turns the warning into
    lerobot-eval failing with the message (a Kitchen policy trained on `left`, evaluated on `right`)."""
    policy = save_untrained_policy(
        tmp_path / "policy", 48, 9, 9, train_suite="kitchen", train_views={"observation.image": "left"}
    )
    env = dict(os.environ, MUJOCO_GL="osmesa", PYOPENGL_PLATFORM="osmesa", HF_HUB_OFFLINE="1")
    out = subprocess.run(
        [
            str(Path(sys.executable).parent / "lerobot-eval"),
            f"--policy.path={policy}",
            "--policy.device=cpu",
            "--policy.view_mismatch=error",
            "--env.type=franka_kitchen",
            "--env.task=sdoor_open",
            "--env.camera=right",
            "--env.image_size=48",
            "--eval.n_episodes=1",
            "--eval.batch_size=1",
            "--eval.use_async_envs=false",
            f"--output_dir={tmp_path / 'eval'}",
        ],
        capture_output=True,
        text=True,
        env=env,
        timeout=600,
    )
    assert out.returncode != 0
    assert (
        "ValueError: VIEW MISMATCH: this tfd_bc policy was trained on Franka Kitchen camera `left`"
        in out.stderr
    ), out.stderr[-3000:]
    assert "Evaluate with --env.camera=left" in out.stderr
    assert not (tmp_path / "eval" / "eval_info.json").exists()
