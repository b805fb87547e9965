"""The R3M-protocol runner end to end on a tiny budget: table, curves, JSON, and resuming an interrupted run."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from lerobot_tfd import TFDEncoder
from lerobot_tfd import benchmark as bench
from lerobot_tfd.benchmark import BenchmarkConfig, EvalBudget, build_table, ci95, run_benchmark

pytestmark = pytest.mark.slow


def tiny(tmp_path: Path, **kw) -> BenchmarkConfig:
    enc = tmp_path / "tfd_run"
    if not (enc / "encoder").exists():
        TFDEncoder.from_backbone("r3m-resnet18", image_size=32).save_pretrained(enc / "encoder")
    args = dict(
        encoders=["r3m-resnet18", str(enc)],
        labels=["base", "tfd"],
        tasks=["drawer-open-v3"],
        views=["top"],
        seeds=[0],
        steps=4,
        eval_every=2,
        eval=EvalBudget(n_episodes=1),
        demos=2,
        image_size=32,
        data_dir=str(tmp_path / "demos"),
        output_dir=str(tmp_path / "bench"),
        num_workers=0,
    )
    return BenchmarkConfig(**(args | kw))


def test_runner_writes_table_curves_and_json_and_resumes(tmp_path, monkeypatch):
    import lerobot.scripts.lerobot_eval as lerobot_eval

    real_eval = lerobot_eval.eval_policy_all
    calls = {"n": 0}

    def interrupted(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 3:  # the first evaluation of the second encoder
            raise KeyboardInterrupt("simulated kill")
        return real_eval(*args, **kwargs)

    monkeypatch.setattr(lerobot_eval, "eval_policy_all", interrupted)
    with pytest.raises(KeyboardInterrupt):
        run_benchmark(tiny(tmp_path))
    first_run = tmp_path / "bench" / "runs" / "base" / "drawer-open-v3" / "top" / "seed0"
    assert json.loads((first_run / "state.json").read_text())["done"]
    monkeypatch.setattr(lerobot_eval, "eval_policy_all", real_eval)
    with pytest.raises(FileExistsError, match="--resume=true"):
        run_benchmark(tiny(tmp_path))
    with pytest.raises(ValueError, match="steps was 4, now 6"):
        run_benchmark(tiny(tmp_path, steps=6, resume=True))
    results = run_benchmark(tiny(tmp_path, resume=True))

    out = tmp_path / "bench"
    runs = results["runs"]
    assert [(r["label"], [e["step"] for e in r["evals"]]) for r in runs] == [
        ("base", [2, 4]),
        ("tfd", [2, 4]),
    ]
    md = (out / "results.md").read_text()
    assert (
        "Max over evaluations" in md
        and "+- 95 % CI over seeds" in md
        and "| base |" in md
        and "| tfd |" in md
    )
    assert (out / "curves_metaworld.png").stat().st_size > 5000
    saved = json.loads((out / "results.json").read_text())
    assert set(saved["table"]) == {"base", "tfd"} and "average" in saved["table"]["tfd"]
    assert len(list((tmp_path / "demos").iterdir())) == 1  # demos recorded once, shared by both encoders


def test_table_statistics():
    cfg = BenchmarkConfig(
        encoders=["a"], tasks=["drawer-open-v3"], views=["left"], seeds=[0, 1, 2], steps=3, eval_every=1
    )
    runs = [
        {
            "label": "a",
            "task": "drawer-open-v3",
            "view": "left",
            "seed": s,
            "evals": [{"step": 1, "success": v0}, {"step": 2, "success": v1}, {"step": 3, "success": v2}],
        }
        for s, (v0, v1, v2) in enumerate([(0, 100, 40), (20, 20, 20), (0, 60, 0)])
    ]
    for r in runs:
        r["summary"] = bench.summarize(r["evals"])
    table, _ = build_table(cfg, runs)
    row = table["a"]["drawer-open-v3"]
    assert row["max_over_evals"] == pytest.approx((100 + 20 + 60) / 3)  # max flatters ...
    assert row["last3_mean"] == pytest.approx((140 / 3 + 20 + 20) / 3)  # ... the last-3 mean less so
    mean, half = ci95([140 / 3, 20, 20])
    assert row["last3_ci95"] == pytest.approx(half) and half > 0
    assert ci95([5.0]) == (5.0, 0.0)


def test_bad_benchmark_configs():
    with pytest.raises(ValueError, match=r"no demonstrations for kitchen task 'sdoor_open'"):
        BenchmarkConfig(suite="kitchen", tasks=["sdoor_open"])
    with pytest.raises(ValueError, match=r"Unknown MetaWorld view 'left_cap2'"):
        BenchmarkConfig(views=["left_cap2"])
    with pytest.raises(ValueError, match=r"`suite` must be one of"):
        BenchmarkConfig(suite="libero")
