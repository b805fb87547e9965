"""Tiny Minari datasets in Minari's real on-disk format (written by `minari.create_dataset_from_buffers`), in
the layout of Minari's D4RL Kitchen and Adroit datasets (Adroit episodes carry `infos["state"]`, the env state
that `set_env_state` takes, as Minari's Adroit datasets do)."""

from __future__ import annotations

import os
from pathlib import Path

import gymnasium as gym
import numpy as np


def _stack(items: list):
    if isinstance(items[0], dict):
        return {k: _stack([it[k] for it in items]) for k in items[0]}
    return np.stack([np.asarray(it) for it in items])


def write_minari(
    root: Path, dataset_id: str, env_id: str, episodes: int = 2, steps: int = 6, **env_kwargs
) -> str:
    """Record `episodes` random-action episodes of `env_id` as Minari dataset `dataset_id` under `root`."""
    import gymnasium_robotics
    import minari
    from minari.data_collector import EpisodeBuffer

    os.environ["MINARI_DATASETS_PATH"] = str(root)
    gym.register_envs(gymnasium_robotics)
    env = gym.make(env_id, max_episode_steps=steps, **env_kwargs)
    adroit = env_id.startswith("AdroitHand")
    buffers = []
    for ep in range(episodes):
        obs, info = env.reset(seed=ep)
        observations, actions, rewards, terms, truncs = [obs], [], [], [], []
        infos = [{"state": env.unwrapped.get_env_state()} if adroit else {"step": 0}]
        for t in range(steps):
            action = env.action_space.sample()
            obs, reward, terminated, truncated, info = env.step(action)
            observations.append(obs)
            actions.append(action)
            rewards.append(reward)
            terms.append(terminated)
            truncs.append(truncated)
            infos.append({"state": env.unwrapped.get_env_state()} if adroit else {"step": t + 1})
            if terminated or truncated:
                break
        buffers.append(
            EpisodeBuffer(
                id=ep,
                seed=ep,
                observations=_stack(observations),
                actions=np.stack(actions),
                rewards=rewards,
                terminations=terms,
                truncations=truncs,
                infos=_stack(infos),
            )
        )
    minari.create_dataset_from_buffers(
        dataset_id, buffers, env=env, algorithm_name="random", description="lerobot_tfd test fixture"
    )
    assert dataset_id in minari.list_local_datasets()
    return dataset_id
