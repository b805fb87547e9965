"""`lerobot-tfd-benchmark`'s driver: the plan's stages and cells on the chosen launcher, then the table.

    lerobot-tfd-benchmark --encoders='["imagenet-efficientnet-lite0", "outputs/tfd_lite0"]' \\
        --tasks='["hammer-v3"]' --views='["left"]' --seeds='[0, 1, 2]' --output_dir=outputs/bench \\
        --launcher.type=local --launcher.workers=2 --threads_per_run=1

One driver per output directory (and shard) at a time: it holds `driver.lease` (host, pid) while it runs,
and a second is refused, naming the first. The cells write everything they compute into their run
directories, so the table is built from those files alone -- after any launcher, after a resume, by
`--table_only` while a grid still runs -- and a finished grid run again runs no cell and writes the same
tables byte for byte.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from pathlib import Path

import draccus

from lerobot_tfd.benchmark.cell import CELLS_DIR, cell_finished, log_path, run_dir_of
from lerobot_tfd.benchmark.config import CONFIG_FILE, RESUME_KEYS, Arm, BenchmarkConfig, parse_shard
from lerobot_tfd.benchmark.lease import Lease, LeaseHeld
from lerobot_tfd.benchmark.local_pool import run_local, run_sequential
from lerobot_tfd.benchmark.offline_table import offline_summary
from lerobot_tfd.benchmark.plan import Plan, make_plan, stage_made
from lerobot_tfd.benchmark.readouts_table import readout_lines, readout_summary
from lerobot_tfd.benchmark.report import build_table, plot_curves, summarize
from lerobot_tfd.benchmark.stages import encoder_digest
from lerobot_tfd.benchmark.state import RUN_STATE_FILE, BCRunState
from lerobot_tfd.cli import run_cli
from lerobot_tfd.errors import UserInputError
from lerobot_tfd.integrity import IntegrityError, read_json
from lerobot_tfd.rundir import atomic_write_json, atomic_write_text, check_same_settings

logger = logging.getLogger("lerobot_tfd.benchmark")
DIGESTS_KEY = "encoder_digests"  # in benchmark_config.json and results.json: {label: `encoder_digest`}


class CellsFailedError(RuntimeError):
    """Units of the plan failed on every attempt (named, with their logs, in the message)."""


def run_benchmark(cfg: BenchmarkConfig) -> dict:
    """Every stage and cell of `cfg` not finished yet (on `cfg.launcher`), then the table, JSON and curves.
    With `table_only`: the table of the runs finished so far, nothing trained. A shard (`--shard=I/N`) runs
    its cells and writes no table (a run without `--shard`, or `--table_only`, aggregates)."""
    # absolute paths: a SLURM job or a worker may start in another directory than the driver
    cfg = dataclasses.replace(
        cfg,
        output_dir=str(Path(cfg.output_dir).expanduser().absolute()),
        data_dir=str(Path(cfg.data_dir).expanduser().absolute()),
    )
    out = Path(cfg.output_dir)
    current = config_record(cfg)
    if cfg.table_only:
        return table_so_far(cfg, out)
    current[DIGESTS_KEY] = {arm.label: encoder_digest(cfg, arm) for arm in cfg.arms()}
    _check_resume(cfg, out, current)
    out.mkdir(parents=True, exist_ok=True)
    index, count = parse_shard(cfg.shard)
    name = "driver.lease" if count == 1 else f"driver_shard{index}of{count}.lease"
    try:
        lease = Lease.acquire(out / name, what=f"the benchmark in {out}")
    except LeaseHeld as e:
        raise UserInputError(f"another lerobot-tfd-benchmark drives {out}: {e.holder.describe()}") from e
    try:
        atomic_write_json(out / CONFIG_FILE, current)
        t0 = time.perf_counter()
        plan = make_plan(cfg).shard(index, count)
        todo = Plan(
            tuple(s for s in plan.demos if not stage_made(cfg, s)),
            tuple(s for s in plan.embeds if not stage_made(cfg, s)),
            tuple(c for c in plan.cells if not cell_finished(cfg, c)),
        )
        logger.info(
            "%d of the %d cells to run (%s launcher, %d threads per run)",
            len(todo.cells),
            len(plan.cells),
            cfg.launcher.type,
            cfg.launcher.threads(cfg.threads_per_run),
        )
        failures = launch(cfg, todo)
        if failures is None:
            return {"submitted": [c.id for c in plan.cells]}
        if failures:
            logs = {c.id: f"; its log: {log_path(out, c)}" for c in plan.cells}
            raise CellsFailedError(
                f"{len(failures)} unit(s) of the benchmark in {out} failed on every attempt (after "
                f"{cfg.launcher.max_requeues} runs again): "
                + "; ".join(f"{unit}: {why}{logs.get(unit, '')}" for unit, why in sorted(failures.items()))
                + ". The finished cells are kept: --table_only=true shows their groups, --resume=true runs "
                "the rest"
            )
        if count > 1:
            logger.info(
                "shard %d/%d: %d cells done; aggregate with --table_only=true", index, count, len(plan.cells)
            )
            return {"shard": cfg.shard, "cells": [c.id for c in plan.cells]}
        return _write_results(cfg, out, plan, round(time.perf_counter() - t0, 1), current)
    finally:
        lease.release()


def launch(cfg: BenchmarkConfig, plan: Plan) -> dict[str, str] | None:
    """Run `plan` on `cfg.launcher`; {unit id: why} of the units that failed on every attempt (None: submitted
    to SLURM without waiting)."""
    kind = cfg.launcher.type
    if kind == "sequential":
        return run_sequential(cfg, plan)
    if kind == "local":
        return run_local(cfg, plan)
    from lerobot_tfd.benchmark.slurm import run_slurm  # needs submitit: imported for this launcher only

    cfg.launcher.check_timeout(measured_cell_seconds(Path(cfg.output_dir).expanduser()))
    return run_slurm(cfg, plan)


def config_record(cfg: BenchmarkConfig) -> dict:
    """The config as `benchmark_config.json` keeps it (the launcher with its `type`)."""
    current = dataclasses.asdict(cfg)
    current["launcher"] = {"type": cfg.launcher.type, **current["launcher"]}
    return current


def config_from_record(record: dict) -> BenchmarkConfig:
    """The `BenchmarkConfig` of a saved record -- `benchmark_config.json`, or the `config` of `results.json` /
    `results_so_far.json` -- without what the record adds beside the flags (the encoders' digests)."""
    return draccus.decode(BenchmarkConfig, {k: v for k, v in record.items() if k != DIGESTS_KEY})


def measured_cell_seconds(out: Path) -> float | None:
    """The longest time one finished cell of `out` took (None before any has finished)."""
    seconds = [read_json(p, "cell record")["seconds"] for p in sorted((out / CELLS_DIR).glob("*.json"))]
    return max(seconds) if seconds else None


def _write_results(cfg: BenchmarkConfig, out: Path, plan: Plan, seconds: float, config: dict) -> dict:
    """The table, `results.json` (with `config`: what `benchmark_config.json` holds) and the curves."""
    runs = [
        run_record(
            cfg, arm, c.task, c.view, c.seed, BCRunState.read(_state_file(out, arm, c.task, c.view, c.seed))
        )
        for c in plan.cells
        for arm in cfg.arms()
    ]
    table, paired, markdown = build_table(cfg, runs)
    readouts = readout_summary(cfg)
    markdown += "\n".join(readout_lines(cfg, readouts)) + "\n" * bool(readouts)
    atomic_write_text(out / "results.md", markdown)
    results = {
        "config": config,
        "table": table,
        "paired": paired,
        "runs": runs,
        "offline": offline_summary(cfg, runs),
        "readouts": readouts,
        "seconds": seconds,
    }
    atomic_write_json(out / "results.json", results)
    plot_curves(cfg, runs, out / f"curves_{cfg.suite}.png")
    logger.info("results in %s:\n%s", out, markdown)
    return results


def _state_file(out: Path, arm: Arm, task: str, view: str, seed: int) -> Path:
    return run_dir_of(out, arm.label, task, view, seed) / RUN_STATE_FILE


def table_so_far(cfg: BenchmarkConfig, out: Path) -> dict:
    """`results_so_far.md` / `.json` from the finished runs in `out` (which must hold this benchmark: same
    protocol). Only (task, view, seed) groups every encoder has finished enter, so every difference is
    paired. A group with a run state that cannot be read is left out and named with the reason (in the
    table, in `unreadable`, and in a warning); nothing is repaired here -- a resumed benchmark does that."""
    config_file = out / CONFIG_FILE
    if not config_file.is_file():
        raise FileNotFoundError(f"{out}: no benchmark here (no {CONFIG_FILE})")
    saved = _saved_config(config_file)
    check_same_settings(saved, dataclasses.asdict(cfg), RESUME_KEYS, what=str(out))
    runs, missing, unreadable = [], [], {}
    for task in cfg.tasks:
        for view in cfg.views:
            for seed in cfg.seeds:
                group, name = [], f"{task} {view} seed {seed}"
                for arm in cfg.arms():
                    f = run_dir_of(out, arm.label, task, view, seed) / RUN_STATE_FILE
                    try:
                        state = BCRunState.read(f) if f.is_file() else BCRunState()
                    except ValueError as e:
                        logger.warning("left out of the table: %s", e)
                        unreadable[name] = str(e)
                        break
                    if not state.done:
                        break
                    group.append(run_record(cfg, arm, task, view, seed, state))
                if len(group) == len(cfg.encoders):
                    runs += group
                else:
                    missing.append(name)
    if not runs and unreadable:
        raise IntegrityError(f"{out}: no group to show; " + "; ".join(unreadable.values()))
    if not runs:
        raise ValueError(f"{out}: no (task, view, seed) has finished for every encoder yet")
    table, paired, markdown = build_table(cfg, runs)
    readouts = {}
    if all(stage_made(cfg, s) for s in make_plan(cfg).embeds if s.heldout):
        readouts = readout_summary(cfg)
        markdown += "\n".join(readout_lines(cfg, readouts)) + "\n" * bool(readouts)
    if missing:
        markdown += f"\n_Not finished yet (left out): {', '.join(missing)}._\n"
    for name, why in unreadable.items():
        markdown += f"\n_{name}: a run state cannot be read: {why}_\n"
    atomic_write_text(out / "results_so_far.md", markdown)
    results = {"config": config_record(cfg), "table": table, "paired": paired, "runs": runs}
    results |= {"offline": offline_summary(cfg, runs), "readouts": readouts}
    results |= {"missing": missing, "unreadable": unreadable}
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
    saved = _saved_config(config_file) if config_file.exists() else {}
    check_same_settings(saved, current, RESUME_KEYS, what=str(out))
    _check_same_encoders(saved, current, out)


def _check_same_encoders(saved: dict, current: dict, out: Path) -> None:
    """The encoders a resumed benchmark compares are the networks its finished runs were made with: same path
    or name is not enough (a fine-tuning run redone in place, a checkpoint replaced, a machine where the
    encoder was trained again). A changed digest is refused, naming the encoder; a benchmark started before
    the digests were recorded is resumed with a warning that this could not be checked."""
    before = saved.get(DIGESTS_KEY)
    if before is None:
        logger.warning(
            "%s was started before benchmarks recorded their encoders' digests: that its encoders are the "
            "networks its finished runs used cannot be checked",
            out,
        )
        return
    encoders = dict(zip(current["labels"], current["encoders"], strict=True))
    changed = [
        f"{label} ({encoders[label]}): saved {before.get(label)}, now {digest}"
        for label, digest in current[DIGESTS_KEY].items()
        if before.get(label) != digest
    ]
    if changed:
        raise UserInputError(
            f"cannot resume {out}: an encoder is not the network its finished runs were made with (weight "
            f"digests: {'; '.join(changed)}); restore those weights, or pass another --output_dir"
        )


def _saved_config(path: Path) -> dict:
    """A benchmark's saved config; one written before `--policy.type` existed was of `tfd_bc`."""
    saved = read_json(path, "benchmark config")
    saved.setdefault("policy", {"type": "tfd_bc"})
    return saved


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
        "offline": state.offline,
    }


def _benchmark_and_print(cfg: BenchmarkConfig) -> None:
    results = run_benchmark(cfg)
    out = Path(cfg.output_dir)
    if cfg.table_only:
        print((out / "results_so_far.md").read_text())
    elif "submitted" in results:
        print(f"submitted {len(results['submitted'])} cells; rerun with --resume=true to wait and aggregate")
    elif "shard" in results:
        print(f"shard {cfg.shard}: {len(results['cells'])} cells done; --table_only=true aggregates")
    else:
        print((out / "results.md").read_text())
        print(f"took {results['seconds']} s; curves and per-run JSON in {cfg.output_dir}")


def main() -> None:
    """`lerobot-tfd-benchmark` entry point."""
    run_cli(
        BenchmarkConfig, _benchmark_and_print, prog="lerobot-tfd-benchmark", user_errors=(CellsFailedError,)
    )


if __name__ == "__main__":
    main()
