"""Latency of `TFDEncoder` at batch 1 against the bare torchvision / timm module it wraps, in one run.

    .venv/bin/python benchmarks/encoder_latency.py [--backbones r3m-resnet18 mvp-vits16] [--repeats 30]

For each backbone the bare module gets an already normalised tensor at its native size; `TFDEncoder` gets
what LeRobot hands a policy (float [0, 1], CHW) at the same size and does its own checks and normalisation.
Calls interleave in a shuffled order and the ratio is of medians. Target: ratio <= 1.05. A second row feeds
TFDEncoder 480x480 images (LeRobot's MetaWorld camera), which adds the resize the bare module cannot do.
As context, the ImageNet EfficientNet-Lite0 base next to r3m-resnet18, both as `TFDEncoder`s at 112 and 224
pixels, measured in the same run (`--context`).
"""

from __future__ import annotations

import argparse
import random
import statistics
import time
from functools import partial

import timm
import torch
import torchvision
from timm.models.vision_transformer import VisionTransformer
from torch import nn

from lerobot_tfd import TFDEncoder
from lerobot_tfd.encoders import available_backbones, get_backbone_spec

TARGET = 1.05


def bare_module(encoder: TFDEncoder) -> nn.Module:
    """The plain library module with the encoder's weights, called as its users call it."""
    spec = encoder.spec
    if spec.family == "r3m":
        net = getattr(torchvision.models, f"resnet{spec.arch['depth']}")(weights=None)
        net.fc = nn.Identity()
        net.load_state_dict(encoder.backbone.convnet.state_dict())
        return net.eval()
    if spec.family == "mvp":
        vit = VisionTransformer(
            img_size=encoder.image_size,
            patch_size=16,
            mlp_ratio=4,
            qkv_bias=True,
            num_classes=0,
            norm_layer=partial(nn.LayerNorm, eps=1e-6),
            **spec.arch,
        )
        vit.load_state_dict(encoder.backbone.vit.state_dict())
        return vit.eval()  # num_classes=0: forward() is the CLS token after the final norm
    if spec.family == "imagenet":
        net = timm.create_model(spec.arch["variant"], pretrained=False, num_classes=0)
        net.load_state_dict(encoder.backbone.effnet.state_dict())
        return net.eval()  # num_classes=0: forward() is the average-pooled head

    class EgoVLPFrame(nn.Module):  # EgoVLP has no library module: our SpaceTimeTransformer, one frame a call
        def __init__(self, backbone: nn.Module) -> None:
            super().__init__()
            self.backbone = backbone

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            return self.backbone.forward_features(x[:, None])[:, 0]

    return EgoVLPFrame(encoder.backbone).eval()


def timed(fn, x: torch.Tensor) -> float:
    start = time.perf_counter()
    fn(x)
    return time.perf_counter() - start


def measure(name: str, repeats: int, warmup: int) -> dict:
    encoder = TFDEncoder.from_backbone(name).eval()
    bare = bare_module(encoder)
    size = encoder.image_size
    images = torch.rand(1, 3, size, size)  # what LeRobot gives: float [0, 1], CHW
    normalised = encoder.preprocess(images)  # what the bare module needs
    big = torch.rand(1, 3, 480, 480)
    with torch.inference_mode():
        torch.testing.assert_close(encoder(images), bare(normalised), rtol=1e-4, atol=1e-4)
        for _ in range(warmup):
            bare(normalised), encoder(images), encoder(big)
        calls = {"bare": (bare, normalised), "enc": (encoder, images), "big": (encoder, big)}
        times: dict[str, list[float]] = {key: [] for key in calls}
        order = list(calls)
        for _ in range(repeats):
            random.shuffle(order)  # no variant always runs first (or right after another)
            for key in order:
                times[key].append(timed(*calls[key]))
    b, e, g = (statistics.median(times[key]) for key in ("bare", "enc", "big"))
    return {
        "name": name,
        "size": size,
        "bare_ms": b * 1e3,
        "enc_ms": e * 1e3,
        "big_ms": g * 1e3,
        "ratio": e / b,
        "ratio_big": g / b,
    }


def context(repeats: int) -> None:
    """TFDEncoder latency, interleaved: ImageNet EfficientNet-Lite0 (the base), r3m-resnet18 at 112 / 224."""
    names = ("r3m-resnet18", "imagenet-efficientnet-lite0")
    calls = {}
    for name in names:
        for size in (112, 224):
            encoder = TFDEncoder.from_backbone(name, image_size=size).eval()
            calls[(name, size)] = (encoder, torch.rand(1, 3, size, size))
    times: dict[tuple, list[float]] = {key: [] for key in calls}
    order = list(calls)
    with torch.inference_mode():
        for fn, x in calls.values():
            for _ in range(3):
                fn(x)
        for _ in range(repeats):
            random.shuffle(order)
            for key in order:
                times[key].append(timed(*calls[key]))
    print("context: TFDEncoder at batch 1, ms (median of interleaved calls)")
    print(f"{'backbone':<30}{'112 px':>9}{'224 px':>9}")
    for name in names:
        row = [statistics.median(times[(name, size)]) * 1e3 for size in (112, 224)]
        print(f"{name:<30}{row[0]:>9.2f}{row[1]:>9.2f}")


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--backbones", nargs="+", default=available_backbones())
    parser.add_argument("--repeats", type=int, default=0, help="timed calls per variant (0: by model size)")
    parser.add_argument("--threads", type=int, default=torch.get_num_threads())
    parser.add_argument("--context", action=argparse.BooleanOptionalAction, default=True)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    random.seed(0)
    print(f"torch {torch.__version__}, {args.threads} threads, batch 1, median of interleaved calls")
    print(
        f"{'backbone':<30}{'size':>5}{'bare ms':>10}{'TFDEnc ms':>11}{'ratio':>8}  "
        f"{'480px ms':>9}{'ratio':>7}  target"
    )
    rows = []
    for name in args.backbones:
        heavy = (
            get_backbone_spec(name).family in ("mvp", "egovlp") and get_backbone_spec(name).embed_dim >= 768
        )
        repeats = args.repeats or (15 if heavy else 40)
        row = measure(name, repeats, warmup=2 if heavy else 5)
        rows.append(row)
        ok = "ok" if row["ratio"] <= TARGET else "MISSED"
        print(
            f"{row['name']:<30}{row['size']:>5}{row['bare_ms']:>10.2f}{row['enc_ms']:>11.2f}"
            f"{row['ratio']:>8.3f}  {row['big_ms']:>9.2f}{row['ratio_big']:>7.3f}  <= {TARGET} {ok}"
        )
    worst = max(r["ratio"] for r in rows)
    print(
        f"worst ratio at native size: {worst:.3f} (target <= {TARGET}: "
        f"{'met' if worst <= TARGET else 'MISSED'})"
    )
    if args.context:
        context(args.repeats or 30)


if __name__ == "__main__":
    main()
