"""The paper-claim results committed in `benchmarks/results/` follow from their own per-episode outcomes: the
table, the paired differences and the power lines are rebuilt from the saved runs by the package's analysis
and must match the committed tables exactly, and every policy of a (task, training seed) group was scored on
the same 50 start states. Two claims are kept: `paper_claim_metaworld` (2026-12-15, encoders fine-tuned 500
steps at batch 4) and `paper_claim_2026-12-25` (the rerun at the budget the encoders learned their tasks at),
whose run states are committed whole so that the table is rebuilt from them and the run can be resumed."""

from __future__ import annotations

import json
from pathlib import Path

from lerobot_tfd.benchmark import BCRunState, build_table, config_from_record, run_dir_of
from lerobot_tfd.benchmark.config import CONFIG_FILE, RESUME_KEYS

RESULTS = Path(__file__).resolve().parents[1] / "benchmarks" / "results" / "paper_claim_metaworld"
RERUN = RESULTS.parent / "paper_claim_2026-12-25" / "bench"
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


def test_the_rerun_table_is_rebuilt_from_its_committed_run_states():
    finished = (RERUN / "results.json").is_file()  # the whole plan; until then the groups finished so far
    name = "results" if finished else "results_so_far"
    saved = json.loads((RERUN / f"{name}.json").read_text())
    cfg = config_from_record(saved["config"])
    record = json.loads((RERUN / CONFIG_FILE).read_text())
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
        state = BCRunState.read(run_dir_of(RERUN, r["label"], r["task"], r["view"], r["seed"]) / "state.json")
        assert state.done and state.evals == r["evals"] and state.offline == r["offline"], r["label"]
        assert len(r["offline"]["episodes"]) == cfg.heldout_demos, r["label"]  # the offline action error
    for task, view, seed in groups:
        assert (RERUN / "cells" / f"{task}_{view}_seed{seed}.json").is_file(), (task, view, seed)

    table, paired, markdown = build_table(cfg, runs)
    assert json.loads(json.dumps(paired)) == saved["paired"], HINT
    assert json.loads(json.dumps(table)) == saved["table"], HINT
    written = (RERUN / f"{name}.md").read_text()
    assert written.startswith(markdown), HINT
    # the readouts without rollouts beside success: state probe and CKA of every encoder on held-out demos
    assert set(saved["readouts"]) and "state probe" in written and "CKA" in written
