"""Each backbone keeps its claims: shapes, grid, feature_info, gradients, and the math of its family."""

from __future__ import annotations

import math
from functools import partial

import pytest
import torch
import torch.nn.functional as F
import torchvision
from timm.models.vision_transformer import VisionTransformer
from torch import nn

from lerobot_tfd.encoders import (
    BACKBONES,
    MVPViT,
    R3MResNet,
    SpaceTimeTransformer,
    TFDEncoder,
    available_backbones,
    get_backbone_spec,
)

SMALL = 64  # a size every family takes (multiple of the ViT patch)


def _check_features(encoder: TFDEncoder, size: int, frames: int, batch: int = 2) -> None:
    spec = get_backbone_spec(encoder.backbone_name)
    d = spec.embed_dim
    h, w = encoder.grid_size
    clips = torch.randint(0, 256, (batch, frames, 3, size, size), dtype=torch.uint8)
    with torch.no_grad():
        feats = encoder.encode_clips(clips)
        emb = encoder(clips[:, 0])
        glob, dense = encoder.encode_frames(clips[:, 0])
    assert encoder.embed_dim == d
    assert feats.frame_global.shape == (batch, frames, d)
    assert feats.dense.shape == (batch, frames, h * w, d)
    assert feats.clip_global.shape == (batch, d)
    assert feats.grid == (h, w)
    assert emb.shape == (batch, d) and glob.shape == (batch, d) and dense.shape == (batch, h * w, d)
    assert torch.isfinite(feats.dense).all() and torch.isfinite(emb).all()
    info = encoder.backbone.feature_info
    assert info[0]["num_chs"] == d and encoder.backbone.num_features == d
    assert encoder.image_size // info[0]["reduction"] in (h, h - 1)  # ResNet rounds its halvings up


@pytest.mark.parametrize("name", available_backbones())
def test_shapes_at_small_size(name):
    _check_features(TFDEncoder.from_backbone(name, image_size=SMALL, num_frames=4), SMALL, frames=3)


@pytest.mark.parametrize("name", available_backbones())
def test_shapes_at_standard_size(name):
    spec = get_backbone_spec(name)
    encoder = TFDEncoder.from_backbone(name, num_frames=2)
    assert encoder.image_size == spec.input_size
    # R3M and EfficientNet-Lite: a side / 32 map rounded up (7, 8, 9 at 224, 240, 260); ViTs: side / 16
    reduction = encoder.backbone.feature_info[0]["reduction"]
    assert encoder.grid_size == (math.ceil(spec.input_size / reduction),) * 2
    # one clip: the batch axis is checked at the small size; at 224-256 px a ViT-L pass costs seconds here
    _check_features(encoder, spec.input_size, frames=2, batch=1)


def test_names_and_widths_are_the_papers():
    assert available_backbones() == [
        "r3m-resnet18",
        "r3m-resnet34",
        "r3m-resnet50",
        "mvp-vits16",
        "mvp-vitb16",
        "mvp-vitl16",
        "egovlp-timesformer",
        "imagenet-efficientnet-lite0",
        "imagenet-efficientnet-lite1",
        "imagenet-efficientnet-lite2",
    ]
    assert {n: s.embed_dim for n, s in BACKBONES.items()} == {
        "r3m-resnet18": 512,
        "r3m-resnet34": 512,
        "r3m-resnet50": 2048,
        "mvp-vits16": 384,
        "mvp-vitb16": 768,
        "mvp-vitl16": 1024,
        "egovlp-timesformer": 768,
        "imagenet-efficientnet-lite0": 1280,
        "imagenet-efficientnet-lite1": 1280,
        "imagenet-efficientnet-lite2": 1280,
    }
    vits = MVPViT(**BACKBONES["mvp-vits16"].arch)
    assert vits.vit.blocks[0].attn.num_heads == 12  # MVP's ViT-S: 12 heads of 32, not timm's 6 of 64
    assert BACKBONES["mvp-vitl16"].input_size == 256


@pytest.mark.parametrize("name", available_backbones())
def test_gradients_reach_every_backbone_parameter(name):
    encoder = TFDEncoder.from_backbone(name, image_size=SMALL, num_frames=2).train()
    if encoder.is_video:
        # EgoVLP's zero-initialised time attention (qkv = 0) gives its projection and norm3 exactly zero
        # gradient at step 0; move off that point, as any imported or once-updated model is.
        with torch.no_grad():
            for block in encoder.backbone.blocks:
                for param in block.timeattn.parameters():
                    param.normal_(0, 0.02)
    feats = encoder.encode_clips(torch.rand(2, 2, 3, SMALL, SMALL))
    loss = (
        feats.frame_global.square().mean() + feats.dense.square().mean() + feats.clip_global.square().mean()
    )
    loss.backward()
    params = dict(encoder.backbone.named_parameters())
    assert params, "the backbone has parameters"
    no_grad = [n for n, p in params.items() if p.grad is None or not torch.any(p.grad != 0)]
    assert no_grad == []


def test_resnet_matches_torchvision_exactly():
    backbone = R3MResNet(depth=34).eval()
    reference = torchvision.models.resnet34(weights=None).eval()
    reference.fc = nn.Identity()
    reference.load_state_dict(backbone.convnet.state_dict())
    x = torch.randn(2, 3, 224, 224)
    with torch.no_grad():
        glob, dense = backbone.encode_frames(x)
        fmap = backbone.forward_features(x)
        assert torch.equal(glob, reference(x))
    assert fmap.shape == (2, 512, 7, 7)  # the layer4 map: 7x7 at 224
    assert torch.equal(dense, fmap.flatten(2).transpose(1, 2))


def test_vit_matches_timm_exactly():
    backbone = MVPViT(embed_dim=384, depth=12, num_heads=12).eval()
    reference = VisionTransformer(
        patch_size=16,
        embed_dim=384,
        depth=12,
        num_heads=12,
        mlp_ratio=4,
        qkv_bias=True,
        norm_layer=partial(nn.LayerNorm, eps=1e-6),
        num_classes=0,
    ).eval()
    reference.load_state_dict(backbone.vit.state_dict())
    x = torch.randn(2, 3, 224, 224)
    with torch.no_grad():
        glob, dense = backbone.encode_frames(x)
        tokens = reference.forward_features(x)
    assert torch.equal(glob, tokens[:, 0])  # CLS after the final norm
    assert torch.equal(dense, tokens[:, 1:])


# ------------------------------------------------------------------------------------------------ TimeSformer
def _naive_spacetime(model: SpaceTimeTransformer, x: torch.Tensor) -> torch.Tensor:
    """Frozen-in-Time, written token by token from the paper's description (no rearranges, no SDPA)."""
    b, t = x.shape[:2]
    out = []
    for i in range(b):
        patches = model.patch_embed.proj(x[i])  # (T, D, h, w)
        patches = patches.flatten(2).transpose(1, 2)  # (T, P, D)
        p = patches.shape[1]
        toks = [model.cls_token[0, 0] + model.pos_embed[0, 0]]
        for f in range(t):
            for j in range(p):
                toks.append(patches[f, j] + model.pos_embed[0, 1 + j] + model.temporal_embed[0, f])
        z = torch.stack(toks)  # (1 + T*P, D)
        time_groups = [[1 + f * p + j for f in range(t)] for j in range(p)]
        space_groups = [[1 + f * p + j for j in range(p)] for f in range(t)]
        for block in model.blocks:
            zt = z + _naive_attention(block.timeattn, block.norm3(z), time_groups)
            zs = z + _naive_attention(block.attn, block.norm1(zt), space_groups)
            z = zs + block.mlp(block.norm2(zs))
        out.append(model.norm(z))
    return torch.stack(out)


def _naive_attention(module, z, groups):
    n, d = z.shape
    heads = module.num_heads
    q, k, v = F.linear(z, module.qkv.weight, module.qkv.bias).chunk(3, dim=-1)
    q, k, v = (a.view(n, heads, d // heads) for a in (q, k, v))
    out = torch.zeros(n, heads, d // heads)

    def attend(queries, keys):
        for h in range(heads):
            w = (q[queries, h] @ k[keys, h].T / math.sqrt(d // heads)).softmax(-1)
            out[queries, h] = w @ v[keys, h]

    attend([0], list(range(n)))  # the CLS token sees every token
    for g in groups:
        attend(g, [0] + g)  # a patch sees the CLS token and its group
    return F.linear(out.reshape(n, d), module.proj.weight, module.proj.bias)


def test_spacetime_attention_matches_a_token_by_token_reference():
    model = SpaceTimeTransformer(embed_dim=32, depth=2, num_heads=4, img_size=48, num_frames=4).eval()
    with torch.no_grad():
        for param in model.parameters():  # time attention starts at zero; make every path count
            param.normal_(0, 0.2)
    x = torch.randn(2, 3, 3, 48, 48)
    with torch.no_grad():
        ours = model.forward_features(x)
        ref = _naive_spacetime(model, x)
    torch.testing.assert_close(ours, ref, rtol=1e-4, atol=1e-4)  # SDPA vs. explicit softmax: rounding only


def test_spacetime_modes():
    model = SpaceTimeTransformer(embed_dim=32, depth=2, num_heads=4, img_size=32, num_frames=4).eval()
    with torch.no_grad():
        for param in model.parameters():
            param.normal_(0, 0.2)
    clip = torch.randn(1, 3, 3, 32, 32)
    with torch.no_grad():
        joint = model.encode_clips(clip, mode="joint")
        frames = model.encode_clips(clip, mode="frames")
        single = model.forward_features(clip[:, :1])
        cls, _ = model.encode_frames(clip[:, 0])
    torch.testing.assert_close(frames.frame_global[:, 0], cls)  # per-frame CLS = one-frame clip
    torch.testing.assert_close(cls, single[:, 0])
    torch.testing.assert_close(joint.frame_global, joint.dense.mean(2))
    assert not torch.allclose(joint.clip_global, frames.clip_global)  # joint attention mixes the frames
    with pytest.raises(ValueError, match="at most 4"):
        model.forward_features(torch.randn(1, 5, 3, 32, 32))
    with pytest.raises(ValueError, match="'joint' or 'frames'"):
        model.encode_clips(clip, mode="both")


def test_untrained_timesformer_starts_as_a_per_frame_vit():
    """With EgoVLP's zero-initialised time attention, frames do not see each other before training."""
    model = SpaceTimeTransformer(embed_dim=32, depth=2, num_heads=4, img_size=32, num_frames=4).eval()
    clip = torch.randn(1, 3, 3, 32, 32)
    with torch.no_grad():
        joint = model.encode_clips(clip, mode="joint").dense
        changed = clip.clone()
        changed[:, 2] = torch.randn(3, 32, 32)
        joint_changed = model.encode_clips(changed, mode="joint").dense
    # The CLS token couples the frames through space attention, so only frame 2's own tokens may change a lot;
    # frame 0's tokens move only through the CLS key/value they all share.
    assert (joint[:, 2] - joint_changed[:, 2]).abs().mean() > 10 * (
        joint[:, 0] - joint_changed[:, 0]
    ).abs().mean()
