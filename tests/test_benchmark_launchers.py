"""The benchmark's plan, launchers and leases without running a cell: what a launcher config that cannot work
says (before anything is submitted), how the plan shards, who a lease names, and that temporary names carry
the host so one node of a cluster never removes what another writes."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from lerobot_tfd import rundir
from lerobot_tfd.benchmark import (
    BenchmarkConfig,
    LauncherError,
    LocalLauncherConfig,
    SlurmLauncherConfig,
    make_plan,
)
from lerobot_tfd.benchmark.lease import Lease, LeaseHeld, exclusive
from lerobot_tfd.cli import run_cli
from lerobot_tfd.rundir import clean_stale_in, host_name

BIN = Path(sys.executable).parent


def _dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def test_launcher_configs_that_cannot_work_are_refused_by_name():
    with pytest.raises(LauncherError, match="`launcher.workers` must be >= 1, got 0"):
        LocalLauncherConfig(workers=0)
    with pytest.raises(LauncherError, match="`launcher.max_requeues` must be >= 0"):
        LocalLauncherConfig(max_requeues=-1)
    with pytest.raises(LauncherError, match="`launcher.cells_per_job` must be >= 1"):
        SlurmLauncherConfig(cells_per_job=0)
    with pytest.raises(LauncherError, match="`threads_per_run` 4 exceeds `launcher.cpus_per_task` 2"):
        BenchmarkConfig(threads_per_run=4, launcher=SlurmLauncherConfig(cpus_per_task=2))
    with pytest.raises(ValueError, match="`threads_per_run` must be >= 1"):
        BenchmarkConfig(threads_per_run=0)
    slurm = SlurmLauncherConfig(timeout_min=5, cells_per_job=2)
    slurm.check_timeout(None)  # nothing measured yet: nothing to refuse
    slurm.check_timeout(140.0)  # 2 cells of 140 s fit in 5 minutes
    with pytest.raises(
        LauncherError, match=r"`launcher.timeout_min` 5 is shorter than 2 cell\(s\) take here"
    ):
        slurm.check_timeout(160.0)
    for shard in ("1/1", "2", "a/b", "-1/3"):
        with pytest.raises(ValueError, match="`shard`"):
            BenchmarkConfig(shard=shard)


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--launcher.type=local", "--launcher.workers=0"], "`launcher.workers` must be >= 1, got 0"),
        (
            ["--launcher.type=slurm", "--launcher.cpus_per_task=1", "--threads_per_run=2"],
            "`threads_per_run` 2 exceeds `launcher.cpus_per_task` 1",
        ),
    ],
)
def test_the_command_line_refuses_a_bad_launcher_in_one_line(tmp_path, args, message):
    def body(cfg):
        raise AssertionError("a bad launcher got past the parser")

    with pytest.raises(SystemExit) as refused:
        argv = [f"--output_dir={tmp_path / 'o'}", *args]
        run_cli(BenchmarkConfig, body, prog="lerobot-tfd-benchmark", argv=argv)
    assert str(refused.value).startswith("lerobot-tfd-benchmark: ") and message in str(refused.value)
    assert "\n" not in str(refused.value)  # one line
    assert not (tmp_path / "o").exists()  # refused before anything was made


def test_an_unknown_launcher_is_refused_naming_the_known_ones(tmp_path, capsys):
    with pytest.raises(SystemExit):
        argv = [f"--output_dir={tmp_path / 'o'}", "--launcher.type=ray"]
        run_cli(BenchmarkConfig, print, prog="lerobot-tfd-benchmark", argv=argv)
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert last == (
        "lerobot-tfd-benchmark: error: argument --launcher.type: invalid choice: 'ray' "
        "(choose from 'sequential', 'local', 'slurm')"
    )
    assert not (tmp_path / "o").exists()


def test_importing_the_benchmark_never_needs_submitit_and_slurm_without_it_says_how_to_install():
    code = (
        "import sys; sys.modules['submitit'] = None\n"  # as if it were not installed
        "import lerobot_tfd.benchmark\n"
        "from lerobot_tfd.benchmark import LauncherError\n"
        "try:\n"
        "    import lerobot_tfd.benchmark.slurm\n"
        "except LauncherError as e:\n"
        "    print(e)\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert "--launcher.type=slurm needs submitit: pip install 'lerobot_policy_tfd[slurm]'" in done.stdout


def test_a_shard_runs_every_nth_cell_and_only_the_stages_they_need():
    cfg = BenchmarkConfig(tasks=["drawer-open-v3", "hammer-v3"], views=["top"], seeds=[0, 1, 2])
    plan = make_plan(cfg)
    assert [c.id for c in plan.cells] == [
        f"{t}_top_seed{s}" for t in ("drawer-open-v3", "hammer-v3") for s in (0, 1, 2)
    ]
    shards = [plan.shard(i, 4) for i in range(4)]
    assert sorted(c.id for s in shards for c in s.cells) == sorted(c.id for c in plan.cells)
    assert [c.id for c in shards[3].cells] == ["hammer-v3_top_seed0"]
    assert [s.id for s in shards[3].demos] == ["demos_hammer-v3_top"]


def test_a_lease_names_its_live_holder_and_is_taken_over_from_a_dead_one(tmp_path):
    path = tmp_path / "cells" / "c.lease"
    holder = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import time; from lerobot_tfd.benchmark.lease import Lease; "
            f"Lease.acquire({str(path)!r}, 'cell c'); print('held', flush=True); time.sleep(60)",
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(LeaseHeld, match=rf"cell c is held by host {host_name()}, pid {holder.pid}"):
            Lease.acquire(path, "cell c")
    finally:
        holder.kill()
        holder.wait()
    lease = Lease.acquire(path, "cell c")  # its holder is dead: taken over, as the next attempt
    assert lease.holder.attempt == 2 and lease.holder.pid == os.getpid()
    lease.release()
    assert sorted(p.name for p in path.parent.iterdir()) == []
    (path.parent / "c.lease").write_text("half a lea")
    with pytest.raises(ValueError, match=r"c.lease: not a lease"):
        Lease.acquire(path, "cell c")


def test_exclusive_waits_for_the_holder_then_runs(tmp_path):
    path = tmp_path / "stage.lease"
    with exclusive(path, "a stage"):
        with pytest.raises(LeaseHeld):
            Lease.acquire(path, "a stage")  # held by this process: never taken twice
    with exclusive(path, "a stage"):
        pass
    assert not path.exists()


def test_only_this_hosts_dead_temporaries_are_cleaned(tmp_path):
    folder = tmp_path / "run"
    folder.mkdir()
    final = folder / "checkpoint"
    mine_dead = folder / f".checkpoint.tmp-{host_name()}-{_dead_pid()}"
    mine_live = folder / f".checkpoint.tmp-{host_name()}-{os.getppid()}"
    other_host = folder / f".checkpoint.tmp-node17-{_dead_pid()}"  # a pid dead here says nothing there
    legacy = folder / f".checkpoint.tmp-{_dead_pid()}"  # named before the host was in it: this host's
    for p in (mine_dead, mine_live, other_host, legacy):
        p.mkdir()
    assert rundir.tmp_path(final).name == f".checkpoint.tmp-{host_name()}-{os.getpid()}"
    removed = clean_stale_in(folder)
    assert sorted(removed) == sorted([mine_dead, legacy])
    assert mine_live.exists() and other_host.exists()


def test_a_cell_refuses_an_output_dir_that_moved_or_holds_another_plan(tmp_path):
    from lerobot_tfd.benchmark import Cell, run_cell
    from lerobot_tfd.benchmark.driver import config_record

    cfg = BenchmarkConfig(
        output_dir=str(tmp_path / "bench"), tasks=["drawer-open-v3"], views=["top"], seeds=[0]
    )
    cell = Cell("drawer-open-v3", "top", 0)
    with pytest.raises(FileNotFoundError, match=r"no benchmark here .*was the output directory moved"):
        run_cell(cfg, cell)
    (tmp_path / "bench").mkdir()
    other = dataclasses.replace(cfg, steps=cfg.steps + 1)
    (tmp_path / "bench" / "benchmark_config.json").write_text(json.dumps(config_record(other)))
    with pytest.raises(ValueError, match=rf"steps: saved {cfg.steps + 1}, now {cfg.steps}"):
        run_cell(cfg, cell)
    assert sorted(p.name for p in (tmp_path / "bench").iterdir()) == ["benchmark_config.json"]  # nothing run
