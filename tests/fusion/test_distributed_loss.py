"""`num_boxes` across processes: 2 CPU processes (gloo, torchrun) against one process on the joined batch."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from lerobot_tfd.fusion import TFDCriterion
from tests.fusion.ddp_num_boxes import WORLD_SIZE, config, make_case, shard

REPO_ROOT = Path(__file__).resolve().parents[2]
SCRIPT = Path(__file__).with_name("ddp_num_boxes.py")


def _one_process(name: str, rank: int | None = None) -> tuple[dict[str, float], torch.Tensor]:
    """Terms and box gradient of a single process on the joined batch (or on rank `rank`'s shard alone)."""
    out, batch = make_case(name)
    if rank is not None:
        out, batch = shard(out, batch, name, rank)
    out = {k: v.clone().requires_grad_(True) for k, v in out.items()}
    loss, terms = TFDCriterion(config())(out, batch)
    loss.backward()
    return {k: float(v.detach()) for k, v in terms.items()}, out["scod_boxes"].grad


@pytest.fixture(scope="module")
def ranks(tmp_path_factory) -> list[dict]:
    out = tmp_path_factory.mktemp("ddp_loss")
    env = dict(os.environ, PYTHONPATH=str(REPO_ROOT), OMP_NUM_THREADS="1")
    cmd = [
        str(Path(sys.executable).parent / "torchrun"),
        "--standalone",  # a free port of its own: no clash with other torchrun tests
        f"--nproc_per_node={WORLD_SIZE}",
        str(SCRIPT),
        str(out),
    ]
    result = subprocess.run(cmd, cwd=REPO_ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-4000:]
    return [json.loads((out / f"rank{r}.json").read_text()) for r in range(WORLD_SIZE)]


def test_box_terms_averaged_over_two_processes_equal_one_process_on_the_joined_batch(ranks):
    """Rank 0 holds 1 box, rank 1 holds 5. With `num_boxes` all-reduced and divided by the world size (DETR),
    each rank's L1 / GIoU is its sum over 6 / 2 boxes, so their mean over the ranks -- and the box gradients
    DDP averages -- equal one process's on all 6 boxes; a per-process normaliser (1 and 5) would not.

    Only the box terms are compared: CE over the SCOD tokens and the OSCC / PNR terms are per-process means
    (as in DETR), which over shards of unequal sizes do not average to the joined batch's mean."""
    joined, joined_grad = _one_process("uneven")
    for key in ("scod_l1", "scod_giou"):
        mean = sum(r["uneven"]["terms"][key] for r in ranks) / WORLD_SIZE
        assert mean == pytest.approx(joined[key], rel=1e-5), key
        local = sum(_one_process("uneven", r)[0][key] for r in range(WORLD_SIZE)) / WORLD_SIZE
        assert abs(local - joined[key]) > 1e-3, key  # the case tells the two normalisers apart
    grads = torch.cat([torch.tensor(r["uneven"]["box_grad"]) for r in ranks])
    torch.testing.assert_close(grads / WORLD_SIZE, joined_grad, rtol=1e-5, atol=1e-7)
    assert joined_grad.abs().sum() > 0


def test_a_process_without_scod_samples_does_not_hang(ranks):
    """Rank 1's batch has no SCOD sample: it still joins the `num_boxes` reduce (else rank 0 would time out),
    drops SCOD from its own terms, and rank 0 normalises by the 3 boxes / 2 processes."""
    rank0, rank1 = (r["no_scod_on_rank1"]["terms"] for r in ranks)
    assert not [k for k in rank1 if k.startswith("scod") or k == "weighted_scod"]
    assert {"oscc", "pnr", "weighted_oscc", "weighted_pnr"} <= set(rank1)
    joined, joined_grad = _one_process("no_scod_on_rank1")
    for key in ("scod_l1", "scod_giou"):
        assert rank0[key] / WORLD_SIZE == pytest.approx(joined[key], rel=1e-5), key
    grads = torch.cat([torch.tensor(r["no_scod_on_rank1"]["box_grad"]) for r in ranks])
    torch.testing.assert_close(grads / WORLD_SIZE, joined_grad, rtol=1e-5, atol=1e-7)
