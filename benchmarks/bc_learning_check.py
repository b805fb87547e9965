"""Honest learning check of `tfd_bc`: does behaviour cloning beat predicting the mean action on held-out
demos?

    .venv/bin/python benchmarks/bc_learning_check.py [--demos 10] [--size 64] [--steps 1500] \\
        [--use_proprio true]

Records MetaWorld drawer-open-v3 expert demos (`lerobot-tfd-record`), trains `tfd_bc` (over a frozen
r3m-resnet18, randomly initialised on purpose with `--policy.encoder_weights=random`: the check is of the BC
head, from the weakest features, and R3M's weights cannot be downloaded here) with the real `lerobot-train`
CLI on all but the last two episodes, then measures the action MSE on the two held-out episodes against the
MSE of the constant mean action of the training episodes.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from lerobot_tfd.compat import offline_train_flags
from lerobot_tfd.datasets.metaworld_record import RecordConfig, record_metaworld
from lerobot_tfd.policies.tfd_bc.offline_eval import offline_action_error

BIN = Path(sys.executable).parent


def run_learning_check(
    workdir: Path,
    demos: int = 10,
    size: int = 64,
    steps: int = 1500,
    use_proprio: bool = True,
    render: str = "fast",
    held_out: int = 2,
    seed: int = 0,
) -> dict:
    workdir = Path(workdir)
    root = workdir / "demos"
    t0 = time.perf_counter()
    if not root.exists():
        record_metaworld(
            RecordConfig(
                repo_id="local/drawer_check",
                root=str(root),
                n_episodes=demos,
                image_size=size,
                render=render,
                seed=seed,
            )
        )
    t_record = time.perf_counter() - t0
    train_eps = list(range(demos - held_out))
    eval_eps = list(range(demos - held_out, demos))
    out = workdir / f"train_proprio_{use_proprio}"
    cmd = [
        str(BIN / "lerobot-train"),
        "--policy.type=tfd_bc",
        "--policy.device=cpu",
        "--policy.push_to_hub=false",
        "--policy.encoder=r3m-resnet18",
        "--policy.encoder_weights=random",
        f"--policy.encoder_image_size={size}",
        f"--policy.use_proprio={str(use_proprio).lower()}",
        "--dataset.repo_id=local/drawer_check",
        f"--dataset.root={root}",
        f"--dataset.episodes={json.dumps(train_eps)}",
        f"--steps={steps}",
        "--batch_size=32",
        "--num_workers=0",
        f"--save_freq={steps}",
        f"--log_freq={max(1, steps // 5)}",
        f"--seed={seed}",
        f"--output_dir={out}",
        *offline_train_flags(),
    ]
    t0 = time.perf_counter()
    result = subprocess.run(cmd, capture_output=True, text=True, env=dict(os.environ, MUJOCO_GL="osmesa"))
    if result.returncode != 0:
        raise RuntimeError(f"lerobot-train failed:\n{result.stderr[-4000:]}")
    t_train = time.perf_counter() - t0
    err = offline_action_error(
        out / "checkpoints" / "last" / "pretrained_model",
        root,
        "local/drawer_check",
        eval_episodes=eval_eps,
        train_episodes=train_eps,
    )
    return {
        **err.as_dict(),
        "use_proprio": use_proprio,
        "demos": demos,
        "size": size,
        "steps": steps,
        "record_s": round(t_record, 1),
        "train_s": round(t_train, 1),
    }


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--demos", type=int, default=10)
    parser.add_argument("--size", type=int, default=64)
    parser.add_argument("--steps", type=int, default=1500)
    parser.add_argument("--render", default="fast")
    parser.add_argument("--use_proprio", default="both", choices=["true", "false", "both"])
    parser.add_argument("--workdir", default=None)
    args = parser.parse_args()
    workdir = Path(args.workdir or tempfile.mkdtemp(prefix="tfd_bc_check_"))
    variants = {"true": [True], "false": [False], "both": [True, False]}[args.use_proprio]
    for use_proprio in variants:
        r = run_learning_check(workdir, args.demos, args.size, args.steps, use_proprio, args.render)
        verdict = "beats" if r["policy_mse"] < r["mean_action_mse"] else "does NOT beat"
        ratio = r["policy_mse"] / r["mean_action_mse"]
        print(
            f"drawer-open-v3, {r['demos']} demos ({r['demos'] - 2} train / 2 held out, {r['frames']} "
            f"held-out frames), {r['size']}px, {r['steps']} steps, proprio={use_proprio}: held-out action "
            f"MSE {r['policy_mse']:.5f} vs mean action {r['mean_action_mse']:.5f} -> {verdict} (ratio "
            f"{ratio:.3f}; record {r['record_s']} s, train {r['train_s']} s)"
        )


if __name__ == "__main__":
    main()
