"""`lerobot-tfd-benchmark`: the R3M protocol behind the paper's tables, run end to end and reported honestly.

    lerobot-tfd-benchmark --encoders='["r3m-resnet18", "outputs/tfd_r3m18"]' --suite=metaworld \\
        --tasks='["drawer-open-v3"]' --views='["left"]' --seeds='[0, 1, 2]' --output_dir=outputs/bench

For every encoder x task x view x seed: demonstrations for (task, view) -- recorded from MetaWorld's experts
(`lerobot-tfd-record`) or re-rendered from the Minari datasets named in `--minari_datasets` -- then `tfd_bc`
trained with LeRobot's own pieces (`make_policy`, the policy's processors, LeRobot's `update_policy` training
step on Accelerate) and evaluated every `eval_every` steps with LeRobot's eval loop (`eval_policy_all`) on the
package's env plugins, on held-out seeds.

Reported (`results.md`, `results.json`, `curves_<suite>.png`): per task and suite average, both
* **max over evaluations** -- R3M's and the paper's number (it picks the best evaluation, which flatters), and
* **mean of the last 3 evaluations, +- 95 % CI over seeds** (Student's t; what reviewers asked for).
Defaults are the full protocol (20k steps, eval every 1000 on 50 episodes, 25 / 50 / 100 demos for MetaWorld /
Kitchen / Adroit); the budget flags shrink it for small machines. Resumable: each run checkpoints after every
evaluation and a restarted benchmark (`--resume=true`) skips finished runs and continues unfinished ones.
"""

# No `from __future__ import annotations`: LeRobot's `parser.wrap` reads the config class off the annotation.

import dataclasses
import json
import logging
import math
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load_file, save_file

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
    """Args: n_episodes per evaluation (R3M: 50); batch_size parallel envs."""

    n_episodes: int = 50
    batch_size: int = 1


@dataclass
class BenchmarkConfig:
    """`lerobot-tfd-benchmark` options.

    Args:
        encoders: encoders to compare (backbone names, TFDEncoder directories, lerobot-tfd-train outputs, Hub ids).
        labels: display names of the encoders (default: derived from them).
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
    """

    encoders: list[str] = field(default_factory=lambda: ["r3m-resnet18"])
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
    minari_datasets: dict[str, str] = field(default_factory=dict)
    data_dir: str = "data/benchmark_demos"
    output_dir: str = "outputs/benchmark"
    eval_seed: int = 100_000
    resume: bool = False
    device: str | None = None
    num_workers: int = 2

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
        if self.eval_every < 1 or self.steps < self.eval_every:
            raise ValueError(f"need 1 <= eval_every <= steps, got {self.eval_every=}, {self.steps=}")
        self._check_names()

    def _check_names(self) -> None:
        from lerobot_tfd.envs import suites

        for task in self.tasks:
            if self.suite == "metaworld":
                suites.mw.check_task(task)
            else:
                valid = suites.KITCHEN_TASKS if self.suite == "kitchen" else suites.ADROIT_TASKS
                suites._check(task, list(valid), f"{self.suite} task")
                if task not in self.minari_datasets:
                    raise ValueError(
                        f"no demonstrations for {self.suite} task {task!r}: pass "
                        f'--minari_datasets=\'{{"{task}": "<local Minari dataset id>"}}\''
                    )
        for view in self.views:
            if self.suite == "metaworld":
                suites.metaworld_camera(view)
            elif self.suite == "kitchen":
                suites._check(view, list(suites.KITCHEN_VIEWS), "Franka Kitchen view")
            else:
                for task in self.tasks:
                    suites._check(view, list(suites.ADROIT_TASKS[task].views), f"Adroit {task} view")


# ---------------------------------------------------------------------------------------------- demos
def demo_dataset(cfg: BenchmarkConfig, task: str, view: str) -> tuple[str, Path]:
    """(repo_id, root) of the demonstrations of (task, view), recorded or converted on first use."""
    from lerobot_tfd.datasets.metaworld_record import RecordConfig, record_metaworld
    from lerobot_tfd.datasets.minari_record import record_minari
    from lerobot_tfd.datasets.writing import check_complete

    name = f"{cfg.suite}_{task}_{view}_{cfg.image_size}px_{cfg.demos}demos_{cfg.render}"
    root = Path(cfg.data_dir).expanduser() / name
    repo_id = f"local/{name}"
    if root.exists():
        check_complete(root)
        return repo_id, root
    if cfg.suite == "metaworld":
        from lerobot_tfd.envs.suites import metaworld_camera

        record_metaworld(
            RecordConfig(
                repo_id=repo_id,
                root=str(root),
                task=task,
                n_episodes=cfg.demos,
                cameras=[metaworld_camera(view)],
                image_size=cfg.image_size,
                render=cfg.render,
                steps_after_success=20,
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


def make_eval_envs(cfg: BenchmarkConfig, task: str, view: str) -> tuple[Any, Any]:
    from lerobot.envs.factory import make_env, make_env_config

    env_cfg = make_env_config(
        SUITE_DEFAULTS[cfg.suite]["env_type"],
        task=task,
        camera=view,
        image_size=cfg.image_size,
        render_quality=cfg.render,
    )
    return env_cfg, make_env(env_cfg, n_envs=cfg.eval.batch_size, use_async_envs=False)


# ---------------------------------------------------------------------------------------------- one run
def train_tracker(batch_size: int, dataset: Any) -> Any:
    """The `MetricsTracker` that LeRobot's `update_policy` fills (loss, grad norm, lr, update time)."""
    from lerobot.utils.logging_utils import AverageMeter, MetricsTracker

    meters = {
        "loss": AverageMeter("loss"),
        "grad_norm": AverageMeter("grdn"),
        "lr": AverageMeter("lr"),
        "update_s": AverageMeter("updt_s"),
    }
    return MetricsTracker(batch_size, dataset.num_frames, dataset.num_episodes, meters)


def run_one(
    cfg: BenchmarkConfig,
    encoder: str,
    label: str,
    task: str,
    view: str,
    seed: int,
    envs: Any,
    env_cfg: Any,
    run_dir: Path,
) -> dict:
    """Train and evaluate one (encoder, task, view, seed); resumes from `run_dir` if it holds a checkpoint."""
    from accelerate import Accelerator
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.envs.factory import make_env_pre_post_processors
    from lerobot.policies.factory import make_policy
    from lerobot.scripts.lerobot_eval import eval_policy_all
    from lerobot.scripts.lerobot_train import update_policy

    from lerobot_tfd.policies.tfd_bc import TFDBCConfig, TFDBCPolicy, make_tfd_bc_pre_post_processors

    state_file = run_dir / "state.json"
    ckpt = run_dir / "checkpoint"
    if state_file.exists() and json.loads(state_file.read_text()).get("done"):
        return json.loads(state_file.read_text())
    # The checkpoint directory holds weights, optimizer, RNG and the evaluations so far, replaced in one rename.
    state = (
        json.loads((ckpt / "state.json").read_text())
        if (ckpt / "state.json").exists()
        else {"step": 0, "evals": []}
    )
    repo_id, root = demo_dataset(cfg, task, view)
    device = cfg.device or ("cuda" if torch.cuda.is_available() else "cpu")
    torch.manual_seed(seed)
    np.random.seed(seed)
    dataset = LeRobotDataset(repo_id, root=root, delta_timestamps={"action": [0.0]})
    if (ckpt / "model.safetensors").exists():
        policy = TFDBCPolicy.from_pretrained(str(ckpt), config=None)
        policy.to(device)
    else:
        size = cfg.image_size if encoder in _backbones() else None
        policy_cfg = TFDBCConfig(
            encoder=encoder, encoder_image_size=size, device=device, push_to_hub=False, optimizer_lr=cfg.lr
        )
        policy = make_policy(policy_cfg, ds_meta=dataset.meta)
    pre, post = make_tfd_bc_pre_post_processors(policy.config, dataset.meta.stats)
    env_pre, env_post = make_env_pre_post_processors(env_cfg, policy.config)
    optimizer = policy.config.get_optimizer_preset().build(policy.get_optim_params())
    if (ckpt / "optimizer.pt").exists():
        optimizer.load_state_dict(torch.load(ckpt / "optimizer.pt", weights_only=True))
        torch.set_rng_state(load_file(str(ckpt / "rng_state.safetensors"))["torch"])
        logger.info("resuming %s %s %s seed %d at step %d", label, task, view, seed, state["step"])
    accelerator = Accelerator(cpu=device == "cpu")
    tracker = train_tracker(cfg.batch_size, dataset)
    step = state["step"]
    gen = torch.Generator().manual_seed(seed * 1_000_003 + step)
    loader = torch.utils.data.DataLoader(
        dataset,
        batch_size=cfg.batch_size,
        shuffle=True,
        drop_last=True,
        num_workers=cfg.num_workers,
        generator=gen,
        persistent_workers=cfg.num_workers > 0,
    )
    batches = iter(loader)
    t0 = time.perf_counter()
    while step < cfg.steps:
        try:
            batch = next(batches)
        except StopIteration:
            batches = iter(loader)
            batch = next(batches)
        batch = pre(batch)
        tracker, _ = update_policy(tracker, policy, batch, optimizer, 10.0, accelerator=accelerator)
        step += 1
        if step % cfg.eval_every == 0 or step == cfg.steps:
            policy.eval()
            with torch.no_grad():
                info = eval_policy_all(
                    envs, policy, env_pre, env_post, pre, post, cfg.eval.n_episodes, start_seed=cfg.eval_seed
                )
            success = float(info["overall"]["pc_success"])
            state["evals"].append(
                {
                    "step": step,
                    "success": success,
                    "train_loss": float(tracker.loss.avg),
                    "eval_s": float(info["overall"].get("eval_s", 0.0)),
                }
            )
            state["step"] = step
            logger.info(
                "%s | %s %s seed %d | step %d: success %.1f %%", label, task, view, seed, step, success
            )
            tmp = run_dir / ".checkpoint.tmp"
            if tmp.exists():
                shutil.rmtree(tmp)
            policy.save_pretrained(tmp)
            torch.save(optimizer.state_dict(), tmp / "optimizer.pt")
            save_file({"torch": torch.get_rng_state()}, str(tmp / "rng_state.safetensors"))
            (tmp / "state.json").write_text(json.dumps(state, indent=2))
            old = run_dir / ".checkpoint.old"
            if ckpt.exists():
                ckpt.replace(old)
            tmp.replace(ckpt)
            if old.exists():
                shutil.rmtree(old)
            policy.train()
    state["done"] = True
    state["train_s"] = state.get("train_s", 0.0) + time.perf_counter() - t0
    state_file.write_text(json.dumps(state, indent=2))
    return state


def _backbones() -> list[str]:
    from lerobot_tfd.encoders import available_backbones

    return available_backbones()


# ---------------------------------------------------------------------------------------------- reporting
def summarize(evals: list[dict]) -> dict:
    successes = [e["success"] for e in evals]
    return {"max": max(successes), "last3": float(np.mean(successes[-3:]))}


def ci95(values: list[float]) -> tuple[float, float]:
    """Mean and half-width of the 95 % Student-t interval (0 for a single value)."""
    from scipy import stats

    arr = np.asarray(values, dtype=float)
    if arr.size < 2:
        return float(arr.mean()), 0.0
    return float(arr.mean()), float(stats.t.ppf(0.975, arr.size - 1) * arr.std(ddof=1) / math.sqrt(arr.size))


def build_table(cfg: BenchmarkConfig, runs: list[dict]) -> tuple[dict, str]:
    """Per (label, task): max over evaluations (mean over views and seeds) and last-3 mean +- CI over seeds."""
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
            }
    head = "| encoder | " + " | ".join(cfg.tasks) + " | average |"
    sep = "|---" * (len(cfg.tasks) + 2) + "|"
    lines = [
        f"# {cfg.suite} success rate (%), views {', '.join(cfg.views)}, seeds {cfg.seeds}",
        "",
        f"{cfg.steps} BC steps, evaluation every {cfg.eval_every} on {cfg.eval.n_episodes} episodes, "
        f"{cfg.demos} demos per task and view, {cfg.image_size}px.",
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
    lines += ["", "**Mean of the last 3 evaluations, +- 95 % CI over seeds:**", "", head, sep]
    for label, row in table.items():
        lines.append(
            f"| {label} | "
            + " | ".join(
                f"{row[t]['last3_mean']:.1f} +- {row[t]['last3_ci95']:.1f}" if t in row else "-"
                for t in cfg.tasks + ["average"]
            )
            + " |"
        )
    return table, "\n".join(lines) + "\n"


def plot_curves(cfg: BenchmarkConfig, runs: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(cfg.tasks), figsize=(4.5 * len(cfg.tasks), 3.4), squeeze=False)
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
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ---------------------------------------------------------------------------------------------- driver
def run_benchmark(cfg: BenchmarkConfig) -> dict:
    out = Path(cfg.output_dir).expanduser()
    config_file = out / "benchmark_config.json"
    current = dataclasses.asdict(cfg)
    if out.exists() and any(out.iterdir()):
        if not cfg.resume:
            raise FileExistsError(
                f"{out} exists; pass --resume=true to continue that benchmark, or another --output_dir"
            )
        saved = json.loads(config_file.read_text()) if config_file.exists() else {}
        keys = (
            "encoders",
            "labels",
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
        )
        differ = [k for k in keys if saved.get(k) != current.get(k)]
        if differ:
            raise ValueError(
                f"cannot resume {out}: {', '.join(f'{k} was {saved.get(k)!r}, now {current.get(k)!r}' for k in differ)}"
            )
    out.mkdir(parents=True, exist_ok=True)
    config_file.write_text(json.dumps(current, indent=2))
    runs = []
    t0 = time.perf_counter()
    for task in cfg.tasks:
        for view in cfg.views:
            env_cfg, envs = make_eval_envs(cfg, task, view)
            try:
                for encoder, label in zip(cfg.encoders, cfg.labels, strict=True):
                    for seed in cfg.seeds:
                        run_dir = out / "runs" / label.replace("/", "_") / task / view / f"seed{seed}"
                        run_dir.mkdir(parents=True, exist_ok=True)
                        state = run_one(cfg, encoder, label, task, view, seed, envs, env_cfg, run_dir)
                        runs.append(
                            {
                                "encoder": encoder,
                                "label": label,
                                "suite": cfg.suite,
                                "task": task,
                                "view": view,
                                "seed": seed,
                                "evals": state["evals"],
                                "summary": summarize(state["evals"]),
                            }
                        )
            finally:
                for group in envs.values():
                    for vec in group.values():
                        vec.close()
    table, markdown = build_table(cfg, runs)
    (out / "results.md").write_text(markdown)
    results = {"config": current, "table": table, "runs": runs, "seconds": round(time.perf_counter() - t0, 1)}
    (out / "results.json").write_text(json.dumps(results, indent=2))
    plot_curves(cfg, runs, out / f"curves_{cfg.suite}.png")
    logger.info("results in %s:\n%s", out, markdown)
    return results


def _parse_and_run() -> None:
    from lerobot.configs import parser

    @parser.wrap()
    def benchmark(cfg: BenchmarkConfig) -> None:
        results = run_benchmark(cfg)
        print((Path(cfg.output_dir) / "results.md").read_text())
        print(f"took {results['seconds']} s; curves and per-run JSON in {cfg.output_dir}")

    benchmark()


def main() -> None:
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(asctime)s %(name)s: %(message)s")
    _parse_and_run()


if __name__ == "__main__":
    main()
