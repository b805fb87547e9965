"""Speed of the `tfd_bc` policy, in one run on this machine.

    .venv/bin/python benchmarks/policy_speed.py [--repeats 40] [--steps 30]

1. `select_action` latency at batch 1 (r3m-resnet18, one 224x224 camera + 4-d state), against
   * the bare encoder: torchvision ResNet-18 forward on the same (normalised) image -- target ratio <= 1.10;
   * LeRobot's ACT `select_action` on the same input -- target ratio <= 1.0. ACT is configured with
     `n_action_steps=1` so that every call runs its network (with its default 100-step chunk it would run
     the network once per 100 calls; that amortised figure is printed as context).
2. BC training steps/s at batch 32 with the embedding cache vs. without (target >= 20x): LeRobot's own
   `update_policy` (forward, backward, clip, Adam step) on batches of a recorded 224x224 MetaWorld dataset,
   pre-loaded so the ratio is of the training step; the cache is warmed by one pass over the dataset first.
   The DataLoader's time per batch (image decoding in LeRobotDataset) is printed as context: it is paid
   with or without the cache.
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
    tfd = TFDBCPolicy(TFDBCConfig(device="cpu", input_features=inputs, output_features=outputs)).eval()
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
        cfg = TFDBCConfig(device="cpu", embedding_cache=use_cache, push_to_hub=False)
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


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--repeats", type=int, default=40)
    parser.add_argument("--steps", type=int, default=30)
    parser.add_argument(
        "--root", type=Path, default=None, help="a recorded 224x224 dataset (default: record 2 demos)"
    )
    args = parser.parse_args()
    random.seed(0)
    torch.manual_seed(0)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, CPU")

    lat = select_action_latency(args.repeats)
    r_enc, r_act = lat["tfd"] / lat["bare"], lat["tfd"] / lat["act"]
    print("select_action, batch 1, one 224x224 camera + 4-d state (median ms):")
    print(
        f"  tfd_bc {lat['tfd']:.2f} | bare ResNet-18 {lat['bare']:.2f} | ACT (n_action_steps=1) {lat['act']:.2f}"
        f" | ACT amortised over its 100-action chunk {lat['act_amortised']:.2f}"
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


if __name__ == "__main__":
    main()
