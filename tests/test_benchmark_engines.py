"""The benchmark's engines on a tiny grid -- 2 encoders x 1 task x 1 view x 2 training seeds, so 2 cells of
4 BC steps and a few 40-step episodes each -- run for real: `sequential` in this process, `local` in 2 spawned
worker processes, `slurm` as job arrays on the one-node cluster (`tests/slurm_fixtures.py`). Kills are real
(SIGKILL of the pid a lease names, `scontrol requeue` of the job that holds a cell), never monkeypatched.

Every engine must give what the sequential run gives at the same thread count (1 per run): the same
per-episode outcomes, every weight tensor `torch.equal`, `results.json` equal but for its timing fields.
"""

from __future__ import annotations

import dataclasses
import json
import multiprocessing
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from lerobot_tfd import TFDEncoder
from lerobot_tfd.benchmark import (
    BenchmarkConfig,
    CellsFailedError,
    EvalBudget,
    LocalLauncherConfig,
    SlurmLauncherConfig,
    run_benchmark,
    stages,
)
from lerobot_tfd.benchmark.lease import Lease, job_state
from lerobot_tfd.errors import UserInputError
from lerobot_tfd.rundir import host_name

pytestmark = pytest.mark.slow

TASK, VIEW, SEEDS, LABELS = "drawer-open-v3", "top", (0, 1), ("base", "tfd")
BIN = Path(sys.executable).parent
SIDE_FILES = re.compile(r"\.(tmp|old|stale)-")


@pytest.fixture(scope="module")
def root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("engines")
    TFDEncoder.from_backbone("r3m-resnet18", image_size=32).save_pretrained(root / "tfd_run" / "encoder")
    return root


def grid(root: Path, name: str, **kw) -> BenchmarkConfig:
    """The tiny grid, its runs in `root/name`, its demonstrations and embeddings shared in `root/data`."""
    args = dict(
        encoders=["r3m-resnet18", str(root / "tfd_run")],
        labels=list(LABELS),
        encoder_weights={"r3m-resnet18": "random"},
        tasks=[TASK],
        views=[VIEW],
        seeds=list(SEEDS),
        steps=4,
        eval_every=2,
        eval=EvalBudget(n_episodes=1, final_n_episodes=3, chunk=1),  # the final evaluation saved per episode
        demos=2,
        image_size=32,
        data_dir=str(root / "data"),
        output_dir=str(root / name),
        num_workers=0,
        episode_length=40,
        threads_per_run=1,
        heldout_demos=2,  # the offline action error of every run, on 2 held-out expert episodes
    )
    return BenchmarkConfig(**(args | kw))


def run_dir(out: Path, label: str, seed: int) -> Path:
    return out / "runs" / label / TASK / VIEW / f"seed{seed}"


def without_timing(out: Path) -> dict:
    """`results.json` less what depends on when and where it ran: the config (output_dir, launcher), the
    seconds, each evaluation's `eval_s`."""
    results = json.loads((out / "results.json").read_text())
    del results["config"], results["seconds"]
    for run in results["runs"]:
        for evaluation in run["evals"]:
            del evaluation["eval_s"]
    return results


def _differences(a: object, b: object, where: str = "") -> list[str]:
    """Where two JSON values differ (paths), for a readable failure."""
    if isinstance(a, dict) and isinstance(b, dict):
        return [d for k in sorted(set(a) | set(b)) for d in _differences(a.get(k), b.get(k), f"{where}.{k}")]
    if isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        return [
            d for i, (x, y) in enumerate(zip(a, b, strict=True)) for d in _differences(x, y, f"{where}[{i}]")
        ]
    return [] if a == b else [f"{where}: {a!r} != {b!r}"]


def assert_same_as(reference: Path, out: Path) -> None:
    differ = _differences(without_timing(out), without_timing(reference))
    assert not differ, differ[:10]
    ref_runs = json.loads((reference / "results.json").read_text())["runs"]
    assert [e["successes"] for r in ref_runs for e in r["evals"]] == [
        e["successes"] for r in json.loads((out / "results.json").read_text())["runs"] for e in r["evals"]
    ]
    for label in LABELS:
        for seed in SEEDS:
            a = load_file(str(run_dir(reference, label, seed) / "checkpoint" / "model.safetensors"))
            b = load_file(str(run_dir(out, label, seed) / "checkpoint" / "model.safetensors"))
            assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a), (label, seed)


def cell_records(out: Path) -> list[dict]:
    return [json.loads(p.read_text()) for p in sorted((out / "cells").glob("*.json"))]


def assert_overlapping(out: Path) -> None:
    """Both cells ran at once (in different processes): each started before the other ended."""
    a, b = cell_records(out)
    assert a["pid"] != b["pid"]
    assert a["start"] < b["end"] and b["start"] < a["end"], (a, b)


def assert_clean(*folders: Path) -> None:
    """No temporary, set-aside or stale file left anywhere, and no lease held."""
    for folder in folders:
        left = [p for p in folder.rglob("*") if SIDE_FILES.search(p.name) or p.suffix == ".lease"]
        assert left == [], left


def file_times(out: Path, *parts: str) -> dict[str, int]:
    return {str(p): p.stat().st_mtime_ns for part in parts for p in sorted((out / part).rglob("*"))}


@pytest.fixture(scope="module")
def reference(root: Path) -> Path:
    """The grid run sequentially: what every engine must reproduce."""
    run_benchmark(grid(root, "sequential"))
    return root / "sequential"


def test_sequential_grid_reruns_no_cell_and_writes_the_same_tables(root, reference, caplog):
    # the demonstrations recorded once, the held-out ones once and the saved encoder's embeddings made once
    kept = sorted(p.name for p in (root / "data").iterdir() if not p.name.startswith("."))
    assert len(kept) == 4 and kept[1].startswith(kept[0] + "_emb_"), kept
    assert "_2heldout50000state_" in kept[2] and kept[3].startswith(kept[2] + "_emb_"), kept
    # the offline readout: every run's action error on the held-out episodes, beside the mean action
    results = json.loads((reference / "results.json").read_text())
    for run in results["runs"]:
        assert run["offline"]["episodes"] == [0, 1] and len(run["offline"]["policy_mse"]) == 2
    diff = results["offline"]["tfd"]["difference_to_first"]
    assert diff["pairs"] == 4 and diff["resampled"] == "training seeds, then held-out episodes"
    assert diff["ci95"][0] <= diff["value"] <= diff["ci95"][1]
    assert "**Offline action error on 2 held-out demonstrations" in (reference / "results.md").read_text()
    # the representation readouts: of the saved encoder only (the random backbone is another net per seed)
    readouts = results["readouts"]
    assert list(readouts["encoders"]) == ["tfd"] and "random weights" in readouts["skipped"]["base"]
    row = readouts["per_task_view"][f"{TASK} {VIEW}"]["tfd"]
    assert row["targets"] == ["hand_x", "hand_y", "hand_z", "obj1_x", "obj1_y", "obj1_z"]
    assert row["ci95"][0] <= row["state_probe_r2"] <= row["ci95"][1] and row["frames"] > 0
    assert "**Representation readouts on 2 held-out demonstrations" in (reference / "results.md").read_text()
    assert {r["threads"] for r in cell_records(reference)} == {1}
    # each group says the machine it ran on (its CPU's kernels and library versions)
    assert {r["machine"]["cpu_capability"] for r in cell_records(reference)} == {
        torch.backends.cpu.get_cpu_capability()
    }
    tables = (reference / "results.md").read_bytes()
    before = file_times(reference, "runs", "cells")
    with caplog.at_level("INFO", logger="lerobot_tfd.benchmark"):
        run_benchmark(grid(root, "sequential", resume=True))
    assert "0 of the 2 cells to run" in caplog.text
    assert (reference / "results.md").read_bytes() == tables
    assert file_times(reference, "runs", "cells") == before  # nothing trained, evaluated or recorded again
    assert_clean(reference, root / "data")


def test_readouts_pair_the_same_frames_and_an_encoder_against_itself_is_cka_1(root, reference):
    """Three arms, two of them the same saved encoder: the same embeddings (one shared stage), so their probe
    difference is 0 and their CKA 1 exactly; another encoder (of another embedding size) has a CKA below 1,
    and the table says the sizes differ. Training demonstrations (no simulator state) are refused, naming
    the key."""
    from lerobot_tfd.benchmark.plan import make_plan, run_stage
    from lerobot_tfd.benchmark.readouts_table import (
        ReadoutInputError,
        heldout_embeddings,
        readout_lines,
        readout_summary,
    )

    torch.manual_seed(11)
    other = TFDEncoder.from_backbone("imagenet-efficientnet-lite0", image_size=32)  # 1280-d, the wheel's
    other.save_pretrained(root / "other" / "encoder")
    saved = str(root / "tfd_run")
    arms = {"encoders": [saved, saved, str(root / "other")], "labels": ["a", "a2", "b"]}
    cfg = grid(root, "readouts", encoder_weights={}, **arms)
    for stage in make_plan(cfg).stages():
        if stage.heldout:
            run_stage(cfg, stage)
    summary = readout_summary(cfg)
    rows = summary["per_task_view"][f"{TASK} {VIEW}"]
    assert rows["a2"]["state_probe_r2"] == rows["a"]["state_probe_r2"]
    assert rows["a2"]["difference_to_first"] == {"r2_difference": 0.0, "ci95": [0.0, 0.0]}
    assert rows["a2"]["cka_to_first"]["value"] == pytest.approx(1.0, abs=1e-9)
    assert rows["b"]["cka_to_first"]["value"] < 0.999
    lo, hi = rows["b"]["cka_to_first"]["ci95"]
    # Two held-out episodes: a resample of both (in either order) is the whole set again, whose CKA the
    # bootstrap computes through the frames' Gram matrices and the value directly -- equal up to rounding.
    assert lo - 1e-12 <= rows["b"]["cka_to_first"]["value"] <= hi + 1e-12
    assert summary["encoders"]["a2"]["difference_to_first"]["value"] == 0.0
    dims = {label: enc["embedding_dims"] for label, enc in summary["encoders"].items()}
    assert dims["a"] == dims["a2"] != dims["b"] == 1280
    note = "\n".join(readout_lines(cfg, summary))
    assert f"Embedding sizes differ (a {dims['a']}, a2 {dims['a2']}, b 1280)" in note
    train_embedded = next(p for p in (root / "data").iterdir() if "_2demos_" in p.name and "_emb_" in p.name)
    with pytest.raises(ReadoutInputError, match="observation.environment_state"):
        heldout_embeddings(train_embedded)


def test_two_local_workers_run_cells_at_once_with_the_same_results(root, reference):
    out = root / "local"
    run_benchmark(grid(root, "local", launcher=LocalLauncherConfig(workers=2)))
    assert_overlapping(out)
    assert_same_as(reference, out)
    assert_clean(out)


def _kill_in_evaluation(out: Path, killed: dict, stop: threading.Event) -> None:
    """SIGKILL the worker holding a cell once one of its runs has saved part of an evaluation (the pid read
    from the cell's lease); what that evaluation had saved goes into `killed`."""
    while not stop.is_set():
        for lease in sorted((out / "cells").glob("*.lease")):
            holder = Lease.read(lease)
            seed = int(lease.stem.rsplit("seed", 1)[1])
            for label in LABELS:
                for saved in run_dir(out, label, seed).glob("eval_step*.json"):
                    if holder is None or holder.pid == os.getpid():
                        continue
                    os.kill(holder.pid, signal.SIGKILL)
                    time.sleep(0.5)  # the file as the dead worker left it
                    done = json.loads(saved.read_text())
                    step = int(saved.stem.removeprefix("eval_step"))
                    killed.update(
                        pid=holder.pid, cell=lease.stem, label=label, step=step, seeds=done["seeds"]
                    )
                    return
        time.sleep(0.02)


def evaluated_seeds(log: str, label: str, step: int) -> list[list[int]]:
    """The env seeds each attempt of a cell evaluated for `label` at `step`, read from the cell's log."""
    attempts: list[list[int]] = []
    for line in log.splitlines():
        if re.search(r"cell .*: attempt \d+", line):
            attempts.append([])
        m = re.search(rf"\b{label} .*\| step {step}: evaluating env seeds (\d+)\.\.(\d+)", line)
        if m:
            attempts[-1] += range(int(m[1]), int(m[2]) + 1)
    return attempts


def test_a_worker_killed_mid_cell_is_replaced_and_the_grid_ends_the_same(root, reference):
    out = root / "killed"
    killed: dict = {}
    stop = threading.Event()
    killer = threading.Thread(target=_kill_in_evaluation, args=(out, killed, stop), daemon=True)
    killer.start()
    try:
        run_benchmark(grid(root, "killed", launcher=LocalLauncherConfig(workers=2)))
    finally:
        stop.set()
        killer.join()
    assert killed, "no worker was killed: the grid ended before any evaluation file was seen"
    assert_same_as(reference, out)
    log = (out / "logs" / f"{killed['cell']}.log").read_text()
    assert "attempt 2" in log
    attempts = evaluated_seeds(log, killed["label"], killed["step"])
    assert len(attempts) == 2, attempts
    # the second attempt evaluated only the episodes the first had not saved (none, when the kill came after
    # the evaluation's last episode was saved), and together they are the evaluation's episodes
    episodes = 3 if killed["step"] == 4 else 1  # the final evaluation has 3, the one at step 2 one
    assert not set(attempts[1]) & set(killed["seeds"]), (killed, attempts)
    assert sorted(killed["seeds"] + attempts[1]) == list(range(100_000, 100_000 + episodes)), (
        killed,
        attempts,
    )
    assert_clean(out, root / "data")


def test_two_drivers_on_one_output_dir_the_second_refuses_naming_the_first(root, reference):
    holder = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import sys, time; from lerobot_tfd.benchmark.lease import Lease; "
            f"Lease.acquire({str(reference / 'driver.lease')!r}, 'a driver'); print('held', flush=True); "
            "time.sleep(120)",
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(UserInputError, match=rf"drives .*host {host_name()}, pid {holder.pid}"):
            run_benchmark(grid(root, "sequential", resume=True))
    finally:
        holder.kill()
        holder.wait()
    (reference / "driver.lease").unlink()


def test_a_cell_that_fails_for_real_is_named_and_the_others_finish(root, reference):
    out = root / "failing"
    shutil.copytree(reference, out)
    for p in (out / "cells").glob("*.json"):
        p.unlink()
    for label in LABELS:  # seed 1 must run again from nothing
        shutil.rmtree(run_dir(out, label, 1))
    broken = run_dir(out, "tfd", 0)  # seed 0's tfd run: a damaged state and no checkpoint to rebuild it from
    (broken / "state.json").write_text('{"step": 4, "ev')
    shutil.rmtree(broken / "checkpoint")
    cfg = grid(root, "failing", resume=True, launcher=LocalLauncherConfig(workers=2, max_requeues=1))
    with pytest.raises(CellsFailedError) as failed:
        run_benchmark(cfg)
    message = str(failed.value)
    assert f"{TASK}_{VIEW}_seed0: IntegrityError: {broken / 'state.json'}" in message
    assert f"its log: {out / 'logs' / f'{TASK}_{VIEW}_seed0.log'}" in message
    assert f"{TASK}_{VIEW}_seed1" not in message
    log = (out / "logs" / f"{TASK}_{VIEW}_seed0.log").read_text()
    assert log.count("no checkpoint to rebuild it from") >= 2  # the first run and the one run again
    assert (out / "cells" / f"{TASK}_{VIEW}_seed1.json").is_file()
    so_far = run_benchmark(dataclasses.replace(cfg, table_only=True))
    assert {r["seed"] for r in so_far["runs"]} == {1}
    assert so_far["missing"] == [f"{TASK} {VIEW} seed 0"]
    md = (out / "results_so_far.md").read_text()
    assert "Not finished yet (left out): drawer-open-v3 top seed 0" in md
    assert f"drawer-open-v3 top seed 0: a run state cannot be read: {broken / 'state.json'}" in md


def _record_counting(cfg: BenchmarkConfig, marks: str) -> str:
    """`stages.demo_dataset` in a spawned process, leaving a file in `marks` if this process recorded."""
    real = stages._record

    def counted(*args, **kwargs):
        Path(marks, f"recorded-{os.getpid()}").touch()
        return real(*args, **kwargs)

    stages._record = counted
    return str(stages.demo_dataset(cfg, TASK, VIEW)[1])


def test_two_cells_needing_the_same_demonstrations_record_them_once(root, tmp_path):
    cfg = grid(root, "unused", data_dir=str(tmp_path / "data"), demos=1)
    context = multiprocessing.get_context("spawn")
    with context.Pool(2) as pool:
        roots = pool.starmap(_record_counting, [(cfg, str(tmp_path))] * 2)
    assert roots[0] == roots[1] and Path(roots[0]).is_dir()
    assert len(list(tmp_path.glob("recorded-*"))) == 1
    assert_clean(tmp_path / "data")


# --- SLURM ------------------------------------------------------------------------------------------------


def slurm(**kw) -> SlurmLauncherConfig:
    return SlurmLauncherConfig(**({"cpus_per_task": 1, "mem_gb": 3, "timeout_min": 15, "poll_s": 1.0} | kw))


@pytest.mark.slurm
def test_slurm_array_runs_cells_at_once_with_the_same_results(root, reference, slurm_cluster):
    out = root / "slurm"
    run_benchmark(grid(root, "slurm", launcher=slurm(max_parallel=2)))
    assert_overlapping(out)
    assert {r["job"].split("_")[0] for r in cell_records(out)} != {None}  # they ran as SLURM array tasks
    assert_same_as(reference, out)
    assert_clean(out)


def _cli_args(cfg: BenchmarkConfig) -> list[str]:
    """The command line of `cfg` (its launcher a SLURM one)."""
    launcher = {f"--launcher.{k}={v}" for k, v in dataclasses.asdict(cfg.launcher).items() if v is not None}
    return [
        f"--encoders={json.dumps(cfg.encoders)}",
        f"--labels={json.dumps(cfg.labels)}",
        f"--encoder_weights={json.dumps(cfg.encoder_weights)}",
        f"--tasks={json.dumps(cfg.tasks)}",
        f"--views={json.dumps(cfg.views)}",
        f"--seeds={json.dumps(cfg.seeds)}",
        *(
            f"--{k}={getattr(cfg, k)}"
            for k in ("steps", "eval_every", "demos", "image_size", "episode_length")
        ),
        *(f"--{k}={getattr(cfg, k)}" for k in ("data_dir", "output_dir", "num_workers", "threads_per_run")),
        f"--heldout_demos={cfg.heldout_demos}",
        *(f"--eval.{k}={v}" for k, v in dataclasses.asdict(cfg.eval).items()),
        "--launcher.type=slurm",
        *sorted(a for a in launcher if not a.startswith("--launcher.setup")),
    ]


def _wait_for(what: str, check, timeout_s: float = 300.0):
    t0 = time.time()
    while time.time() - t0 < timeout_s:
        found = check()
        if found:
            return found
        time.sleep(0.2)
    raise AssertionError(f"waited {timeout_s:.0f} s for {what}")


@pytest.mark.slurm
def test_slurm_driver_killed_then_resumed_and_a_requeued_cell_end_the_same(root, reference, slurm_cluster):
    """One array task at a time: the driver is SIGKILLed once the first cell has finished and the second one
    runs; that cell's job is requeued by SLURM (`scontrol requeue`) once it has saved part of its first run's
    final evaluation; the resumed driver submits nothing, waits for the requeued job, and the grid ends as the
    sequential one."""
    out = root / "slurm_resumed"
    cfg = grid(root, "slurm_resumed", launcher=slurm(max_parallel=1))
    driver = subprocess.Popen([str(BIN / "lerobot-tfd-benchmark"), *_cli_args(cfg)], start_new_session=True)
    first, second = (f"{TASK}_{VIEW}_seed{s}" for s in SEEDS)
    try:
        _wait_for("the first cell to finish", lambda: (out / "cells" / f"{first}.json").is_file())
        holder = _wait_for("the second cell to start", lambda: Lease.read(out / "cells" / f"{second}.lease"))
    finally:
        driver.send_signal(signal.SIGKILL)
        driver.wait()
    assert holder.job is not None
    finished = file_times(out, f"runs/base/{TASK}/{VIEW}/seed0", f"runs/tfd/{TASK}/{VIEW}/seed0")
    jobs = json.loads((out / "launch.json").read_text())["jobs"]
    # the rest of the cell (an episode or two, then the whole tfd run) outlasts SLURM's KillWait (2 s): the
    # job's first run does not finish it
    saved = run_dir(out, "base", 1) / "eval_step4.json"
    _wait_for("the second cell to save part of its final evaluation", saved.is_file)
    subprocess.run(["scontrol", "requeue", holder.job], check=True)
    _wait_for("the job's first run to end", lambda: job_state(holder.job) not in ("RUNNING", "COMPLETING"))
    seeds = json.loads(saved.read_text())["seeds"] if saved.is_file() else []  # as the first run left it
    assert not (out / "cells" / f"{second}.json").exists(), "the cell finished before SLURM killed its job"
    run_benchmark(dataclasses.replace(cfg, resume=True))
    assert (
        json.loads((out / "launch.json").read_text())["jobs"] == jobs
    )  # the live job was not submitted again
    assert file_times(out, f"runs/base/{TASK}/{VIEW}/seed0", f"runs/tfd/{TASK}/{VIEW}/seed0") == finished
    record = json.loads((out / "cells" / f"{second}.json").read_text())
    assert record["job"] == holder.job and record["attempt"] == 2  # the requeued job's second run of the cell
    attempts = evaluated_seeds((out / "logs" / f"{second}.log").read_text(), "base", 4)
    assert len(attempts) == 2 and not set(attempts[1]) & set(seeds), (seeds, attempts)
    assert_same_as(reference, out)
    assert_clean(out)
