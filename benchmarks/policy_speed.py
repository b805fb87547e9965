"""Speed of the `tfd_bc` policy, in one run on this machine.

    .venv/bin/python benchmarks/policy_speed.py [--repeats 40] [--steps 30]

1. `select_action` latency at batch 1 (r3m-resnet18, randomly initialised -- speed does not depend on the
   weights --, one 224x224 camera + 4-d state), against
   * the bare encoder: torchvision ResNet-18 forward on the same (normalised) image -- target ratio <= 1.10;
   * LeRobot's ACT `select_action` on the same input -- target ratio <= 1.0. ACT is configured with
     `n_action_steps=1` so that every call runs its network (with its default 100-step chunk it would run
     the network once per 100 calls; that amortised figure is printed as context).
2. BC training steps/s at batch 32 with the embedding cache vs. without (target >= 20x), same encoder:
   LeRobot's own `update_policy` (forward, backward, clip, Adam step) on batches of a recorded 224x224
   MetaWorld dataset, pre-loaded so the ratio is of the training step; the cache is warmed by one pass over
   the dataset first.
   The DataLoader's time per batch (image decoding in LeRobotDataset) is printed as context: it is paid
   with or without the cache.
3. End to end (`--end_to_end`): `lerobot-train --policy.type=tfd_bc` steps/s at batch 32, 224 px, on a
   recorded MetaWorld dataset with the frozen, pretrained `imagenet-efficientnet-lite0` -- on the images with
   the embedding cache, against on the copy `lerobot-tfd-embed` made (same seed, so the same batches), with
   `--num_workers` at LeRobot's default (4) and at 0. Each figure is the difference of two real runs
   (`steps_long` and `steps_short` steps, both past the first epoch, so the cache is warm and start-up
   cancels out). Target: >= 10x. The embedding pass itself is printed in frames/s.
"""

from __future__ import annotations

import argparse
import random
import statistics
import tempfile
import time
from pathlib import Path

import torch
import torchvision
from torch import nn

SIZE = 224
# The encoder of parts 1 and 2, named explicitly (tfd_bc's default is the pretrained EfficientNet-Lite0).
ENCODER = {"encoder": "r3m-resnet18", "encoder_weights": "random"}


def _median_ms(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times) * 1e3


def select_action_latency(repeats: int) -> dict:
    from lerobot.configs import FeatureType, PolicyFeature
    from lerobot.policies.act.configuration_act import ACTConfig
    from lerobot.policies.act.modeling_act import ACTPolicy

    from lerobot_tfd.policies.tfd_bc import TFDBCConfig, TFDBCPolicy

    inputs = {
        "observation.image": PolicyFeature(FeatureType.VISUAL, (3, SIZE, SIZE)),
        "observation.state": PolicyFeature(FeatureType.STATE, (4,)),
    }
    outputs = {"action": PolicyFeature(FeatureType.ACTION, (4,))}
    tfd = TFDBCPolicy(TFDBCConfig(device="cpu", input_features=inputs, output_features=outputs, **ENCODER))
    tfd.eval()
    act_cfg = dict(
        device="cpu", input_features=inputs, output_features=outputs, pretrained_backbone_weights=None
    )
    act = ACTPolicy(ACTConfig(**act_cfg, n_action_steps=1)).eval()
    act_chunked = ACTPolicy(ACTConfig(**act_cfg)).eval()  # n_action_steps = chunk_size = 100
    bare = torchvision.models.resnet18(weights=None).eval()
    bare.fc = nn.Identity()
    bare.load_state_dict(tfd.encoder.backbone.convnet.state_dict())

    obs = {"observation.image": torch.rand(1, 3, SIZE, SIZE), "observation.state": torch.randn(1, 4)}
    normalised = tfd.encoder.preprocess(obs["observation.image"])

    def run_tfd() -> None:
        tfd.reset()
        tfd.select_action(obs)

    def run_act() -> None:
        act.reset()
        act.select_action(obs)

    def run_bare() -> None:
        bare(normalised)

    calls = {"tfd": run_tfd, "act": run_act, "bare": run_bare}
    times: dict[str, list[float]] = {k: [] for k in calls}
    with torch.inference_mode():
        for fn in calls.values():
            for _ in range(3):
                fn()
        order = list(calls)
        for _ in range(repeats):
            random.shuffle(order)
            for key in order:
                t = time.perf_counter()
                calls[key]()
                times[key].append(time.perf_counter() - t)
        act_chunked.reset()
        amortised = _median_ms(lambda: [act_chunked.select_action(obs) for _ in range(100)], 3) / 100
    med = {k: statistics.median(v) * 1e3 for k, v in times.items()}
    return {**med, "act_amortised": amortised}


def training_speed(steps: int, root: Path | None) -> dict:
    from accelerate import Accelerator
    from lerobot.configs import FeatureType
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.factory import make_policy
    from lerobot.scripts.lerobot_train import update_policy

    from lerobot_tfd.benchmark import train_tracker
    from lerobot_tfd.datasets.metaworld_record import RecordConfig, record_metaworld
    from lerobot_tfd.policies.tfd_bc import TFDBCConfig, make_tfd_bc_pre_post_processors

    if root is None:
        root = Path(tempfile.mkdtemp(prefix="tfd_speed_")) / "demos"
        record_metaworld(
            RecordConfig(repo_id="local/speed", root=str(root), n_episodes=2, image_size=SIZE, render="fast")
        )
    dataset = LeRobotDataset("local/speed", root=root, delta_timestamps={"action": [0.0]})
    loader = torch.utils.data.DataLoader(
        dataset,
        batch_size=32,
        shuffle=True,
        num_workers=0,
        drop_last=True,
        generator=torch.Generator().manual_seed(0),
    )
    t = time.perf_counter()
    batches = []
    while len(batches) < steps:
        for batch in loader:
            batches.append(batch)
            if len(batches) == steps:
                break
    data_ms = (time.perf_counter() - t) / steps * 1e3
    accelerator = Accelerator(cpu=True)
    result = {"data_ms": data_ms, "frames": dataset.num_frames}
    for use_cache in (False, True):
        torch.manual_seed(0)
        cfg = TFDBCConfig(device="cpu", embedding_cache=use_cache, push_to_hub=False, **ENCODER)
        policy = make_policy(cfg, ds_meta=dataset.meta)
        assert policy.config.input_features["observation.image"].type is FeatureType.VISUAL
        pre, _ = make_tfd_bc_pre_post_processors(policy.config, dataset.meta.stats)
        ready = [pre(dict(b)) for b in batches]
        optimizer = torch.optim.Adam(policy.get_optim_params(), lr=1e-3)
        tracker = train_tracker(32, dataset)
        if use_cache:  # warm: one pass over every frame of the dataset
            with torch.no_grad():
                for b in torch.utils.data.DataLoader(dataset, batch_size=64, num_workers=0):
                    policy.train()
                    policy.features(pre(dict(b)))
        t = time.perf_counter()
        for b in ready:
            tracker, out = update_policy(tracker, policy, b, optimizer, 10.0, accelerator=accelerator)
        per_step = (time.perf_counter() - t) / len(ready)
        result["cache" if use_cache else "no_cache"] = per_step * 1e3
        if use_cache:
            result["hit_rate"] = out["cache_hit_rate"]
    return result


def _lerobot_train_seconds(repo_id: str, root: Path, out: Path, steps: int, workers: int) -> float:
    import os
    import subprocess
    import sys

    from lerobot_tfd.compat import offline_train_flags

    cmd = [
        str(Path(sys.executable).parent / "lerobot-train"),
        "--policy.type=tfd_bc",
        "--policy.encoder=imagenet-efficientnet-lite0",
        f"--policy.encoder_image_size={SIZE}",
        "--policy.device=cpu",
        "--policy.push_to_hub=false",
        f"--dataset.repo_id={repo_id}",
        f"--dataset.root={root}",
        f"--steps={steps}",
        "--batch_size=32",
        f"--num_workers={workers}",
        f"--save_freq={steps}",
        f"--log_freq={steps}",
        "--seed=0",
        f"--output_dir={out}",
        *offline_train_flags(),
    ]
    env = dict(os.environ, MUJOCO_GL="osmesa", HF_HUB_OFFLINE="1")
    t = time.perf_counter()
    done = subprocess.run(cmd, capture_output=True, text=True, env=env)
    if done.returncode != 0:
        raise RuntimeError(f"lerobot-train failed:\n{done.stderr[-3000:]}")
    return time.perf_counter() - t


def end_to_end(episodes: int, short: int, long_images: int, long_embedded: int) -> dict:
    import json

    from lerobot_tfd.datasets.embed import EmbedConfig, embed_dataset
    from lerobot_tfd.datasets.metaworld_record import RecordConfig, record_metaworld

    work = Path(tempfile.mkdtemp(prefix="tfd_e2e_"))
    images = record_metaworld(
        RecordConfig(
            repo_id="local/e2e", root=str(work / "demos"), n_episodes=episodes, image_size=SIZE, render="fast"
        )
    )
    t = time.perf_counter()
    embedded = embed_dataset(
        EmbedConfig(
            repo_id="local/e2e",
            root=str(images),
            encoder="imagenet-efficientnet-lite0",
            out_root=str(work / "emb"),
            out_repo_id="local/e2e_emb",
            num_workers=0,
        )
    )
    embed_s = time.perf_counter() - t
    record = json.loads((embedded / "meta" / "tfd_embeddings.json").read_text())
    result = {
        "frames": record["source"]["frames"],
        "embed_frames_per_s": record["frames_per_s"],
        "embed_s": embed_s,
    }
    datasets = (
        ("images", "local/e2e", images, long_images),
        ("embedded", "local/e2e_emb", embedded, long_embedded),
    )
    for workers in (4, 0):
        for name, repo_id, root, long in datasets:
            runs = {
                n: _lerobot_train_seconds(repo_id, root, work / f"{name}{workers}_{n}", n, workers)
                for n in (short, long)
            }
            result[(name, workers)] = (long - short) / (runs[long] - runs[short])
    return result


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--repeats", type=int, default=40)
    parser.add_argument("--steps", type=int, default=30)
    parser.add_argument(
        "--root", type=Path, default=None, help="a recorded 224x224 dataset (default: record 2 demos)"
    )
    parser.add_argument("--end_to_end", action=argparse.BooleanOptionalAction, default=True)
    parser.add_argument("--episodes", type=int, default=8, help="end to end: demos recorded at 224 px")
    parser.add_argument("--steps_short", type=int, default=40, help="end to end: past the first epoch")
    parser.add_argument("--steps_long_images", type=int, default=100)
    parser.add_argument("--steps_long_embedded", type=int, default=640)
    parser.add_argument("--only_end_to_end", action="store_true")
    args = parser.parse_args()
    random.seed(0)
    torch.manual_seed(0)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, CPU")

    if args.only_end_to_end:
        return print_end_to_end(args)
    lat = select_action_latency(args.repeats)
    r_enc, r_act = lat["tfd"] / lat["bare"], lat["tfd"] / lat["act"]
    print("select_action, batch 1, one 224x224 camera + 4-d state (median ms):")
    print(
        f"  tfd_bc {lat['tfd']:.2f} | bare ResNet-18 {lat['bare']:.2f} | ACT (n_action_steps=1) "
        f"{lat['act']:.2f} | ACT amortised over its 100-action chunk {lat['act_amortised']:.2f}"
    )
    print(f"  tfd_bc / bare encoder = {r_enc:.3f} (target <= 1.10: {'met' if r_enc <= 1.10 else 'MISSED'})")
    print(f"  tfd_bc / ACT          = {r_act:.3f} (target <= 1.0: {'met' if r_act <= 1.0 else 'MISSED'})")

    tr = training_speed(args.steps, args.root)
    ratio = tr["no_cache"] / tr["cache"]
    print(f"BC training step, batch 32, 224x224 ({tr['frames']} frames, LeRobot's update_policy):")
    print(
        f"  without cache {tr['no_cache']:.1f} ms/step ({1e3 / tr['no_cache']:.1f} steps/s) | with cache "
        f"{tr['cache']:.2f} ms/step ({1e3 / tr['cache']:.0f} steps/s, batch hit rate {tr['hit_rate']:.2f})"
    )
    print(f"  speed-up {ratio:.1f}x (target >= 20x: {'met' if ratio >= 20 else 'MISSED'})")
    print(
        f"  context: DataLoader (num_workers=0) {tr['data_ms']:.1f} ms/batch, paid with or without the cache"
    )
    if args.end_to_end:
        print_end_to_end(args)


def print_end_to_end(args: argparse.Namespace) -> None:
    e2e = end_to_end(args.episodes, args.steps_short, args.steps_long_images, args.steps_long_embedded)
    print(
        f"lerobot-train end to end, batch 32, {SIZE} px, {e2e['frames']} frames, frozen "
        "imagenet-efficientnet-lite0 (steps/s, the difference of two runs past the first epoch):"
    )
    print(
        f"  embedding pass (lerobot-tfd-embed): {e2e['embed_frames_per_s']:.1f} frames/s "
        f"({e2e['embed_s']:.0f} s with the dataset write)"
    )
    for workers in (4, 0):
        img, emb = e2e[("images", workers)], e2e[("embedded", workers)]
        ratio = emb / img
        print(
            f"  --num_workers={workers}: images + cache {img:.2f} steps/s | embedded copy {emb:.1f} steps/s "
            f"| speed-up {ratio:.1f}x (target >= 10x: {'met' if ratio >= 10 else 'MISSED'})"
        )


if __name__ == "__main__":
    main()
