"""Speed of `tfd_act` and `tfd_diffusion` against stock ACT and Diffusion, in one run on this machine.

    .venv/bin/python benchmarks/host_policy_speed.py [--repeats 10] [--steps 6] [--size 224] [--batch 8]

The same backbone size on both sides: stock with a torchvision ResNet-18 (random weights: speed does not
depend on them), the TFD host with `r3m-resnet18` (the same network inside a TFDEncoder, which normalises the
images itself). One 224x224 camera + 4-d state, batch 8:

1. training steps/s: forward + backward + AdamW step on the policy's `get_optim_params` (the parameter groups
   LeRobot's optimiser gets), the median over `--steps` timed steps after 2 warm-up ones. Target: the TFD
   host's time per step <= 1.10x stock's. Also a frozen `tfd_act` (`freeze_encoder=true`) against a
   trainable one.
2. `select_action` latency at batch 1: ACT with `n_action_steps=1` (every call runs the network); Diffusion
   with its queues emptied before each call (every call runs the DDIM sampling, 10 steps). Median of
   `--repeats` calls.

Ratios are of medians in this one process; the machine's load varies by the hour (compare within a run).
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from collections.abc import Callable

import torch

STATE, ACTION = 4, 4


def _median_ms(fn: Callable[[], object], repeats: int, warmup: int = 2) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times) * 1e3


def _features(size: int) -> tuple[dict, dict]:
    from lerobot.configs import FeatureType, PolicyFeature

    inputs = {
        "observation.image": PolicyFeature(FeatureType.VISUAL, (3, size, size)),
        "observation.state": PolicyFeature(FeatureType.STATE, (STATE,)),
    }
    return inputs, {"action": PolicyFeature(FeatureType.ACTION, (ACTION,))}


def _policies(size: int) -> dict[str, torch.nn.Module]:
    from lerobot.policies.act.configuration_act import ACTConfig
    from lerobot.policies.act.modeling_act import ACTPolicy
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy

    from lerobot_tfd.policies import TFDACTConfig, TFDACTPolicy, TFDDiffusionConfig, TFDDiffusionPolicy

    inputs, outputs = _features(size)
    act = dict(input_features=inputs, output_features=outputs, n_action_steps=1)
    diff = dict(
        input_features=inputs,
        output_features=outputs,
        crop_shape=None,
        noise_scheduler_type="DDIM",
        num_inference_steps=10,
    )
    tfd = dict(encoder="r3m-resnet18", encoder_weights="random", encoder_image_size=size)
    torch.manual_seed(0)
    return {
        "act": ACTPolicy(ACTConfig(pretrained_backbone_weights=None, **act)),
        "tfd_act": TFDACTPolicy(TFDACTConfig(**act, **tfd)),
        "tfd_act_frozen": TFDACTPolicy(TFDACTConfig(freeze_encoder=True, **act, **tfd)),
        "diffusion": DiffusionPolicy(DiffusionConfig(pretrained_backbone_weights=None, **diff)),
        "tfd_diffusion": TFDDiffusionPolicy(TFDDiffusionConfig(**diff, **tfd)),
    }


def _batch(name: str, policy: torch.nn.Module, size: int, n: int) -> dict[str, torch.Tensor]:
    """A training batch of `n` for `policy`; stock policies get ImageNet-normalised images (MEAN_STD), the
    TFD hosts images in [0, 1] -- what each gets from its preprocessor."""
    g = torch.Generator().manual_seed(0)
    cfg = policy.config
    obs = 1 if "act" in name else cfg.n_obs_steps
    horizon = cfg.chunk_size if "act" in name else cfg.horizon
    image = torch.rand(n, obs, 3, size, size, generator=g)
    state = torch.randn(n, obs, STATE, generator=g)
    if "act" in name:
        image, state = image[:, 0], state[:, 0]
    return {
        "observation.image": image,
        "observation.state": state,
        "action": torch.randn(n, horizon, ACTION, generator=g),
        "action_is_pad": torch.zeros(n, horizon, dtype=torch.bool),
    }


def train_step_ms(name: str, policy: torch.nn.Module, size: int, batch_size: int, steps: int) -> float:
    policy.train()
    opt = torch.optim.AdamW(policy.get_optim_params(), lr=1e-5)
    batch = _batch(name, policy, size, batch_size)

    def step() -> None:
        loss, _ = policy.forward(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()

    return _median_ms(step, steps)


def select_ms(name: str, policy: torch.nn.Module, size: int, repeats: int) -> float:
    policy.eval()
    batch = _batch(name, policy, size, 1)
    obs = {"observation.image": batch["observation.image"], "observation.state": batch["observation.state"]}
    if "diffusion" in name:
        obs = {k: v[:, -1] for k, v in obs.items()}

    def call() -> None:
        policy.reset()  # every call predicts (ACT: n_action_steps=1; Diffusion: empty queues)
        policy.select_action(dict(obs))

    return _median_ms(call, repeats)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--steps", type=int, default=6)
    parser.add_argument("--size", type=int, default=224)
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--json", default=None, help="also write the numbers here")
    args = parser.parse_args()
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads")
    policies = _policies(args.size)
    train = {n: train_step_ms(n, p, args.size, args.batch, args.steps) for n, p in policies.items()}
    select = {n: select_ms(n, p, args.size, args.repeats) for n, p in policies.items()}
    for name in policies:
        print(f"{name:16s} train step {train[name]:8.1f} ms   select_action {select[name]:8.1f} ms")
    ratios = {
        "tfd_act/act train": train["tfd_act"] / train["act"],
        "tfd_act/act select": select["tfd_act"] / select["act"],
        "tfd_diffusion/diffusion train": train["tfd_diffusion"] / train["diffusion"],
        "tfd_diffusion/diffusion select": select["tfd_diffusion"] / select["diffusion"],
        "tfd_act frozen/trainable train": train["tfd_act_frozen"] / train["tfd_act"],
    }
    for what, ratio in ratios.items():
        print(f"{what:32s} {ratio:.3f}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(
                {"train_ms": train, "select_ms": select, "ratios": ratios, "args": vars(args)}, f, indent=2
            )


if __name__ == "__main__":
    main()
