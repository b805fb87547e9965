"""Offline check of a trained `tfd_bc` policy: action error on held-out demonstration frames.

Loads the policy and its processors exactly as `lerobot-eval` does, runs it on the frames of the given
episodes, and compares the unnormalised actions with the demonstrated ones. The baseline is the constant
prediction of the mean action of the training episodes -- what a policy that learned nothing from its
inputs would score.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from lerobot.configs.policies import PreTrainedConfig
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.policies.factory import make_pre_post_processors

from lerobot_tfd.policies.tfd_bc.modeling_tfd_bc import TFDBCPolicy


@dataclass
class OfflineActionError:
    policy_mse: float
    mean_action_mse: float
    frames: int
    episodes: list[int]

    def as_dict(self) -> dict:
        return asdict(self)


def load_policy_and_processors(path: str | Path, device: str = "cpu") -> tuple:
    """(policy, preprocessor, postprocessor) of a saved `tfd_bc` checkpoint, as `lerobot-eval` builds
    them."""
    cfg = PreTrainedConfig.from_pretrained(str(path))
    cfg.device = device
    cfg.pretrained_path = str(path)
    policy = TFDBCPolicy.from_pretrained(str(path), config=cfg)
    pre, post = make_pre_post_processors(
        cfg, pretrained_path=str(path), preprocessor_overrides={"device_processor": {"device": device}}
    )
    return policy, pre, post


@torch.no_grad()
def episode_action_errors(
    policy: TFDBCPolicy, pre: Any, post: Any, held_out: Any, mean_action: torch.Tensor, batch_size: int = 64
) -> dict[str, list]:
    """Per episode of the LeRobotDataset `held_out`: the mean squared error of the policy's first predicted
    action against the demonstrated one, and of the constant `mean_action` (both in the dataset's action
    units), with the episode's frame count -- {"episodes", "policy_mse", "mean_action_mse", "frames"}."""
    was_training = policy.training
    policy.eval()
    loader = torch.utils.data.DataLoader(held_out, batch_size=batch_size, shuffle=False, num_workers=0)
    sums: dict[int, list[float]] = {}
    for batch in loader:
        target = batch["action"].float().reshape(len(batch["action"]), -1)
        obs = {k: v for k, v in batch.items() if k.startswith("observation.")}
        pred = post(policy.predict_action_chunk(pre(obs))[:, 0]).float().cpu().reshape(target.shape)
        for ep, p_err, m_err in zip(
            batch["episode_index"].tolist(),
            ((pred - target) ** 2).mean(dim=1).tolist(),
            ((mean_action.reshape(1, -1) - target) ** 2).mean(dim=1).tolist(),
            strict=True,
        ):
            entry = sums.setdefault(int(ep), [0.0, 0.0, 0])
            entry[0] += p_err
            entry[1] += m_err
            entry[2] += 1
    policy.train(was_training)
    episodes = sorted(sums)
    return {
        "episodes": episodes,
        "policy_mse": [sums[e][0] / sums[e][2] for e in episodes],
        "mean_action_mse": [sums[e][1] / sums[e][2] for e in episodes],
        "frames": [sums[e][2] for e in episodes],
    }


@torch.no_grad()
def offline_action_error(
    policy_path: str | Path,
    dataset_root: str | Path,
    repo_id: str,
    eval_episodes: list[int],
    train_episodes: list[int],
    batch_size: int = 64,
) -> OfflineActionError:
    """MSE of the policy's first predicted action vs. the demonstrations on `eval_episodes`, and of the
    train-episode mean action on the same frames (both in the dataset's action units)."""
    policy, pre, post = load_policy_and_processors(policy_path)
    held_out = LeRobotDataset(repo_id, root=dataset_root, episodes=eval_episodes)
    train = LeRobotDataset(repo_id, root=dataset_root, episodes=train_episodes)
    errors = episode_action_errors(policy, pre, post, held_out, mean_action(train), batch_size)
    frames = errors["frames"]
    return OfflineActionError(
        float(np.average(errors["policy_mse"], weights=frames)),
        float(np.average(errors["mean_action_mse"], weights=frames)),
        held_out.num_frames,
        list(eval_episodes),
    )


def mean_action(dataset: LeRobotDataset) -> torch.Tensor:
    """The mean action over every frame of `dataset` (what a policy that ignores its inputs would predict)."""
    actions = dataset.hf_dataset.select_columns(["action"]).with_format("numpy")[:]["action"]
    return torch.as_tensor(np.asarray(actions, dtype=np.float32)).reshape(len(actions), -1).mean(dim=0)
