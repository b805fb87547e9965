"""The paper-claim results committed in `benchmarks/results/` follow from their own per-episode outcomes: the
table, the paired differences and the power lines are rebuilt from the saved runs by the package's analysis
and must match the committed tables exactly, and every policy of a (task, training seed) group was scored on
the same 50 start states. Two claims are kept: `paper_claim_metaworld` (2026-12-15, encoders fine-tuned 500
steps at batch 4) and `paper_claim_2026-12-25` (the rerun at the budget the encoders learned their tasks at),
whose run states are committed whole so that the table is rebuilt from them; and `paper_claim_2026-12-25b`,
the same claim started again with its two fine-tuned encoders committed, which its `restore.sh` puts back
where `scripts/paper_claim.sh` resumes -- checked here to be the networks its runs are made with."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from safetensors import safe_open
from safetensors.torch import load_file, save_file

from lerobot_tfd.benchmark import BCRunState, build_table, config_from_record, run_dir_of
from lerobot_tfd.benchmark.config import CONFIG_FILE, RESUME_KEYS
from lerobot_tfd.benchmark.offline_table import offline_summary

RESULTS = Path(__file__).resolve().parents[1] / "benchmarks" / "results" / "paper_claim_metaworld"
RERUN = RESULTS.parent / "paper_claim_2026-12-25" / "bench"
KEPT = RESULTS.parent / "paper_claim_2026-12-25b"  # the same claim started again, its encoders committed
HINT = "the committed results no longer follow from their episodes: rebuild them (see README.md there)"


def _same_start_states(cfg, runs: list[dict]) -> None:
    finals = {}
    for r in runs:
        last = r["evals"][-1]
        assert last["step"] == cfg.steps and len(last["successes"]) == len(last["seeds"]) == 50, r["label"]
        finals.setdefault((r["task"], r["view"], r["seed"]), {})[r["label"]] = tuple(last["seeds"])
    # every encoder of a group, and every group, on the same 50 env seeds
    for group, seeds in finals.items():
        assert set(seeds) == set(cfg.labels), group
        assert set(seeds.values()) == {tuple(range(cfg.eval_seed, cfg.eval_seed + 50))}, group


def test_the_committed_claim_table_is_rebuilt_from_its_episodes():
    saved = json.loads((RESULTS / "results.json").read_text())
    cfg = config_from_record(saved["config"])
    runs = saved["runs"]
    assert len(runs) == len(cfg.labels) * len(cfg.tasks) * len(cfg.views) * len(cfg.seeds) == 27
    _same_start_states(cfg, runs)

    table, paired, markdown = build_table(cfg, runs)
    assert json.loads(json.dumps(paired)) == saved["paired"], HINT
    assert json.loads(json.dumps(table)) == saved["table"], HINT
    assert markdown == (RESULTS / "results.md").read_text(), HINT
    assert "No difference shown at this size" in markdown
    # two evaluations a run (steps 2500 and 5000): the "last 3" table says it averages both
    assert "**Mean of the last 2 evaluations (all a run has), +- 95 % CI over seeds:**" in markdown


@pytest.mark.parametrize("bench", [RERUN, KEPT / "bench"], ids=["first-start", "kept"])
def test_the_rerun_table_is_rebuilt_from_its_committed_run_states(bench: Path):
    finished = (bench / "results.json").is_file()  # the whole plan; until then the groups finished so far
    name = "results" if finished else "results_so_far"
    saved = json.loads((bench / f"{name}.json").read_text())
    cfg = config_from_record(saved["config"])
    record = json.loads((bench / CONFIG_FILE).read_text())
    assert {k: record[k] for k in RESUME_KEYS} == {k: saved["config"][k] for k in RESUME_KEYS}
    assert set(record["encoder_digests"]) == set(cfg.labels)  # the networks the runs used, by their weights
    runs = saved["runs"]
    groups = {(r["task"], r["view"], r["seed"]) for r in runs}
    assert runs and len(runs) == len(groups) * len(cfg.labels)
    if finished:
        assert len(groups) == len(cfg.tasks) * len(cfg.views) * len(cfg.seeds)
    _same_start_states(cfg, runs)
    # each run is its committed state.json: the table needs nothing else, and a resumed benchmark skips it
    for r in runs:
        state = BCRunState.read(run_dir_of(bench, r["label"], r["task"], r["view"], r["seed"]) / "state.json")
        assert state.done and state.evals == r["evals"] and state.offline == r["offline"], r["label"]
        assert len(r["offline"]["episodes"]) == cfg.heldout_demos, r["label"]  # the offline action error
    for task, view, seed in groups:
        assert (bench / "cells" / f"{task}_{view}_seed{seed}.json").is_file(), (task, view, seed)

    table, paired, markdown = build_table(cfg, runs)
    assert json.loads(json.dumps(paired)) == saved["paired"], HINT
    assert json.loads(json.dumps(table)) == saved["table"], HINT
    assert json.loads(json.dumps(offline_summary(cfg, runs))) == saved["offline"], HINT
    written = (bench / f"{name}.md").read_text()
    assert written.startswith(markdown), HINT
    # the readouts without rollouts beside success: state probe and CKA of every encoder on held-out demos
    assert set(saved["readouts"]) and "state probe" in written and "CKA" in written


def _restore(results: Path, out: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "OUT": str(out), "BIN": str(Path(sys.executable).parent)}
    return subprocess.run(
        ["bash", str(results / "restore.sh")], env=env, capture_output=True, text=True, timeout=600
    )


def test_the_kept_claim_restores_elsewhere_with_the_encoders_its_runs_were_made_with(tmp_path):
    out = tmp_path / "claim"
    done = _restore(KEPT, out)
    assert done.returncode == 0, done.stdout + done.stderr
    # paper_claim.sh skips what is restored: both encoders' training and their validation metrics
    for name in ("tfd_all", "tfd_time"):
        for file in (
            "train_summary.json",
            "eval_val.json",
            "encoder/model.safetensors",
            "encoder/config.json",
        ):
            assert (out / name / file).is_file(), (name, file)
    digests = json.loads((KEPT / "encoders" / "digests.json").read_text())
    assert list(digests) == ["imagenet", "imagenet+tfd(all)", "imagenet+tfd(time)"]
    # recomputed from the restored weights, the way a resumed benchmark checks them
    for label, entry in digests.items():
        assert f"{label}: " in done.stdout, label
        assert f"digest {entry['digest']} (its runs: {entry['digest']})" in done.stdout, label
    record = json.loads((out / "bench" / CONFIG_FILE).read_text())
    committed = json.loads((KEPT / "bench" / CONFIG_FILE).read_text())
    assert record["encoders"] == [
        committed["encoders"][0],
        str(out / "tfd_all" / "encoder"),
        str(out / "tfd_time" / "encoder"),
    ]
    assert record["output_dir"] == str(out / "bench")
    assert (
        record["encoder_digests"]
        == committed["encoder_digests"]
        == {k: v["digest"] for k, v in digests.items()}
    )


def test_a_restored_encoder_with_other_weights_is_refused_by_name(tmp_path):
    # another network saved in its place (as a retrained encoder would be): the digest check names it
    copy = tmp_path / "results"
    shutil.copytree(KEPT, copy)
    time_encoder = copy / "encoders" / "tfd_time" / "encoder"
    shutil.rmtree(time_encoder)
    shutil.copytree(copy / "encoders" / "tfd_all" / "encoder", time_encoder)
    done = _restore(copy, tmp_path / "claim")
    assert done.returncode != 0
    assert "imagenet+tfd(time) do not hash to the digests the runs were made with" in done.stderr
    # a weight file changed after saving: the encoder's own checksum refuses it, naming the file
    weights = copy / "encoders" / "tfd_all" / "encoder" / "model.safetensors"
    with safe_open(str(weights), "pt") as f:
        metadata = f.metadata()
    tensors = load_file(weights)
    name = next(k for k, v in tensors.items() if v.is_floating_point())
    tensors[name] = tensors[name] + 1e-3
    save_file(tensors, weights, metadata=metadata)
    done = _restore(copy, tmp_path / "claim2")
    assert done.returncode != 0
    assert "restore.sh: imagenet+tfd(all)" in done.stderr and "cannot be loaded" in done.stderr
    assert "damaged or incomplete" in done.stderr and "Traceback" not in done.stderr
