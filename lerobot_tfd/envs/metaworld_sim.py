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
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from lerobot_tfd.compat import metaworld_module, metaworld_task_names

logger = logging.getLogger(__name__)

LEROBOT_CORNER2_POS = (0.75, 0.075, 0.7)  # lerobot.envs.metaworld.MetaworldEnv._ensure_env
METAWORLD_SEED = 42  # the MT1 benchmark seed LeRobot uses
MAX_EPISODE_STEPS = 500  # MetaWorld's max_path_length; LeRobot's `_max_episode_steps`
FLIPPED_CAMERAS = ("corner2",)
RenderQuality = Literal["lerobot", "fast"]


def metaworld_tasks() -> list[str]:
    """The MetaWorld v3 task names LeRobot knows (MT50), e.g. `drawer-open-v3`."""
    return metaworld_task_names()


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
    return metaworld_module().TASK_DESCRIPTIONS[check_task(task)]


def expert_policy(task: str) -> Any:
    """MetaWorld 3's scripted expert for `task` (LeRobot's task -> policy mapping)."""
    return metaworld_module().TASK_POLICY_MAPPING[check_task(task)]()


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


# MetaWorld v3's 39-d observation: the hand, the gripper opening, two objects (position, quaternion), the same
# 18 values of the previous step, and the goal -- `observation.environment_state` of `lerobot-tfd-record
# --environment_state=true` (privileged simulator state, for readouts; never a policy input)
_NOW = ["hand_x", "hand_y", "hand_z", "gripper"]
_NOW += [f"obj{i}_{c}" for i in (1, 2) for c in ("x", "y", "z", "qw", "qx", "qy", "qz")]
OBSERVATION_NAMES = _NOW + [f"prev_{n}" for n in _NOW] + ["goal_x", "goal_y", "goal_z"]
# the hand's and the first object's positions: what the state probe reads
PROBE_NAMES = ["hand_x", "hand_y", "hand_z", "obj1_x", "obj1_y", "obj1_z"]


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


@dataclass(frozen=True)
class FreeCamera:
    """A camera the model does not have, given as MuJoCo's free-camera parameters (metres, degrees)."""

    lookat: tuple[float, float, float]
    distance: float
    azimuth: float
    elevation: float


class CameraRenderer:
    """Offscreen RGB frames of a MuJoCo env (MetaWorld, Franka Kitchen, Adroit) from named cameras, flipped as
    LeRobot shows MetaWorld's `corner2`.

    `cameras` are model camera names, or a dict of view name -> model camera name | `FreeCamera`. One OpenGL
    context serves every camera. Create it after any gymnasium renderer of the same process has been used: a
    gymnasium renderer does not make its context current again once another exists.
    """

    def __init__(
        self,
        env: Any,
        cameras: list[str] | tuple[str, ...] | dict[str, str | FreeCamera] = ("corner2",),
        width: int = 480,
        height: int = 480,
        quality: RenderQuality = "fast",
        model: Any = None,
        data: Any = None,
    ) -> None:
        import mujoco

        if quality not in ("lerobot", "fast"):
            raise ValueError(f"`quality` must be 'lerobot' or 'fast', got {quality!r}")
        model = model if model is not None else env.model
        self._data = data
        views = cameras if isinstance(cameras, dict) else {name: name for name in cameras}
        self._cams: dict[str, Any] = {}
        self._flipped = set()
        for view, source in views.items():
            if isinstance(source, FreeCamera):
                cam = mujoco.MjvCamera()
                cam.type = mujoco.mjtCamera.mjCAMERA_FREE
                cam.lookat[:] = source.lookat
                cam.distance, cam.azimuth, cam.elevation = source.distance, source.azimuth, source.elevation
                self._cams[view] = cam
            else:
                self._cams[view] = camera_id(model, source)
                if source in FLIPPED_CAMERAS:
                    self._flipped.add(view)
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
        self._renderer.update_scene(
            self._data if self._data is not None else self.env.data, camera=self._cams[name]
        )
        image = self._renderer.render()
        if name in self._flipped:
            image = image[::-1, ::-1]
        return np.ascontiguousarray(image)

    def render_all(self) -> dict[str, np.ndarray]:
        return {name: self.render(name) for name in self._cams}

    def close(self) -> None:
        self._renderer.close()

    def project(self, points: np.ndarray, camera: str | None = None) -> np.ndarray:
        """World points (N, 3) -> pixel coordinates (N, 2) (x right, y down) in the images `render` returns
        (flips included), and their depth in front of the camera (N,) as a third column."""
        return project_points(
            self.env.model, self.env.data, camera or next(iter(self._cams)), self.width, self.height, points
        )

    def box_of_bodies(
        self, bodies: list[int], camera: str | None = None
    ) -> tuple[float, float, float, float] | None:
        """Pixel box (x, y, width, height) around the visible geoms of `bodies` in `camera`'s image, clipped
        to the image; None when nothing of them is in view."""
        corners = visible_geom_corners(self.env.model, self.env.data, bodies)
        if corners.shape[0] == 0:
            return None
        uvz = self.project(corners, camera)
        uvz = uvz[uvz[:, 2] > 1e-6]  # in front of the camera
        if uvz.shape[0] == 0:
            return None
        x0, y0 = np.clip(uvz[:, :2].min(0), 0, [self.width, self.height])
        x1, y1 = np.clip(uvz[:, :2].max(0), 0, [self.width, self.height])
        if x1 - x0 < 1 or y1 - y0 < 1:
            return None
        return float(x0), float(y0), float(x1 - x0), float(y1 - y0)


# ------------------------------------------------------------------------------------------------- geometry
ROBOT_JOINT_PREFIXES = ("right_j", "r_close", "l_close")
GRIPPER_BODY = "hand"
VISIBLE_GROUPS = (0, 1, 2)  # MuJoCo's default visible geom groups (collision geoms sit in groups 3-5)


def subtree(model: Any, root: int) -> list[int]:
    """`root` and every body below it."""
    out = [root]
    for b in range(root + 1, model.nbody):
        if model.body_parentid[b] in out:
            out.append(b)
    return out


def gripper_bodies(model: Any) -> list[int]:
    import mujoco

    return subtree(model, mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, GRIPPER_BODY))


def object_joints(model: Any) -> list[int]:
    """Hinge and slide joints of the scene's object (every non-robot, non-free joint)."""
    import mujoco

    joints = []
    for j in range(model.njnt):
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j) or ""
        if int(model.jnt_type[j]) in (
            int(mujoco.mjtJoint.mjJNT_HINGE),
            int(mujoco.mjtJoint.mjJNT_SLIDE),
        ) and not name.startswith(ROBOT_JOINT_PREFIXES):
            joints.append(j)
    return joints


def object_bodies(model: Any) -> list[int]:
    """The bodies moved by the object's joints (the part whose state changes), with their subtrees."""
    bodies: list[int] = []
    for j in object_joints(model):
        for b in subtree(model, int(model.jnt_bodyid[j])):
            if b not in bodies:
                bodies.append(b)
    return bodies


def object_state(model: Any, data: Any) -> np.ndarray:
    """Positions of the object's joints (m or rad)."""
    return np.array([data.qpos[model.jnt_qposadr[j]] for j in object_joints(model)], dtype=np.float64)


def visible_geom_corners(model: Any, data: Any, bodies: list[int]) -> np.ndarray:
    """World corners (8 per geom) of the bounding boxes of the visible geoms of `bodies`."""
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64)
    out = []
    body_set = set(bodies)
    for g in range(model.ngeom):
        if (
            model.geom_bodyid[g] not in body_set
            or model.geom_group[g] not in VISIBLE_GROUPS
            or model.geom_rgba[g][3] == 0
        ):
            continue
        center, half = model.geom_aabb[g][:3], model.geom_aabb[g][3:]
        local = center + signs * half  # (8, 3) in the geom's frame
        rot = data.geom_xmat[g].reshape(3, 3)
        out.append(data.geom_xpos[g] + local @ rot.T)
    return np.concatenate(out) if out else np.zeros((0, 3))


def project_points(
    model: Any, data: Any, camera: str, width: int, height: int, points: np.ndarray
) -> np.ndarray:
    """Pinhole projection through a MuJoCo camera (looks along its -z, y up; vertical field of view
    `cam_fovy`), then the same flips `CameraRenderer.render` applies. Returns (N, 3): x, y pixels and
    depth."""
    cam = camera_id(model, camera)
    rot = data.cam_xmat[cam].reshape(3, 3)  # columns: camera axes in world coordinates
    local = (np.asarray(points, dtype=np.float64) - data.cam_xpos[cam]) @ rot  # (N, 3) in the camera frame
    depth = -local[:, 2]
    focal = 0.5 * height / np.tan(np.deg2rad(model.cam_fovy[cam]) / 2)
    safe = np.where(np.abs(depth) < 1e-9, 1e-9, depth)
    x = width / 2 + focal * local[:, 0] / safe
    y = height / 2 - focal * local[:, 1] / safe
    if camera in FLIPPED_CAMERAS:
        x, y = width - x, height - y
    return np.stack([x, y, depth], axis=1)
