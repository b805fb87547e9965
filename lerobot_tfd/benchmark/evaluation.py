"""The benchmark's evaluations: LeRobot's eval loop (`eval_policy_all`) on the package's env plugins, on the
env seeds `eval_seed`, `eval_seed + 1`, ... -- the same start states for every policy -- saved a chunk of
episodes at a time so that an interrupted evaluation continues where it stopped."""

from __future__ import annotations

import logging
import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from lerobot.envs.factory import make_env, make_env_config
from lerobot.scripts.lerobot_eval import eval_policy_all

from lerobot_tfd.benchmark.config import SUITE_DEFAULTS, BenchmarkConfig
from lerobot_tfd.benchmark.state import CHECKPOINT
from lerobot_tfd.comparison import lerobot_eval_outcomes
from lerobot_tfd.integrity import read_json
from lerobot_tfd.rundir import atomic_write_json
from lerobot_tfd.training_state import forked_rng, update_training_state

logger = logging.getLogger("lerobot_tfd.benchmark")


def make_eval_envs(cfg: BenchmarkConfig, task: str, view: str) -> tuple[Any, Any]:
    """(env config, LeRobot's `{suite: {task_id: vector env}}`) of (task, view) at the benchmark's size."""
    extra = {"episode_length": cfg.episode_length} if cfg.episode_length is not None else {}
    env_cfg = make_env_config(
        SUITE_DEFAULTS[cfg.suite]["env_type"],
        task=task,
        camera=view,
        image_size=cfg.image_size,
        render_quality=cfg.render,
        **extra,
    )
    return env_cfg, make_env(env_cfg, n_envs=cfg.eval.batch_size, use_async_envs=cfg.eval.async_envs)


def _eval_chunk(chunk: int, batch_size: int) -> int:
    """Episodes evaluated (and saved) at a time: `chunk`, rounded up to whole batches of envs."""
    return batch_size * max(1, math.ceil(chunk / batch_size))


def finish_evaluation(cfg: BenchmarkConfig, run: Any, envs: Any, run_dir: Path, name: str) -> None:
    """Run (or complete) the evaluation `run.state.pending_eval` names on the env seeds `eval_seed`,
    `eval_seed + 1`, ... -- the same start states for every policy of the benchmark -- saving its per-episode
    outcomes after every chunk (`eval_step<N>.json`), so an interrupted evaluation continues where it stopped;
    then the evaluation goes into the run's state, in its checkpoint."""
    pending = run.state.pending_eval
    step = pending["step"]
    n = cfg.eval.episodes_at(step, cfg.steps)
    path = run_dir / f"eval_step{step}.json"
    if path.exists():
        done = read_json(path, "evaluation's saved episodes")
    else:
        done = {"seeds": [], "successes": [], "eval_s": 0.0}
    expected = list(range(cfg.eval_seed, cfg.eval_seed + len(done["seeds"])))
    if done["seeds"] != expected or len(done["successes"]) != len(done["seeds"]) or len(done["seeds"]) > n:
        raise ValueError(
            f"{path}: the saved episodes of this evaluation are not env seeds {cfg.eval_seed}.. in order "
            f"(found {done['seeds'][:5]}... for {n} episodes); remove the file to evaluate step {step} again"
        )
    chunk = _eval_chunk(cfg.eval.chunk, cfg.eval.batch_size)
    while len(done["seeds"]) < n:
        start, count = cfg.eval_seed + len(done["seeds"]), min(chunk, n - len(done["seeds"]))
        logger.info("%s | step %d: evaluating env seeds %d..%d", name, step, start, start + count - 1)
        t = time.perf_counter()
        seeds, successes = episode_outcomes(evaluate(cfg, run, envs, count, start), start, count)
        done["seeds"] += seeds
        done["successes"] += successes
        done["eval_s"] += time.perf_counter() - t
        atomic_write_json(path, done)
    success = 100.0 * float(np.mean(done["successes"]))
    evaluation = {
        "step": step,
        "success": success,
        "train_loss": pending["train_loss"],
        "eval_s": round(done["eval_s"], 2),
        "n_episodes": n,
        "seeds": done["seeds"],
        "successes": done["successes"],
    }
    run.state.evals.append(evaluation)
    run.state.pending_eval = None
    update_training_state(run_dir / CHECKPOINT, run.state.to_json())
    path.unlink()
    logger.info("%s | step %d: success %.1f %% (%d episodes)", name, step, success, n)


def episode_outcomes(info: dict, start_seed: int, n: int) -> tuple[list[int], list[bool]]:
    """(env seeds, successes) of the `n` episodes of one `eval_policy_all` result on one task, seeded
    `start_seed`, `start_seed + 1`, ... (`comparison.lerobot_eval_outcomes` checks the seeds LeRobot 0.7
    reports); fewer or more episodes than asked for is an error, never a silently unpaired evaluation."""
    (_task,) = info["per_task"]
    outcomes = lerobot_eval_outcomes(info, start_seed)
    seeds = list(range(start_seed, start_seed + n))
    if list(outcomes) != seeds:
        raise RuntimeError(
            f"LeRobot's eval loop returned {len(outcomes)} episodes, expected {n} on env seeds "
            f"{start_seed}..{start_seed + n - 1}"
        )
    return seeds, [outcomes[s] for s in seeds]


def evaluate(cfg: BenchmarkConfig, run: Any, envs: Any, n_episodes: int, start_seed: int) -> dict:
    """`n_episodes` of `run.policy` in LeRobot's eval loop from env seed `start_seed` (then back to training),
    on a fork of every RNG: evaluating does not change what training draws next."""
    run.policy.eval()
    try:
        with torch.no_grad(), forked_rng():
            return eval_policy_all(
                envs,
                run.policy,
                run.env_pre,
                run.env_post,
                run.pre,
                run.post,
                n_episodes,
                start_seed=start_seed,
            )
    finally:
        run.policy.train()
