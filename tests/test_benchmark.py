"""The R3M-protocol runner end to end on a tiny budget: table, curves, JSON, and resuming an interrupted
run."""

from __future__ import annotations

import dataclasses
import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from lerobot_tfd import TFDEncoder
from lerobot_tfd.benchmark import (
    BenchmarkConfig,
    EvalBudget,
    bc_run,
    build_table,
    ci95,
    config,
    config_from_record,
    evaluation,
    report,
    run_benchmark,
    stages,
)

pytestmark = pytest.mark.slow


def tiny(tmp_path: Path, **kw) -> BenchmarkConfig:
    enc = tmp_path / "tfd_run"
    if not (enc / "encoder").exists():
        TFDEncoder.from_backbone("r3m-resnet18", image_size=32).save_pretrained(enc / "encoder")
    args = dict(
        encoders=["r3m-resnet18", str(enc)],
        labels=["base", "tfd"],
        encoder_weights={"r3m-resnet18": "random"},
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
        episode_length=40,
    )
    return BenchmarkConfig(**(args | kw))


def _weights(run_dir: Path) -> dict:
    from safetensors.torch import load_file

    return load_file(str(run_dir / "checkpoint" / "model.safetensors"))


def test_runner_writes_table_curves_and_json_and_resumes_exactly(tmp_path, monkeypatch, caplog):
    real_eval = evaluation.eval_policy_all
    calls = {"n": 0, "kill_at": 5, "seeds": []}
    monkeypatch.setattr(bc_run, "PROGRESS_S", 0.0)  # every training step says how far its stretch is
    caplog.set_level("INFO", logger="lerobot_tfd.benchmark")

    def interrupted(*args, **kwargs):
        calls["n"] += 1
        calls["seeds"].append(kwargs["start_seed"])
        if calls["n"] == calls["kill_at"]:
            raise KeyboardInterrupt("simulated kill")
        return real_eval(*args, **kwargs)

    monkeypatch.setattr(evaluation, "eval_policy_all", interrupted)
    cfg = dict(eval=EvalBudget(n_episodes=1, final_n_episodes=3, chunk=1))  # one episode per saved chunk
    # evaluations: base step 2 (1 call), step 4 (3 calls); tfd step 2 = call 5: killed after the first stretch
    with pytest.raises(KeyboardInterrupt):
        run_benchmark(tiny(tmp_path, **cfg))
    first_run = tmp_path / "bench" / "runs" / "base" / "drawer-open-v3" / "top" / "seed0"
    assert json.loads((first_run / "state.json").read_text())["done"]
    progress = re.findall(
        r"base \| drawer-open-v3 top seed 0 \| step (\d) of 4: loss [\d.e+-]+, [\d.]+ steps/s", caplog.text
    )
    assert progress == ["1", "3"]  # within each stretch between evaluations (steps 0-2, 2-4), not at its end
    monkeypatch.setattr(evaluation, "eval_policy_all", real_eval)
    with pytest.raises(FileExistsError, match="--resume=true"):
        run_benchmark(tiny(tmp_path, **cfg))
    with pytest.raises(ValueError, match="steps: saved 4, now 6"):
        run_benchmark(tiny(tmp_path, steps=6, resume=True, **cfg))
    # the same path holding another network (fine-tuned again in place) is refused, naming the encoder
    encoder_dir = tmp_path / "tfd_run" / "encoder"
    shutil.copytree(encoder_dir, tmp_path / "tfd_run_kept")
    moved = TFDEncoder.from_pretrained(encoder_dir)
    with torch.no_grad():
        next(moved.parameters()).add_(1e-3)
    moved.save_pretrained(encoder_dir)
    refused = r"not the network its finished runs .*tfd \(.*tfd_run\): saved (\w{12}), now (?!\1)\w{12}"
    with pytest.raises(ValueError, match=refused):
        run_benchmark(tiny(tmp_path, resume=True, **cfg))
    shutil.rmtree(encoder_dir)
    shutil.copytree(tmp_path / "tfd_run_kept", encoder_dir)
    # a benchmark saved before the digests were recorded resumes, saying that it could not check them
    config_file = tmp_path / "bench" / "benchmark_config.json"
    saved_config = json.loads(config_file.read_text())
    assert set(saved_config["encoder_digests"]) == {"base", "tfd"}
    assert saved_config["encoder_digests"]["base"] == "random"
    config_file.write_text(json.dumps({k: v for k, v in saved_config.items() if k != "encoder_digests"}))
    # resumed, and killed again in the middle of tfd's final evaluation (its second episode)
    monkeypatch.setattr(evaluation, "eval_policy_all", interrupted)
    calls.update(n=0, kill_at=3, seeds=[])
    with pytest.raises(KeyboardInterrupt):
        run_benchmark(tiny(tmp_path, resume=True, **cfg))
    # the cut-short step-2 evaluation, then the final one
    assert calls["seeds"] == [100_000, 100_000, 100_001]
    assert "encoders are the networks its finished runs used cannot be checked" in caplog.text
    assert json.loads(config_file.read_text())["encoder_digests"] == saved_config["encoder_digests"]
    calls.update(n=0, kill_at=-1, seeds=[])
    results = run_benchmark(tiny(tmp_path, resume=True, **cfg))
    assert calls["seeds"] == [100_001, 100_002]  # only the episodes the kill left out

    out = tmp_path / "bench"
    runs = results["runs"]
    assert [(r["label"], [(e["step"], e["n_episodes"], e["seeds"]) for e in r["evals"]]) for r in runs] == [
        ("base", [(2, 1, [100_000]), (4, 3, [100_000, 100_001, 100_002])]),
        ("tfd", [(2, 1, [100_000]), (4, 3, [100_000, 100_001, 100_002])]),
    ]
    # an uninterrupted benchmark gives the same weights and the same per-episode outcomes
    clean = run_benchmark(tiny(tmp_path, output_dir=str(tmp_path / "clean"), **cfg))
    for r, c in zip(runs, clean["runs"], strict=True):
        assert [e["successes"] for e in r["evals"]] == [e["successes"] for e in c["evals"]]
    for label in ("base", "tfd"):
        a = _weights(out / "runs" / label / "drawer-open-v3" / "top" / "seed0")
        b = _weights(tmp_path / "clean" / "runs" / label / "drawer-open-v3" / "top" / "seed0")
        assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a), label

    md = (out / "results.md").read_text()
    assert "Max over evaluations" in md and "+- 95 % CI over seeds" in md and "| base |" in md
    assert "**Paired difference against base**" in md and "| tfd | " in md and "power:" in md
    assert (out / "curves_metaworld.png").stat().st_size > 5000
    saved = json.loads((out / "results.json").read_text())
    assert set(saved["table"]) == {"base", "tfd"} and "average" in saved["table"]["tfd"]
    # the saved config (with the encoders' digests beside the flags) decodes back to the benchmark's config
    assert saved["config"]["encoder_digests"] == saved_config["encoder_digests"]
    assert config_from_record(saved["config"]) == dataclasses.replace(
        tiny(tmp_path, resume=True, **cfg), output_dir=str(out), data_dir=str(tmp_path / "demos")
    )
    pair = saved["paired"]["tfd"]["all"]
    assert pair["episodes"] == 3 and pair["seeds"] == 1 and pair["method"] == "paired bootstrap over episodes"
    assert set(saved["paired"]["tfd"]) == {"drawer-open-v3", "all", "power"}
    # one training seed: the between-seed variance is not measurable, taken as 0, so one seed can suffice
    assert saved["paired"]["tfd"]["power"]["fewest_seeds"] == 1
    # demos recorded once, shared by both encoders; the saved encoder's embeddings made once
    # (lerobot-tfd-embed), the random-init base trained from the images
    kept = sorted(p.name for p in (tmp_path / "demos").iterdir())
    assert len(kept) == 2 and kept[1].startswith(kept[0] + "_emb_"), kept


@pytest.mark.lerobot_compat
def test_policies_on_the_same_seeds_see_the_same_start_states(tmp_path, monkeypatch):
    """The benchmark's evaluation resets every policy's envs on the same seeds: the first observation of each
    episode is the same for both policies (and differs between seeds)."""
    from lerobot_tfd.envs.suites import TFDMetaworldEnv

    first: dict[str, list] = {}
    real_reset = TFDMetaworldEnv.reset

    def spy(self, seed=None, options=None):
        obs, info = real_reset(self, seed=seed, options=options)
        first.setdefault(current["label"], []).append((seed, obs["agent_pos"].copy(), obs["pixels"].copy()))
        return obs, info

    monkeypatch.setattr(TFDMetaworldEnv, "reset", spy)
    current = {}
    cfg = tiny(tmp_path, eval=EvalBudget(n_episodes=2, batch_size=2), steps=1, eval_every=1)
    env_cfg, envs = evaluation.make_eval_envs(cfg, "drawer-open-v3", "top")
    for arm in cfg.arms():
        current["label"] = arm.label
        run = bc_run.build_or_resume(cfg, arm, _dataset(cfg), env_cfg, "cpu", tmp_path / arm.label)
        info = evaluation.evaluate(cfg, run, envs, 2, cfg.eval_seed)
        # LeRobot 0.6.1 reports no seeds
        seeds, successes = evaluation.episode_outcomes(info, cfg.eval_seed, 2)
        assert seeds == [100_000, 100_001] and len(successes) == 2
    seeded = {label: [(s, p, x) for s, p, x in obs if s is not None] for label, obs in first.items()}
    assert [s for s, _, _ in seeded["base"]] == [s for s, _, _ in seeded["tfd"]] == [100_000, 100_001]
    for (_, pa, xa), (_, pb, xb) in zip(seeded["base"], seeded["tfd"], strict=True):
        assert np.array_equal(pa, pb) and np.array_equal(xa, xb)
    assert not np.array_equal(seeded["base"][0][2], seeded["base"][1][2])  # another seed, another start state


def test_episode_outcomes_refuse_missing_extra_or_reseeded_episodes():
    """One evaluation's outcomes are the episodes asked for, on the seeds asked for, or an error."""
    from lerobot_tfd.comparison import UnpairedError

    def info(successes, seeds=None):
        per_episode = [{"seed": s} for s in seeds] if seeds is not None else []
        return {"per_task": [{"metrics": {"successes": successes, "per_episode": per_episode}}]}

    assert evaluation.episode_outcomes(info([1, 0, 1]), 7, 3) == ([7, 8, 9], [True, False, True])
    assert evaluation.episode_outcomes(info([0, 1], [7, 8]), 7, 2) == ([7, 8], [False, True])
    with pytest.raises(RuntimeError, match="returned 2 episodes, expected 3 on env seeds 7..9"):
        evaluation.episode_outcomes(info([1, 0]), 7, 3)
    with pytest.raises(RuntimeError, match="returned 3 episodes, expected 2"):
        evaluation.episode_outcomes(info([1, 0, 1]), 7, 2)
    with pytest.raises(UnpairedError, match="env seeds \\[8, 9\\]"):
        evaluation.episode_outcomes(info([1, 0], [8, 9]), 7, 2)


def _dataset(cfg: BenchmarkConfig):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    repo_id, root = stages.demo_dataset(cfg, "drawer-open-v3", "top")
    return LeRobotDataset(repo_id, root=root, delta_timestamps={"action": [0.0]})


def test_in_memory_frames_batch_as_the_dataloader_does(tmp_path):
    """The image-free fast path yields, batch for batch, what LeRobot's DataLoader yields with the same
    seed."""
    from lerobot_tfd.datasets.embed import EmbedConfig, embed_dataset

    cfg = tiny(tmp_path)
    repo_id, root = stages.demo_dataset(cfg, "drawer-open-v3", "top")
    embed = EmbedConfig(
        repo_id=repo_id,
        root=str(root),
        encoder=str(tmp_path / "tfd_run"),
        out_root=str(tmp_path / "emb"),
        out_repo_id="local/emb",
        num_workers=0,
    )
    emb = embed_dataset(embed)
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset("local/emb", root=emb, delta_timestamps={"action": [0.0]})
    assert not ds.meta.camera_keys
    fast = bc_run._batches(cfg, ds, bc_run.InMemoryFrames(ds), torch.Generator().manual_seed(7))
    slow = bc_run._batches(cfg, ds, None, torch.Generator().manual_seed(7))
    n_per_epoch = len(ds) // cfg.batch_size
    for _ in range(n_per_epoch + 2):  # past the end of an epoch
        a, b = next(fast), next(slow)
        assert a.keys() == b.keys()
        for k in a:
            assert torch.equal(a[k], b[k]) if torch.is_tensor(a[k]) else a[k] == b[k], k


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
        r["summary"] = report.summarize(r["evals"])
    table, paired, _ = build_table(cfg, runs)
    assert paired == {}  # one encoder: nothing to pair
    row = table["a"]["drawer-open-v3"]
    assert row["max_over_evals"] == pytest.approx((100 + 20 + 60) / 3)  # max flatters ...
    assert row["last3_mean"] == pytest.approx((140 / 3 + 20 + 20) / 3)  # ... the last-3 mean less so
    mean, half = ci95([140 / 3, 20, 20])
    assert row["last3_ci95"] == pytest.approx(half) and half > 0
    assert ci95([5.0]) == (5.0, None)  # one seed: no interval, not a zero-width one


def test_power_is_not_claimed_from_pairs_that_never_differ():
    # every episode solved by both or by neither: the variance is unmeasured, not zero -- no sample size
    same = [([1.0, 0.0, 1.0, 0.0], [1.0, 0.0, 1.0, 0.0])]
    pw = report.power_for(same)
    assert pw["measured"] is False and pw["episodes_per_seed_needed"] == {}
    cfg = BenchmarkConfig(encoders=["a", "b"], tasks=["drawer-open-v3"], views=["left"], seeds=[0])
    cell = {"diff": 0.0, "ci95": [0.0, 0.0], "sentence": "no difference", "seeds": 1}
    cell["mcnemar"] = {"b_only": 0, "a_only": 0, "p_value": 1.0}
    md = "\n".join(report._paired_lines(cfg, {"b": {"drawer-open-v3": cell, "all": cell, "power": pw}}))
    assert "no paired episode differed" in md and "episodes per seed" not in md
    # one discordant pair is enough to measure it, and then a sample size follows
    pw = report.power_for([([1.0, 0.0, 1.0, 0.0], [1.0, 1.0, 1.0, 0.0])])
    assert pw["measured"] is True and pw["episode"] == pytest.approx(0.25)
    assert all(n is not None and n > 1 for n in pw["episodes_per_seed_needed"].values())


def test_bad_benchmark_configs():
    with pytest.raises(ValueError, match=r"no demonstrations for kitchen task 'sdoor_open'"):
        BenchmarkConfig(suite="kitchen", tasks=["sdoor_open"])
    with pytest.raises(ValueError, match=r"Unknown MetaWorld view 'left_cap2'"):
        BenchmarkConfig(views=["left_cap2"])
    with pytest.raises(ValueError, match=r"`suite` must be one of"):
        BenchmarkConfig(suite="libero")


def test_a_weightless_backbone_needs_its_encoder_weights(tmp_path):
    """A backbone with no weights installed is refused unless `encoder_weights` names an original checkpoint
    or `random` for it (under its name or its label); entries must name an encoder and a file."""
    with pytest.raises(ValueError, match=r"'r3m-resnet18' has no pretrained weights .*--encoder_weights="):
        BenchmarkConfig(encoders=["r3m-resnet18"])
    random = BenchmarkConfig(encoders=["r3m-resnet18"], labels=["base"], encoder_weights={"base": "random"})
    (arm,) = random.arms()
    assert arm == config.Arm("r3m-resnet18", "base", "random") and not stages.fixed_weights(arm)
    checkpoint = tmp_path / "model.pt"
    checkpoint.write_bytes(b"")
    two = BenchmarkConfig(
        encoders=["r3m-resnet18", "r3m-resnet18"],
        labels=["r3m", "random"],
        encoder_weights={"r3m-resnet18": str(checkpoint), "random": "random"},
    )
    assert [a.weights for a in two.arms()] == [str(checkpoint), "random"]  # the label's entry wins
    assert [stages.fixed_weights(a) for a in two.arms()] == [True, False]
    assert config.BenchmarkConfig().arms()[0].encoder == "imagenet-efficientnet-lite0"  # weights installed
    with pytest.raises(ValueError, match=r"`encoder_weights` names 'r3m', which is none of the `encoders`"):
        BenchmarkConfig(encoder_weights={"r3m": "random"})
    with pytest.raises(ValueError, match=r"`encoder_weights` of 'r3m-resnet18': .*missing.pt is no file"):
        BenchmarkConfig(
            encoders=["r3m-resnet18"], encoder_weights={"r3m-resnet18": str(tmp_path / "missing.pt")}
        )
    saved_encoder = tmp_path / "enc"
    TFDEncoder.from_backbone("r3m-resnet18", image_size=32).save_pretrained(saved_encoder)
    with pytest.raises(ValueError, match=r"imports weights into a backbone, but '.*enc' is no backbone name"):
        BenchmarkConfig(encoders=[str(saved_encoder)], encoder_weights={str(saved_encoder): "random"})


def test_table_so_far_reads_only_groups_every_encoder_finished(tmp_path):
    """`--table_only`: a running benchmark's table from its finished runs, pairing only complete groups."""
    cfg = BenchmarkConfig(
        encoders=["a", "b"],
        labels=["a", "b"],
        tasks=["drawer-open-v3"],
        views=["left"],
        seeds=[0, 1],
        steps=2,
        eval_every=1,
        output_dir=str(tmp_path / "bench"),
    )
    out = tmp_path / "bench"
    out.mkdir()
    (out / "benchmark_config.json").write_text(json.dumps(dataclasses.asdict(cfg)))
    seeds = list(range(100_000, 100_010))
    outcomes = {("a", 0): [0] * 10, ("b", 0): [1] * 6 + [0] * 4, ("a", 1): [1] * 10}  # b seed 1 not finished
    for (label, seed), ok in outcomes.items():
        d = out / "runs" / label / "drawer-open-v3" / "left" / f"seed{seed}"
        d.mkdir(parents=True)
        final = {"step": 2, "success": 10.0 * sum(ok), "seeds": seeds, "successes": [bool(x) for x in ok]}
        evals = [{"step": 1, "success": 0.0}, final]
        (d / "state.json").write_text(json.dumps({"done": True, "evals": evals}))
    (out / "runs" / "b" / "drawer-open-v3" / "left" / "seed1").mkdir(parents=True)  # started, not done

    saved = dataclasses.asdict(cfg) | {"eval": EvalBudget(), "launcher": cfg.launcher, "policy": cfg.policy}
    results = run_benchmark(BenchmarkConfig(**{**saved, "table_only": True}))
    assert results["missing"] == ["drawer-open-v3 left seed 1"]
    assert {(r["label"], r["seed"]) for r in results["runs"]} == {("a", 0), ("b", 0)}
    c = results["paired"]["b"]["all"]
    assert c["diff"] == pytest.approx(0.6) and c["seeds"] == 1
    assert c["mcnemar"]["b_only"] == 6 and c["mcnemar"]["a_only"] == 0
    md = (out / "results_so_far.md").read_text()
    assert "Not finished yet (left out): drawer-open-v3 left seed 1" in md and "+60.0" in md
    assert not (out / "results.md").exists()  # the final table is the runner's alone

    with pytest.raises(ValueError, match="steps"):  # another protocol's directory is refused
        run_benchmark(BenchmarkConfig(**{**saved, "table_only": True, "steps": 3}))
