"""The three downstream suites of the TFD paper as gymnasium envs for LeRobot's eval loop, one camera each.

Every env returns LeRobot's observation keys (`pixels` HWC uint8 -> `observation.image`, `agent_pos` ->
`observation.state`), `info["is_success"]`, and has `_max_episode_steps` and `task_description`. Episodes run
the protocol's full horizon (no termination on success) and success follows R3M's rules
(facebookresearch/r3m, branch `eval`, `evaluation/r3meval`; shared/reference section 3.2):

* **MetaWorld** (`tfd_metaworld`): 500 steps; success = the success flag at the final step (R3M reads
  `env_infos['success'][-1]`). Built as LeRobot's own MetaWorld env (same seeding, same `agent_pos`).
  Views: R3M used the `left_cap2` / `right_cap2` / `top_cap2` cameras of a MetaWorld fork that MetaWorld 3
  does not ship; they map onto MetaWorld 3's cameras `left` -> `corner2` (LeRobot's default, flipped upright
  as LeRobot does), `right` -> `corner3`, `top` -> `topview`. Raw camera names work too.
* **Franka Kitchen** (`franka_kitchen`): gymnasium-robotics `FrankaKitchen-v1`, 50 steps, 9-d proprio (robot
  joint positions). R3M's five tasks are joint goals of robohive / mj_envs' kitchen v3 envs, two of which
  (`ldoor_open`, `knob1_on`) gymnasium-robotics has no task for: sdoor_open `slide_cabinet` 0.44, ldoor_open
  `left_hinge_cabinet` -1.25, light_on `light_switch` -0.7, micro_open `microwave` -1.25, knob1_on
  `knob_Joint_1` -1.57. Success: the joint within 0.3 of its goal (gymnasium-robotics' BONUS_THRESH) for more
  than 5 steps (robohive's `evaluate_success(successful_steps=5)`). Views `left` / `right`: free cameras
  placed like R3M's `left_cap2` / `right_cap2` (gymnasium-robotics has no `*_cap2`, and its `left_cap` /
  `right_cap` look past the scene; they stay available by name).
* **Adroit** (`adroit`): gymnasium-robotics `AdroitHandPen-v1` / `AdroitHandRelocate-v1`, horizons 100 / 200,
  proprio the first 24 / 30 entries of the observation (hand joints), success = the env's per-step
  `success` for more than 20 / 25 steps (R3M). Views `view_1`, `top`, `view_4` (R3M's); where the model has no
  such camera (pen: `top`; relocate: all three) a free camera placed like the pen model's is used (below).
"""

from __future__ import annotations

import difflib
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from lerobot_tfd.envs import metaworld_sim as mw
from lerobot_tfd.envs.metaworld_sim import FreeCamera

# -------------------------------------------------------------------------------------------------- MetaWorld
METAWORLD_TASKS = ["assembly-v3", "bin-picking-v3", "button-press-topdown-v3", "drawer-open-v3", "hammer-v3"]
METAWORLD_VIEWS = {"left": "corner2", "right": "corner3", "top": "topview"}

# --------------------------------------------------------------------------------------------------- Kitchen
KITCHEN_TASKS = {
    "sdoor_open": ("slide_cabinet", 0.44, "Slide the top right door open"),
    "ldoor_open": ("left_hinge_cabinet", -1.25, "Open the top left door"),
    "light_on": ("light_switch", -0.7, "Turn the light on"),
    "micro_open": ("microwave", -1.25, "Open the microwave"),
    "knob1_on": ("knob_Joint_1", -1.57, "Turn the top left knob clockwise"),
}
# gymnasium-robotics' own `left_cap` / `right_cap` look past the scene (checked by rendering them), so the two
# views are free cameras placed as R3M's left_cap2 / right_cap2 look: robot, knobs, microwave and cabinets.
KITCHEN_VIEWS = {
    "left": FreeCamera((-0.35, 0.4, 2.15), 2.1, 70.0, -35.0),
    "right": FreeCamera((-0.2, 0.4, 2.15), 2.1, 125.0, -35.0),
}
KITCHEN_RAW_CAMERAS = ("left_cap", "right_cap")  # gymnasium-robotics' own, by name
KITCHEN_HORIZON = 50
KITCHEN_GOAL_TOLERANCE = 0.3
KITCHEN_SUCCESS_STEPS = 5

# --------------------------------------------------------------------------------------------------- Adroit
_PEN_CENTRE, _RELOCATE_CENTRE = (0.0, -0.2, 0.25), (0.0, -0.15, 0.1)


def _like_pen_views(centre: tuple[float, float, float]) -> dict[str, FreeCamera]:
    """Free cameras at the pen model's view_1 (-0.8, -0.8, 0.8) and view_4 (0.8, -0.8, 0.8) offsets, and a
    top view."""
    return {
        "view_1": FreeCamera(centre, 1.19, 37.0, -33.0),
        "view_4": FreeCamera(centre, 1.19, 143.0, -33.0),
        "top": FreeCamera(centre, 0.9, 90.0, -89.0),
    }


@dataclass(frozen=True)
class AdroitTask:
    env_id: str
    proprio: int
    horizon: int
    success_steps: int
    description: str
    views: dict


ADROIT_TASKS = {
    "pen": AdroitTask(
        "AdroitHandPen-v1",
        24,
        100,
        20,
        "Reorient the pen to the goal orientation",
        {
            "view_1": "view_1",
            "view_4": "view_4",
            "top": _like_pen_views(_PEN_CENTRE)["top"],
            "vil_camera": "vil_camera",
            "fixed": "fixed",
        },
    ),
    "relocate": AdroitTask(
        "AdroitHandRelocate-v1",
        30,
        200,
        25,
        "Pick up the ball and move it to the target",
        {**_like_pen_views(_RELOCATE_CENTRE), "vil_camera": "vil_camera", "fixed": "fixed"},
    ),
}


def _check(name: str, valid: list[str], what: str) -> str:
    if name not in valid:
        close = difflib.get_close_matches(name, valid, n=2)
        hint = f" Did you mean {' or '.join(close)}?" if close else ""
        raise ValueError(f"Unknown {what} {name!r}.{hint} Valid: {', '.join(valid)}")
    return name


def check(suite: str, task: str, view: str) -> None:
    """Validate a `task` and a `view` of a `suite` (`metaworld`, `kitchen`, `adroit`) as the benchmark names
    them: a ValueError naming the bad one, with close matches and the valid names."""
    if suite == "metaworld":
        mw.check_task(task)
        metaworld_camera(view)
    elif suite == "kitchen":
        _check(task, list(KITCHEN_TASKS), "Franka Kitchen task")
        _check(view, list(KITCHEN_VIEWS) + list(KITCHEN_RAW_CAMERAS), "Franka Kitchen view")
    elif suite == "adroit":
        _check(task, list(ADROIT_TASKS), "Adroit task")
        _check(view, list(ADROIT_TASKS[task].views), f"Adroit {task} view")
    else:
        raise ValueError(f"Unknown suite {suite!r}; valid: metaworld, kitchen, adroit")


def _make_gymnasium_robotics(env_id: str, **kwargs: Any) -> Any:
    import gymnasium_robotics

    gym.register_envs(gymnasium_robotics)
    return gym.make(env_id, **kwargs).unwrapped


class SuiteEnv(gym.Env):
    """Shared mechanics: lazy simulator creation (safe in AsyncVectorEnv workers), one camera, horizon and
    success counting. Subclasses provide `_build`, `_step` and `_proprio` (and `_reset` where the simulator is
    not a gymnasium env)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 30}
    horizon: int
    proprio_dim: int
    action_dim: int

    def __init__(self, task: str, camera: str, image_size: int = 224, render_quality: str = "fast") -> None:
        super().__init__()
        self.task, self.camera, self.image_size = task, camera, int(image_size)
        self.render_quality, self.render_mode = render_quality, "rgb_array"
        self._max_episode_steps = self.horizon
        self.observation_space = spaces.Dict(
            {
                "pixels": spaces.Box(0, 255, (self.image_size, self.image_size, 3), dtype=np.uint8),
                "agent_pos": spaces.Box(-1000.0, 1000.0, (self.proprio_dim,), dtype=np.float32),
            }
        )
        self.action_space = spaces.Box(-1.0, 1.0, (self.action_dim,), dtype=np.float32)
        self._sim: Any = None
        self._renderer: mw.CameraRenderer | None = None
        self._frame: np.ndarray | None = None  # the last observation's image, which `render` hands out again
        self._t = 0
        self._hits = 0

    # -- subclass hooks
    def _build(self) -> tuple[Any, mw.CameraRenderer]:
        raise NotImplementedError

    def _reset(self, seed: int | None) -> Any:
        """A gymnasium simulator's reset; MetaWorld overrides it."""
        obs, _ = self._sim.reset(seed=seed)
        return obs

    def _camera_renderer(self, env: Any, raw_camera: str, **sim: Any) -> mw.CameraRenderer:
        """This env's one camera (`raw_camera` in the simulator) at its image size and render quality."""
        return mw.CameraRenderer(
            env,
            {self.camera: raw_camera},
            self.image_size,
            self.image_size,
            quality=self.render_quality,
            **sim,
        )

    def _step(self, action: np.ndarray) -> tuple[Any, float, bool]:
        """-> (raw observation, reward, goal achieved at this step)."""
        raise NotImplementedError

    def _proprio(self, raw: Any) -> np.ndarray:
        raise NotImplementedError

    def _episode_success(self, achieved: bool, last: bool) -> bool:
        return self._hits > self.success_steps

    success_steps = 0

    # -- gymnasium API
    def _ensure(self) -> None:
        if self._sim is None:
            self._sim, self._renderer = self._build()

    def _obs(self, raw: Any) -> dict:
        self._frame = self._renderer.render(self.camera)
        return {"pixels": self._frame, "agent_pos": self._proprio(raw).astype(np.float32)}

    def reset(self, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        super().reset(seed=seed)
        self._ensure()
        raw = self._reset(seed)
        self._t, self._hits = 0, 0
        return self._obs(raw), {"is_success": False}

    def step(self, action: np.ndarray) -> tuple[dict, float, bool, bool, dict]:
        self._ensure()
        action = np.asarray(action, dtype=np.float32)
        if action.shape != self.action_space.shape:
            raise ValueError(f"action must have shape {self.action_space.shape}, got {action.shape}")
        raw, reward, achieved = self._step(np.clip(action, -1.0, 1.0))
        self._t += 1
        self._hits += int(achieved)
        truncated = self._t >= self.horizon
        success = bool(self._episode_success(achieved, truncated))
        info = {"is_success": success, "goal_achieved": bool(achieved), "task": self.task}
        return self._obs(raw), float(reward), False, truncated, info

    def render(self) -> np.ndarray:
        """The image of the current state: the last observation's (a copy), which shows this very state --
        LeRobot's eval loop calls `render` after every step of the episodes it films, and rendering again
        would double the cost of those steps. Before the first reset, a fresh render."""
        if self._frame is not None:
            return self._frame.copy()
        self._ensure()
        return self._renderer.render(self.camera)

    def close(self) -> None:
        """Free the renderer and the simulator; a later `reset` builds them again (LeRobot's eval loop may
        close an env between evaluations)."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        self._frame = None
        if self._sim is not None:
            self._close_sim()
        self._sim = None

    def _close_sim(self) -> None:
        """Close the simulator (a gymnasium env); `TFDMetaworldEnv` overrides it."""
        if hasattr(self._sim, "close"):
            self._sim.close()


class TFDMetaworldEnv(SuiteEnv):
    """MetaWorld 3 with a chosen camera and image size, fast rendering, R3M's final-step success."""

    horizon = mw.MAX_EPISODE_STEPS
    proprio_dim = 4
    action_dim = 4

    def __init__(
        self,
        task: str,
        camera: str = "left",
        image_size: int = 224,
        render_quality: str = "fast",
        success: str = "final",
        episode_length: int | None = None,
    ) -> None:
        task = mw.check_task(task)
        if success not in ("final", "any"):
            raise ValueError(
                f"`success` must be 'final' (R3M) or 'any' (LeRobot's metaworld), got {success!r}"
            )
        if episode_length is not None:
            if not 1 <= episode_length <= mw.MAX_EPISODE_STEPS:
                raise ValueError(
                    f"`episode_length` must be in [1, {mw.MAX_EPISODE_STEPS}] (MetaWorld's max_path_length), "
                    f"got {episode_length}"
                )
            self.horizon = int(episode_length)
        self.raw_camera = metaworld_camera(camera)
        self.success_rule = success
        super().__init__(task, camera, image_size, render_quality)
        self.task_description = mw.task_description(task)

    def _build(self) -> tuple[Any, mw.CameraRenderer]:
        env = mw.make_metaworld_env(self.task)
        return env, self._camera_renderer(env, self.raw_camera)

    def _reset(self, seed: int | None) -> Any:
        return mw.reset_env(self._sim, seed)

    def _close_sim(self) -> None:
        """MetaWorld's env is dropped, not closed: its `close()` only tears down a gymnasium renderer that
        this env never renders with (the `CameraRenderer` does)."""

    def _step(self, action: np.ndarray) -> tuple[Any, float, bool]:
        raw, reward, _, _, info = self._sim.step(action)
        return raw, reward, bool(info.get("success", 0))

    def _proprio(self, raw: Any) -> np.ndarray:
        return mw.agent_pos(raw)

    def _episode_success(self, achieved: bool, last: bool) -> bool:
        return achieved if (last or self.success_rule == "any") else False


def metaworld_camera(view: str) -> str:
    """The MetaWorld 3 camera of a paper view (`left`, `right`, `top`) or of a raw camera name."""
    valid = list(METAWORLD_VIEWS) + ["corner", "corner2", "corner3", "topview", "behindGripper", "gripperPOV"]
    return METAWORLD_VIEWS.get(_check(view, valid, "MetaWorld view"), view)


class FrankaKitchenEnv(SuiteEnv):
    """gymnasium-robotics Franka Kitchen with R3M's tasks, horizon 50, two views."""

    horizon = KITCHEN_HORIZON
    proprio_dim = 9
    action_dim = 9
    success_steps = KITCHEN_SUCCESS_STEPS

    def __init__(
        self, task: str, camera: str = "left", image_size: int = 224, render_quality: str = "fast"
    ) -> None:
        _check(task, list(KITCHEN_TASKS), "Franka Kitchen task")
        self.raw_camera = KITCHEN_VIEWS.get(
            _check(camera, list(KITCHEN_VIEWS) + list(KITCHEN_RAW_CAMERAS), "Franka Kitchen view"), camera
        )
        super().__init__(task, camera, image_size, render_quality)
        self.joint, self.goal, self.task_description = KITCHEN_TASKS[task]

    def _build(self) -> tuple[Any, mw.CameraRenderer]:
        import mujoco

        env = _make_gymnasium_robotics(
            "FrankaKitchen-v1",
            tasks_to_complete=["microwave"],
            terminate_on_tasks_completed=False,
            max_episode_steps=None,
        )
        self._qpos_adr = int(
            env.model.jnt_qposadr[mujoco.mj_name2id(env.model, mujoco.mjtObj.mjOBJ_JOINT, self.joint)]
        )
        return env, self._camera_renderer(env, self.raw_camera, model=env.model, data=env.data)

    def _step(self, action: np.ndarray) -> tuple[Any, float, bool]:
        obs, _, _, _, _ = self._sim.step(action.astype(np.float64))
        distance = abs(float(self._sim.data.qpos[self._qpos_adr]) - self.goal)
        achieved = distance < KITCHEN_GOAL_TOLERANCE
        return obs, -distance, achieved

    def _proprio(self, raw: Any) -> np.ndarray:
        return np.asarray(raw["observation"][:9])


class AdroitEnv(SuiteEnv):
    """gymnasium-robotics Adroit pen / relocate with R3M's horizons, proprio and success rules."""

    def __init__(
        self, task: str, camera: str = "view_1", image_size: int = 224, render_quality: str = "fast"
    ) -> None:
        spec = ADROIT_TASKS[_check(task, list(ADROIT_TASKS), "Adroit task")]
        _check(camera, list(spec.views), f"Adroit {task} view")
        self.spec_, self.horizon, self.proprio_dim = spec, spec.horizon, spec.proprio
        self.action_dim, self.success_steps = spec.proprio, spec.success_steps
        super().__init__(task, camera, image_size, render_quality)
        self.task_description = spec.description

    def _build(self) -> tuple[Any, mw.CameraRenderer]:
        env = _make_gymnasium_robotics(self.spec_.env_id)
        return env, self._camera_renderer(env, self.spec_.views[self.camera], model=env.model, data=env.data)

    def _step(self, action: np.ndarray) -> tuple[Any, float, bool]:
        obs, reward, _, _, info = self._sim.step(action.astype(np.float64))
        return obs, reward, bool(info.get("success", False))

    def _proprio(self, raw: Any) -> np.ndarray:
        return np.asarray(raw[: self.proprio_dim])
