"""The paper-claim results committed in `benchmarks/results/paper_claim_metaworld` follow from their own
per-episode outcomes: the table, the paired differences and the power lines are rebuilt from `results.json`
by the package's analysis and must match `results.md` exactly, and every policy of a (task, training seed)
group was scored on the same 50 start states."""

from __future__ import annotations

import json
from pathlib import Path

import draccus

from lerobot_tfd.benchmark import BenchmarkConfig, build_table

RESULTS = Path(__file__).resolve().parents[1] / "benchmarks" / "results" / "paper_claim_metaworld"


def test_the_committed_claim_table_is_rebuilt_from_its_episodes():
    saved = json.loads((RESULTS / "results.json").read_text())
    cfg = draccus.decode(BenchmarkConfig, saved["config"])
    runs = saved["runs"]
    assert len(runs) == len(cfg.labels) * len(cfg.tasks) * len(cfg.views) * len(cfg.seeds) == 27
    finals = {}
    for r in runs:
        last = r["evals"][-1]
        assert last["step"] == cfg.steps and len(last["successes"]) == len(last["seeds"]) == 50, r["label"]
        finals.setdefault((r["task"], r["seed"]), set()).add(tuple(last["seeds"]))
    # the same start states for every encoder of a group, and the same 50 env seeds everywhere
    assert all(len(s) == 1 for s in finals.values())
    assert {next(iter(s)) for s in finals.values()} == {tuple(range(cfg.eval_seed, cfg.eval_seed + 50))}

    table, paired, markdown = build_table(cfg, runs)
    hint = "the committed results no longer follow from their episodes: rebuild them (see README.md there)"
    assert json.loads(json.dumps(paired)) == saved["paired"], hint
    assert json.loads(json.dumps(table)) == saved["table"], hint
    assert markdown == (RESULTS / "results.md").read_text(), hint
    assert "No difference shown at this size" in markdown
    # two evaluations a run (steps 2500 and 5000): the "last 3" table says it averages both
    assert "**Mean of the last 2 evaluations (all a run has), +- 95 % CI over seeds:**" in markdown
