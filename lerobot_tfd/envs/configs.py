"""LeRobot env types `tfd_metaworld`, `franka_kitchen` and `adroit` (registered when lerobot_tfd is imported,
which LeRobot's CLIs do through the `lerobot_policy_tfd` plugin module):

    lerobot-eval --policy.path=... --env.type=tfd_metaworld --env.task=drawer-open-v3 --env.camera=left
    lerobot-eval --policy.path=... --env.type=franka_kitchen --env.task=sdoor_open --env.camera=right
    lerobot-eval --policy.path=... --env.type=adroit --env.task=pen --env.camera=view_1

`--env.task` takes one task or a comma-separated list; results come per task. See `lerobot_tfd.envs.suites`
for the tasks, views, horizons and success rules.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import partial
from typing import ClassVar

import gymnasium as gym
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.processor import PolicyProcessorPipeline
from lerobot.utils.constants import ACTION, OBS_IMAGE, OBS_STATE

from lerobot_tfd.envs import suites
from lerobot_tfd.envs.views import EnvViewInfoStep


def _features(image_size: int, proprio: int, action: int) -> tuple[dict, dict]:
    features = {
        "action": PolicyFeature(type=FeatureType.ACTION, shape=(action,)),
        "agent_pos": PolicyFeature(type=FeatureType.STATE, shape=(proprio,)),
        "pixels": PolicyFeature(type=FeatureType.VISUAL, shape=(image_size, image_size, 3)),
    }
    return features, {"action": ACTION, "agent_pos": OBS_STATE, "pixels": OBS_IMAGE}


@dataclass
class SuiteEnvConfig(EnvConfig):
    """Common fields: `camera` (a view of the suite), `image_size`, `render_quality` (`fast` | `lerobot`)."""

    camera: str = "left"
    image_size: int = 224
    render_quality: str = "fast"
    suite: ClassVar[str] = ""

    def _make(self, task: str) -> gym.Env:
        raise NotImplementedError

    def _tasks(self) -> list[str]:
        if not self.task:
            raise ValueError(f"env type {self.type!r} needs --env.task")
        return [t.strip() for t in self.task.split(",") if t.strip()]

    @property
    def gym_kwargs(self) -> dict:
        return {"camera": self.camera, "image_size": self.image_size, "render_quality": self.render_quality}

    def create_envs(
        self, n_envs: int, use_async_envs: bool = False
    ) -> dict[str, dict[int, gym.vector.VectorEnv]]:
        tasks = self._tasks()
        for task in tasks:  # fail here, with the list of valid names, not inside a worker
            self._make(task).close()
        env_cls = gym.vector.AsyncVectorEnv if (use_async_envs and n_envs > 1) else gym.vector.SyncVectorEnv
        kwargs = {"context": "forkserver"} if env_cls is gym.vector.AsyncVectorEnv else {}
        out = {}
        for task in tasks:
            out[task] = {0: env_cls([partial(self._make, task) for _ in range(n_envs)], **kwargs)}
        return out

    def get_env_processors(self) -> tuple[PolicyProcessorPipeline, PolicyProcessorPipeline]:
        """Tags every observation with this env's view (`info["tfd_view"]`), so that a `tfd_bc` policy trained
        on another view warns (`lerobot_tfd.envs.views`); observations and actions pass unchanged."""
        tag = EnvViewInfoStep(suite=self.suite, camera=self.camera, image_key=OBS_IMAGE)
        return PolicyProcessorPipeline(steps=[tag]), PolicyProcessorPipeline(steps=[])


@EnvConfig.register_subclass("tfd_metaworld")
@dataclass
class TFDMetaworldEnvConfig(SuiteEnvConfig):
    """MetaWorld 3, R3M protocol: `camera` left | right | top (or a MetaWorld camera name), 500 steps, success
    at the final step (`success=any` gives LeRobot's first-success rule). `episode_length` shortens episodes
    (unlike LeRobot's own `metaworld` env, which ignores it); null keeps the protocol's 500."""

    suite: ClassVar[str] = "metaworld"
    task: str = "drawer-open-v3"
    fps: int = 80
    success: str = "final"
    episode_length: int | None = None
    features: dict[str, PolicyFeature] = field(default_factory=dict)
    features_map: dict[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.features, self.features_map = _features(self.image_size, 4, 4)
        for task in self._tasks():
            suites.mw.check_task(task)
        suites.metaworld_camera(self.camera)

    def _make(self, task: str) -> gym.Env:
        return suites.TFDMetaworldEnv(
            task, self.camera, self.image_size, self.render_quality, self.success, self.episode_length
        )


@EnvConfig.register_subclass("franka_kitchen")
@dataclass
class FrankaKitchenEnvConfig(SuiteEnvConfig):
    """Franka Kitchen (gymnasium-robotics) with R3M's tasks: sdoor_open, ldoor_open, light_on, micro_open,
    knob1_on; `camera` left | right; 50 steps; 9-d proprio."""

    suite: ClassVar[str] = "kitchen"
    task: str = "sdoor_open"
    fps: int = 12
    features: dict[str, PolicyFeature] = field(default_factory=dict)
    features_map: dict[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.features, self.features_map = _features(self.image_size, 9, 9)
        for task in self._tasks():
            suites._check(task, list(suites.KITCHEN_TASKS), "Franka Kitchen task")

    def _make(self, task: str) -> gym.Env:
        return suites.FrankaKitchenEnv(task, self.camera, self.image_size, self.render_quality)


@EnvConfig.register_subclass("adroit")
@dataclass
class AdroitEnvConfig(SuiteEnvConfig):
    """Adroit (gymnasium-robotics) pen or relocate; `camera` view_1 | top | view_4 (R3M's) or vil_camera | fixed."""

    suite: ClassVar[str] = "adroit"
    task: str = "pen"
    camera: str = "view_1"
    fps: int = 25
    features: dict[str, PolicyFeature] = field(default_factory=dict)
    features_map: dict[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        tasks = self._tasks()
        for task in tasks:
            suites._check(task, list(suites.ADROIT_TASKS), "Adroit task")
        dims = {suites.ADROIT_TASKS[t].proprio for t in tasks}
        if len(dims) > 1:
            raise ValueError(f"Adroit tasks {tasks} have different action sizes; evaluate them one at a time")
        dim = dims.pop()
        self.features, self.features_map = _features(self.image_size, dim, dim)

    def _make(self, task: str) -> gym.Env:
        return suites.AdroitEnv(task, self.camera, self.image_size, self.render_quality)
