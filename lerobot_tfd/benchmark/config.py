"""`lerobot-tfd-benchmark`'s settings: the protocol (`BenchmarkConfig`, `EvalBudget`), the encoders compared
(`Arm`), and what a resumed benchmark must share with the one it continues (`RESUME_KEYS`)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from lerobot_tfd.benchmark.launchers import LauncherConfig, SequentialLauncherConfig
from lerobot_tfd.encoders import available_backbones, has_installed_weights
from lerobot_tfd.encoders.tfd_encoder import RANDOM_WEIGHTS
from lerobot_tfd.envs import suites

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
    per step); async_envs: step the envs in worker processes; chunk: episodes evaluated and saved at a time
    (rounded up to whole batches): an interrupted evaluation loses at most one chunk."""

    n_episodes: int = 50
    final_n_episodes: int | None = None
    batch_size: int = 1
    async_envs: bool = False
    chunk: int = 10

    def __post_init__(self) -> None:
        if self.n_episodes < 1 or (self.final_n_episodes is not None and self.final_n_episodes < 1):
            raise ValueError(
                f"episodes per evaluation must be >= 1, got {self.n_episodes=}, {self.final_n_episodes=}"
            )
        if self.batch_size < 1 or self.chunk < 1:
            raise ValueError(
                f"`eval.batch_size` and `eval.chunk` must be >= 1, got {self.batch_size}, {self.chunk}"
            )

    def episodes_at(self, step: int, last: int) -> int:
        return (self.final_n_episodes or self.n_episodes) if step == last else self.n_episodes


POLICY_TYPES = ("tfd_bc", "tfd_act", "tfd_diffusion")
ENCODER_FIELDS = ("encoder", "encoder_weights", "encoder_image_size", "device", "push_to_hub", "type")
# what the policies read of the held-out demonstrations: one frame -> the first action of a chunk (a
# Diffusion Policy needs a history of observations, which single held-out frames do not give)
OFFLINE_READOUT_POLICIES = ("tfd_bc", "tfd_act")


@dataclass
class BenchmarkPolicy:
    """The policy every encoder is the backbone of (`--policy.type`): `tfd_bc` (R3M's protocol, the paper's),
    `tfd_act` or `tfd_diffusion` (LeRobot's ACT and Diffusion Policy, with their own defaults: optimiser and
    learning rates, chunk / horizon, schedule). `options` sets more of the policy's config fields, the same
    for every encoder (e.g. `--policy.options='{"chunk_size": 20, "n_action_steps": 20}'`); the encoder
    fields come from `encoders` / `encoder_weights` / `image_size`."""

    type: str = "tfd_bc"
    options: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.type not in POLICY_TYPES:
            raise ValueError(f"`policy.type` must be one of {', '.join(POLICY_TYPES)}, got {self.type!r}")
        taken = sorted(set(self.options) & set(ENCODER_FIELDS))
        if taken:
            raise ValueError(
                f"`policy.options` sets {taken}: the encoder comes from --encoders, --encoder_weights and "
                "--image_size, the same way for every arm"
            )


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
        policy: `--policy.type=tfd_bc|tfd_act|tfd_diffusion`, the policy over every encoder (the rest of the
            protocol as it is); `tfd_act` and `tfd_diffusion` train from the images (their backbone needs the
            encoder's map, not one embedding) with their own optimiser presets.
        batch_size, lr: BC optimisation (R3M: 32, Adam 1e-3 -- tfd_bc's preset; `lr` is tfd_bc's only).
        image_size: camera side of demos and evaluation; encoders named by backbone run at this size too.
        render: `fast` (no shadows) for demos and evaluation alike.
        minari_datasets: kitchen / adroit only -- task -> local Minari dataset id for the demonstrations.
        data_dir: where demonstration datasets are kept (shared between runs and benchmarks).
        output_dir: results, curves and per-run checkpoints.
        eval_seed: first environment seed of the evaluations (demos use seeds from 0).
        heldout_demos: MetaWorld expert episodes recorded from other seeds (from `HELDOUT_SEED`) for the
            offline action error of every trained policy on frames it never saw, beside the mean action of
            its training demonstrations, and (with `embed`) the representation readouts of every fixed-weight
            encoder -- state probe and CKA (`readouts_table`); recorded with the simulator state (0: none).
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
    policy: BenchmarkPolicy = field(default_factory=BenchmarkPolicy)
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
    launcher: LauncherConfig = field(default_factory=SequentialLauncherConfig)
    threads_per_run: int | None = None
    shard: str | None = None
    heldout_demos: int = 0

    def __post_init__(self) -> None:
        if self.heldout_demos < 0:
            raise ValueError(f"`heldout_demos` must be >= 0, got {self.heldout_demos}")
        if self.heldout_demos and self.suite != "metaworld":
            raise ValueError("`heldout_demos` are recorded for the metaworld suite only")
        if self.heldout_demos == 1 and self.embed:
            raise ValueError(
                "`heldout_demos=1`: the state probe of the representation readouts holds whole episodes out, "
                "so it needs at least 2 held-out episodes (or --embed=false, which has no readouts)"
            )
        if self.threads_per_run is not None and self.threads_per_run < 1:
            raise ValueError(f"`threads_per_run` must be >= 1, got {self.threads_per_run}")
        parse_shard(self.shard)
        self.launcher.check_threads(self.threads_per_run)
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

    @property
    def trains_from_embeddings(self) -> bool:
        """Whether fixed-weight encoders train from precomputed embeddings (`embed`, and a policy that takes
        one embedding per frame: `tfd_bc`)."""
        return self.embed and self.policy.type == "tfd_bc"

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


CONFIG_FILE = "benchmark_config.json"
HELDOUT_SEED = (
    50_000  # first reset seed of the held-out demonstrations (training demos from 0, evals 100_000)
)
# What a resumed benchmark must share with the interrupted one (tasks, views and seeds may grow or shrink;
# the launcher, the threads and the shard may change: the cells compute the same whatever runs them).
RESUME_KEYS = (
    "encoders",
    "labels",
    "policy",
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


def parse_shard(shard: str | None) -> tuple[int, int]:
    """`I/N` -> (I, N) with 0 <= I < N; None -> (0, 1), every cell."""
    if shard is None:
        return 0, 1
    try:
        index, count = (int(x) for x in shard.split("/"))
    except ValueError:
        raise ValueError(f"`shard` must be I/N (e.g. 0/4), got {shard!r}") from None
    if not 0 <= index < count:
        raise ValueError(f"`shard` {shard!r}: need 0 <= I < N")
    return index, count
