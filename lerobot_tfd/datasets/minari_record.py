"""Franka Kitchen and Adroit demonstrations from Minari datasets, re-rendered per view into a LeRobotDataset.

Minari's D4RL datasets (`D4RL/kitchen/complete-v2`, `D4RL/pen/human-v2`, `D4RL/relocate/human-v2`, ...) are
state-only. Each recorded step is put back into the simulator and rendered from the chosen views with the
suite's renderer (`lerobot_tfd.envs.suites`), so demos and evaluation see the same cameras:

* Kitchen: the simulator state comes from the observation itself (`observation` = robot qpos (9), robot qvel
  (9), object qpos (21), object qvel (20)); the state is set with `set_state(qpos, qvel)`.
* Adroit: from `infos["state"]` (qpos, qvel and the target: `desired_orien` for pen; `obj_pos`,
  `target_pos`, ... for relocate), which Minari's Adroit datasets carry for exactly this purpose; set with the
  env's `set_env_state`.

`observation.state` is the suite's proprioception (kitchen: robot joint positions; Adroit: the first 24 / 30
observation entries), `action` the recorded action, the task string the suite's description. Datasets are
read locally (`minari.load_dataset`, `MINARI_DATASETS_PATH`), never downloaded.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from lerobot_tfd.datasets.writing import atomic_dataset_dir, mark_in_progress
from lerobot_tfd.envs import suites
from lerobot_tfd.envs.views import write_record

logger = logging.getLogger(__name__)

SUITE_ENV = {"kitchen": "FrankaKitchen", "pen": "AdroitHandPen", "relocate": "AdroitHandRelocate"}
FPS = {"kitchen": 12, "adroit": 25}


def load_minari(dataset_id: str) -> Any:
    import minari

    try:
        return minari.load_dataset(dataset_id, download=False)
    except Exception as e:  # minari raises FileNotFoundError / ValueError variants for unknown ids
        from minari.storage.datasets_root_dir import get_dataset_path

        raise FileNotFoundError(
            f"Minari dataset {dataset_id!r} is not available locally (looked in {get_dataset_path()}; set "
            f"MINARI_DATASETS_PATH or run `minari download {dataset_id}` on a machine with network) -- {e}"
        ) from e


def check_dataset_env(dataset: Any, dataset_id: str, expected: str) -> None:
    env_id = getattr(getattr(dataset, "env_spec", None), "id", None) or dataset.spec.env_spec.id
    base = env_id.split("/")[-1].split("-")[0]
    if base != expected:
        raise ValueError(
            f"Minari dataset {dataset_id!r} was recorded in {env_id}, not in {expected}-*: it does not "
            "match the suite/task asked for"
        )


def _kitchen_state(obs: dict, t: int) -> tuple[np.ndarray, np.ndarray]:
    vec = np.asarray(obs["observation"][t], dtype=np.float64)
    if vec.shape[0] != 59:
        raise ValueError(
            f"kitchen observation has {vec.shape[0]} entries, expected 59 (gymnasium-robotics layout)"
        )
    return np.concatenate([vec[:9], vec[18:39]]), np.concatenate([vec[9:18], vec[39:59]])


def _adroit_state(infos: dict, t: int, dataset_id: str) -> dict:
    state = infos.get("state") if isinstance(infos, dict) else None
    if not isinstance(state, dict) or "qpos" not in state:
        raise ValueError(
            f"Minari dataset {dataset_id!r} has no infos['state'] (qpos, qvel, target) to re-render its "
            "episodes from"
        )
    return {k: np.asarray(v[t]) for k, v in state.items()}


def record_minari(cfg: Any) -> Path:
    """Convert `cfg.minari_dataset` into a LeRobotDataset with `cfg.cameras` views (module docstring)."""
    import mujoco
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.utils.constants import HF_LEROBOT_HOME

    suite = cfg.suite
    if suite == "kitchen":
        env = suites.FrankaKitchenEnv(cfg.task, cfg.cameras[0], cfg.image_size, cfg.render)
        expected, proprio, description = SUITE_ENV["kitchen"], 9, env.task_description
    else:
        env = suites.AdroitEnv(cfg.task, cfg.cameras[0], cfg.image_size, cfg.render)
        expected, proprio, description = SUITE_ENV[cfg.task], env.proprio_dim, env.task_description
    dataset = load_minari(cfg.minari_dataset)
    check_dataset_env(dataset, cfg.minari_dataset, expected)
    env._ensure()
    sim = env._sim
    views = {
        cam: (suites.KITCHEN_VIEWS.get(cam, cam) if suite == "kitchen" else env.spec_.views[cam])
        for cam in cfg.cameras
    }
    from lerobot_tfd.envs.metaworld_sim import CameraRenderer

    env.close()
    renderer = CameraRenderer(
        sim, views, cfg.image_size, cfg.image_size, quality=cfg.render, model=sim.model, data=sim.data
    )
    keys = {
        cam: "observation.image" if len(cfg.cameras) == 1 else f"observation.images.{cam}"
        for cam in cfg.cameras
    }
    action_dim = int(np.prod(dataset.action_space.shape))
    features = {
        key: {
            "dtype": "video" if cfg.video else "image",
            "shape": (cfg.image_size, cfg.image_size, 3),
            "names": ["height", "width", "channels"],
        }
        for key in keys.values()
    }
    features |= {
        "observation.state": {"dtype": "float32", "shape": (proprio,), "names": None},
        "action": {"dtype": "float32", "shape": (action_dim,), "names": None},
    }
    root = Path(cfg.root).expanduser() if cfg.root else HF_LEROBOT_HOME / cfg.repo_id
    episodes = list(dataset.iterate_episodes())[: cfg.n_episodes]
    if not episodes:
        raise ValueError(f"Minari dataset {cfg.minari_dataset!r} has no episodes")
    fps = FPS["kitchen" if suite == "kitchen" else "adroit"]
    with atomic_dataset_dir(root, overwrite=cfg.overwrite) as tmp:
        out = LeRobotDataset.create(
            repo_id=cfg.repo_id,
            fps=fps,
            features=features,
            root=tmp,
            robot_type="franka" if suite == "kitchen" else "adroit_hand",
            use_videos=cfg.video,
            image_writer_threads=0 if cfg.video else 4,
        )
        mark_in_progress(tmp, "lerobot-tfd-record")
        for episode in tqdm(episodes, desc=f"{cfg.minari_dataset} -> {', '.join(cfg.cameras)}", unit="ep"):
            obs, actions = episode.observations, np.asarray(episode.actions, dtype=np.float32)
            for t in range(len(actions)):
                if suite == "kitchen":
                    qpos, qvel = _kitchen_state(obs, t)
                    # KitchenEnv keeps its MujocoEnv inside
                    getattr(sim, "robot_env", sim).set_state(qpos, qvel)
                    state = np.asarray(obs["observation"][t][:9], dtype=np.float32)
                else:
                    sim.set_env_state(_adroit_state(episode.infos, t, cfg.minari_dataset))
                    state = np.asarray(obs[t][:proprio], dtype=np.float32)
                mujoco.mj_forward(sim.model, sim.data)
                frame = {keys[cam]: renderer.render(cam) for cam in cfg.cameras}
                out.add_frame(
                    {**frame, "observation.state": state, "action": actions[t], "task": description}
                )
            out.save_episode()
        out.finalize()
        renderer.close()
        write_record(
            tmp,
            suite=suite,
            task=cfg.task,
            cameras=keys,
            minari_dataset=cfg.minari_dataset,
            episodes=len(episodes),
            image_size=cfg.image_size,
            render=cfg.render,
        )
    return root
