"""The benchmark's engines on this machine, in one run: a grid of cells run sequentially against the same grid
on `--launcher.type=local` with 2 workers, both at 1 torch thread per run; and the time of one cell at the
power-sized protocol that the README's wall-time estimate uses.

    .venv/bin/python benchmarks/engine_speed.py [--seeds 4] [--cell] [--out outputs/engine_speed]

1. Grid: 2 encoders (r3m-resnet18 at 64 px, randomly initialised on purpose -- speed does not depend on the
   weights -- and so trained from the images, no embedding stage) x drawer-open-v3 x `top` x `--seeds`
   training seeds: `--seeds` cells of 2 runs, each 60 BC steps and 2 + 4 evaluation episodes of 100 steps.
   The demonstrations are recorded once before either timing (a shared stage, made once for both). Ideal:
   2x on 2 cores, with identical per-episode outcomes; printed beside it, the workers' start-up (from the
   local run's start to its first cell's lease), which is what a short grid loses.
2. `--cell`: one run of the power-sized protocol (`scripts/paper_claim.sh` with 10 + 10 episodes: the frozen
   ImageNet EfficientNet-Lite0 at 112 px from its embeddings, 5000 BC steps, evaluations at 2500 and 5000 on
   batches of 10 envs) at 2 threads, as a SLURM task with `--launcher.cpus_per_task=2` runs it. A cell of the
   paper claim is three such runs (the three encoders share the backbone, so their runs cost the same).
"""

from __future__ import annotations

import argparse
import json
import shutil
import time
from pathlib import Path

from lerobot_tfd.benchmark import (
    BenchmarkConfig,
    EvalBudget,
    LocalLauncherConfig,
    SequentialLauncherConfig,
    run_benchmark,
)
from lerobot_tfd.benchmark.plan import make_plan, run_stage


def grid(out: Path, name: str, seeds: int, launcher) -> BenchmarkConfig:  # noqa: ANN001
    return BenchmarkConfig(
        encoders=["r3m-resnet18", "r3m-resnet18"],
        labels=["a", "b"],
        encoder_weights={"a": "random", "b": "random"},
        tasks=["drawer-open-v3"],
        views=["top"],
        seeds=list(range(seeds)),
        steps=60,
        eval_every=30,
        eval=EvalBudget(n_episodes=2, final_n_episodes=4, batch_size=2),
        demos=4,
        image_size=64,
        episode_length=100,
        num_workers=0,
        data_dir=str(out / "data"),
        output_dir=str(out / name),
        threads_per_run=1,
        launcher=launcher,
    )


def outcomes(results: dict) -> list:
    return [e["successes"] for r in results["runs"] for e in r["evals"]]


def grid_ratio(out: Path, seeds: int) -> dict:
    for name in ("sequential", "local"):
        shutil.rmtree(out / name, ignore_errors=True)
    prepare = grid(out, "sequential", seeds, SequentialLauncherConfig())
    t = time.perf_counter()
    for stage in make_plan(prepare).stages():
        run_stage(prepare, stage)
    stages_s = time.perf_counter() - t
    timings, results, started = {}, {}, {}
    for name, launcher in (
        ("sequential", SequentialLauncherConfig()),
        ("local", LocalLauncherConfig(workers=2)),
    ):
        t, started[name] = time.perf_counter(), time.time()
        results[name] = run_benchmark(grid(out, name, seeds, launcher))
        timings[name] = time.perf_counter() - t
    cells = sorted((out / "sequential" / "cells").glob("*.json"))
    per_cell = [json.loads(p.read_text())["seconds"] for p in cells]
    local_starts = [json.loads(p.read_text())["start"] for p in (out / "local" / "cells").glob("*.json")]
    return {
        "cells": seeds,
        "shared_stages_s": round(stages_s, 1),
        "sequential_s": round(timings["sequential"], 1),
        "local2_s": round(timings["local"], 1),
        "speedup": round(timings["sequential"] / timings["local"], 2),
        "sequential_cell_s": per_cell,
        "local_worker_startup_s": round(min(local_starts) - started["local"], 1),
        "identical_outcomes": outcomes(results["sequential"]) == outcomes(results["local"]),
    }


def power_cell(out: Path) -> dict:
    shutil.rmtree(out / "power", ignore_errors=True)
    cfg = BenchmarkConfig(
        encoders=["imagenet-efficientnet-lite0"],
        labels=["imagenet"],
        tasks=["hammer-v3"],
        views=["left"],
        seeds=[0],
        image_size=112,
        steps=5000,
        eval_every=2500,
        eval=EvalBudget(n_episodes=10, final_n_episodes=10, batch_size=10, async_envs=False),
        data_dir=str(out / "power_data"),
        output_dir=str(out / "power"),
        threads_per_run=2,
    )
    t = time.perf_counter()
    for stage in make_plan(cfg).stages():
        run_stage(cfg, stage)
    stages_s = time.perf_counter() - t
    run_benchmark(cfg)
    (record,) = [json.loads(p.read_text()) for p in (out / "power" / "cells").glob("*.json")]
    return {
        "stages_s": round(stages_s, 1),
        "run_s": record["seconds"],
        "cell_of_3_encoders_s": 3 * record["seconds"],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seeds", type=int, default=4, help="cells of the grid (>= 4)")
    parser.add_argument("--cell", action="store_true", help="also time one run of the power-sized protocol")
    parser.add_argument("--out", type=Path, default=Path("outputs/engine_speed"))
    args = parser.parse_args()
    report = {"grid": grid_ratio(args.out, args.seeds)}
    g = report["grid"]
    print(
        f"grid of {g['cells']} cells (2 runs each, 1 thread per run): sequential {g['sequential_s']} s, "
        f"local with 2 workers {g['local2_s']} s -> {g['speedup']}x (ideal 2x; the workers' start-up "
        f"{g['local_worker_startup_s']} s); identical outcomes: "
        f"{g['identical_outcomes']}; shared stages once before both: {g['shared_stages_s']} s; sequential "
        f"cells {g['sequential_cell_s']} s"
    )
    if args.cell:
        report["power_cell"] = p = power_cell(args.out)
        print(
            f"one run of the power-sized protocol at 2 threads: {p['run_s']} s (demonstrations + embeddings "
            f"{p['stages_s']} s, once per task); a 3-encoder cell: {p['cell_of_3_encoders_s']:.0f} s"
        )
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "engine_speed.json").write_text(json.dumps(report, indent=2) + "\n")


if __name__ == "__main__":
    main()
