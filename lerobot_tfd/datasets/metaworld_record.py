"""MetaWorld expert demonstrations as a LeRobotDataset v3 (`lerobot-tfd-record`).

Rolls out MetaWorld 3's scripted expert (`metaworld.policies`) for a task, keeps the episodes that succeed,
and writes them in the conventions of LeRobot's own MetaWorld env, so a policy trained on them runs under
`lerobot-eval --env.type=metaworld` as it is:

* camera `corner2` (repositioned and flipped on both axes as LeRobot does), 480x480 by default; with one
  camera the key is `observation.image` (the env's key), with several `observation.images.<camera>`;
* `observation.state` = LeRobot's `agent_pos` (hand xyz + gripper, `raw_obs[:4]`), `action` (4) clipped
  to [-1, 1] as the env's action space, the task string from LeRobot's MetaWorld task descriptions;
* episodes end at the first successful step (LeRobot's env terminates there), at most 500 steps;
* the reset seed of every episode is stored (`episode_seed`) and in `meta/tfd_record.json`.

    lerobot-tfd-record --task=drawer-open-v3 --n_episodes=10 --root=data/drawer_open
"""

from __future__ import annotations

import logging
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from lerobot_tfd.datasets.writing import atomic_dataset_dir, mark_in_progress
from lerobot_tfd.envs import metaworld_sim as mw
from lerobot_tfd.envs import suites, views

logger = logging.getLogger(__name__)

FPS = 80  # LeRobot's MetaworldEnv config
DEFAULT_CAMERA_KEY = "observation.image"
ENV_STATE = "observation.environment_state"  # LeRobot's key (OBS_ENV_STATE)


@dataclass
class RecordConfig:
    """`lerobot-tfd-record` options.

    Args:
        repo_id: dataset id (`namespace/name`), also its Hub repo when pushed.
        root: where to write it (default: LeRobot's cache, `$HF_LEROBOT_HOME/<repo_id>`). Must not exist.
        suite: `metaworld` (scripted experts), or `kitchen` / `adroit` (re-rendered Minari demonstrations,
            `lerobot_tfd.datasets.minari_record`).
        task: a MetaWorld v3 task (`drawer-open-v3`), a kitchen task (`sdoor_open`, ...) or `pen` /
            `relocate`.
        n_episodes: successful episodes to keep (Minari: the first n episodes).
        minari_dataset: the local Minari dataset id for the kitchen and adroit suites.
        max_attempts: rollouts to try before giving up (default 3 x n_episodes).
        cameras: MetaWorld camera names (corner, corner2, corner3, topview, behindGripper, gripperPOV) or the
            paper's views (left = corner2, right = corner3, top = topview); kitchen / adroit: the suite's
            views.
        image_size: square image side (LeRobot's env: 480).
        render: `lerobot` (the env's look, shadows included) or `fast` (no shadows, ~6x cheaper on a CPU).
        seed: reset seed of the first rollout; rollout i uses seed + i.
        max_steps: cap on the steps of an episode (MetaWorld's limit is 500).
        steps_after_success: keep recording the expert this many steps after its first success (0: end there,
            as LeRobot's env does; the R3M protocol's 500-step episodes also show what follows success).
        video: store cameras as MP4 video (LeRobot's default codec) instead of PNG images in parquet.
        environment_state: also store MetaWorld's whole 39-d observation (hand, gripper, objects, goal) as
            `observation.environment_state` -- privileged simulator state for readouts such as the state probe
            of `lerobot-tfd-analyze`; `tfd_bc` never takes it as an input.
        overwrite: replace an existing dataset at `root`.
        push_to_hub: upload the dataset to the Hub repo `repo_id` when done.
    """

    repo_id: str = "local/metaworld_drawer-open-v3"
    root: str | None = None
    suite: str = "metaworld"
    task: str = "drawer-open-v3"
    n_episodes: int = 10
    max_attempts: int | None = None
    cameras: list[str] = field(default_factory=lambda: ["corner2"])
    image_size: int = 480
    render: str = "lerobot"
    seed: int = 0
    max_steps: int = mw.MAX_EPISODE_STEPS
    steps_after_success: int = 0
    video: bool = False
    environment_state: bool = False
    overwrite: bool = False
    push_to_hub: bool = False

    minari_dataset: str | None = None

    def __post_init__(self) -> None:
        if self.suite not in ("metaworld", "kitchen", "adroit"):
            raise ValueError(f"`suite` must be metaworld, kitchen or adroit; got {self.suite!r}")
        if self.suite == "metaworld":
            self.task = mw.check_task(self.task)
            for cam in self.cameras:
                suites.metaworld_camera(cam)
            if self.minari_dataset:
                raise ValueError(
                    "`minari_dataset` is for the kitchen and adroit suites; MetaWorld demos come from experts"
                )
        else:
            valid = suites.KITCHEN_TASKS if self.suite == "kitchen" else suites.ADROIT_TASKS
            suites._check(self.task, list(valid), f"{self.suite} task")
            if not self.minari_dataset:
                raise ValueError(
                    f"the {self.suite} suite records from a Minari dataset: pass --minari_dataset=<id> "
                    "(e.g. D4RL/kitchen/complete-v2, D4RL/pen/human-v2)"
                )
            if self.cameras == ["corner2"]:  # the MetaWorld default: use the suite's first view
                self.cameras = ["left"] if self.suite == "kitchen" else ["view_1"]
            views = (
                list(suites.KITCHEN_VIEWS) + ["left_cap", "right_cap"]
                if self.suite == "kitchen"
                else list(suites.ADROIT_TASKS[self.task].views)
            )
            for cam in self.cameras:
                suites._check(cam, views, f"{self.suite} view")
        if self.environment_state and self.suite != "metaworld":
            raise ValueError("`environment_state` is recorded for the metaworld suite only")
        if self.n_episodes < 1:
            raise ValueError(f"`n_episodes` must be >= 1, got {self.n_episodes}")
        if not self.cameras:
            raise ValueError("`cameras` must name at least one MetaWorld camera")
        if self.render not in ("lerobot", "fast"):
            raise ValueError(f"`render` must be 'lerobot' or 'fast', got {self.render!r}")
        if not 16 <= self.image_size <= 2048:
            raise ValueError(f"`image_size` must be between 16 and 2048, got {self.image_size}")
        if not 1 <= self.max_steps <= mw.MAX_EPISODE_STEPS:
            raise ValueError(
                f"`max_steps` must be between 1 and {mw.MAX_EPISODE_STEPS}, got {self.max_steps}"
            )


def camera_keys(cameras: list[str]) -> dict[str, str]:
    """Dataset key per camera: `observation.image` for a single camera (LeRobot's env key), else per name."""
    if len(cameras) == 1:
        return {cameras[0]: DEFAULT_CAMERA_KEY}
    return {cam: f"observation.images.{cam}" for cam in cameras}


def dataset_features(cfg: RecordConfig) -> dict:
    image = {
        "dtype": "video" if cfg.video else "image",
        "shape": (cfg.image_size, cfg.image_size, 3),
        "names": ["height", "width", "channels"],
    }
    features = {key: dict(image) for key in camera_keys(cfg.cameras).values()}
    features |= {
        "observation.state": {"dtype": "float32", "shape": (4,), "names": ["x", "y", "z", "gripper"]},
        "action": {"dtype": "float32", "shape": (4,), "names": ["x", "y", "z", "gripper"]},
        "next.reward": {"dtype": "float32", "shape": (1,), "names": None},
        "next.success": {"dtype": "bool", "shape": (1,), "names": None},
        "episode_seed": {"dtype": "int64", "shape": (1,), "names": None},
    }
    if cfg.environment_state:
        names = list(mw.OBSERVATION_NAMES)
        features[ENV_STATE] = {"dtype": "float32", "shape": (len(names),), "names": names}
    return features


def rollout_expert(
    env: Any, renderer: mw.CameraRenderer, policy: Any, seed: int, max_steps: int, after_success: int = 0
) -> tuple[list[dict], bool]:
    """One expert episode from reset seed `seed`: frames (images, state, action, reward, success) and whether
    it succeeded; it ends `after_success` steps after the first success (or at `max_steps`)."""
    obs = mw.reset_env(env, seed)
    frames: list[dict] = []
    first_success = None
    for _ in range(max_steps):
        images = renderer.render_all()
        action = np.clip(policy.get_action(obs), -1.0, 1.0).astype(np.float32)
        state, env_state = mw.agent_pos(obs), np.asarray(obs, dtype=np.float32)
        obs, reward, _, truncated, info = env.step(action)
        success = bool(info.get("success", 0))
        frames.append(
            {
                "images": images,
                "state": state,
                "env_state": env_state,
                "action": action,
                "reward": float(reward),
                "success": success,
            }
        )
        if success and first_success is None:
            first_success = len(frames)
        if truncated or (first_success is not None and len(frames) >= first_success + after_success):
            break
    return frames, first_success is not None


def record_metaworld(cfg: RecordConfig) -> Path:
    """Record `cfg.n_episodes` successful expert episodes; returns the dataset root."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.utils.constants import HF_LEROBOT_HOME

    root = Path(cfg.root).expanduser() if cfg.root else HF_LEROBOT_HOME / cfg.repo_id
    keys = camera_keys(cfg.cameras)
    description = mw.task_description(cfg.task)
    max_attempts = cfg.max_attempts or 3 * cfg.n_episodes
    env = mw.make_metaworld_env(cfg.task)
    renderer = mw.CameraRenderer(
        env,
        {cam: suites.metaworld_camera(cam) for cam in cfg.cameras},
        cfg.image_size,
        cfg.image_size,
        quality=cfg.render,
    )
    policy = mw.expert_policy(cfg.task)
    kept, failed = [], []
    with atomic_dataset_dir(root, overwrite=cfg.overwrite) as tmp:
        dataset = LeRobotDataset.create(
            repo_id=cfg.repo_id,
            fps=FPS,
            features=dataset_features(cfg),
            root=tmp,
            robot_type="sawyer",
            use_videos=cfg.video,
            image_writer_threads=4 if not cfg.video else 0,
        )
        mark_in_progress(tmp, "lerobot-tfd-record")
        bar = tqdm(total=cfg.n_episodes, desc=f"{cfg.task} demos", unit="ep")
        attempt = 0
        while len(kept) < cfg.n_episodes:
            if attempt >= max_attempts:
                raise RuntimeError(
                    f"only {len(kept)} of {cfg.n_episodes} expert rollouts of {cfg.task} succeeded in "
                    f"{max_attempts} attempts (failed seeds {failed}); raise --max_attempts or --max_steps"
                )
            seed = cfg.seed + attempt
            attempt += 1
            frames, success = rollout_expert(
                env, renderer, policy, seed, cfg.max_steps, cfg.steps_after_success
            )
            if not success:
                failed.append(seed)
                bar.set_postfix(failed=len(failed))
                continue
            for frame in frames:
                extra = {ENV_STATE: frame["env_state"]} if cfg.environment_state else {}
                dataset.add_frame(
                    {
                        **extra,
                        **{keys[cam]: img for cam, img in frame["images"].items()},
                        "observation.state": frame["state"],
                        "action": frame["action"],
                        "next.reward": np.array([frame["reward"]], dtype=np.float32),
                        "next.success": np.array([frame["success"]], dtype=bool),
                        "episode_seed": np.array([seed], dtype=np.int64),
                        "task": description,
                    }
                )
            dataset.save_episode()
            kept.append({"seed": seed, "length": len(frames)})
            bar.update(1)
            bar.set_postfix(steps=len(frames), failed=len(failed))
        bar.close()
        dataset.finalize()
        renderer.close()
        views.write_record(
            tmp,
            suite="metaworld",
            task=cfg.task,
            cameras=keys,
            config=asdict(cfg),
            task_description=description,
            episodes=kept,
            failed_seeds=failed,
            expert=type(policy).__name__,
            fps=FPS,
        )
    logger.info(
        "wrote %d episodes (%d frames) of %s to %s", len(kept), sum(e["length"] for e in kept), cfg.task, root
    )
    if cfg.push_to_hub:
        LeRobotDataset(cfg.repo_id, root=root).push_to_hub()
    return root
