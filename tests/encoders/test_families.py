"""Each backbone family carries its own knowledge; the registry, the checkpoint import and the CAM only ask it."""

from __future__ import annotations

import pytest
import torch
from torch import Tensor, nn

from lerobot_tfd.encoders import (
    BACKBONES,
    FAMILIES,
    Backbone,
    BackboneSpec,
    CheckpointLayout,
    EfficientNetLite,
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
    dense_is_conv_map = True

    def __init__(self, width: int = 4) -> None:
        super().__init__()
        self.embed_dim = width
        self.net = nn.Conv2d(3, width, 8, stride=8)

    @classmethod
    def build(cls, spec: BackboneSpec, image_size: int, num_frames: int) -> _Toy:
        return cls(**spec.arch)

    def grid_size(self, image_size: int) -> tuple[int, int]:
        return image_size // 8, image_size // 8

    def encode_frames(self, x: Tensor) -> tuple[Tensor, Tensor]:
        fmap = self.net(x)
        return fmap.mean(dim=(2, 3)), fmap.flatten(2).transpose(1, 2)

    def cam_layer(self, grid: tuple[int, int]):
        return self.net, None, self.cam_layer_name


def test_the_registry_is_built_from_the_families():
    assert [f.family for f in FAMILIES] == ["r3m", "mvp", "egovlp", "imagenet"]
    assert list(BACKBONES) == [spec.name for family in FAMILIES for spec in family.variants]
    for family in FAMILIES:
        assert get_family(family.family) is family
        assert family.kind and family.card_description and family.cam_layer_name
        assert all(spec.family == family.family for spec in family.variants)
    assert [f for f in FAMILIES if f.dense_is_conv_map] == [R3MResNet, EfficientNetLite]
    with pytest.raises(
        ValueError, match=r"Unknown backbone family 'vgg'; expected one of: r3m, mvp, egovlp, imagenet"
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
