"""Fusion fine-tuning on a cluster: `scripts/train.sbatch` (the README's sbatch script: srun, one `accelerate
launch` per node) as a real SLURM job on the one-node cluster, 2 CPU processes, ends with the same encoder,
tensor for tensor, as `accelerate launch --num_processes=2` run directly."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from tests.fho_fixtures import write_fixture

pytestmark = [pytest.mark.slow, pytest.mark.slurm]

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _train_args(fho: Path, out: Path) -> list[str]:
    return [
        "--encoder=r3m-resnet18",
        "--encoder_weights=random",
        f"--data.root={fho}",
        "--data.image_size=32",
        "--data.num_workers=0",
        "--decoder.num_frames=4",
        "--decoder.d_model=32",
        "--decoder.num_heads=4",
        "--decoder.num_layers=2",
        "--decoder.dim_feedforward=64",
        "--steps=3",
        "--batch_size=2",
        "--save_freq=3",
        "--lr=1e-3",
        f"--output_dir={out}",
    ]


def test_fine_tuning_as_a_slurm_job_ends_as_accelerate_launch_run_directly(tmp_path, slurm_cluster):
    fho = tmp_path / "fho"
    write_fixture(fho, "train", fmt="jpeg", include_real_row=False)
    write_fixture(fho, "val", fmt="jpeg", include_real_row=False, n_pos=1, n_neg=1)
    env = dict(os.environ, PATH=f"{BIN}{os.pathsep}{os.environ['PATH']}", OMP_NUM_THREADS="1")

    direct = tmp_path / "direct"
    launch = [str(BIN / "accelerate"), "launch", "--multi_gpu", "--num_processes=2", "--num_machines=1"]
    launch += [f"--main_process_port={_free_port()}", "--num_cpu_threads_per_process=1"]
    done = subprocess.run(
        [*launch, "-m", "lerobot_tfd.train", *_train_args(fho, direct)],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert done.returncode == 0, done.stderr[-4000:]

    job = tmp_path / "slurm"
    log = tmp_path / "train-job.out"
    sbatch = ["sbatch", "--wait", "--parsable", "--nodes=1", "--cpus-per-task=2", f"--output={log}"]
    sbatch += [f"--export=ALL,PROCS_PER_NODE=2,MAIN_PORT={_free_port()}"]
    done = subprocess.run(
        [*sbatch, str(ROOT / "scripts" / "train.sbatch"), *_train_args(fho, job)],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    text = log.read_text() if log.exists() else ""
    assert done.returncode == 0, (done.stderr, text[-4000:])
    assert f"job {done.stdout.strip()}: 1 node(s) x 2 process(es)" in text

    summaries = [json.loads((d / "train_summary.json").read_text()) for d in (direct, job)]
    assert [(s["processes"], s["steps"]) for s in summaries] == [(2, 3), (2, 3)]
    assert summaries[0]["rank_checksums"] == summaries[1]["rank_checksums"]
    a = load_file(str(direct / "encoder" / "model.safetensors"))
    b = load_file(str(job / "encoder" / "model.safetensors"))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
