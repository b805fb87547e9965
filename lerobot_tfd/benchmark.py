"""`lerobot-tfd-benchmark`: the R3M protocol behind the paper's tables, run end to end and reported honestly.

    lerobot-tfd-benchmark --encoders='["r3m-resnet18", "outputs/tfd_r3m18"]' --suite=metaworld \\
        --tasks='["drawer-open-v3"]' --views='["left"]' --seeds='[0, 1, 2]' --output_dir=outputs/bench

For every encoder x task x view x seed: demonstrations for (task, view) -- recorded from MetaWorld's experts
(`lerobot-tfd-record`) or re-rendered from the Minari datasets named in `--minari_datasets` -- then `tfd_bc`
trained with LeRobot's own pieces (`make_policy`, the policy's processors, LeRobot's `update_policy` training
step on Accelerate) and evaluated every `eval_every` steps with LeRobot's eval loop (`eval_policy_all`) on the
package's env plugins, on held-out seeds.

Each run keeps its state in a typed `BCRunState`: in its checkpoint (`checkpoint/training_state.json`, beside
the weights, optimizer and RNG states it goes with) while it trains, and once finished as the run's own
`state.json`, which resume and `--table_only` read; every such file is written whole or not at all.

Reported (`results.md`, `results.json`, `curves_<suite>.png`): per task and suite average, both
* **max over evaluations** -- R3M's and the paper's number (it picks the best evaluation, which flatters),
* **mean of the last 3 evaluations (all of them when a run has fewer), +- 95 % CI over seeds** (Student's t),
  and
* **the paired difference against the first encoder** at the final evaluation: every policy is evaluated on
  the same start states (env seeds `eval_seed`, `eval_seed + 1`, ...), so episodes pair up; a paired
  bootstrap over episodes (one training seed) or a hierarchical bootstrap over seeds then episodes (several)
  gives its 95 % interval, the exact McNemar test its p-value, and the measured variances the seeds x episodes
  that would resolve a 3-point difference. Per-episode outcomes are in `results.json`.
Defaults are the full protocol (20k steps, eval every 1000 on 50 episodes, 25 / 50 / 100 demos for MetaWorld /
Kitchen / Adroit); the budget flags shrink it for small machines (`--eval.final_n_episodes` makes the last
evaluation the large one). Resumable, exactly: each run checkpoints before every evaluation and saves the
evaluation's episodes as they finish, and a restarted benchmark (`--resume=true`) skips finished runs,
completes a cut-short evaluation with the episodes it lacks and continues training with the batches it would
have drawn.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import logging
import math
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from accelerate import Accelerator
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.envs.factory import make_env, make_env_config, make_env_pre_post_processors
from lerobot.policies.factory import make_policy
from lerobot.scripts.lerobot_eval import eval_policy_all
from lerobot.scripts.lerobot_train import update_policy
from lerobot.utils.logging_utils import AverageMeter, MetricsTracker
from matplotlib.figure import Figure
from scipy import stats

from lerobot_tfd.cli import run_cli
from lerobot_tfd.comparison import (
    SEED_COUNTS,
    check_comparable,
    compare,
    fewest_seeds,
    lerobot_eval_outcomes,
    pair_by_seed,
    sample_size,
    variance_components,
)
from lerobot_tfd.datasets.embed import EmbedConfig, embed_dataset
from lerobot_tfd.datasets.metaworld_record import RecordConfig, record_metaworld
from lerobot_tfd.datasets.minari_record import record_minari
from lerobot_tfd.datasets.writing import check_complete
from lerobot_tfd.encoders import available_backbones, has_installed_weights, load_encoder
from lerobot_tfd.encoders.tfd_encoder import RANDOM_WEIGHTS
from lerobot_tfd.envs import metaworld_sim as mw
from lerobot_tfd.envs import suites
from lerobot_tfd.integrity import IntegrityError, read_json
from lerobot_tfd.policies.tfd_bc import TFDBCConfig, TFDBCPolicy, make_tfd_bc_pre_post_processors
from lerobot_tfd.rundir import (
    atomic_dir,
    atomic_file,
    atomic_write_json,
    atomic_write_text,
    check_same_settings,
    clean_stale_in,
)
from lerobot_tfd.training_state import (
    STATE_FILE,
    forked_rng,
    load_training_state,
    save_training_state,
    update_training_state,
)

logger = logging.getLogger("lerobot_tfd.benchmark")

SUITE_DEFAULTS = {
    "metaworld": {
        "tasks": ["assembly-v3", "bin-picking-v3", "button-press-topdown-v3", "drawer-open-v3", "hammer-v3"],
        "views": ["left", "right", "top"],
        "demos": 25,
        "env_type": "tfd_metaworld",
    },
    "kitchen": {
        "tasks": ["sdoor_open", "ldoor_open", "light_on", "micro_open", "knob1_on"],
        "views": ["left", "right"],
        "demos": 50,
        "env_type": "franka_kitchen",
    },
    "adroit": {
        "tasks": ["pen", "relocate"],
        "views": ["view_1", "top", "view_4"],
        "demos": 100,
        "env_type": "adroit",
    },
}


@dataclass
class EvalBudget:
    """Args: n_episodes per evaluation (R3M: 50); final_n_episodes at the last one (default: n_episodes) --
    the paired comparison reads it, so make it the larger; batch_size parallel envs (one batched encoder call
    per step); async_envs: step the envs in worker processes."""

    n_episodes: int = 50
    final_n_episodes: int | None = None
    batch_size: int = 1
    async_envs: bool = False

    def __post_init__(self) -> None:
        if self.n_episodes < 1 or (self.final_n_episodes is not None and self.final_n_episodes < 1):
            raise ValueError(
                f"episodes per evaluation must be >= 1, got {self.n_episodes=}, {self.final_n_episodes=}"
            )
        if self.batch_size < 1:
            raise ValueError(f"`eval.batch_size` must be >= 1, got {self.batch_size}")

    def episodes_at(self, step: int, last: int) -> int:
        return (self.final_n_episodes or self.n_episodes) if step == last else self.n_episodes


@dataclass
class BenchmarkConfig:
    """`lerobot-tfd-benchmark` options.

    Args:
        encoders: encoders to compare (backbone names, TFDEncoder directories, lerobot-tfd-train outputs, Hub
            ids).
        labels: display names of the encoders (default: derived from them).
        encoder_weights: encoder name or label -> the weights of a backbone named in `encoders`: an original
            R3M / MVP / EgoVLP checkpoint file, or `random` (a randomly initialised backbone, on purpose; it
            then trains from the images). A backbone with no weights installed must have an entry.
        suite: metaworld, kitchen or adroit.
        tasks, views: subsets (default: the paper's tasks and views of the suite).
        seeds: training seeds; the error bars are over them.
        steps, eval_every, eval: the protocol (20000, 1000, 50 episodes).
        demos: demonstrations per task and view (default 25 / 50 / 100 as R3M).
        batch_size, lr: BC optimisation (R3M: 32, Adam 1e-3 -- tfd_bc's preset).
        image_size: camera side of demos and evaluation; encoders named by backbone run at this size too.
        render: `fast` (no shadows) for demos and evaluation alike.
        minari_datasets: kitchen / adroit only -- task -> local Minari dataset id for the demonstrations.
        data_dir: where demonstration datasets are kept (shared between runs and benchmarks).
        output_dir: results, curves and per-run checkpoints.
        eval_seed: first environment seed of the evaluations (demos use seeds from 0).
        resume: continue the benchmark in `output_dir`.
        device: `cpu`, `cuda`, or null for auto.
        embed: precompute each encoder's embeddings of the demonstrations once (`lerobot-tfd-embed`, kept in
            `data_dir`) and train every seed from them -- BC over a frozen encoder at the speed of its MLP;
            false trains from the images (tfd_bc's embedding cache then fills on the first epoch of every
            run). A `random` backbone (another network for every seed) always trains from the images.
        episode_length: metaworld only -- shorter evaluation episodes than the protocol's 500 steps (quick
            looks and tests; null keeps the protocol).
        table_only: train and evaluate nothing: write the table (`results_so_far.md` / `.json`) from the runs
            of `output_dir` finished so far -- a long benchmark read while it runs. Paired differences use
            only (task, view, training seed) groups that every encoder has finished.
    """

    encoders: list[str] = field(default_factory=lambda: ["imagenet-efficientnet-lite0"])
    labels: list[str] | None = None
    suite: str = "metaworld"
    tasks: list[str] | None = None
    views: list[str] | None = None
    seeds: list[int] = field(default_factory=lambda: [0, 1, 2])
    steps: int = 20000
    eval_every: int = 1000
    eval: EvalBudget = field(default_factory=EvalBudget)
    demos: int | None = None
    batch_size: int = 32
    lr: float = 1e-3
    image_size: int = 224
    render: str = "fast"
    encoder_weights: dict[str, str] = field(default_factory=dict)
    minari_datasets: dict[str, str] = field(default_factory=dict)
    data_dir: str = "data/benchmark_demos"
    output_dir: str = "outputs/benchmark"
    eval_seed: int = 100_000
    resume: bool = False
    device: str | None = None
    num_workers: int = 2
    embed: bool = True
    episode_length: int | None = None
    table_only: bool = False

    def __post_init__(self) -> None:
        if self.suite not in SUITE_DEFAULTS:
            raise ValueError(f"`suite` must be one of {list(SUITE_DEFAULTS)}, got {self.suite!r}")
        defaults = SUITE_DEFAULTS[self.suite]
        self.tasks = list(self.tasks or defaults["tasks"])
        self.views = list(self.views or defaults["views"])
        self.demos = int(self.demos or defaults["demos"])
        if not self.encoders or not self.seeds:
            raise ValueError("`encoders` and `seeds` must not be empty")
        if self.labels is not None and len(self.labels) != len(self.encoders):
            raise ValueError(f"{len(self.labels)} `labels` for {len(self.encoders)} `encoders`")
        if self.labels is None:
            self.labels = [Path(e).name if Path(e).exists() else e for e in self.encoders]
        if len(set(self.labels)) != len(self.labels):
            raise ValueError(f"encoder labels must be distinct, got {self.labels}; pass --labels")
        if self.episode_length is not None and self.suite != "metaworld":
            raise ValueError(f"`episode_length` is for the metaworld suite only, not {self.suite!r}")
        if self.eval_every < 1 or self.steps < self.eval_every:
            raise ValueError(f"need 1 <= eval_every <= steps, got {self.eval_every=}, {self.steps=}")
        self._check_names()
        self._check_weights()

    def _check_names(self) -> None:
        for task in self.tasks:
            for view in self.views:
                suites.check(self.suite, task, view)
            if self.suite != "metaworld" and task not in self.minari_datasets:
                raise ValueError(
                    f"no demonstrations for {self.suite} task {task!r}: pass "
                    f'--minari_datasets=\'{{"{task}": "<local Minari dataset id>"}}\''
                )

    def _check_weights(self) -> None:
        names = {*self.encoders, *self.labels}
        for key, weights in self.encoder_weights.items():
            if key not in names:
                raise ValueError(
                    f"`encoder_weights` names {key!r}, which is none of the `encoders` {self.encoders} or "
                    f"`labels` {self.labels}"
                )
            if weights != RANDOM_WEIGHTS and not Path(weights).expanduser().is_file():
                raise ValueError(
                    f"`encoder_weights` of {key!r}: {weights} is no file; name an original checkpoint (e.g. "
                    f"R3M's model.pt) or {RANDOM_WEIGHTS!r}"
                )
        backbones = available_backbones()
        for arm in self.arms():
            if arm.weights is not None and arm.encoder not in backbones:
                raise ValueError(
                    f"`encoder_weights` of {arm.label!r} imports weights into a backbone, but "
                    f"{arm.encoder!r} is no backbone name ({', '.join(backbones)})"
                )
            if arm.weights is None and arm.encoder in backbones and not has_installed_weights(arm.encoder):
                raise ValueError(
                    f"encoder {arm.encoder!r} has no pretrained weights installed: it would be a randomly "
                    f'initialised network. Pass --encoder_weights=\'{{"{arm.label}": "<its original '
                    f'checkpoint>"}}\', or --encoder_weights=\'{{"{arm.label}": "{RANDOM_WEIGHTS}"}}\' if a '
                    "random encoder is what you want"
                )

    def arms(self) -> list[Arm]:
        """The encoders compared, in order, each with its label and weights (an entry of `encoder_weights`
        under its label, else under its name)."""
        return [
            Arm(encoder, label, self.encoder_weights.get(label, self.encoder_weights.get(encoder)))
            for encoder, label in zip(self.encoders, self.labels, strict=True)
        ]


@dataclass(frozen=True)
class Arm:
    """One encoder of the comparison: what it is (`encoder`: a backbone name, a saved encoder, a Hub id), its
    name in the tables and run directories (`label`) and the weights imported into a backbone (`weights`: an
    original checkpoint, `random`, or None for a pretrained backbone or a saved encoder)."""

    encoder: str
    label: str
    weights: str | None = None


# ---------------------------------------------------------------------------------------------- demos
def demo_dataset(cfg: BenchmarkConfig, task: str, view: str) -> tuple[str, Path]:
    """(repo_id, root) of the demonstrations of (task, view), recorded or converted on first use."""
    name = f"{cfg.suite}_{task}_{view}_{cfg.image_size}px_{cfg.demos}demos_{cfg.render}"
    hold = 0
    if cfg.suite == "metaworld":
        # R3M's demonstrations are whole 500-step episodes: the expert goes on (holding the goal) after
        # success, which the final-step success of the evaluation needs; a shortened evaluation holds that
        # long
        hold = cfg.episode_length or mw.MAX_EPISODE_STEPS
        name += f"_hold{hold}"
    root = Path(cfg.data_dir).expanduser() / name
    repo_id = f"local/{name}"
    if root.exists():
        check_complete(root)
        return repo_id, root
    if cfg.suite == "metaworld":
        record_metaworld(
            RecordConfig(
                repo_id=repo_id,
                root=str(root),
                task=task,
                n_episodes=cfg.demos,
                cameras=[suites.metaworld_camera(view)],
                image_size=cfg.image_size,
                render=cfg.render,
                steps_after_success=hold,
            )
        )
    else:
        record_minari(
            RecordConfig(
                repo_id=repo_id,
                root=str(root),
                suite=cfg.suite,
                task=task,
                n_episodes=cfg.demos,
                cameras=[view],
                image_size=cfg.image_size,
                render=cfg.render,
                minari_dataset=cfg.minari_datasets[task],
            )
        )
    return repo_id, root


def embedded_dataset(cfg: BenchmarkConfig, arm: Arm, repo_id: str, root: Path) -> tuple[str, Path]:
    """(repo_id, root) of the demonstrations with `arm`'s embeddings (`lerobot-tfd-embed`), written once per
    (encoder identity, dataset) into `data_dir` and shared by every seed and benchmark."""
    size = cfg.image_size if arm.encoder in available_backbones() else None
    name = f"{root.name}_emb_{_identity_digest(arm.encoder, arm.weights, size)}"
    out = Path(cfg.data_dir).expanduser() / name
    if out.exists():
        return f"local/{name}", check_complete(out)
    embed = EmbedConfig(
        repo_id=repo_id,
        root=str(root),
        encoder=arm.encoder,
        encoder_weights=arm.weights,
        encoder_image_size=size,
        out_root=str(out),
        out_repo_id=f"local/{name}",
        num_workers=cfg.num_workers,
        device=cfg.device,
    )
    embed_dataset(embed)
    return f"local/{name}", out


def _fixed_weights(arm: Arm) -> bool:
    """Whether `arm` has fixed weights (a saved encoder, a Hub id, a pretrained backbone, an imported
    checkpoint): a `random` backbone is another network for every seed, so it trains from the images instead
    of shared embeddings."""
    return not (arm.encoder in available_backbones() and arm.weights == RANDOM_WEIGHTS)


@functools.cache
def _identity_digest(encoder: str, weights: str | None, size: int | None) -> str:
    """12 hex digits naming an encoder's identity (backbone, size, preprocessing, weights)."""
    identity = load_encoder(encoder, weights=weights, image_size=size).identity()
    return hashlib.sha256(json.dumps(identity, sort_keys=True).encode()).hexdigest()[:12]


def make_eval_envs(cfg: BenchmarkConfig, task: str, view: str) -> tuple[Any, Any]:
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


# ---------------------------------------------------------------------------------------------- run state
RUN_STATE_FILE = "state.json"  # the finished run's state, in its run directory
CHECKPOINT = "checkpoint"  # the run's checkpoint folder; its state is `training_state.STATE_FILE`


@dataclass
class BCRunState:
    """Where one BC run (encoder, task, view, training seed) is -- one type, saved in two roles:

    * in the run's checkpoint as `training_state.json`, beside the weights, optimizer and RNG states it goes
      with (the folder is swapped in whole, so they always agree): where training and evaluation resume;
    * once the run has finished, as the run's own `state.json` (`done` true), which a resumed benchmark and
      `--table_only` read.

    Both are written whole or not at all. A `state.json` that is not JSON (a copy cut short) is rebuilt from
    the checkpoint; a file that is JSON but no run state is refused, naming it.

    Args:
        step: BC steps done.
        evals: the finished evaluations in order: step, success (%), train_loss, eval_s, n_episodes, and the
            per-episode env `seeds` and `successes`.
        pending_eval: the evaluation due at `step` (`step`, `train_loss`) until it has finished; its episodes
            so far are in `eval_step<step>.json`.
        train_s: seconds spent training (evaluations not counted).
        done: every step trained and every evaluation finished.
        policy_config: the trained policy's `config.json` (the paired comparison checks that runs compare).
    """

    step: int = 0
    evals: list[dict] = field(default_factory=list)
    pending_eval: dict | None = None
    train_s: float = 0.0
    done: bool = False
    policy_config: dict | None = None

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_json(cls, data: dict[str, Any], source: Path) -> BCRunState:
        """The state in `data` (read from `source`); an `IntegrityError` naming `source` for anything else."""
        unknown = sorted(set(data) - {f.name for f in dataclasses.fields(cls)})
        if unknown:
            raise IntegrityError(f"{source}: not the state of a benchmark run (unknown keys {unknown})")
        state = cls(**data)
        if not isinstance(state.step, int) or not isinstance(state.evals, list):
            raise IntegrityError(
                f"{source}: not the state of a benchmark run (step {state.step!r}, evals of type "
                f"{type(state.evals).__name__})"
            )
        return state

    @classmethod
    def read(cls, path: Path) -> BCRunState:
        return cls.from_json(read_json(path, "benchmark run state"), path)

    def write(self, path: Path) -> None:
        atomic_write_json(path, self.to_json())


def finished_run(run_dir: Path) -> BCRunState | None:
    """The state of the finished run in `run_dir`, or None while it has not finished.

    A `state.json` that is not JSON is what a copy cut short leaves (this package writes it atomically): with
    the run's checkpoint present it is removed -- the run is finished again from the checkpoint, with no step
    trained and no episode evaluated twice -- and without one it is refused, naming it."""
    path = run_dir / RUN_STATE_FILE
    if not path.exists():
        return None
    try:
        data = read_json(path, "benchmark run state")
    except IntegrityError as e:
        if not (run_dir / CHECKPOINT / STATE_FILE).is_file():
            raise IntegrityError(
                f"{e}; the run has no checkpoint to rebuild it from: remove {run_dir} to run it again"
            ) from e
        logger.warning("%s; the run is finished again from its checkpoint", e)
        path.unlink()
        return None
    state = BCRunState.from_json(data, path)
    return state if state.done else None


# ---------------------------------------------------------------------------------------------- one run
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
    """Train and evaluate one (encoder, task, view, seed); resumes from `run_dir` if it holds a checkpoint."""
    clean_stale_in(run_dir)  # what killed writers left: a temporary state file, a checkpoint half swapped in
    finished = finished_run(run_dir)
    if finished is not None:
        return finished
    repo_id, root = demo_dataset(cfg, task, view)
    if cfg.embed and _fixed_weights(arm):
        repo_id, root = embedded_dataset(cfg, arm, repo_id, root)
    device = cfg.device or ("cuda" if torch.cuda.is_available() else "cpu")
    torch.manual_seed(seed)
    np.random.seed(seed)
    dataset = LeRobotDataset(repo_id, root=root, delta_timestamps={"action": [0.0]})
    run = build_or_resume(cfg, arm, dataset, env_cfg, device, run_dir / CHECKPOINT)
    if run.state.step:
        logger.info("resuming %s %s %s seed %d at step %d", arm.label, task, view, seed, run.state.step)
    frames = None if dataset.meta.camera_keys else InMemoryFrames(dataset)
    name = f"{arm.label} | {task} {view} seed {seed}"
    train_and_evaluate(cfg, run, dataset, frames, envs, seed, run_dir, name)
    policy_config = read_json(run_dir / CHECKPOINT / "config.json", "policy config")
    state = dataclasses.replace(run.state, done=True, policy_config=policy_config)
    state.write(run_dir / RUN_STATE_FILE)
    for stale in run_dir.glob("eval_step*.json"):  # episodes of an evaluation already in `evals`
        stale.unlink()
    return state


def build_or_resume(
    cfg: BenchmarkConfig, arm: Arm, dataset: Any, env_cfg: Any, device: str, ckpt: Path
) -> Trainee:
    """A fresh `tfd_bc` policy and optimizer, or those of the checkpoint `ckpt` (weights, optimizer, every RNG
    and the run's state) when there is one."""
    if ckpt.exists():
        policy = TFDBCPolicy.from_pretrained(str(ckpt), config=None)
        policy.to(device)
    else:
        size = cfg.image_size if arm.encoder in available_backbones() else None
        policy_cfg = TFDBCConfig(
            encoder=arm.encoder,
            encoder_weights=arm.weights,
            encoder_image_size=size,
            device=device,
            push_to_hub=False,
            optimizer_lr=cfg.lr,
        )
        policy = make_policy(policy_cfg, ds_meta=dataset.meta)
    pre, post = make_tfd_bc_pre_post_processors(policy.config, dataset.meta.stats)
    env_pre, env_post = make_env_pre_post_processors(env_cfg, policy.config)
    optimizer = policy.config.get_optimizer_preset().build(policy.get_optim_params())
    state = BCRunState()
    if ckpt.exists():
        saved = load_training_state(ckpt, optimizer, what="benchmark checkpoint")
        state = BCRunState.from_json(saved, ckpt / STATE_FILE)
    return Trainee(policy, optimizer, pre, post, env_pre, env_post, state)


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
        while step < stop:
            batch = run.pre(next(batches))
            tracker, _ = update_policy(
                tracker, run.policy, batch, run.optimizer, 10.0, accelerator=accelerator
            )
            step += 1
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


EVAL_CHUNK = 10  # episodes evaluated (and saved) at a time, rounded up to whole batches of envs


def _eval_chunk(batch_size: int) -> int:
    return batch_size * max(1, math.ceil(EVAL_CHUNK / batch_size))


def finish_evaluation(cfg: BenchmarkConfig, run: Trainee, envs: Any, run_dir: Path, name: str) -> None:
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
    chunk = _eval_chunk(cfg.eval.batch_size)
    while len(done["seeds"]) < n:
        start, count = cfg.eval_seed + len(done["seeds"]), min(chunk, n - len(done["seeds"]))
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


def evaluate(cfg: BenchmarkConfig, run: Trainee, envs: Any, n_episodes: int, start_seed: int) -> dict:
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


def save_checkpoint(run: Trainee, ckpt: Path) -> None:
    """Weights, optimizer, every RNG and the run's state in `ckpt`, replaced as a whole (`atomic_dir`)."""
    with atomic_dir(ckpt, what="benchmark checkpoint") as tmp:
        run.policy.save_pretrained(tmp)
        save_training_state(tmp, run.optimizer, run.state.to_json())


# ---------------------------------------------------------------------------------------------- reporting
def summarize(evals: list[dict]) -> dict:
    successes = [e["success"] for e in evals]
    return {"max": max(successes), "last3": float(np.mean(successes[-3:]))}


def ci95(values: list[float]) -> tuple[float, float | None]:
    """Mean and half-width of the 95 % Student-t interval (None for a single value: no interval exists)."""
    arr = np.asarray(values, dtype=float)
    if arr.size < 2:
        return float(arr.mean()), None
    return float(arr.mean()), float(stats.t.ppf(0.975, arr.size - 1) * arr.std(ddof=1) / math.sqrt(arr.size))


def build_table(cfg: BenchmarkConfig, runs: list[dict]) -> tuple[dict, dict, str]:
    """Per (label, task): max over evaluations (mean over views and seeds) and last-3 mean +- CI over seeds;
    the paired differences against the first encoder (`paired_comparisons`); the markdown of both."""
    table: dict[str, dict[str, dict]] = {}
    for label in cfg.labels:
        table[label] = {}
        for task in cfg.tasks + ["average"]:
            sel = [r for r in runs if r["label"] == label and (task == "average" or r["task"] == task)]
            if not sel:
                continue
            by_seed: dict[int, list[float]] = {}
            for r in sel:
                by_seed.setdefault(r["seed"], []).append(r["summary"]["last3"])
            seed_means = [float(np.mean(v)) for v in by_seed.values()]
            mean, half = ci95(seed_means)
            table[label][task] = {
                "max_over_evals": float(np.mean([r["summary"]["max"] for r in sel])),
                "last3_mean": mean,
                "last3_ci95": half,
                "runs": len(sel),
                "seeds": len(seed_means),
            }
    head = "| encoder | " + " | ".join(cfg.tasks) + " | average |"
    sep = "|---" * (len(cfg.tasks) + 2) + "|"
    lines = [
        f"# {cfg.suite} success rate (%), views {', '.join(cfg.views)}, seeds {cfg.seeds}",
        "",
        f"{cfg.steps} BC steps, evaluation every {cfg.eval_every} on {cfg.eval.n_episodes} episodes "
        f"({cfg.eval.episodes_at(cfg.steps, cfg.steps)} at the last, on env seeds from {cfg.eval_seed}, the "
        "same for every encoder), "
        f"{cfg.demos} demos per task and view, {cfg.image_size}px"
        + (f", evaluation episodes cut to {cfg.episode_length} steps." if cfg.episode_length else "."),
        "",
        "**Max over evaluations** (R3M's and the paper's number; mean over views and seeds):",
        "",
        head,
        sep,
    ]
    for label, row in table.items():
        lines.append(
            f"| {label} | "
            + " | ".join(
                f"{row[t]['max_over_evals']:.1f}" if t in row else "-" for t in cfg.tasks + ["average"]
            )
            + " |"
        )
    n_evals = max((len(r["evals"]) for r in runs), default=0)
    last = "3 evaluations" if n_evals >= 3 else f"{n_evals} evaluations (all a run has)"
    lines += ["", f"**Mean of the last {last}, +- 95 % CI over seeds:**", "", head, sep]
    for label, row in table.items():
        lines.append(
            f"| {label} | "
            + " | ".join(_mean_ci(row[t]) if t in row else "-" for t in cfg.tasks + ["average"])
            + " |"
        )
    paired = paired_comparisons(cfg, runs)
    if paired:
        lines += _paired_lines(cfg, paired)
    return table, paired, "\n".join(lines) + "\n"


def _mean_ci(cell: dict) -> str:
    if cell["last3_ci95"] is None:
        return f"{cell['last3_mean']:.1f} (1 seed: no interval)"
    return f"{cell['last3_mean']:.1f} +- {cell['last3_ci95']:.1f}"


def paired_comparisons(cfg: BenchmarkConfig, runs: list[dict]) -> dict:
    """Every encoder against the first one (`labels[0]`) on the final evaluation's episodes, matched by
    (task, view, env seed) within each training seed: per task, and over every task (`all`). One training
    seed: paired bootstrap + exact McNemar; several: hierarchical bootstrap (seeds, then episodes). Runs of
    policies trained for other tasks, views or action sizes are refused, as are unpaired episodes."""
    base = cfg.labels[0]
    final = {
        (r["label"], r["task"], r["view"], r["seed"]): r
        for r in runs
        if r["evals"] and "seeds" in r["evals"][-1]
    }
    out: dict[str, dict] = {}
    for label in cfg.labels[1:]:
        for task in [*cfg.tasks, "all"]:
            per_seed = []
            for seed in cfg.seeds:
                arms: dict[str, dict] = {base: {}, label: {}}
                for (lab, t, v, sd), r in final.items():
                    if lab in arms and sd == seed and task in ("all", t):
                        last = r["evals"][-1]
                        arms[lab].update(
                            {(t, v, x): ok for x, ok in zip(last["seeds"], last["successes"], strict=True)}
                        )
                        other = final.get((base if lab == label else label, t, v, sd))
                        if other is not None and r.get("policy_config") and other.get("policy_config"):
                            check_comparable(lab, r["policy_config"], other["label"], other["policy_config"])
                if arms[base] or arms[label]:
                    per_seed.append((arms[base], arms[label]))
            if per_seed:
                out.setdefault(label, {})[task] = compare(base, label, per_seed).to_json()
                if task == "all":
                    out[label]["power"] = power_for([pair_by_seed(a, b) for a, b in per_seed])
    return out


def power_for(paired_runs: list[tuple[list[float], list[float]]], delta: float = 0.03) -> dict:
    """Variance components of measured paired differences and the (seeds, episodes) that would resolve
    `delta`."""
    comps = variance_components(paired_runs)
    least = fewest_seeds(delta, comps["seed"])
    seeds = sorted({*SEED_COUNTS, least, 2 * least})
    return {
        "delta": delta,
        **comps,
        "fewest_seeds": least,
        "episodes_per_seed_needed": sample_size(delta, comps["episode"], comps["seed"], seeds=seeds),
    }


def _paired_lines(cfg: BenchmarkConfig, paired: dict) -> list[str]:
    base = cfg.labels[0]
    head = "| encoder | " + " | ".join(cfg.tasks) + " | all tasks |"
    lines = [
        "",
        f"**Paired difference against {base}** (success-rate points, final evaluation; every policy on the "
        "same env seeds; 95 % interval: paired bootstrap for one training seed, hierarchical bootstrap over "
        "seeds and episodes for several):",
        "",
        head,
        "|---" * (len(cfg.tasks) + 2) + "|",
    ]
    for label, row in paired.items():
        cells = []
        for t in [*cfg.tasks, "all"]:
            c = row.get(t)
            cells.append(
                f"{100 * c['diff']:+.1f} [{100 * c['ci95'][0]:+.1f}, {100 * c['ci95'][1]:+.1f}]" if c else "-"
            )
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    lines.append("")
    for label, row in paired.items():
        c, pw = row["all"], row["power"]
        mc = c["mcnemar"]
        lines.append(
            f"- {c['sentence']} ({c['seeds']} training seed(s); McNemar on the pooled pairs: {mc['b_only']} "
            f"episodes only {label} solved, {mc['a_only']} only {base}, p = {mc['p_value']:.3g})"
        )
        need = ", ".join(
            f"{s} seeds x {n if n is not None else 'no N'}" for s, n in pw["episodes_per_seed_needed"].items()
        )
        between = (
            f"between seeds {pw['seed']:.4f} (measured over {pw['seeds_measured']} seeds)"
            if pw["seeds_measured"] > 1
            else "between seeds not measurable from 1 seed (taken as 0, so the numbers are lower bounds)"
        )
        lines.append(
            f"  - power: variance of a paired episode difference {pw['episode']:.3f}, {between}; a true "
            f"{100 * pw['delta']:.0f}-point difference needs, at 80 % power and 5 % two-sided, "
            f"episodes per seed: {need}"
            + (
                f" (with fewer than {pw['fewest_seeds']} seeds no number of episodes resolves it)"
                if pw["fewest_seeds"] > 1
                else ""
            )
        )
    return lines


def plot_curves(cfg: BenchmarkConfig, runs: list[dict], path: Path) -> None:
    fig = Figure(figsize=(4.5 * len(cfg.tasks), 3.4))
    axes = fig.subplots(1, len(cfg.tasks), squeeze=False)
    for ax, task in zip(axes[0], cfg.tasks, strict=True):
        for label in cfg.labels:
            sel = [r for r in runs if r["label"] == label and r["task"] == task]
            if not sel:
                continue
            steps = sorted({e["step"] for r in sel for e in r["evals"]})
            curves = np.array(
                [
                    [next((e["success"] for e in r["evals"] if e["step"] == s), np.nan) for s in steps]
                    for r in sel
                ]
            )
            mean = np.nanmean(curves, axis=0)
            ax.plot(steps, mean, marker="o", label=label)
            if len(sel) > 1:
                ax.fill_between(steps, np.nanmin(curves, axis=0), np.nanmax(curves, axis=0), alpha=0.2)
        ax.set_title(task)
        ax.set_xlabel("BC step")
        ax.set_ylabel("success (%)")
        ax.set_ylim(-2, 102)
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=8)
    fig.suptitle(f"{cfg.suite}: success vs. step (line: mean over views and seeds; band: min-max)")
    fig.tight_layout()
    with atomic_file(path) as tmp:
        fig.savefig(tmp, format="png", dpi=110)


# ---------------------------------------------------------------------------------------------- driver
CONFIG_FILE = "benchmark_config.json"
# What a resumed benchmark must share with the interrupted one (tasks, views and seeds may grow or shrink).
RESUME_KEYS = (
    "encoders",
    "labels",
    "encoder_weights",
    "suite",
    "steps",
    "eval_every",
    "eval",
    "demos",
    "batch_size",
    "lr",
    "image_size",
    "render",
    "eval_seed",
    "embed",
    "episode_length",
)


def run_benchmark(cfg: BenchmarkConfig) -> dict:
    """Every run of `cfg` (finished ones of an interrupted benchmark are kept), then the table, JSON and
    curves. With `table_only`: the table of the runs finished so far, nothing trained."""
    out = Path(cfg.output_dir).expanduser()
    current = dataclasses.asdict(cfg)
    if cfg.table_only:
        return table_so_far(cfg, out)
    _check_resume(cfg, out, current)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out / CONFIG_FILE, current)
    t0 = time.perf_counter()
    runs = [run for task in cfg.tasks for view in cfg.views for run in _runs_of(cfg, out, task, view)]
    table, paired, markdown = build_table(cfg, runs)
    atomic_write_text(out / "results.md", markdown)
    seconds = round(time.perf_counter() - t0, 1)
    results = {"config": current, "table": table, "paired": paired, "runs": runs, "seconds": seconds}
    atomic_write_json(out / "results.json", results)
    plot_curves(cfg, runs, out / f"curves_{cfg.suite}.png")
    logger.info("results in %s:\n%s", out, markdown)
    return results


def table_so_far(cfg: BenchmarkConfig, out: Path) -> dict:
    """`results_so_far.md` / `.json` from the finished runs in `out` (which must hold this benchmark: same
    protocol). Only (task, view, seed) groups every encoder has finished enter, so every difference is
    paired. A run state that is not what it should be is refused, naming the file (nothing is repaired here:
    a resumed benchmark does that)."""
    config_file = out / CONFIG_FILE
    if not config_file.is_file():
        raise FileNotFoundError(f"{out}: no benchmark here (no {CONFIG_FILE})")
    saved = read_json(config_file, "benchmark config")
    check_same_settings(saved, dataclasses.asdict(cfg), RESUME_KEYS, what=str(out))
    runs, missing = [], []
    for task in cfg.tasks:
        for view in cfg.views:
            for seed in cfg.seeds:
                group = []
                for arm in cfg.arms():
                    f = run_dir_of(out, arm.label, task, view, seed) / RUN_STATE_FILE
                    state = BCRunState.read(f) if f.is_file() else BCRunState()
                    if not state.done:
                        break
                    group.append(run_record(cfg, arm, task, view, seed, state))
                if len(group) == len(cfg.encoders):
                    runs += group
                else:
                    missing.append(f"{task} {view} seed {seed}")
    if not runs:
        raise ValueError(f"{out}: no (task, view, seed) has finished for every encoder yet")
    table, paired, markdown = build_table(cfg, runs)
    if missing:
        markdown += f"\n_Not finished yet (left out): {', '.join(missing)}._\n"
    atomic_write_text(out / "results_so_far.md", markdown)
    config = dataclasses.asdict(cfg)
    results = {"config": config, "table": table, "paired": paired, "runs": runs, "missing": missing}
    atomic_write_json(out / "results_so_far.json", results)
    return results


def _check_resume(cfg: BenchmarkConfig, out: Path, current: dict) -> None:
    """A non-empty `out` only with `--resume=true`, and then only with the same protocol (`RESUME_KEYS`)."""
    if not (out.exists() and any(out.iterdir())):
        return
    if not cfg.resume:
        raise FileExistsError(
            f"{out} exists; pass --resume=true to continue that benchmark, or another --output_dir"
        )
    config_file = out / CONFIG_FILE
    saved = read_json(config_file, "benchmark config") if config_file.exists() else {}
    check_same_settings(saved, current, RESUME_KEYS, what=str(out))


def run_dir_of(out: Path, label: str, task: str, view: str, seed: int) -> Path:
    """Where one (encoder, task, view, training seed) run keeps its checkpoint and its `state.json`."""
    return out / "runs" / label.replace("/", "_") / task / view / f"seed{seed}"


def run_record(cfg: BenchmarkConfig, arm: Arm, task: str, view: str, seed: int, state: BCRunState) -> dict:
    """One run as the table, `results.json` and the paired comparison read it."""
    return {
        "encoder": arm.encoder,
        "label": arm.label,
        "suite": cfg.suite,
        "task": task,
        "view": view,
        "seed": seed,
        "evals": state.evals,
        "summary": summarize(state.evals),
        "policy_config": state.policy_config,
    }


def _runs_of(cfg: BenchmarkConfig, out: Path, task: str, view: str) -> list[dict]:
    """Every encoder and seed on (task, view), sharing one set of evaluation envs. Seed by seed, every encoder
    within a seed, so a run stopped part-way leaves whole paired groups for `--table_only`."""
    env_cfg, envs = make_eval_envs(cfg, task, view)
    runs = []
    try:
        for seed in cfg.seeds:
            for arm in cfg.arms():
                run_dir = run_dir_of(out, arm.label, task, view, seed)
                run_dir.mkdir(parents=True, exist_ok=True)
                state = run_one(cfg, arm, task, view, seed, envs, env_cfg, run_dir)
                runs.append(run_record(cfg, arm, task, view, seed, state))
    finally:
        for group in envs.values():
            for vec in group.values():
                vec.close()
    return runs


def _benchmark_and_print(cfg: BenchmarkConfig) -> None:
    results = run_benchmark(cfg)
    if cfg.table_only:
        print((Path(cfg.output_dir) / "results_so_far.md").read_text())
        return
    print((Path(cfg.output_dir) / "results.md").read_text())
    print(f"took {results['seconds']} s; curves and per-run JSON in {cfg.output_dir}")


def main() -> None:
    """`lerobot-tfd-benchmark` entry point."""
    run_cli(BenchmarkConfig, _benchmark_and_print, prog="lerobot-tfd-benchmark")


if __name__ == "__main__":
    main()
