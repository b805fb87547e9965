"""The SCOD box normaliser across processes: run by `test_distributed_loss.py` as

    torchrun --standalone --nproc_per_node=2 tests/fusion/ddp_num_boxes.py OUT_DIR

Each process takes its shard of a joined batch (`make_case`), builds `TFDCriterion` the way the trainer does
(`reduce_sum` = accelerate's sum-reduce, `world_size` = the number of processes, the criterion wrapped by
`accelerator.prepare`), computes the loss, back-propagates, and writes its terms and the gradient of its box
predictions to OUT_DIR/rank<r>.json. The test compares them with one process on the joined batch.
"""

from __future__ import annotations

import json
import sys
from datetime import timedelta
from pathlib import Path

import torch

from lerobot_tfd.data.contract import empty_boxes, one_hot_pnr, pack_boxes, uniform_pnr
from lerobot_tfd.fusion import FusionConfig

T = 4
WORLD_SIZE = 2
# Per case, per rank: the box count of each sample; None for a clip labelled for OSCC / PNR only (no SCOD).
CASES: dict[str, list[list[int | None]]] = {
    "uneven": [[1, 0], [2, 3]],  # rank 0: 1 box (and an annotated empty frame), rank 1: 5 boxes
    "no_scod_on_rank1": [[2, 1], [None, None]],  # rank 1 has no SCOD sample at all
}


def config() -> FusionConfig:
    return FusionConfig(num_frames=T, d_model=32, num_heads=4, num_layers=2, dim_feedforward=64, dropout=0.0)


def make_case(name: str) -> tuple[dict[str, torch.Tensor], dict]:
    """(model outputs, batch) of the joined batch of `CASES[name]`: rank 0's samples first, then rank 1's."""
    g = torch.Generator().manual_seed(sorted(CASES).index(name))
    counts = [c for rank in CASES[name] for c in rank]
    n = len(counts)
    packed = []
    for i, c in enumerate(counts):
        if c is None:
            packed.append(empty_boxes())
            continue
        centres = torch.rand(c, 2, generator=g) * 0.4 + 0.3
        sizes = torch.rand(c, 2, generator=g) * 0.3 + 0.1
        labels = torch.randint(0, 2, (c,), generator=g)
        packed.append(pack_boxes(torch.cat([centres, sizes], 1), labels, clip_id=f"{name}{i}"))
    batch = {
        "oscc_label": torch.tensor([i % 2 for i in range(n)]),
        "oscc_mask": torch.tensor([c is None for c in counts]),
        "pnr_target": torch.stack([one_hot_pnr(T, 1) if i % 2 else uniform_pnr(T) for i in range(n)]),
        "pnr_mask": torch.tensor([c is None for c in counts]),
        "boxes": torch.stack([p["boxes"] for p in packed]),
        "box_labels": torch.stack([p["box_labels"] for p in packed]),
        "box_mask": torch.stack([p["box_mask"] for p in packed]),
        "scod_mask": torch.tensor([c is not None for c in counts]),
        "clip_id": [f"{name}{i}" for i in range(n)],
    }
    out = {
        "oscc_logits": torch.randn(n, 2, generator=g),
        "pnr_logits": torch.randn(n, T, generator=g),
        "scod_logits": torch.randn(n, 8, 3, generator=g),
        "scod_boxes": torch.rand(n, 8, 4, generator=g) * 0.5 + 0.2,
    }
    return out, batch


def shard(out: dict[str, torch.Tensor], batch: dict, name: str, rank: int) -> tuple[dict, dict]:
    """Rank `rank`'s rows of the joined case."""
    sizes = [len(r) for r in CASES[name]]
    lo = sum(sizes[:rank])
    rows = slice(lo, lo + sizes[rank])
    return {k: v[rows] for k, v in out.items()}, {k: v[rows] for k, v in batch.items()}


def main(out_dir: Path) -> None:
    from accelerate import Accelerator
    from accelerate.utils import DistributedDataParallelKwargs, InitProcessGroupKwargs

    from lerobot_tfd.fusion import TFDCriterion

    accelerator = Accelerator(
        cpu=True,
        kwargs_handlers=[
            InitProcessGroupKwargs(
                backend="gloo", timeout=timedelta(seconds=60)
            ),  # a missed collective fails fast
            DistributedDataParallelKwargs(find_unused_parameters=True),
        ],
    )
    rank, world = accelerator.process_index, accelerator.num_processes
    if world != WORLD_SIZE:
        raise SystemExit(f"run with {WORLD_SIZE} processes, got {world}")
    criterion = TFDCriterion(
        config(), reduce_sum=lambda t: accelerator.reduce(t, reduction="sum"), world_size=world
    )
    criterion = accelerator.prepare(criterion)  # DDP, as in the trainer
    results = {}
    for name in CASES:
        out, batch = shard(*make_case(name), name, rank)
        out = {k: v.clone().requires_grad_(True) for k, v in out.items()}
        loss, terms = criterion(out, batch)
        loss.backward()
        grad = out["scod_boxes"].grad
        results[name] = {
            "terms": {k: float(v.detach()) for k, v in terms.items()},
            "box_grad": (grad if grad is not None else torch.zeros_like(out["scod_boxes"])).tolist(),
        }
    accelerator.wait_for_everyone()
    (out_dir / f"rank{rank}.json").write_text(json.dumps(results))
    accelerator.end_training()


if __name__ == "__main__":
    main(Path(sys.argv[1]))
