"""`lerobot-tfd-demo`: the whole pipeline at the tiny budget as real subprocesses, its report checked against
the files the steps wrote, resume and refusal rules, and a failing step's message."""

from __future__ import annotations

import base64
import json
import os
import re
import subprocess
import sys
from collections import namedtuple
from pathlib import Path

import numpy as np
import pytest

from lerobot_tfd.demo import STEPS, DemoConfig, DemoError, plan, run_demo
from lerobot_tfd.report import eval_successes, wilson_ci

BIN = Path(sys.executable).parent


def _demo(*args: str, timeout: int = 1200) -> subprocess.CompletedProcess:
    env = dict(os.environ, MUJOCO_GL="osmesa", PYOPENGL_PLATFORM="osmesa", HF_HUB_OFFLINE="1")
    return subprocess.run(
        [str(BIN / "lerobot-tfd-demo"), *args], capture_output=True, text=True, env=env, timeout=timeout
    )


@pytest.mark.slow
def test_tiny_demo_end_to_end(tmp_path, capsys):
    out = tmp_path / "demo"
    proc = _demo(f"--output_dir={out}", "--budget=tiny")
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    for k, name in enumerate(STEPS, start=1):
        assert f"[{k}/{len(STEPS)}] {name}" in proc.stdout
    report = json.loads((out / "report.json").read_text())

    # success rates: exactly what lerobot-eval wrote
    for label in ("base", "tfd"):
        info = json.loads((out / f"eval_{label}" / "eval_info.json").read_text())
        flags = eval_successes(info)
        s = report["success"][label]
        assert (s["successes"], s["episodes"]) == (sum(flags), len(flags)) == (sum(flags), 2)
        assert s["ci95"] == pytest.approx(list(wilson_ci(sum(flags), len(flags))))
        assert s["rate"] * 100 == pytest.approx(info["overall"]["pc_success"])
    # paired: both policies on the same env seeds, the difference recomputed from the per-episode outcomes
    ep = report["episodes"]
    assert set(ep["base"]) == set(ep["tfd"]) and len(ep["base"]) == 2
    assert sorted(int(k) for k in ep["base"]) == [100_000, 100_001]
    flags = {label: [ep[label][k] for k in sorted(ep["base"])] for label in ("base", "tfd")}
    p = report["paired"]
    assert p["diff"] == pytest.approx(np.mean(flags["tfd"]) - np.mean(flags["base"]))
    assert p["episodes"] == 2 and p["seeds"] == 1
    assert p["mcnemar"]["b_only"] == sum(
        t and not b for b, t in zip(flags["base"], flags["tfd"], strict=True)
    )
    # perception: the fine-tuning's own validation
    val = json.loads((out / "finetune" / "train_summary.json").read_text())["validation"]
    assert report["perception"]["oscc_accuracy"] == val["oscc_accuracy"]
    assert report["perception"]["pnr_error_exact_s"] == val["pnr_error_exact_s"]
    # analysis: the analysis step's metrics
    metrics = json.loads((out / "analysis" / "metrics.json").read_text())
    for label in ("base", "tfd"):
        a, e = report["analysis"][label], metrics["encoders"][label]
        assert a["cam_mass"] == e["cam_mass"]["mean"] and a["uniform_floor"] == e["cam_mass"]["floor"]
        assert a["probe_balanced_accuracy"] == e["separability"]["probe_balanced_accuracy"]
        assert a["silhouette"] == e["separability"]["silhouette"]

    md = (out / "report.md").read_text()
    lo, hi = p["ci95"]
    assert f"**{100 * p['diff']:+.1f} points, 95 % interval [{100 * lo:+.1f}, {100 * hi:+.1f}]**" in md
    assert p["sentence"] in md and "small-sample check" in md
    assert "at the final step of each 20-step episode" in md  # the tiny budget's --env.episode_length
    for label in ("base", "tfd"):
        s = report["success"][label]
        assert f"| tfd_bc on {label} | {s['successes']} / {s['episodes']} | {s['rate']:.3f} |" in md
        assert f"{report['analysis'][label]['cam_mass']:.3f} [" in md
    # beside it, the trivial baselines on the same validation clips
    summary = json.loads((out / "finetune" / "train_summary.json").read_text())
    majority = summary["validation_baselines"]["majority class"]["oscc_accuracy"]
    assert f"| baseline: majority class | {majority:.3f} [" in md
    lo, hi = summary["validation_baselines"]["intervals"]["model"]["oscc_accuracy"]["ci95"]
    assert f"| fine-tuned model | {val['oscc_accuracy']:.3f} [{lo:.3f}, {hi:.3f}] |" in md
    # ... and how far from the budget search's plateau its encoder is
    steps = summary["steps"]
    assert f"this demo fine-tuned for {steps} steps at batch 2 ({2 * steps} clips)" in md
    assert "The budget search (benchmarks/results/tfd_budget_2026-12-24: 1500 steps at batch 8" in md
    images = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", md)
    assert {"training_curves.png", "analysis/gradcam.png", "analysis/tsne.png"} <= set(images)
    html = (out / "report.html").read_text()
    inlined = re.findall(r'src="data:image/png;base64,([A-Za-z0-9+/=]+)"', html)
    assert len(inlined) == len(images)
    assert all(base64.b64decode(b)[:8] == b"\x89PNG\r\n\x1a\n" for b in inlined)
    assert "lerobot-tfd-train --encoder=imagenet-efficientnet-lite0" in md and "accelerate launch" in md
    # which weights each policy's encoder started from: the ImageNet wheel's, and those after TFD
    base, tfd = report["encoders"]["base"], report["encoders"]["tfd"]
    assert base["backbone"] == tfd["backbone"] == "imagenet-efficientnet-lite0"
    assert (
        base["source_checkpoint"].endswith("efficientnet-lite0-57934424.pth") and not base["tfd_fine_tuned"]
    )
    assert tfd["tfd_fine_tuned"] and tfd["tfd_tasks"] == "all" and tfd["tfd_base_encoder"] == base["backbone"]
    assert "from the weights of `efficientnet-lite0-57934424.pth`, then fine-tuned with the Task Fusion" in md

    # --resume with the same settings keeps every finished step and rewrites the report (in this process,
    # as the CLI calls it: two CLI starts fewer; the CLI's own exit path is tested in test_cli_errors.py)
    capsys.readouterr()
    run_demo(DemoConfig(output_dir=str(out), budget="tiny", resume=True), echo=False)
    assert capsys.readouterr().out.count("done earlier, kept") == len(STEPS) - 1
    assert json.loads((out / "report.json").read_text())["success"] == report["success"]
    # ... and refuses otherwise
    with pytest.raises(DemoError, match="holds a demo run already"):
        run_demo(DemoConfig(output_dir=str(out), budget="tiny"), echo=False)
    with pytest.raises(DemoError, match="seed: saved 0, now 1"):
        run_demo(DemoConfig(output_dir=str(out), budget="tiny", resume=True, seed=1), echo=False)


def test_failing_step_names_its_log_and_rerun_command(tmp_path):
    empty = tmp_path / "no_fho"
    empty.mkdir()
    out = tmp_path / "demo"
    proc = _demo(f"--output_dir={out}", "--budget=tiny", f"--fho_root={empty}", timeout=600)
    assert proc.returncode != 0
    assert "step `finetune`" in proc.stderr and f"{out / 'logs' / 'finetune.log'}" in proc.stderr
    assert "rerun the step alone: lerobot-tfd-train --encoder=imagenet-efficientnet-lite0" in proc.stderr
    assert "--resume=true" in proc.stderr
    assert (out / "logs" / "finetune.log").read_text().startswith("$ lerobot-tfd-train")
    assert (out / "demo.json").exists() and not (out / "steps" / "finetune.json").exists()


def test_output_dir_and_disk_are_checked(tmp_path, monkeypatch):
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("someone else's")
    with pytest.raises(DemoError, match="not empty and holds no demo run"):
        run_demo(DemoConfig(output_dir=str(foreign), budget="tiny"), echo=False)
    assert (foreign / "notes.txt").read_text() == "someone else's"

    Usage = namedtuple("Usage", "total used free")
    monkeypatch.setattr("shutil.disk_usage", lambda _p: Usage(10**12, 10**12, 10**8))
    with pytest.raises(DemoError, match=r"not enough disk for the `default` budget: 0\.10 GB free"):
        run_demo(DemoConfig(output_dir=str(tmp_path / "new")), echo=False)
    assert not (tmp_path / "new").exists()


def test_plan_uses_the_real_clis_with_one_seed(tmp_path):
    steps = plan(DemoConfig(output_dir=str(tmp_path), budget="default", seed=7))
    assert [s.name for s in steps] == STEPS[:-1]
    programs = [Path(s.argv[0]).name for s in steps]
    assert programs == [
        "lerobot-tfd-synth",
        "lerobot-tfd-train",
        "lerobot-tfd-record",
        "lerobot-tfd-embed",
        "lerobot-tfd-embed",
        "lerobot-train",
        "lerobot-train",
        "lerobot-eval",
        "lerobot-eval",
        "lerobot-tfd-analyze",
    ]
    by_name = {s.name: s.argv for s in steps}
    for name in ("synth", "finetune", "record", "bc_base", "bc_tfd", "analysis"):
        assert "--seed=7" in by_name[name], name
    # same demonstrations, seed and budget: only the encoder, its embedded copy and the output differ
    diff = set(by_name["bc_base"]) ^ set(by_name["bc_tfd"])
    assert diff and all("encoder" in a or "output_dir" in a or "_emb_" in a for a in diff), diff
    for label in ("base", "tfd"):  # each policy trains on its own encoder's embeddings of the same demos
        assert f"--dataset.root={tmp_path.resolve() / f'demos_emb_{label}'}" in by_name[f"bc_{label}"]
        assert f"--root={tmp_path.resolve() / 'demos'}" in by_name[f"embed_{label}"]
    assert "--env.type=tfd_metaworld" in by_name["eval_base"] and "--seed=100007" in by_name["eval_base"]
    with pytest.raises(ValueError, match="unknown `steps`"):
        DemoConfig(steps=["nope"])


def test_default_budget_evaluates_episodes_as_long_as_its_demonstrations(tmp_path):
    """The default budget shortens MetaWorld's 500-step episodes to 200, for the demonstrations and the
    evaluation alike: a policy scored at the final step of a longer episode than it ever saw would drift."""
    by_name = {s.name: s.argv for s in plan(DemoConfig(output_dir=str(tmp_path), budget="default"))}
    assert "--max_steps=200" in by_name["record"] and "--steps_after_success=200" in by_name["record"]
    for label in ("base", "tfd"):
        assert "--env.episode_length=200" in by_name[f"eval_{label}"]
        assert "--eval.n_episodes=30" in by_name[f"eval_{label}"]
        assert "--eval.use_async_envs=true" in by_name[f"eval_{label}"]  # the measured choice, stated
    full = {s.name: s.argv for s in plan(DemoConfig(output_dir=str(tmp_path / "f"), budget="full"))}
    assert not any(a.startswith("--max_steps") for a in full["record"])  # the protocol's 500 steps
    assert not any(a.startswith("--env.episode_length") for a in full["eval_base"])


def test_a_base_without_weights_is_refused_at_config_time_and_random_is_passed_on(tmp_path):
    from lerobot_tfd.encoders import MissingWeightsError

    with pytest.raises(
        MissingWeightsError, match=r"'r3m-resnet18' has no pretrained weights installed"
    ) as err:
        DemoConfig(base="r3m-resnet18")
    assert "`--base_weights=<its original checkpoint>`" in str(err.value)
    assert "`--base_weights=random`" in str(err.value)
    with pytest.raises(ValueError, match=r"pass --embed=false"):  # each step would draw other random weights
        DemoConfig(base="r3m-resnet18", base_weights="random")
    cfg = DemoConfig(output_dir=str(tmp_path), base="r3m-resnet18", base_weights="random", embed=False)
    by_name = {s.name: s.argv for s in plan(cfg)}
    assert "--encoder_weights=random" in by_name["finetune"]
    assert "--policy.encoder_weights=random" in by_name["bc_base"]
    assert not any("encoder_weights" in a for a in by_name["bc_tfd"])  # the fine-tuned encoder has its own
    assert '--encoder_weights={"base": "random"}' in by_name["analysis"]


def test_the_budget_search_the_report_cites_is_the_committed_one():
    """The report's reference numbers (`report.BUDGET_SEARCH`) are the committed run's final validation."""
    from lerobot_tfd.report import BUDGET_SEARCH

    root = Path(__file__).resolve().parents[1] / BUDGET_SEARCH["results"]
    measured = json.loads((root / "eval_val.json").read_text())
    config = json.loads((root / "train_config.json").read_text())
    assert (config["steps"], config["batch_size"]) == (BUDGET_SEARCH["steps"], BUDGET_SEARCH["batch_size"])
    for key in ("oscc_accuracy", "pnr_error_official_s", "scod_ap50"):
        assert round(measured[key], 3) == BUDGET_SEARCH[key], key
