"""The one MetaWorld simulator set-up and renderer shared by the demo recorder, the env plugin and the
simulated FHO writer: one place for task names, cameras, image flips and render settings.

Environment construction follows LeRobot 0.6.1's `lerobot.envs.metaworld.MetaworldEnv` exactly
(`MT1(task, seed=42)`, `train_tasks[0]`, randomised but seeded object positions, the repositioned
`corner2` camera), so that a reset with seed `s` here gives the state LeRobot's env gives.

Rendering goes through `mujoco.Renderer` instead of gymnasium's renderer:

* `quality="lerobot"`: MuJoCo's defaults (shadows, reflections, skybox, 4x multisampling) -- pixel for pixel
  the image LeRobot's env shows (checked by a test). About 0.1 s a frame on a 2-core CPU with OSMesa.
* `quality="fast"`: shadows, reflections and multisampling off, skybox kept -- about 15 ms at 480x480 and
  10 ms at 224x224 there. The picture differs from LeRobot's only by the missing shadows.

Orientation: as LeRobot's env, images of `corner2` are flipped on both axes (that camera looks upside down);
the other cameras are returned as MuJoCo renders them.
"""

from __future__ import annotations

import difflib
import logging
from typing import Any, Literal

import numpy as np

logger = logging.getLogger(__name__)

LEROBOT_CORNER2_POS = (0.75, 0.075, 0.7)  # lerobot.envs.metaworld.MetaworldEnv._ensure_env
METAWORLD_SEED = 42  # the MT1 benchmark seed LeRobot uses
MAX_EPISODE_STEPS = 500  # MetaWorld's max_path_length; LeRobot's `_max_episode_steps`
FLIPPED_CAMERAS = ("corner2",)
RenderQuality = Literal["lerobot", "fast"]


def metaworld_tasks() -> list[str]:
    """The MetaWorld v3 task names LeRobot knows (MT50), e.g. `drawer-open-v3`."""
    from lerobot.envs.metaworld import TASK_DESCRIPTIONS

    return sorted(TASK_DESCRIPTIONS)


def check_task(task: str) -> str:
    """`task` without LeRobot's optional `metaworld-` prefix; a ValueError listing close names if unknown."""
    name = task.removeprefix("metaworld-")
    tasks = metaworld_tasks()
    if name not in tasks:
        close = difflib.get_close_matches(name, tasks, n=3)
        hint = f" Did you mean {', '.join(close)}?" if close else ""
        raise ValueError(f"Unknown MetaWorld task {task!r}.{hint} Valid tasks: {', '.join(tasks)}")
    return name


def task_description(task: str) -> str:
    """LeRobot's language description of a task (its MetaWorld dataset and env use the same strings)."""
    from lerobot.envs.metaworld import TASK_DESCRIPTIONS

    return TASK_DESCRIPTIONS[check_task(task)]


def expert_policy(task: str) -> Any:
    """MetaWorld 3's scripted expert for `task` (LeRobot's task -> policy mapping)."""
    from lerobot.envs.metaworld import TASK_POLICY_MAPPING

    return TASK_POLICY_MAPPING[check_task(task)]()


def make_metaworld_env(task: str) -> Any:
    """The raw MetaWorld env for `task`, built as LeRobot 0.6.1's MetaworldEnv builds it."""
    import metaworld

    name = check_task(task)
    mt1 = metaworld.MT1(name, seed=METAWORLD_SEED)
    env = mt1.train_classes[name](render_mode="rgb_array", camera_name="corner2")
    env.set_task(mt1.train_tasks[0])
    env.model.cam_pos[camera_id(env.model, "corner2")] = LEROBOT_CORNER2_POS
    env.reset()
    env._freeze_rand_vec = False  # randomise object and goal positions at every reset ...
    env.seeded_rand_vec = True  # ... from the env's seeded RNG, so reset(seed) fixes them
    return env


def reset_env(env: Any, seed: int | None) -> np.ndarray:
    """Reset as LeRobot does (`env.seed(seed)` then `env.reset(seed=seed)`); the raw 39-d observation."""
    if seed is not None:
        env.seed(seed)
    obs, _ = env.reset(seed=seed)
    return obs


def agent_pos(raw_obs: np.ndarray) -> np.ndarray:
    """LeRobot's `observation.state` for MetaWorld: hand xyz + gripper opening (`raw_obs[:4]`), float32."""
    return np.asarray(raw_obs[:4], dtype=np.float32)


def camera_names(model: Any) -> list[str]:
    import mujoco

    return [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_CAMERA, i) for i in range(model.ncam)]


def camera_id(model: Any, name: str) -> int:
    import mujoco

    cam = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, name)
    if cam < 0:
        raise ValueError(
            f"Unknown MetaWorld camera {name!r}; valid cameras: {', '.join(camera_names(model))}"
        )
    return cam


class CameraRenderer:
    """Offscreen RGB frames of a MetaWorld env from named cameras, flipped as LeRobot shows them.

    One OpenGL context serves every camera. Create it after any gymnasium renderer of the same process
    has been used: a gymnasium renderer does not make its context current again once another exists.
    """

    def __init__(
        self,
        env: Any,
        cameras: list[str] | tuple[str, ...] = ("corner2",),
        width: int = 480,
        height: int = 480,
        quality: RenderQuality = "fast",
    ) -> None:
        import mujoco

        if quality not in ("lerobot", "fast"):
            raise ValueError(f"`quality` must be 'lerobot' or 'fast', got {quality!r}")
        model = env.model
        self._cams = {name: camera_id(model, name) for name in cameras}
        self.env = env
        self.quality = quality
        self.width, self.height = int(width), int(height)
        model.vis.global_.offwidth = max(model.vis.global_.offwidth, self.width)
        model.vis.global_.offheight = max(model.vis.global_.offheight, self.height)
        if quality == "fast":
            model.vis.quality.offsamples = 0
        self._renderer = mujoco.Renderer(model, self.height, self.width)
        if quality == "fast":
            flags = self._renderer.scene.flags
            flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
            flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0

    @property
    def cameras(self) -> list[str]:
        return list(self._cams)

    def render(self, camera: str | None = None) -> np.ndarray:
        """(height, width, 3) uint8 from `camera` (default: the first one)."""
        name = camera or next(iter(self._cams))
        self._renderer.update_scene(self.env.data, camera=self._cams[name])
        image = self._renderer.render()
        if name in FLIPPED_CAMERAS:
            image = image[::-1, ::-1]
        return np.ascontiguousarray(image)

    def render_all(self) -> dict[str, np.ndarray]:
        return {name: self.render(name) for name in self._cams}

    def close(self) -> None:
        self._renderer.close()
