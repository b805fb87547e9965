"""Training-step cost of the Task Fusion Decoder next to its encoder, in one run.

    .venv/bin/python benchmarks/fusion_step.py [--steps 4] [--backbones r3m-resnet18 mvp-vits16] \\
        [--sizes 224 112]

For each backbone and image size, on the same clips (batch 4, 8 frames): one training step (forward, backward,
AdamW step) of `TFDModel` + `TFDCriterion` (all three tasks, default decoder: 4 layers, d_model 256) against
the same encoder with a single linear head (OSCC logits from the mean frame feature). Steps of the two
alternate; the ratio is of medians. Target: <= 1.15. Peak memory of each variant is measured in a fresh
subprocess: the most memory two training steps take above what the model, optimizer and batch hold before
them (resident set size sampled every 2 ms on a CPU; `max_memory_allocated` on a GPU).
"""

from __future__ import annotations

import argparse
import copy
import json
import statistics
import subprocess
import sys
import time

import torch
from torch import nn

from lerobot_tfd import FusionConfig, TFDEncoder, TFDModel
from lerobot_tfd.data.contract import one_hot_pnr, pack_boxes, uniform_pnr
from lerobot_tfd.fusion import TFDCriterion
from lerobot_tfd.train import make_adamw

B, T = 4, 8
TARGET = 1.15


def make_batch(size: int, device: str) -> dict:
    g = torch.Generator().manual_seed(0)
    boxes = [
        pack_boxes(torch.tensor([[0.4, 0.5, 0.2, 0.3], [0.6, 0.4, 0.3, 0.2]]), torch.tensor([0, 1]))
        for _ in range(B)
    ]
    batch = {
        "frames": torch.randint(0, 256, (B, T, 3, size, size), dtype=torch.uint8, generator=g),
        "oscc_label": torch.tensor([1, 0, 1, 0]),
        "oscc_mask": torch.ones(B, dtype=torch.bool),
        "pnr_target": torch.stack([one_hot_pnr(T, 3), uniform_pnr(T), one_hot_pnr(T, 5), uniform_pnr(T)]),
        "pnr_mask": torch.ones(B, dtype=torch.bool),
        "keyframe": torch.tensor([3, 4, 5, 4]),
        "boxes": torch.stack([b["boxes"] for b in boxes]),
        "box_labels": torch.stack([b["box_labels"] for b in boxes]),
        "box_mask": torch.stack([b["box_mask"] for b in boxes]),
        "scod_mask": torch.ones(B, dtype=torch.bool),
        "clip_id": [str(i) for i in range(B)],
    }
    return {k: v.to(device) if torch.is_tensor(v) else v for k, v in batch.items()}


class LinearHead(nn.Module):
    """The baseline: the encoder and one linear layer on the clip's mean frame feature."""

    def __init__(self, encoder: TFDEncoder) -> None:
        super().__init__()
        self.encoder = encoder
        self.head = nn.Linear(encoder.embed_dim, 2)

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        return self.head(self.encoder.encode_clips(frames).frame_global.mean(1))


def build(variant: str, backbone: str, size: int, device: str, encoder: TFDEncoder | None = None):
    encoder = encoder or TFDEncoder.from_backbone(backbone, image_size=size)
    if variant == "tfd":
        model = TFDModel(encoder, FusionConfig(num_frames=T)).to(device).train()
        criterion = TFDCriterion(model.config).to(device)
        params = list(model.parameters()) + list(criterion.parameters())

        def step(batch: dict) -> None:
            loss, _ = criterion(model(batch["frames"], batch["keyframe"]), batch)
            loss.backward()
    else:
        model = LinearHead(encoder).to(device).train()
        params = list(model.parameters())

        def step(batch: dict) -> None:
            nn.functional.cross_entropy(model(batch["frames"]), batch["oscc_label"]).backward()

    optimizer = make_adamw(params, lr=3e-5, weight_decay=1e-4)  # the trainer's optimizer

    def train_step(batch: dict) -> None:
        step(batch)
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)

    return train_step


def sync(device: str) -> None:
    if device == "cuda":
        torch.cuda.synchronize()


def measure_memory(variant: str, backbone: str, size: int, device: str) -> float:
    """Peak memory (MiB) of 2 training steps of one variant, in a fresh process."""
    code = (
        "import benchmarks.fusion_step as f; "
        f"print('MEM', f._memory_child({variant!r}, {backbone!r}, {size}, {device!r}))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=1200)
    line = [ln for ln in out.stdout.splitlines() if ln.startswith("MEM")]
    if not line:
        raise RuntimeError(out.stderr[-2000:])
    return float(line[-1].split()[1])


def _memory_child(variant: str, backbone: str, size: int, device: str) -> float:
    """Peak memory of two training steps above the memory held before them (model, optimizer, batch)."""
    torch.manual_seed(0)
    step = build(variant, backbone, size, device)
    batch = make_batch(size, device)
    if device == "cuda":
        torch.cuda.reset_peak_memory_stats()
        before = torch.cuda.memory_allocated()
        for _ in range(2):
            step(batch)
        return (torch.cuda.max_memory_allocated() - before) / 2**20
    import threading

    import psutil

    proc = psutil.Process()
    before = proc.memory_info().rss
    peak, done = [before], threading.Event()

    def sample() -> None:
        while not done.is_set():
            peak[0] = max(peak[0], proc.memory_info().rss)
            done.wait(0.002)

    thread = threading.Thread(target=sample, daemon=True)
    thread.start()
    for _ in range(2):
        step(batch)
    done.set()
    thread.join()
    return (peak[0] - before) / 2**20


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--steps", type=int, default=4)
    parser.add_argument(
        "--backbones", nargs="+", default=["r3m-resnet18", "imagenet-efficientnet-lite0", "mvp-vits16"]
    )
    parser.add_argument("--sizes", nargs="+", type=int, default=[224, 112])
    parser.add_argument("--no-memory", action="store_true")
    parser.add_argument("--json", default=None, help="also write the rows to this file")
    args = parser.parse_args()
    device = "cuda" if torch.cuda.is_available() else "cpu"
    print(
        f"torch {torch.__version__}, {device}, {torch.get_num_threads()} threads; batch {B} x {T} frames; "
        f"step = forward + backward + AdamW (fused, as lerobot-tfd-train)"
    )
    print(
        f"{'backbone':<28}{'size':>5}{'encoder+linear s':>18}{'TFDModel s':>12}{'ratio':>8}"
        f"{'step mem lin MiB':>18}{'step mem TFD MiB':>18}  target"
    )
    rows = []
    for backbone in args.backbones:
        for size in args.sizes:
            torch.manual_seed(0)
            encoder = TFDEncoder.from_backbone(backbone, image_size=size)
            steps = {
                "linear": build("linear", backbone, size, device, copy.deepcopy(encoder)),
                "tfd": build("tfd", backbone, size, device, copy.deepcopy(encoder)),
            }
            batch = make_batch(size, device)
            for fn in steps.values():
                fn(batch)  # warm-up
            times: dict[str, list[float]] = {k: [] for k in steps}
            for i in range(args.steps):
                for key in ("linear", "tfd") if i % 2 == 0 else ("tfd", "linear"):
                    sync(device)
                    t = time.perf_counter()
                    steps[key](batch)
                    sync(device)
                    times[key].append(time.perf_counter() - t)
            lin, tfd = statistics.median(times["linear"]), statistics.median(times["tfd"])
            mem = (
                {}
                if args.no_memory
                else {k: measure_memory(k, backbone, size, device) for k in ("linear", "tfd")}
            )
            row = {
                "backbone": backbone,
                "size": size,
                "linear_s": lin,
                "tfd_s": tfd,
                "ratio": tfd / lin,
                "mem_linear_mib": mem.get("linear"),
                "mem_tfd_mib": mem.get("tfd"),
            }
            rows.append(row)
            ok = "ok" if row["ratio"] <= TARGET else "MISSED"
            print(
                f"{backbone:<28}{size:>5}{lin:>18.3f}{tfd:>12.3f}{row['ratio']:>8.3f}"
                f"{mem.get('linear', float('nan')):>18.0f}{mem.get('tfd', float('nan')):>18.0f}"
                f"  <= {TARGET} {ok}"
            )
    worst = max(r["ratio"] for r in rows)
    print(f"worst ratio {worst:.3f} (target <= {TARGET}: {'met' if worst <= TARGET else 'MISSED'})")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=2)


if __name__ == "__main__":
    main()
