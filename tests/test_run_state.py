"""Run state that survives a kill: the training-state helper both trainers use (optimizer, schedule, every
RNG, the state JSON), and the benchmark's run state resumed from what a kill during a write leaves behind."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from lerobot_tfd.benchmark import (
    BCRunState,
    BenchmarkConfig,
    CellsFailedError,
    SequentialLauncherConfig,
    bc_run,
    cell,
    evaluation,
    finished_run,
    run_benchmark,
)
from lerobot_tfd.integrity import IntegrityError
from lerobot_tfd.rundir import atomic_dir
from lerobot_tfd.training_state import (
    OPTIMIZER_FILE,
    RNG_FILE,
    STATE_FILE,
    forked_rng,
    load_training_state,
    rng_state,
    save_training_state,
    set_rng_state,
)
from tests.test_benchmark import tiny


def _trained(seed: int) -> tuple[torch.nn.Module, torch.optim.Optimizer, torch.optim.lr_scheduler.LambdaLR]:
    torch.manual_seed(seed)
    model = torch.nn.Linear(3, 2)
    optimizer = torch.optim.AdamW(model.parameters(), lr=0.1)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda step: 1 / (step + 1))
    for _ in range(3):
        model(torch.randn(4, 3)).sum().backward()
        optimizer.step()
        scheduler.step()
    return model, optimizer, scheduler


def _checkpoint(folder: Path) -> Path:
    _, optimizer, scheduler = _trained(0)
    with atomic_dir(folder, what="checkpoint") as tmp:
        save_training_state(tmp, optimizer, {"step": 3, "note": "kept"}, scheduler)
    return folder


def test_a_saved_training_state_restores_the_optimizer_the_schedule_and_every_generator(tmp_path):
    _, optimizer, scheduler = _trained(0)
    torch.manual_seed(5)
    np.random.seed(5)
    np.random.standard_normal()  # numpy's legacy generator now holds a cached gaussian
    with atomic_dir(tmp_path / "ckpt", what="checkpoint") as tmp:
        save_training_state(tmp, optimizer, {"step": 3}, scheduler)
    expected = torch.rand(4), np.random.standard_normal(3), np.random.rand(2)

    _, fresh_optimizer, fresh_scheduler = _trained(1)
    torch.manual_seed(0)
    np.random.seed(0)
    assert load_training_state(tmp_path / "ckpt", fresh_optimizer, fresh_scheduler) == {"step": 3}
    assert torch.equal(torch.rand(4), expected[0])
    assert np.array_equal(np.random.standard_normal(3), expected[1])
    assert np.array_equal(np.random.rand(2), expected[2])
    saved, loaded = optimizer.state_dict(), fresh_optimizer.state_dict()
    assert saved["param_groups"] == loaded["param_groups"]
    for key in ("exp_avg", "exp_avg_sq", "step"):
        assert all(torch.equal(saved["state"][i][key], loaded["state"][i][key]) for i in saved["state"])
    assert fresh_scheduler.last_epoch == 3 and fresh_scheduler.get_last_lr() == scheduler.get_last_lr()


def test_forked_rng_leaves_every_generator_as_it_was():
    torch.manual_seed(1)
    np.random.seed(1)
    before = rng_state()
    with forked_rng():
        torch.rand(10)
        np.random.rand(10)
    after = rng_state()
    assert before.keys() == after.keys() and all(torch.equal(before[k], after[k]) for k in before)
    torch.rand(1)
    assert not torch.equal(rng_state()["torch"], before["torch"])  # outside the fork, draws count


def test_generators_saved_on_another_machine_restore_what_they_can_and_say_so(caplog):
    """A state saved with another number of CUDA devices restores the CPU generators and warns; one saved
    before numpy's state was kept (older checkpoints) leaves numpy's generator alone."""
    saved = rng_state()
    if torch.cuda.is_available():  # saved on a machine without CUDA
        other = {k: v for k, v in saved.items() if not k.startswith("cuda_")}
    else:  # saved on a machine with one CUDA device
        other = {**saved, "cuda_0": torch.zeros(16, dtype=torch.uint8)}
    torch.rand(3)
    with caplog.at_level("WARNING", logger="lerobot_tfd.training_state"):
        set_rng_state(other, "ckpt/rng_state.safetensors")
    assert "ckpt/rng_state.safetensors: saved the generators of" in caplog.text
    assert "does not continue exactly" in caplog.text and torch.equal(torch.get_rng_state(), saved["torch"])
    np.random.seed(3)
    numpy_before = np.random.get_state()[1].copy()
    set_rng_state({"torch": saved["torch"]}, "an older checkpoint")
    assert np.array_equal(np.random.get_state()[1], numpy_before)


def test_a_damaged_training_state_is_refused_naming_the_file(tmp_path):
    good = _checkpoint(tmp_path / "good")
    _, optimizer, scheduler = _trained(2)

    def damaged(name: str, cut: bool = True) -> Path:
        folder = tmp_path / f"bad_{name}_{'cut' if cut else 'missing'}"
        shutil.copytree(good, folder)
        data = (folder / name).read_bytes()
        if cut:
            (folder / name).write_bytes(data[: len(data) // 2])  # what a writer killed mid-file leaves
        else:
            (folder / name).unlink()
        return folder

    with pytest.raises(IntegrityError, match=r"training_state.json: this checkpoint's training state is not"):
        load_training_state(damaged(STATE_FILE), optimizer, scheduler)
    with pytest.raises(
        IntegrityError, match=r"optimizer.pt: this checkpoint's optimizer state is not readable"
    ):
        load_training_state(damaged(OPTIMIZER_FILE), optimizer, scheduler)
    with pytest.raises(IntegrityError, match=r"rng_state.safetensors: not a readable safetensors file"):
        load_training_state(damaged(RNG_FILE), optimizer, scheduler)
    with pytest.raises(FileNotFoundError, match=r"has no rng_state.safetensors; it cannot be resumed"):
        load_training_state(damaged(RNG_FILE, cut=False), optimizer, scheduler)
    assert load_training_state(good, optimizer, scheduler) == {"step": 3, "note": "kept"}


def test_a_run_state_that_is_no_run_state_is_refused_by_name(tmp_path):
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    state = run_dir / "state.json"
    state.write_text(json.dumps({"done": True, "evals": [], "surprise": 1}))
    with pytest.raises(IntegrityError, match=r"state.json: not the state of a benchmark run .*'surprise'"):
        finished_run(run_dir)
    state.write_text('{"step": 4, "evals": [{"st')  # cut short, and no checkpoint to rebuild it from
    with pytest.raises(
        IntegrityError, match=r"state.json: this benchmark run state is not valid JSON.*remove"
    ):
        finished_run(run_dir)
    state.write_text(json.dumps(BCRunState(step=4, done=False).to_json()))
    assert finished_run(run_dir) is None  # a state that says "not done" is no finished run

    cfg = BenchmarkConfig(
        encoders=["a"], tasks=["drawer-open-v3"], views=["left"], seeds=[0], steps=2, eval_every=1
    )
    out = tmp_path / "bench"
    out.mkdir()
    (out / "benchmark_config.json").write_text(json.dumps(dataclasses.asdict(cfg)))
    cut = cell.run_dir_of(out, "a", "drawer-open-v3", "left", 0) / "state.json"
    cut.parent.mkdir(parents=True)
    cut.write_text('{"done": true, "ev')
    table_only = dataclasses.replace(cfg, output_dir=str(out), table_only=True)
    with pytest.raises(IntegrityError, match=r"seed0/state.json: this benchmark run state is not valid JSON"):
        run_benchmark(table_only)


def _dead_pid() -> int:
    """The pid of a process that has ended (what a killed writer's temporary names carry)."""
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


@pytest.mark.slow
def test_the_benchmarks_run_state_survives_a_kill_during_its_write(tmp_path, monkeypatch, caplog):
    """Killed while it checkpointed step 4 -- the step-2 checkpoint set aside, the new folder half written, a
    temporary state file cut short beside them -- the resumed run ends as an uninterrupted one; then its
    `state.json` cut in half is rebuilt from the checkpoint with nothing trained or evaluated again; and with
    the checkpoint's own state cut short too, resuming is refused, naming that file."""
    arms = dict(encoders=["r3m-resnet18"], labels=["base"])
    clean = run_benchmark(tiny(tmp_path, output_dir=str(tmp_path / "clean"), **arms))
    clean_ckpt = tmp_path / "clean" / "runs" / "base" / "drawer-open-v3" / "top" / "seed0" / "checkpoint"

    real_save = bc_run.save_checkpoint

    def killed_at_step_4(run, ckpt):
        if run.state.step == 4:
            raise KeyboardInterrupt("killed while writing the checkpoint of step 4")
        real_save(run, ckpt)

    monkeypatch.setattr(bc_run, "save_checkpoint", killed_at_step_4)
    with pytest.raises(KeyboardInterrupt):
        run_benchmark(tiny(tmp_path, **arms))
    monkeypatch.setattr(bc_run, "save_checkpoint", real_save)
    run_dir = tmp_path / "bench" / "runs" / "base" / "drawer-open-v3" / "top" / "seed0"
    ckpt = run_dir / "checkpoint"
    assert json.loads((ckpt / STATE_FILE).read_text())["step"] == 2
    dead = _dead_pid()
    os.replace(ckpt, run_dir / f".checkpoint.old-{dead}")  # the swap set the old checkpoint aside ...
    half = run_dir / f".checkpoint.tmp-{dead}"  # ... while the new one was not whole
    shutil.copytree(clean_ckpt, half)
    weights = (half / "model.safetensors").read_bytes()
    (half / "model.safetensors").write_bytes(weights[: len(weights) // 3])
    (run_dir / f".state.json.tmp-{dead}").write_text('{"step": 4, "evals": [{"step": 2, "succ')

    real_update, updates = bc_run.update_policy, []

    def counted(*args, **kwargs):
        updates.append(1)
        return real_update(*args, **kwargs)

    monkeypatch.setattr(bc_run, "update_policy", counted)
    resumed = run_benchmark(tiny(tmp_path, resume=True, **arms))
    assert len(updates) == 2  # steps 3 and 4: resumed from the step-2 checkpoint put back, not from scratch
    assert sorted(p.name for p in run_dir.iterdir() if p.name.startswith(".")) == []  # temporaries gone
    assert [e["successes"] for e in resumed["runs"][0]["evals"]] == [
        e["successes"] for e in clean["runs"][0]["evals"]
    ]
    a = load_file(str(ckpt / "model.safetensors"))
    b = load_file(str(clean_ckpt / "model.safetensors"))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)

    state_file = run_dir / "state.json"
    whole = state_file.read_text()
    state_file.write_text(whole[: len(whole) // 2])

    def nothing_again(*args, **kwargs):
        raise AssertionError("a finished run trained or evaluated again")

    monkeypatch.setattr(bc_run, "update_policy", nothing_again)
    monkeypatch.setattr(evaluation, "eval_policy_all", nothing_again)
    with caplog.at_level("WARNING", logger="lerobot_tfd.benchmark"):
        again = run_benchmark(tiny(tmp_path, resume=True, **arms))
    assert "state.json: this benchmark run state is not valid JSON" in caplog.text
    assert "finished again from its checkpoint" in caplog.text
    assert json.loads(state_file.read_text()) == json.loads(whole)
    assert again["runs"] == resumed["runs"]

    state_file.write_text(whole[:20])
    (ckpt / STATE_FILE).write_text('{"step": 4, "evals": [')
    # the cell fails on every attempt: reported by name, with the file and the cell's log
    with pytest.raises(
        CellsFailedError, match=r"checkpoint/training_state.json: this benchmark checkpoint's"
    ):
        run_benchmark(tiny(tmp_path, resume=True, launcher=SequentialLauncherConfig(max_requeues=0), **arms))
    log = (tmp_path / "bench" / "logs" / "drawer-open-v3_top_seed0.log").read_text()
    assert "training_state.json: this benchmark checkpoint's training state is not valid JSON" in log


def test_pruning_keeps_the_newest_checkpoints_and_a_cut_short_removal_is_cleaned(tmp_path, monkeypatch):
    """`prune_checkpoints` removes the oldest numbered folders, never `last`'s target; a removal killed
    between its rename and its deletion leaves only a temporary folder, which the next start cleans."""
    from lerobot_tfd import rundir
    from lerobot_tfd.rundir import atomic_symlink, clean_stale_in
    from lerobot_tfd.train_checkpoints import prune_checkpoints

    ckpts = tmp_path / "checkpoints"
    for step in (1, 2, 3, 4):
        (ckpts / f"{step:06d}").mkdir(parents=True)
        (ckpts / f"{step:06d}" / "model.safetensors").write_bytes(b"w" * step)
    atomic_symlink(ckpts / "last", "000002")  # e.g. a resumed run whose newest save is not the highest number
    removed = prune_checkpoints(tmp_path, keep=1)
    assert [p.name for p in removed] == ["000001", "000003"]
    assert sorted(p.name for p in ckpts.iterdir()) == ["000002", "000004", "last"]
    with pytest.raises(ValueError, match="keep must be >= 1"):
        prune_checkpoints(tmp_path, keep=0)

    def killed(path, *args, **kwargs):
        raise KeyboardInterrupt("killed while removing")

    monkeypatch.setattr(rundir.shutil, "rmtree", killed)
    with pytest.raises(KeyboardInterrupt):
        rundir.atomic_remove(ckpts / "000004")
    monkeypatch.undo()
    assert not (ckpts / "000004").exists() and [p.name for p in ckpts.glob(".000004.tmp-*")]
    clean_stale_in(ckpts)
    assert sorted(p.name for p in ckpts.iterdir()) == ["000002", "last"]
