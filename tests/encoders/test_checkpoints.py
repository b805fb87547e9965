"""Original checkpoints, written here in their published layouts, import strictly and give the original
outputs."""

from __future__ import annotations

import os
from functools import partial
from pathlib import Path

import pytest
import torch
import torchvision
from safetensors.torch import save_file
from timm.models.vision_transformer import VisionTransformer
from torch import nn
from torchvision import transforms

from lerobot_tfd.encoders import CheckpointError, SpaceTimeTransformer, TFDEncoder
from lerobot_tfd.encoders import base as encoders_base
from lerobot_tfd.encoders import checkpoints as encoders_checkpoints

IN_MEAN, IN_STD = [0.485, 0.456, 0.406], [0.229, 0.224, 0.225]
# The encoder folds /255 and ImageNet normalisation into one multiply-add, which rounds differently from
# torchvision's two-step Normalize by ~1e-7 per pixel; through a random network that stays below 1e-4.
PIPELINE_TOL = {"rtol": 1e-4, "atol": 1e-4}


def test_checkpoint_error_is_one_class_under_its_three_names():
    assert CheckpointError is encoders_base.CheckpointError is encoders_checkpoints.CheckpointError
    assert issubclass(CheckpointError, ValueError)


def _torchvision_resnet(depth: int) -> nn.Module:
    net = getattr(torchvision.models, f"resnet{depth}")(weights=None).eval()
    net.fc = nn.Identity()
    with torch.no_grad():  # non-trivial BatchNorm statistics, so a wrong buffer mapping would show
        for name, buf in net.named_buffers():
            if name.endswith("running_mean"):
                buf.normal_(0, 0.1)
            elif name.endswith("running_var"):
                buf.uniform_(0.5, 1.5)
    return net


def _write_r3m(path: Path, net: nn.Module) -> Path:
    """R3M's model.pt: {'r3m': DataParallel state dict with module.convnet.* and the language head}."""
    sd = {f"module.convnet.{k}": v for k, v in net.state_dict().items()}
    sd["module.lang_enc.model.embeddings.word_embeddings.weight"] = torch.randn(10, 4)
    sd["module.lang_rew.pred.0.weight"] = torch.randn(4, 4)
    torch.save({"r3m": sd, "global_step": 5}, path)
    return path


def _mvp_vit(embed_dim: int = 384, depth: int = 12, heads: int = 12, img: int = 224) -> VisionTransformer:
    return VisionTransformer(
        img_size=img,
        patch_size=16,
        embed_dim=embed_dim,
        depth=depth,
        num_heads=heads,
        mlp_ratio=4,
        qkv_bias=True,
        norm_layer=partial(nn.LayerNorm, eps=1e-6),
        num_classes=0,
    ).eval()


def _write_mvp(path: Path, vit: nn.Module, nested: bool = True) -> Path:
    """MVP's MAE file: {'model': timm ViT keys + MAE decoder keys}."""
    sd = dict(vit.state_dict())
    sd["mask_token"] = torch.zeros(1, 1, 512)
    sd["decoder_embed.weight"] = torch.randn(512, 384)
    sd["decoder_blocks.0.attn.qkv.weight"] = torch.randn(1536, 512)
    sd["decoder_pred.weight"] = torch.randn(768, 512)
    torch.save({"model": sd, "epoch": 400} if nested else sd, path)
    return path


def _images(n: int = 2, h: int = 224, w: int = 224) -> torch.Tensor:
    return torch.randint(0, 256, (n, 3, h, w), dtype=torch.uint8)


# ------------------------------------------------------------------------------------------------- R3M
def test_r3m_import_is_strict_and_exact(tmp_path):
    net = _torchvision_resnet(18)
    path = _write_r3m(tmp_path / "model.pt", net)
    encoder = TFDEncoder.from_backbone("r3m-resnet18", weights=path).eval()
    report = encoder.import_report
    assert report.loaded == len(net.state_dict()) and report.missing == [] and report.unexpected == []
    assert sorted(report.dropped) == [
        "module.lang_enc.model.embeddings.word_embeddings.weight",
        "module.lang_rew.pred.0.weight",
    ]
    assert encoder.source_checkpoint == str(path)
    for key, value in net.state_dict().items():
        assert torch.equal(encoder.backbone.convnet.state_dict()[key], value), key

    x = torch.randn(2, 3, 224, 224)
    with torch.no_grad():
        assert torch.equal(encoder.backbone(x), net(x))  # same normalised input: bitwise the same


def test_r3m_convention_0_255_with_normalisation_inside(tmp_path):
    """R3M's forward takes [0, 255] floats, resizes non-224 inputs (256, crop 224) and normalises inside."""
    net = _torchvision_resnet(18)
    encoder = TFDEncoder.from_backbone("r3m-resnet18", weights=_write_r3m(tmp_path / "m.pt", net)).eval()
    r3m_preprocess = transforms.Compose(
        [transforms.Resize(256), transforms.CenterCrop(224), transforms.Normalize(IN_MEAN, IN_STD)]
    )
    for h, w in [(224, 224), (300, 400)]:
        u8 = _images(2, h, w)
        obs = u8.float()  # R3M's input: [0, 255]
        with torch.no_grad():
            x = obs / 255.0
            x = r3m_preprocess(x) if (h, w) != (224, 224) else transforms.Normalize(IN_MEAN, IN_STD)(x)
            expected = net(x)
            torch.testing.assert_close(encoder(u8), expected, **PIPELINE_TOL)
            torch.testing.assert_close(encoder(u8.float() / 255.0), expected, **PIPELINE_TOL)
            torch.testing.assert_close(encoder(u8.permute(0, 2, 3, 1)), expected, **PIPELINE_TOL)  # HWC
            torch.testing.assert_close(encoder.backbone.forward_r3m(obs), expected, rtol=0, atol=0)


def test_r3m_accepts_the_tfd_authors_layout_and_plain_torchvision(tmp_path):
    net = _torchvision_resnet(50)
    flat = {f"module.video_model.{k}": v for k, v in net.state_dict().items()}
    flat |= {
        "module.decoder.layers.0.linear1.weight": torch.randn(4, 4),
        "module.vid_proj.weight": torch.randn(2, 4),
        "module.resnet_proj.weight": torch.randn(4, 4),
        "module.encoder.layers.0.norm1.weight": torch.ones(4),
        "module.norm.weight": torch.ones(4),
    }
    torch.save(flat, tmp_path / "r3m88.pth")
    encoder = TFDEncoder.from_backbone("r3m-resnet50", weights=tmp_path / "r3m88.pth")
    assert len(encoder.import_report.dropped) == 5
    x = torch.randn(1, 3, 224, 224)
    with torch.no_grad():
        assert torch.equal(encoder.eval().backbone(x), net(x))

    plain = dict(net.state_dict()) | {"fc.weight": torch.randn(1000, 2048), "fc.bias": torch.randn(1000)}
    torch.save(plain, tmp_path / "resnet50-imagenet.pth")
    encoder = TFDEncoder.from_backbone("r3m-resnet50", weights=tmp_path / "resnet50-imagenet.pth")
    assert encoder.import_report.dropped == ["fc.weight", "fc.bias"]


def test_r3m_wrong_depth_names_the_right_backbone(tmp_path):
    path = _write_r3m(tmp_path / "r3m_50.pt", _torchvision_resnet(50))
    with pytest.raises(CheckpointError, match=r"ResNet-50.*r3m-resnet50") as err:
        TFDEncoder.from_backbone("r3m-resnet18", weights=path)
    assert str(path) in str(err.value)


def test_strictness(tmp_path):
    net = _torchvision_resnet(18)
    sd = {f"module.convnet.{k}": v for k, v in net.state_dict().items() if not k.startswith("layer4.1.conv2")}
    sd["module.convnet.extra.weight"] = torch.zeros(3)
    torch.save({"r3m": sd}, tmp_path / "partial.pt")
    with pytest.raises(
        CheckpointError, match=r"1 missing \['convnet.layer4.1.conv2.weight'\].*1 unexpected"
    ) as err:
        TFDEncoder.from_backbone("r3m-resnet18", weights=tmp_path / "partial.pt")
    assert "partial.pt" in str(err.value) and "strict=False" in str(err.value)
    encoder = TFDEncoder.from_backbone("r3m-resnet18", weights=tmp_path / "partial.pt", strict=False)
    assert encoder.import_report.missing == ["convnet.layer4.1.conv2.weight"]
    assert encoder.import_report.unexpected == ["convnet.extra.weight"]
    assert torch.equal(encoder.backbone.convnet.conv1.weight, net.conv1.weight)


# ------------------------------------------------------------------------------------------------- MVP
@pytest.mark.parametrize("nested", [True, False], ids=["model-key", "flat"])
def test_mvp_import_is_strict_and_exact(tmp_path, nested):
    vit = _mvp_vit()
    path = _write_mvp(tmp_path / "mae_pretrain_hoi_vit_small.pth", vit, nested=nested)
    encoder = TFDEncoder.from_backbone("mvp-vits16", weights=path).eval()
    report = encoder.import_report
    assert report.missing == [] and report.unexpected == [] and report.loaded == len(vit.state_dict())
    assert set(report.dropped) == {
        "mask_token",
        "decoder_embed.weight",
        "decoder_blocks.0.attn.qkv.weight",
        "decoder_pred.weight",
    }
    x = torch.randn(2, 3, 224, 224)
    with torch.no_grad():
        assert torch.equal(encoder.backbone(x), vit.forward_features(x)[:, 0])

    # MVP normalises outside its model: /255, then ImageNet mean/std. The encoder does it for the caller.
    u8 = _images()
    with torch.no_grad():
        expected = vit.forward_features(transforms.Normalize(IN_MEAN, IN_STD)(u8.float() / 255.0))[:, 0]
        torch.testing.assert_close(encoder(u8), expected, **PIPELINE_TOL)
        torch.testing.assert_close(encoder(u8.float() / 255.0), expected, **PIPELINE_TOL)


def test_mvp_at_another_image_size_resamples_pos_embed(tmp_path):
    path = _write_mvp(tmp_path / "vits.pth", _mvp_vit())
    encoder = TFDEncoder.from_backbone("mvp-vits16", weights=path, image_size=112)
    assert encoder.import_report.adapted == ["pos_embed resampled from 196 to 49 patches"]
    assert encoder.backbone.vit.pos_embed.shape == (1, 50, 384)
    with torch.no_grad():
        assert encoder(_images(1, 112, 112)).shape == (1, 384)


def test_mvp_wrong_size_and_wrong_family(tmp_path):
    path = _write_mvp(tmp_path / "vits.pth", _mvp_vit())
    with pytest.raises(CheckpointError, match=r"embedding width is 384, the backbone's 768"):
        TFDEncoder.from_backbone("mvp-vitb16", weights=path, image_size=64)
    r3m = _write_r3m(tmp_path / "r3m.pt", _torchvision_resnet(18))
    with pytest.raises(CheckpointError, match=r"not a mvp checkpoint.*looks like an R3M") as err:
        TFDEncoder.from_backbone("mvp-vits16", weights=r3m)
    assert "r3m.pt" in str(err.value)
    with pytest.raises(CheckpointError, match=r"looks like an MVP ViT"):
        TFDEncoder.from_backbone("egovlp-timesformer", weights=path, image_size=64)
    with pytest.raises(CheckpointError, match=r"looks like an MVP ViT"):
        TFDEncoder.from_backbone("r3m-resnet18", weights=path)


# ------------------------------------------------------------------------------------------------- EgoVLP
def _write_egovlp(path: Path, model: SpaceTimeTransformer, nested: bool = True) -> Path:
    """EgoVLP's checkpoint: {'state_dict': DataParallel FrozenInTime keys}, video model under video_model."""
    sd = {f"module.video_model.{k}": v for k, v in model.state_dict().items()}
    sd |= {
        "module.text_model.embeddings.word_embeddings.weight": torch.randn(8, 4),
        "module.vid_proj.0.weight": torch.randn(4, 768),
        "module.txt_proj.1.weight": torch.randn(4, 4),
    }
    torch.save({"state_dict": sd, "epoch": 10, "arch": "FrozenInTime"} if nested else sd, path)
    return path


@pytest.mark.parametrize("ckpt_frames,model_frames", [(4, 4), (4, 16), (16, 2)])
def test_egovlp_import_fits_temporal_embed(tmp_path, ckpt_frames, model_frames):
    original = SpaceTimeTransformer(img_size=64, num_frames=ckpt_frames).eval()
    with torch.no_grad():
        original.temporal_embed.normal_()
        for block in original.blocks:
            for param in block.timeattn.parameters():
                param.normal_(0, 0.02)
    path = _write_egovlp(tmp_path / "egovlp.pth", original, nested=ckpt_frames != 16)
    encoder = TFDEncoder.from_backbone(
        "egovlp-timesformer", weights=path, image_size=64, num_frames=model_frames
    ).eval()
    report = encoder.import_report
    assert report.missing == [] and report.unexpected == []
    assert {k.split(".")[1] for k in report.dropped} == {"text_model", "vid_proj", "txt_proj"}
    loaded = encoder.backbone.temporal_embed
    if model_frames <= ckpt_frames:
        assert torch.equal(loaded, original.temporal_embed[:, :model_frames])
    else:  # EgoVLP's `load_temporal_fix='zeros'`
        assert torch.equal(loaded[:, :ckpt_frames], original.temporal_embed)
        assert torch.all(loaded[:, ckpt_frames:] == 0)
        assert report.adapted == [
            f"temporal_embed zeros-inflated from {ckpt_frames} to {model_frames} frames"
        ]

    t = min(ckpt_frames, model_frames)
    clip = torch.randn(1, t, 3, 64, 64)
    with torch.no_grad():
        ours = encoder.backbone.encode_clips(clip)
        ref = original.forward_features(clip)
    assert torch.equal(ours.clip_global, ref[:, 0])
    assert torch.equal(ours.dense, ref[:, 1:].unflatten(1, (t, -1)))


def test_egovlp_interp_fix(tmp_path):
    original = SpaceTimeTransformer(img_size=64, num_frames=4)
    with torch.no_grad():
        original.temporal_embed.normal_()
    path = _write_egovlp(tmp_path / "egovlp.pth", original)
    encoder = TFDEncoder.from_backbone(
        "egovlp-timesformer", weights=path, image_size=64, num_frames=7, temporal_fix="interp"
    )
    loaded = encoder.backbone.temporal_embed
    torch.testing.assert_close(loaded[:, 0], original.temporal_embed[:, 0])
    torch.testing.assert_close(loaded[:, -1], original.temporal_embed[:, -1])
    torch.testing.assert_close(loaded[:, 2], original.temporal_embed[:, 1])  # 2/6 of the way = frame 1 of 3


# ------------------------------------------------------------------------------------------------- bad files
def test_missing_truncated_and_foreign_files(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.pt"):
        TFDEncoder.from_backbone("r3m-resnet18", weights=tmp_path / "nope.pt")

    good = _write_r3m(tmp_path / "good.pt", _torchvision_resnet(18))
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    with pytest.raises(
        CheckpointError, match=r"truncated\.pt: not a readable PyTorch checkpoint -- truncated"
    ):
        TFDEncoder.from_backbone("r3m-resnet18", weights=truncated)

    text = tmp_path / "notes.txt"
    text.write_text("these are not weights\n")
    with pytest.raises(CheckpointError, match=r"notes\.txt"):
        TFDEncoder.from_backbone("r3m-resnet18", weights=text)

    with pytest.raises(CheckpointError, match="is a directory"):
        TFDEncoder.from_backbone("r3m-resnet18", weights=tmp_path)

    torch.save([torch.zeros(1)], tmp_path / "list.pt")
    with pytest.raises(CheckpointError, match="expected a dict of tensors, found a list"):
        TFDEncoder.from_backbone("r3m-resnet18", weights=tmp_path / "list.pt")

    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"\x00\x01garbage")
    with pytest.raises(CheckpointError, match=r"bad\.safetensors: not a readable safetensors file"):
        TFDEncoder.from_backbone("r3m-resnet18", weights=bad)


class _Payload:
    """An object whose unpickling would run a command: weights_only loading must refuse it."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_pickles_are_never_executed(tmp_path):
    marker = tmp_path / "executed"
    sd = {f"module.convnet.{k}": v for k, v in _torchvision_resnet(18).state_dict().items()}
    torch.save({"r3m": sd, "config": _Payload(marker)}, tmp_path / "evil.pt")
    with pytest.raises(CheckpointError, match=r"evil\.pt: refused to unpickle it with weights_only=True"):
        TFDEncoder.from_backbone("r3m-resnet18", weights=tmp_path / "evil.pt")
    assert not marker.exists()


def test_safetensors_state_dicts_are_accepted(tmp_path):
    net = _torchvision_resnet(18)
    save_file({k: v.contiguous() for k, v in net.state_dict().items()}, tmp_path / "resnet18.safetensors")
    encoder = TFDEncoder.from_backbone("r3m-resnet18", weights=tmp_path / "resnet18.safetensors").eval()
    x = torch.randn(1, 3, 64, 64)
    with torch.no_grad():
        assert torch.equal(encoder.backbone(x), net(x))


def test_unknown_backbone_lists_the_names():
    with pytest.raises(ValueError, match=r"Unknown backbone 'resnet18'.*r3m-resnet18.*egovlp-timesformer"):
        TFDEncoder.from_backbone("resnet18")
