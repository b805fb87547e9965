"""`lerobot-tfd-benchmark --policy.type=tfd_act|tfd_diffusion`: the same protocol (paired evaluation on the
same start states, the readouts, resume) with LeRobot's ACT or Diffusion Policy over every encoder, on a tiny
grid run for real (1 task x 1 view x 1 seed, 2 encoders, 2 BC steps, 20-step episodes)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from lerobot_tfd import TFDEncoder
from lerobot_tfd.benchmark import BenchmarkConfig, EvalBudget, run_benchmark
from lerobot_tfd.benchmark.config import BenchmarkPolicy

pytestmark = pytest.mark.slow

TASK, VIEW = "drawer-open-v3", "top"
OPTIONS = {
    "tfd_act": {"dim_model": 64, "dim_feedforward": 128, "n_encoder_layers": 1, "n_vae_encoder_layers": 1,
                "chunk_size": 10, "n_action_steps": 10},
    "tfd_diffusion": {"down_dims": [32, 64], "horizon": 8, "n_action_steps": 4, "num_inference_steps": 4,
                      "noise_scheduler_type": "DDIM"},
}  # fmt: skip


@pytest.fixture(scope="module")
def root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("policies")
    torch.manual_seed(0)
    TFDEncoder.from_backbone("r3m-resnet18", image_size=32).save_pretrained(root / "tfd_run" / "encoder")
    return root


def grid(root: Path, policy: str, **kw) -> BenchmarkConfig:
    args = dict(
        encoders=["r3m-resnet18", str(root / "tfd_run")],
        labels=["base", "tfd"],
        encoder_weights={"r3m-resnet18": "random"},
        policy=BenchmarkPolicy(type=policy, options=OPTIONS[policy]),
        tasks=[TASK],
        views=[VIEW],
        seeds=[0],
        steps=2,
        eval_every=2,
        eval=EvalBudget(n_episodes=2),
        demos=2,
        batch_size=4,
        image_size=32,
        data_dir=str(root / "data"),
        output_dir=str(root / policy),
        num_workers=0,
        episode_length=20,
        threads_per_run=1,
        heldout_demos=2,
    )
    return BenchmarkConfig(**(args | kw))


@pytest.mark.parametrize("policy", ["tfd_act", "tfd_diffusion"])
def test_the_benchmark_runs_lerobots_policies_over_every_encoder(root, policy, caplog):
    results = run_benchmark(grid(root, policy))
    runs = results["runs"]
    assert {r["label"] for r in runs} == {"base", "tfd"}
    for run in runs:
        assert run["policy_config"]["type"] == policy
        (final,) = run["evals"]
        assert final["step"] == 2 and len(final["successes"]) == 2
        for key, value in OPTIONS[policy].items():
            assert run["policy_config"][key] == (list(value) if isinstance(value, tuple) else value), key
    # the same start states for both encoders, so the difference is paired
    assert len({tuple(r["evals"][-1]["seeds"]) for r in runs}) == 1 and "tfd" in results["paired"]
    # ACT predicts from one frame: the offline action error; Diffusion needs a history of frames: none
    offline = [r["offline"] for r in runs]
    assert all(o and len(o["policy_mse"]) == 2 for o in offline) if policy == "tfd_act" else not any(offline)
    # no training embeddings (ACT and Diffusion read the encoder's map); the held-out ones for the readouts
    data = sorted(p.name for p in (root / "data").iterdir() if not p.name.startswith("."))
    assert not [n for n in data if "_2demos_" in n and "_emb_" in n], data
    assert "tfd" in results["readouts"]["encoders"]
    with caplog.at_level("INFO", logger="lerobot_tfd.benchmark"):
        run_benchmark(grid(root, policy, resume=True))
    assert "0 of the 1 cells to run" in caplog.text


def test_a_benchmark_of_one_policy_is_not_resumed_with_another_and_options_cannot_set_the_encoder(root):
    out = root / "tfd_act_then_diffusion"
    out.mkdir()
    (out / "benchmark_config.json").write_text(
        json.dumps({"policy": {"type": "tfd_act", "options": {}}, "encoders": ["x"]})
    )
    from lerobot_tfd.errors import UserInputError

    with pytest.raises(UserInputError, match="policy: saved"):
        run_benchmark(grid(root, "tfd_diffusion", output_dir=str(out), resume=True))
    with pytest.raises(ValueError, match=r"`policy.options` sets \['encoder'\]"):
        BenchmarkPolicy(type="tfd_act", options={"encoder": "r3m-resnet18"})
    with pytest.raises(ValueError, match="needs at least 2 held-out episodes"):
        grid(root, "tfd_act", heldout_demos=1)
    with pytest.raises(ValueError, match="`policy.type` must be one of tfd_bc, tfd_act, tfd_diffusion"):
        BenchmarkPolicy(type="act")
    cli = subprocess.run(
        [str(Path(sys.executable).parent / "lerobot-tfd-benchmark"), "--policy.type=diffusion"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert cli.returncode != 0 and "`policy.type` must be one of" in cli.stderr
