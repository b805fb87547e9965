"""FHO data speed, in one run on this machine.

    .venv/bin/python benchmarks/fho_data.py [--frames 150] [--steps 12]

1. Rendering: frames per second of a MetaWorld drawer-open-v3 rollout (physics step + frame) through the
   simulated-FHO renderer (`lerobot-tfd-synth`'s defaults: 224x224, fast settings) vs. the same task through
   LeRobot's MetaWorld env with its defaults (480x480, MuJoCo's full render settings). Target >= 4x.
2. Reading: clips per second `FHODataset` loads (8 frames, 112 px, training augmentation, one process) from
   videos (`full_scale/`) and from JPEG folders (`frames_jpeg/`), on a small simulated set written in both.
3. Keeping ahead: an r3m-resnet18 TFD training step (batch 4, 8 frames, 112 px, as lerobot-tfd-train) fed by a
   2-worker DataLoader: the time each step waits for its batch, for both sources. Target: the reader keeps
   ahead (the wait is a small fraction of the step).
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch


def render_speed(frames: int) -> dict:
    from lerobot_tfd.compat import metaworld_module
    from lerobot_tfd.data.sim_fho import SynthConfig
    from lerobot_tfd.envs import metaworld_sim as mw

    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, size=(frames, 4)).astype(np.float32)
    # LeRobot's env first: its gymnasium renderer must be done before another OpenGL context exists.
    env = metaworld_module().MetaworldEnv("drawer-open-v3", obs_type="pixels_agent_pos")
    env.reset(seed=0)
    t = time.perf_counter()
    for a in actions:
        obs, _, terminated, truncated, _ = env.step(a)
        if terminated or truncated:
            env.reset(seed=0)
    lerobot_fps = frames / (time.perf_counter() - t)
    size = obs["pixels"].shape[0]
    env.close()
    defaults = SynthConfig()
    sim = mw.make_metaworld_env("drawer-open-v3")
    renderer = mw.CameraRenderer(
        sim, [defaults.camera], defaults.image_size, defaults.image_size, quality="fast"
    )
    mw.reset_env(sim, 0)
    t = time.perf_counter()
    for a in actions:
        _, _, _, truncated, _ = sim.step(a)
        renderer.render()
        if truncated:
            mw.reset_env(sim, 0)
    ours_fps = frames / (time.perf_counter() - t)
    renderer.close()
    return {
        "lerobot_fps": lerobot_fps,
        "lerobot_size": size,
        "ours_fps": ours_fps,
        "ours_size": defaults.image_size,
    }


def make_data(root: Path) -> Path:
    from lerobot_tfd.data.sim_fho import SynthConfig, synthesize

    return synthesize(
        SynthConfig(
            out=str(root),
            tasks=["drawer-open-v3", "button-press-topdown-v3"],
            train_rollouts=3,
            val_rollouts=0,
            train_perturbed=1,
            val_perturbed=1,
            image_size=112,
            format="both",
            workers=2,
        )
    )


def read_speed(root: Path, source: str, clips: int) -> float:
    from lerobot_tfd.data.fho_dataset import FHODataset

    ds = FHODataset(root, "train", num_frames=8, image_size=112, source=source)
    ds[0]  # warm caches (decoder open, directory listings)
    t = time.perf_counter()
    n = 0
    while n < clips:
        for i in range(len(ds)):
            ds[i]
            n += 1
            if n >= clips:
                break
        ds.set_epoch(ds.epoch + 1)
    return n / (time.perf_counter() - t)


def keep_ahead(root: Path, source: str, steps: int) -> dict:
    from torch.utils.data import DataLoader

    from lerobot_tfd import FusionConfig, TFDEncoder, TFDModel
    from lerobot_tfd.data.fho_dataset import FHODataset, fho_collate
    from lerobot_tfd.fusion import TFDCriterion
    from lerobot_tfd.train import make_adamw
    from lerobot_tfd.train_progress import EpochSampler

    torch.manual_seed(0)
    ds = FHODataset(root, "train", num_frames=8, image_size=112, source=source)
    loader = DataLoader(
        ds,
        batch_size=4,
        sampler=EpochSampler(len(ds), 0),
        num_workers=2,
        collate_fn=fho_collate,
        drop_last=True,
        persistent_workers=True,
        prefetch_factor=2,
    )
    model = TFDModel(
        TFDEncoder.from_backbone("r3m-resnet18", image_size=112), FusionConfig(num_frames=8)
    ).train()
    criterion = TFDCriterion(model.config)
    optimizer = make_adamw(list(model.parameters()) + list(criterion.parameters()), 3e-5, 1e-4)
    waits, computes = [], []
    it = iter(loader)
    done = 0
    while done < steps + 2:
        t0 = time.perf_counter()
        try:
            batch = next(it)
        except StopIteration:
            it = iter(loader)
            batch = next(it)
        t1 = time.perf_counter()
        loss, _ = criterion(model(batch["frames"], batch["keyframe"]), batch)
        loss.backward()
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)
        t2 = time.perf_counter()
        if done >= 2:  # the first batches start the workers
            waits.append(t1 - t0)
            computes.append(t2 - t1)
        done += 1
    return {
        "wait_ms": statistics.median(waits) * 1e3,
        "mean_wait_ms": statistics.mean(waits) * 1e3,
        "step_ms": statistics.median(computes) * 1e3,
    }


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--frames", type=int, default=150)
    parser.add_argument("--clips", type=int, default=40)
    parser.add_argument("--steps", type=int, default=12)
    parser.add_argument(
        "--root", type=Path, default=None, help="an existing sim FHO set written with --format=both"
    )
    args = parser.parse_args()
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads")
    r = render_speed(args.frames)
    ratio = r["ours_fps"] / r["lerobot_fps"]
    print(
        f"render: simulated FHO {r['ours_fps']:.1f} frames/s ({r['ours_size']}px, fast) vs LeRobot MetaWorld "
        f"env {r['lerobot_fps']:.1f} frames/s ({r['lerobot_size']}px, defaults) -> {ratio:.1f}x (target >= "
        f"4x: {'met' if ratio >= 4 else 'MISSED'})"
    )
    root = args.root or make_data(Path(tempfile.mkdtemp(prefix="fho_bench_")) / "fho")
    for source in ("video", "jpeg"):
        speed = read_speed(root, source, args.clips)
        print(f"reader, {source}: {speed:.1f} clips/s (8 frames, 112 px, training augmentation, one process)")
    for source in ("video", "jpeg"):
        k = keep_ahead(root, source, args.steps)
        share = k["mean_wait_ms"] / k["step_ms"]
        print(
            f"2-worker DataLoader + r3m-resnet18 TFD step ({source}): step {k['step_ms']:.0f} ms, wait for "
            f"data median {k['wait_ms']:.1f} ms / mean {k['mean_wait_ms']:.1f} ms ({share:.1%} of a step) -> "
            f"{'keeps ahead' if share < 0.1 else 'does NOT keep ahead'}"
        )


if __name__ == "__main__":
    main()
