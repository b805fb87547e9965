"""`lerobot-tfd-benchmark`: the R3M protocol behind the paper's tables, run end to end and reported honestly,
at the scale its answer needs.

    lerobot-tfd-benchmark --encoders='["r3m-resnet18", "outputs/tfd_r3m18"]' --suite=metaworld \\
        --tasks='["drawer-open-v3"]' --views='["left"]' --seeds='[0, 1, 2]' --output_dir=outputs/bench \\
        --launcher.type=local --launcher.workers=2

For every encoder x task x view x seed: demonstrations for (task, view) -- recorded from MetaWorld's experts
(`lerobot-tfd-record`) or re-rendered from the Minari datasets named in `--minari_datasets` -- then `tfd_bc`
trained with LeRobot's own pieces (`make_policy`, the policy's processors, LeRobot's `update_policy` training
step on Accelerate) and evaluated every `eval_every` steps with LeRobot's eval loop (`eval_policy_all`) on the
package's env plugins, on held-out seeds.

The work is a plan (`plan`): shared stages -- demonstrations per (task, view), embeddings per (encoder, task,
view), each made once under an exclusive lease (`stages`) -- then cells, (task, view, training seed) x every
encoder (`cell`: safe to run twice; a lease says who holds it), run by a launcher (`launchers`:
`sequential` in this process, `local` worker processes (`local_pool`), `slurm` job arrays through submitit
(`slurm`)) and aggregated from the run directories alone (`driver`, `report`). Each run keeps its state in a
typed `BCRunState` (`state`), in its checkpoint while it trains and as its `state.json` once finished; every
such file is written whole or not at all. One run is `bc_run`, its evaluations `evaluation`.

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
evaluation's episodes as they finish, and a restarted benchmark (`--resume=true`) skips finished cells,
completes a cut-short evaluation with the episodes it lacks and continues training with the batches it would
have drawn.
"""

from lerobot_tfd.benchmark.bc_run import InMemoryFrames, train_tracker
from lerobot_tfd.benchmark.cell import run_cell, run_dir_of
from lerobot_tfd.benchmark.config import SUITE_DEFAULTS, Arm, BenchmarkConfig, EvalBudget
from lerobot_tfd.benchmark.driver import (
    CellsFailedError,
    config_from_record,
    main,
    run_benchmark,
    table_so_far,
)
from lerobot_tfd.benchmark.launchers import (
    LauncherConfig,
    LauncherError,
    LocalLauncherConfig,
    SequentialLauncherConfig,
    SlurmLauncherConfig,
)
from lerobot_tfd.benchmark.plan import Cell, Plan, Stage, make_plan
from lerobot_tfd.benchmark.report import build_table, ci95, paired_comparisons, power_for
from lerobot_tfd.benchmark.state import BCRunState, finished_run

__all__ = [
    "SUITE_DEFAULTS",
    "Arm",
    "BCRunState",
    "BenchmarkConfig",
    "Cell",
    "CellsFailedError",
    "EvalBudget",
    "InMemoryFrames",
    "LauncherConfig",
    "LauncherError",
    "LocalLauncherConfig",
    "Plan",
    "SequentialLauncherConfig",
    "SlurmLauncherConfig",
    "Stage",
    "build_table",
    "ci95",
    "config_from_record",
    "finished_run",
    "main",
    "make_plan",
    "paired_comparisons",
    "power_for",
    "run_benchmark",
    "run_cell",
    "run_dir_of",
    "table_so_far",
    "train_tracker",
]
