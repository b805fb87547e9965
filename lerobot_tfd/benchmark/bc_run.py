"""One BC run of the benchmark -- (encoder, task, view, training seed): the benchmark's policy (`tfd_bc`,
`tfd_act` or `tfd_diffusion`) trained with LeRobot's own pieces (`make_policy`, the policy's processors and
optimiser and schedule presets, `update_policy` on Accelerate), checkpointed before every evaluation, resumed
exactly from its checkpoint."""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import draccus
import numpy as np
import torch
from accelerate import Accelerator
from lerobot.configs.policies import PreTrainedConfig
from lerobot.datasets.factory import resolve_delta_timestamps
from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata
from lerobot.envs.factory import make_env_pre_post_processors
from lerobot.policies.factory import get_policy_class, make_policy, make_pre_post_processors
from lerobot.scripts.lerobot_train import update_policy
from lerobot.utils.logging_utils import AverageMeter, MetricsTracker

from lerobot_tfd.benchmark.config import OFFLINE_READOUT_POLICIES, Arm, BenchmarkConfig
from lerobot_tfd.benchmark.evaluation import finish_evaluation
from lerobot_tfd.benchmark.stages import demo_dataset, demo_root, embedded_dataset, fixed_weights
from lerobot_tfd.benchmark.state import CHECKPOINT, RUN_STATE_FILE, BCRunState, finished_run
from lerobot_tfd.encoders import available_backbones
from lerobot_tfd.integrity import read_json
from lerobot_tfd.policies.tfd_bc.offline_eval import episode_action_errors, mean_action
from lerobot_tfd.rundir import atomic_dir, clean_stale_in
from lerobot_tfd.training_state import STATE_FILE, load_training_state, save_training_state

logger = logging.getLogger("lerobot_tfd.benchmark")
PROGRESS_S = 60.0  # a training stretch logs its step, loss and speed at most this often


def train_tracker(batch_size: int, dataset: Any) -> MetricsTracker:
    """The `MetricsTracker` that LeRobot's `update_policy` fills (loss, grad norm, lr, update time)."""
    meters = {
        "loss": AverageMeter("loss"),
        "grad_norm": AverageMeter("grdn"),
        "lr": AverageMeter("lr"),
        "update_s": AverageMeter("updt_s"),
    }
    return MetricsTracker(batch_size, dataset.num_frames, dataset.num_episodes, meters)


@dataclass
class Trainee:
    """What one run trains: the policy, its optimizer, LeRobot's processors and its progress (`state`)."""

    policy: Any
    optimizer: Any
    pre: Any
    post: Any
    env_pre: Any
    env_post: Any
    state: BCRunState
    scheduler: Any = None


class InMemoryFrames:
    """Every frame of an image-free dataset (an embedded copy) held as tensors, read once through the
    dataset's own `__getitem__`: a batch is an index into them -- the same items, collated as the DataLoader
    collates them, without LeRobotDataset's per-row cost (~0.5 ms a frame here, which would bound BC over
    embeddings)."""

    def __init__(self, dataset: Any) -> None:
        items = [dataset[i] for i in range(len(dataset))]
        self.tensors = {
            k: torch.stack([it[k] for it in items]) for k, v in items[0].items() if torch.is_tensor(v)
        }
        self.lists = {k: [it[k] for it in items] for k, v in items[0].items() if not torch.is_tensor(v)}
        self.n = len(items)

    def batch(self, indices: list[int]) -> dict:
        idx = torch.as_tensor(indices)
        return {k: v[idx] for k, v in self.tensors.items()} | {
            k: [v[i] for i in indices] for k, v in self.lists.items()
        }


def run_one(
    cfg: BenchmarkConfig, arm: Arm, task: str, view: str, seed: int, envs: Any, env_cfg: Any, run_dir: Path
) -> BCRunState:
    """Train and evaluate one (encoder, task, view, seed); resumes from `run_dir` if it holds a checkpoint.
    torch's thread count (pinned by the cell) is recorded in the state."""
    clean_stale_in(run_dir)  # what killed writers left: a temporary state file, a checkpoint half swapped in
    finished = finished_run(run_dir)
    if finished is not None:
        return finished
    repo_id, root = demo_dataset(cfg, task, view)
    if cfg.trains_from_embeddings and fixed_weights(arm):
        repo_id, root = embedded_dataset(cfg, arm, repo_id, root)
    device = cfg.device or ("cuda" if torch.cuda.is_available() else "cpu")
    torch.manual_seed(seed)
    np.random.seed(seed)
    dataset = LeRobotDataset(repo_id, root=root, delta_timestamps=delta_timestamps(cfg, arm, repo_id, root))
    run = build_or_resume(cfg, arm, dataset, env_cfg, device, run_dir / CHECKPOINT)
    if run.state.step:
        logger.info("resuming %s %s %s seed %d at step %d", arm.label, task, view, seed, run.state.step)
    frames = None if dataset.meta.camera_keys else InMemoryFrames(dataset)
    name = f"{arm.label} | {task} {view} seed {seed}"
    train_and_evaluate(cfg, run, dataset, frames, envs, seed, run_dir, name)
    if cfg.heldout_demos and run.state.offline is None and cfg.policy.type in OFFLINE_READOUT_POLICIES:
        run.state.offline = heldout_action_errors(cfg, run.policy, run.pre, run.post, dataset, task, view)
        logger.info(
            "%s | held-out action MSE %.4g (mean action %.4g)",
            name,
            float(np.average(run.state.offline["policy_mse"], weights=run.state.offline["frames"])),
            float(np.average(run.state.offline["mean_action_mse"], weights=run.state.offline["frames"])),
        )
    policy_config = read_json(run_dir / CHECKPOINT / "config.json", "policy config")
    state = dataclasses.replace(
        run.state, done=True, policy_config=policy_config, threads=torch.get_num_threads()
    )
    state.write(run_dir / RUN_STATE_FILE)
    for stale in run_dir.glob("eval_step*.json"):  # episodes of an evaluation already in `evals`
        stale.unlink()
    return state


def heldout_action_errors(
    cfg: BenchmarkConfig, policy: Any, pre: Any, post: Any, dataset: Any, task: str, view: str
) -> dict:
    """A trained policy's per-episode action error (through its processors `pre` / `post`) on the held-out
    demonstrations of (task, view), beside the mean action of its own training demonstrations `dataset`
    (`offline_eval.episode_action_errors`)."""
    repo_id, root, _ = demo_root(cfg, task, view, heldout=True)
    held_out = LeRobotDataset(repo_id, root=root)
    return episode_action_errors(policy, pre, post, held_out, mean_action(dataset))


def new_policy_config(cfg: BenchmarkConfig, arm: Arm, device: str) -> PreTrainedConfig:
    """The config of a new run's policy (`cfg.policy.type`) over `arm`'s encoder: the policy's own defaults
    with `cfg.policy.options` (decoded by draccus, as the CLI would), `tfd_bc` at the benchmark's `lr`."""
    size = cfg.image_size if arm.encoder in available_backbones() else None
    extra = {"optimizer_lr": cfg.lr} if cfg.policy.type == "tfd_bc" else {}
    fields = {"encoder": arm.encoder, "encoder_weights": arm.weights, "encoder_image_size": size}
    fields |= {"device": device, "push_to_hub": False, **extra, **cfg.policy.options}
    return draccus.decode(PreTrainedConfig.get_choice_class(cfg.policy.type), fields)


def delta_timestamps(cfg: BenchmarkConfig, arm: Arm, repo_id: str, root: Path) -> dict[str, list]:
    """What each training sample holds of its neighbours: the current action for `tfd_bc` (R3M's protocol),
    else what the policy's config asks (ACT's action chunk; Diffusion's observation history and horizon)."""
    if cfg.policy.type == "tfd_bc":
        return {"action": [0.0]}
    meta = LeRobotDatasetMetadata(repo_id, root=root)
    return resolve_delta_timestamps(new_policy_config(cfg, arm, "cpu"), meta)


def build_or_resume(
    cfg: BenchmarkConfig, arm: Arm, dataset: Any, env_cfg: Any, device: str, ckpt: Path
) -> Trainee:
    """A fresh policy (`cfg.policy.type`) and optimizer, or those of the checkpoint `ckpt` (weights,
    optimizer, every RNG, the schedule and the run's state) when there is one."""
    if ckpt.exists():
        policy = get_policy_class(cfg.policy.type).from_pretrained(str(ckpt), config=None)
        # the run's own checkpoint is where it resumes from, not what it was made from: a resumed run saves
        # the config an uninterrupted one saves
        policy.config.pretrained_path = None
        policy.to(device)
    else:
        policy = make_policy(new_policy_config(cfg, arm, device), ds_meta=dataset.meta)
    pre, post = make_pre_post_processors(policy.config, dataset_stats=dataset.meta.stats)
    env_pre, env_post = make_env_pre_post_processors(env_cfg, policy.config)
    optimizer = policy.config.get_optimizer_preset().build(policy.get_optim_params())
    preset = policy.config.get_scheduler_preset()  # Diffusion's warm-up and cosine; none for tfd_bc, ACT
    scheduler = preset.build(optimizer, cfg.steps) if preset is not None else None
    state = BCRunState()
    if ckpt.exists():
        saved = load_training_state(ckpt, optimizer, scheduler, what="benchmark checkpoint")
        state = BCRunState.from_json(saved, ckpt / STATE_FILE)
    return Trainee(policy, optimizer, pre, post, env_pre, env_post, state, scheduler)


def train_and_evaluate(
    cfg: BenchmarkConfig,
    run: Trainee,
    dataset: Any,
    frames: InMemoryFrames | None,
    envs: Any,
    seed: int,
    run_dir: Path,
    name: str,
) -> None:
    """LeRobot's `update_policy` from `run.state.step` to `cfg.steps`; every `eval_every` steps (and at the
    last) a checkpoint in `run_dir`, then an evaluation, appended to `run.state.evals`.

    Resumes exactly: the batches of each stretch between two evaluations come from a generator seeded by
    (seed, step at its start), in an interrupted run as in one that was not; the evaluation runs on a fork
    of the RNGs; and an evaluation the interruption cut short is completed from its saved episodes."""
    if run.state.pending_eval:
        finish_evaluation(cfg, run, envs, run_dir, name)
    accelerator = Accelerator(cpu=str(run.policy.config.device) == "cpu")
    step = run.state.step
    while step < cfg.steps:
        t0 = time.perf_counter()
        tracker = train_tracker(cfg.batch_size, dataset)
        batches = _batches(cfg, dataset, frames, torch.Generator().manual_seed(seed * 1_000_003 + step))
        stop = min(cfg.steps, (step // cfg.eval_every + 1) * cfg.eval_every)
        said, said_step = t0, step
        while step < stop:
            batch = run.pre(next(batches))
            tracker, _ = update_policy(
                tracker,
                run.policy,
                batch,
                run.optimizer,
                10.0,
                accelerator=accelerator,
                lr_scheduler=run.scheduler,
            )
            step += 1
            now = time.perf_counter()
            if now - said >= PROGRESS_S and step < stop:  # a long stretch says how far it is
                rate = (step - said_step) / (now - said)
                loss = tracker.loss.avg
                logger.info("%s | step %d of %d: loss %.4g, %.2f steps/s", name, step, cfg.steps, loss, rate)
                said, said_step = now, step
        run.state.step = step
        run.state.train_s += time.perf_counter() - t0
        run.state.pending_eval = {"step": step, "train_loss": float(tracker.loss.avg)}
        save_checkpoint(run, run_dir / CHECKPOINT)
        finish_evaluation(cfg, run, envs, run_dir, name)


def _batches(
    cfg: BenchmarkConfig, dataset: Any, frames: InMemoryFrames | None, generator: torch.Generator
) -> Iterator[dict]:
    """Shuffled training batches without end (the order starts over when an epoch is used up): from the
    DataLoader, or -- for an image-free dataset -- from its frames in memory, in the order the DataLoader's
    sampler draws with the same generator."""
    if frames is not None:
        sampler = torch.utils.data.BatchSampler(
            torch.utils.data.RandomSampler(range(frames.n), generator=generator),
            cfg.batch_size,
            drop_last=True,
        )

        def epoch() -> Iterator[dict]:
            # a DataLoader iterator draws its workers' base seed from the generator before the sampler's
            # permutation; drawn here too, so both paths see the same order epoch after epoch
            torch.empty((), dtype=torch.int64).random_(generator=generator)
            return (frames.batch(indices) for indices in sampler)

        source: Any = epoch()
        restart = epoch
    else:
        loader = torch.utils.data.DataLoader(
            dataset,
            batch_size=cfg.batch_size,
            shuffle=True,
            drop_last=True,
            num_workers=cfg.num_workers,
            generator=generator,
            persistent_workers=cfg.num_workers > 0,
        )
        source, restart = iter(loader), lambda: iter(loader)
    while True:
        empty = True
        for batch in source:
            empty = False
            yield batch
        if empty:
            raise ValueError(
                f"no training batch: {len(dataset)} frames make no full batch of {cfg.batch_size}; "
                "lower --batch_size or record more demos"
            )
        source = restart()


def save_checkpoint(run: Trainee, ckpt: Path) -> None:
    """Weights, optimizer, every RNG and the run's state in `ckpt`, replaced as a whole (`atomic_dir`)."""
    with atomic_dir(ckpt, what="benchmark checkpoint") as tmp:
        run.policy.save_pretrained(tmp)
        save_training_state(tmp, run.optimizer, run.state.to_json(), run.scheduler)
