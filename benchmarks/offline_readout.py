"""The readouts without rollouts, added to a finished `lerobot-tfd-benchmark` run made without
`--heldout_demos`: its saved policies and encoders read on held-out demonstrations, with the benchmark's own
stages and tables.

    .venv/bin/python benchmarks/offline_readout.py --output_dir outputs/act_comparison/bench \
        [--heldout_demos 5] [--base lite0]

What it does, all through `lerobot_tfd.benchmark`: records the held-out expert demonstrations of every (task,
view) (`--heldout_demos` episodes from seed 50000, with the simulator state) and embeds them with every
fixed-weight encoder (the benchmark's shared stages, kept in its `data_dir`); reads every finished run's
saved policy (`runs/.../checkpoint`) on those frames (`offline_eval.episode_action_errors`: the first
predicted action against the demonstrated one, beside the mean action of its training demonstrations); then
writes, with `--base` as the encoder every other is paired against (default: the benchmark's first), the
success table rebuilt from the per-episode outcomes, the offline action error (`offline_table`) and the state
probe and CKA (`readouts_table`) into `<output_dir>/readouts_<base>.md` / `.json`. Nothing of the run itself
is changed.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.policies.factory import get_policy_class, make_pre_post_processors

from lerobot_tfd.benchmark import BenchmarkConfig, build_table, config_from_record
from lerobot_tfd.benchmark.bc_run import heldout_action_errors
from lerobot_tfd.benchmark.cell import run_dir_of
from lerobot_tfd.benchmark.offline_table import offline_summary
from lerobot_tfd.benchmark.plan import make_plan, run_stage
from lerobot_tfd.benchmark.readouts_table import readout_lines, readout_summary
from lerobot_tfd.benchmark.stages import demo_dataset
from lerobot_tfd.rundir import atomic_write_json, atomic_write_text


def with_base(cfg: BenchmarkConfig, base: str, heldout_demos: int) -> BenchmarkConfig:
    """`cfg` with `base` as its first encoder (the one every other is paired against) and held-out demos."""
    if base not in cfg.labels:
        raise SystemExit(f"--base {base!r} is none of the benchmark's encoders {cfg.labels}")
    order = [base] + [label for label in cfg.labels if label != base]
    index = [cfg.labels.index(label) for label in order]
    return dataclasses.replace(
        cfg, encoders=[cfg.encoders[i] for i in index], labels=order, heldout_demos=heldout_demos
    )


def action_errors(cfg: BenchmarkConfig, run: dict) -> dict:
    """The saved policy of `run` on the held-out demonstrations of its (task, view)."""
    out = Path(cfg.output_dir).expanduser()
    ckpt = run_dir_of(out, run["label"], run["task"], run["view"], run["seed"]) / "checkpoint"
    policy = get_policy_class(cfg.policy.type).from_pretrained(str(ckpt), config=None).eval()
    repo_id, root = demo_dataset(cfg, run["task"], run["view"])
    training = LeRobotDataset(repo_id, root=root)
    pre, post = make_pre_post_processors(policy.config, dataset_stats=training.meta.stats)
    with torch.no_grad():
        return heldout_action_errors(cfg, policy, pre, post, training, run["task"], run["view"])


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--output_dir", type=Path, required=True, help="a finished lerobot-tfd-benchmark run")
    parser.add_argument("--heldout_demos", type=int, default=5)
    parser.add_argument("--base", default=None, help="the encoder label the others are paired against")
    args = parser.parse_args()
    if args.heldout_demos < 2:
        raise SystemExit("--heldout_demos must be >= 2: the state probe holds whole episodes out")
    saved = json.loads((args.output_dir / "results.json").read_text())
    cfg = config_from_record(saved["config"])
    cfg = with_base(cfg, args.base or cfg.labels[0], args.heldout_demos)
    for stage in make_plan(cfg).stages():
        if stage.heldout:
            print(f"stage: {stage.describe()}", flush=True)
            run_stage(cfg, stage)
    runs = saved["runs"]
    for run in runs:
        run["offline"] = action_errors(cfg, run)
        print(
            f"offline action error: {run['label']} {run['task']} {run['view']} seed {run['seed']}", flush=True
        )
    table, paired, markdown = build_table(cfg, runs)  # with the offline table: the runs now have one
    offline = offline_summary(cfg, runs)
    readouts = readout_summary(cfg)
    markdown += "\n".join(readout_lines(cfg, readouts)) + "\n"
    base = cfg.labels[0]
    atomic_write_text(args.output_dir / f"readouts_{base}.md", markdown)
    record = {"base": base, "heldout_demos": cfg.heldout_demos, "paired": paired, "offline": offline}
    record |= {
        "readouts": readouts,
        "runs_offline": [{k: r[k] for k in ("label", "task", "view", "seed", "offline")} for r in runs],
    }
    atomic_write_json(args.output_dir / f"readouts_{base}.json", record)
    print(markdown)


if __name__ == "__main__":
    main()
