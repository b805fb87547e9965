"""Each backbone family carries its own knowledge; the registry, the checkpoint import and the CAM only ask
it."""

from __future__ import annotations

import importlib
import inspect
import pkgutil
import re

import pytest
import torch
from torch import Tensor, nn

import lerobot_tfd.encoders
from lerobot_tfd.encoders import (
    BACKBONES,
    FAMILIES,
    Backbone,
    BackboneSpec,
    CheckpointLayout,
    MVPViT,
    R3MResNet,
    SpaceTimeTransformer,
    TFDEncoder,
    build_backbone,
    get_family,
    registry,
)
from lerobot_tfd.encoders.checkpoints import describe_checkpoint


class _Toy(Backbone):
    """A made-up family, defined in one place, to show what plugging one in takes."""

    family = "toy"
    variants = (BackboneSpec("toy-tiny", family, {"width": 4}, 4),)
    kind = "a toy"
    card_description = "A toy backbone"
    checkpoint_layout = CheckpointLayout(target_prefix="net.", markers=("toy_stem.weight",))
    cam_layer_name = "net"
    feature_module = "net"
    stride = 8  # grid_size and feature_info follow
    dense_is_conv_map = True

    def __init__(self, width: int = 4) -> None:
        super().__init__()
        self.embed_dim = width
        self.net = nn.Conv2d(3, width, 8, stride=8)

    @classmethod
    def build(cls, spec: BackboneSpec, image_size: int, num_frames: int) -> _Toy:
        return cls(**spec.arch)

    def encode_frames(self, x: Tensor) -> tuple[Tensor, Tensor]:
        fmap = self.net(x)
        return fmap.mean(dim=(2, 3)), fmap.flatten(2).transpose(1, 2)

    def cam_layer(self, grid: tuple[int, int]):
        return self.net, None, self.cam_layer_name


def _families_defined_in_the_package() -> list[type[Backbone]]:
    """Every `Backbone` subclass that a module of `lerobot_tfd.encoders` defines."""
    found = []
    for info in pkgutil.iter_modules(lerobot_tfd.encoders.__path__, "lerobot_tfd.encoders."):
        module = importlib.import_module(info.name)
        found += [
            obj
            for _, obj in inspect.getmembers(module, inspect.isclass)
            if issubclass(obj, Backbone) and obj is not Backbone and obj.__module__ == module.__name__
        ]
    return found


def test_the_registry_is_built_from_the_families():
    defined = _families_defined_in_the_package()
    assert len(defined) >= 4 and sorted(FAMILIES, key=str) == sorted(defined, key=str)  # none left out
    assert list(BACKBONES) == [spec.name for family in FAMILIES for spec in family.variants]
    for family in FAMILIES:
        assert get_family(family.family) is family
        assert family.kind and family.card_description and family.cam_layer_name
        assert all(spec.family == family.family for spec in family.variants)
    names = ", ".join(f.family for f in FAMILIES)
    with pytest.raises(
        ValueError, match=rf"Unknown backbone family 'vgg'; expected one of: {re.escape(names)}$"
    ):
        get_family("vgg")


def test_a_new_family_is_one_class():
    by_family, backbones = registry._index((*FAMILIES, _Toy))
    assert by_family["toy"] is _Toy and backbones["toy-tiny"].family == "toy"
    toy = _Toy.build(backbones["toy-tiny"], 32, 1)
    feats = toy.encode_clips(torch.rand(2, 3, 3, 32, 32))  # the base class encodes frames one by one
    assert feats.dense.shape == (2, 3, 16, 4) and feats.clip_global.shape == (2, 4)
    assert toy.cam_layer(toy.grid_size(32)) == (toy.net, None, "net")
    t = torch.zeros(1)
    assert describe_checkpoint({"toy_stem.weight": t}, (*FAMILIES, _Toy)) == "toy"
    with pytest.raises(ValueError, match="taken"):
        registry._index((R3MResNet, R3MResNet))
    with pytest.raises(ValueError, match="taken"):
        registry._index((R3MResNet, type("Again", (_Toy,), {"family": "r3m"})))


def test_build_follows_the_spec():
    resnet = build_backbone(BACKBONES["r3m-resnet18"], 64, 2)
    assert isinstance(resnet, R3MResNet) and resnet.depth == 18
    vit = build_backbone(BACKBONES["mvp-vits16"], 32, 2)
    assert isinstance(vit, MVPViT) and vit.img_size == 32 and vit.embed_dim == 384
    assert TFDEncoder("r3m-resnet18", image_size=32).dense_is_conv_map
    assert not TFDEncoder("mvp-vits16", image_size=32).dense_is_conv_map


def test_image_size_rules_are_the_families():
    R3MResNet.check_image_size(33, "r3m-resnet18")  # a ResNet takes any side >= 32
    with pytest.raises(ValueError, match=r"`image_size` must be at least 32, got 31"):
        R3MResNet.check_image_size(31, "r3m-resnet18")
    with pytest.raises(ValueError, match=r"`image_size` must be at least 32, got 16"):
        MVPViT.check_image_size(16, "mvp-vits16")
    with pytest.raises(ValueError, match=r"multiple of the patch size 16 for 'egovlp-timesformer', got 40"):
        SpaceTimeTransformer.check_image_size(40, "egovlp-timesformer")
    with pytest.raises(ValueError, match=r"`image_size` must be at least 32, got 16"):
        TFDEncoder("r3m-resnet18", image_size=16)


def _sides(family: type[Backbone]) -> tuple[int, ...]:
    """Input sides a family takes, odd ones included where it allows them."""
    p = family.patch_size
    return (2 * p, 3 * p) if p else (family.min_image_size + 1, 70)


@pytest.mark.parametrize("family", FAMILIES, ids=[f.family for f in FAMILIES])
def test_the_declared_geometry_is_what_the_network_computes(family):
    """The base class derives `grid_size` and `feature_info` from `patch_size` / `stride` and
    `feature_module`; the real network agrees: the module named makes the dense features, of that width and
    grid."""
    spec = family.variants[0]
    for side in _sides(family):
        family.check_image_size(side, spec.name)
        backbone = family.build(spec, side, 1).eval()
        (info,) = backbone.feature_info
        assert info["reduction"] == (family.patch_size or family.stride)
        made = []
        module = backbone.get_submodule(info["module"])
        hook = module.register_forward_hook(lambda _module, _input, output, made=made: made.append(output))
        with torch.no_grad():
            _, dense = backbone.encode_frames(torch.rand(1, 3, side, side))
        hook.remove()
        (out,) = made
        h, w = backbone.grid_size(side)
        assert dense.shape == (1, h * w, info["num_chs"]) and info["num_chs"] == backbone.embed_dim, side
        if family.dense_is_conv_map:  # the cells of a conv map: ceil(side / stride) a side
            assert out.shape == (1, info["num_chs"], h, w) and h == w == -(-side // family.stride), side
        else:  # tokens: a prefix (CLS) and one per patch
            assert out.shape[0] == 1 and out.shape[2] == info["num_chs"], side
            assert out.shape[1] > h * w == (side // family.patch_size) ** 2, side


def test_a_token_family_refuses_a_side_that_is_not_a_multiple_of_its_patch():
    token_families = [f for f in FAMILIES if f.patch_size]
    assert token_families
    for family in token_families:
        side = 2 * family.patch_size + 1
        with pytest.raises(
            ValueError, match=rf"multiple of the patch size {family.patch_size} for '{family.__name__}'"
        ):
            family.build(family.variants[0], side, 1)  # the module itself, not only TFDEncoder, checks


def test_a_family_that_declares_no_reduction_says_what_to_declare():
    class Bare(Backbone):
        embed_dim = 4

    with pytest.raises(NotImplementedError, match=r"Bare declares neither `patch_size` nor `stride`"):
        Bare().grid_size(64)


@pytest.mark.parametrize("order", ["registry", "reversed"])
def test_checkpoint_detection_does_not_depend_on_the_order(order):
    families = FAMILIES if order == "registry" else FAMILIES[::-1]
    t = torch.zeros(1)
    resnet = {"conv1.weight": t, "layer1.0.conv1.weight": t, "fc.weight": t}
    vit = {"cls_token": t, "pos_embed": t, "blocks.0.attn.qkv.weight": t}
    video = vit | {"temporal_embed": t, "blocks.0.timeattn.qkv.weight": t}  # also a ViT's keys
    assert describe_checkpoint({"r3m": {"module.convnet.conv1.weight": t}}, families) == "r3m"
    assert describe_checkpoint(resnet, families) == "r3m"
    assert describe_checkpoint({"model": vit, "epoch": 3}, families) == "mvp"
    ego = {"state_dict": {f"module.video_model.{k}": v for k, v in video.items()}}
    assert describe_checkpoint(ego, families) == "egovlp"
    assert describe_checkpoint(video, families) == "egovlp"
    assert describe_checkpoint({"weights": t}, families) is None
    assert describe_checkpoint(resnet | vit, families) is None  # as much evidence for two families: no guess


def test_cam_layers_are_the_families():
    resnet = R3MResNet(depth=18)
    assert resnet.cam_layer(resnet.grid_size(64)) == (resnet.convnet.layer4[-1], None, "convnet.layer4[-1]")
    tsf = SpaceTimeTransformer(embed_dim=32, depth=1, num_heads=2, img_size=32, num_frames=1)
    layer, reshape, name = tsf.cam_layer(tsf.grid_size(32))
    assert layer is tsf.blocks[-1].norm1 and name == "blocks[-1].norm1"
    assert reshape(torch.randn(2, 1 + 4, 32)).shape == (2, 32, 2, 2)
    with pytest.raises(ValueError, match=r"patch tokens, expected 2x2"):
        reshape(torch.randn(2, 1 + 9, 32))

    class Flat(Backbone):
        embed_dim = 4

    with pytest.raises(ValueError, match=r"Flat has no spatial map for Grad-CAM"):
        Flat().cam_layer((1, 1))
