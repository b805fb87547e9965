"""TFDEncoder: input handling, clear errors, exact save/load, and the Hub paths (offline cache, upload
boundary)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from huggingface_hub import HfApi
from safetensors.torch import load_file, save_file

from lerobot_tfd import TFDEncoder
from lerobot_tfd.encoders.tfd_encoder import _encoder_shapes, _fit_at_another_size
from lerobot_tfd.integrity import IntegrityError, sha256_file
from tests.hub_cache import add_to_hub_cache

REPO_ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def r18() -> TFDEncoder:
    return TFDEncoder.from_backbone("r3m-resnet18", image_size=64).eval()


def test_readme_one_liner_prints_512():
    code = (
        "from lerobot_tfd import TFDEncoder; e = TFDEncoder.from_backbone('r3m-resnet18'); print(e.embed_dim)"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=REPO_ROOT
    )
    assert out.stdout.strip() == "512"


def test_layouts_dtypes_and_sizes_agree(r18):
    u8 = torch.randint(0, 256, (3, 3, 64, 64), dtype=torch.uint8)
    with torch.no_grad():
        ref = r18(u8)
        torch.testing.assert_close(r18(u8.permute(0, 2, 3, 1)), ref, rtol=0, atol=0)  # HWC = CHW
        torch.testing.assert_close(r18(u8.float() / 255), ref, rtol=1e-4, atol=1e-4)  # [0,1] float = uint8
        torch.testing.assert_close(r18(u8.double() / 255), ref, rtol=1e-4, atol=1e-4)
        big = torch.rand(2, 480, 480, 3)  # LeRobot's MetaWorld size, HWC
        assert r18(big).shape == (2, 512)
        wide = torch.rand(2, 3, 90, 160)  # non-square: shorter side resized, centre crop
        assert r18(wide).shape == (2, 512)
    pre = r18.preprocess(wide)
    assert pre.shape == (2, 3, 64, 64)


def test_preprocessing_resizes_to_the_backbones_recipe():
    enc = TFDEncoder.from_backbone("r3m-resnet18")
    # R3M: Resize(256), CenterCrop(224)
    assert (enc.preprocess.resize_size, enc.preprocess.crop_size) == (256, 224)
    ego = TFDEncoder.from_backbone("egovlp-timesformer", image_size=64, num_frames=2)
    assert (ego.preprocess.resize_size, ego.preprocess.crop_size) == (73, 73)  # 256/256/224 scaled to 64
    # A centre crop keeps the middle: an image whose border alone is bright normalises like a dark one.
    img = torch.zeros(1, 3, 256, 256)
    img[..., :16, :] = 1.0
    torch.testing.assert_close(enc.preprocess(img), enc.preprocess(torch.zeros(1, 3, 256, 256)))


@pytest.mark.parametrize(
    "images, error, match",
    [
        (torch.rand(3, 64, 64), ValueError, r"`images` must have rank 4.*images\[None\]"),
        (torch.rand(1, 2, 3, 64, 64), ValueError, r"`images` must have rank 4"),
        (torch.rand(1, 4, 64, 64), ValueError, r"3 \(RGB\) channels.*\(1, 4, 64, 64\)"),
        (torch.rand(1, 64, 64, 1), ValueError, r"3 \(RGB\) channels"),
        (
            torch.randint(0, 255, (1, 3, 64, 64)),
            TypeError,
            r"uint8 in \[0, 255\] or floating point.*torch.int64",
        ),
        (torch.rand(1, 3, 64, 64) * 255, ValueError, r"values up to .*expected \[0, 1\].*uint8"),
        (torch.randn(1, 3, 64, 64), ValueError, r"values down to .*IDENTITY"),
        ([[0.0]], TypeError, r"must be a torch.Tensor, got list"),
    ],
    ids=["rank3", "rank5", "rgba", "gray", "int64", "0-255-float", "normalised", "list"],
)
def test_bad_images_are_named(r18, images, error, match):
    with pytest.raises(error, match=match):
        r18(images)


def test_bad_clips_are_named():
    ego = TFDEncoder.from_backbone("egovlp-timesformer", image_size=32, num_frames=2)
    with pytest.raises(ValueError, match=r"`clips` must have rank 5"):
        ego.encode_clips(torch.rand(2, 3, 32, 32))
    with pytest.raises(ValueError, match=r"`clips` have 3 frames; this encoder takes at most num_frames=2"):
        ego.encode_clips(torch.rand(1, 3, 3, 32, 32))
    with pytest.raises(ValueError, match=r"'joint' or 'frames'"):
        TFDEncoder.from_backbone("r3m-resnet18").encode_clips(torch.rand(1, 2, 3, 32, 32), mode="x")
    with pytest.raises(ValueError, match=r"`image_size` must be a multiple of the patch size 16"):
        TFDEncoder.from_backbone("mvp-vits16", image_size=100)


@pytest.mark.parametrize("name", ["r3m-resnet18", "mvp-vits16", "egovlp-timesformer"])
def test_save_load_is_bitwise_identical(tmp_path, name):
    enc = TFDEncoder.from_backbone(name, image_size=64, num_frames=3)
    with torch.no_grad():
        for p in enc.parameters():
            p.add_(torch.randn_like(p) * 0.01)
    enc.fine_tuning = {"tasks": "all", "steps": 10, "data": "simulated FHO", "sigmas": {"oscc": 0.9}}
    enc.save_pretrained(tmp_path / "enc")

    files = sorted(p.name for p in (tmp_path / "enc").iterdir())
    assert files == ["README.md", "config.json", "model.safetensors"]
    config = json.loads((tmp_path / "enc" / "config.json").read_text())
    assert config["backbone"] == name and config["image_size"] == 64 and config["num_frames"] == 3
    assert config["fine_tuning"]["tasks"] == "all"

    loaded = TFDEncoder.from_pretrained(tmp_path / "enc")
    assert not loaded.training  # Hub mixin convention: loaded models are in eval()
    assert loaded.fine_tuning == enc.fine_tuning and loaded.backbone_name == name
    ours, theirs = enc.state_dict(), loaded.state_dict()
    assert ours.keys() == theirs.keys()
    for key in ours:
        assert torch.equal(ours[key], theirs[key]), key
    x = torch.rand(2, 3, 64, 64)
    with torch.no_grad():
        assert torch.equal(enc.eval()(x), loaded(x))


def test_model_card_names_backbone_source_and_training(tmp_path):
    enc = TFDEncoder(
        "r3m-resnet50",
        source_checkpoint="/data/r3m_50/model.pt",
        fine_tuning={"tasks": "all", "steps": 2000, "data": "ego4d fho v1", "val_oscc_acc": 0.7312},
    )
    enc.save_pretrained(tmp_path / "card")
    card = (tmp_path / "card" / "README.md").read_text()
    header = card.split("---")[1]
    assert "library_name: lerobot_tfd" in header and "- r3m-resnet50" in header and "- lerobot" in header
    assert "`r3m-resnet50`" in card and "| embedding width D | 2048 |" in card
    assert "/data/r3m_50/model.pt" in card
    assert "| tasks | all |" in card and "| steps | 2000 |" in card and "| val_oscc_acc | 0.7312 |" in card
    plain = TFDEncoder("mvp-vits16", image_size=32)
    plain.save_pretrained(tmp_path / "plain")
    assert "Not fine-tuned" in (tmp_path / "plain" / "README.md").read_text()


def test_loading_is_strict(tmp_path, r18):
    r18.save_pretrained(tmp_path / "enc")
    weights = tmp_path / "enc" / "model.safetensors"
    state = load_file(weights)
    dropped = next(k for k in state if k.endswith("layer4.1.bn2.weight"))
    del state[dropped]
    state["backbone.convnet.fc.weight"] = torch.zeros(10, 512)  # a classifier the encoder does not have
    save_file(state, weights)
    config = json.loads((tmp_path / "enc" / "config.json").read_text())
    del config["weights_sha256"]  # as saved before weights carried a hash: only the structural checks apply
    (tmp_path / "enc" / "config.json").write_text(json.dumps(config))
    with pytest.raises(
        ValueError,
        match=rf"model\.safetensors: the weights do not fit the r3m-resnet18 encoder .*config\.json "
        rf"describes \(image_size=64, num_frames=16\) -- other shapes: 0 \[\], missing: 1 \['{dropped}'\], "
        r"unexpected: 1 \['backbone.convnet.fc.weight'\]. Pass strict=False",
    ):
        TFDEncoder.from_pretrained(tmp_path / "enc")
    loaded = TFDEncoder.from_pretrained(tmp_path / "enc", strict=False)
    assert torch.equal(loaded.state_dict()[dropped], TFDEncoder("r3m-resnet18").state_dict()[dropped])  # init
    key = "backbone.convnet.layer4.1.bn1.weight"
    assert torch.equal(loaded.state_dict()[key], state[key])

    state[key] = torch.ones(256)  # a tensor of another shape is refused, strict or not
    save_file(state, weights)
    with pytest.raises(ValueError, match=rf"other shapes: 1 \[{key}: \(256,\) in the file, \(512,\) here\]"):
        TFDEncoder.from_pretrained(tmp_path / "enc", strict=False)


def _saved(tmp_path: Path, encoder: TFDEncoder, name: str) -> tuple[Path, dict]:
    encoder.save_pretrained(tmp_path / name)
    return tmp_path / name, json.loads((tmp_path / name / "config.json").read_text())


def test_weights_of_another_backbone_are_refused_naming_both(tmp_path, r18):
    """config.json edited to another backbone (its hash still that of the weights), or another encoder's
    weights copied in (the hash then differs too): refused naming what the config says and what the weights
    are, not a state-dict size mismatch."""
    directory, config = _saved(tmp_path, r18, "enc")
    (directory / "config.json").write_text(json.dumps(config | {"backbone": "r3m-resnet50"}))
    with pytest.raises(ValueError, match=r"config\.json says r3m-resnet50, the weights are r3m-resnet18: "):
        TFDEncoder.from_pretrained(directory)

    lite0 = TFDEncoder.from_backbone("imagenet-efficientnet-lite0", weights="random", image_size=64)
    other, _ = _saved(tmp_path, lite0, "lite0")
    shutil.copyfile(tmp_path / "enc" / "model.safetensors", other / "model.safetensors")
    with pytest.raises(
        ValueError, match=r"config\.json says imagenet-efficientnet-lite0, the weights are r3m-resnet18: "
    ):
        TFDEncoder.from_pretrained(other)


def test_weights_of_another_image_size_are_refused_naming_the_size(tmp_path):
    vit = TFDEncoder.from_backbone("mvp-vits16", image_size=64)
    directory, config = _saved(tmp_path, vit, "enc")
    (directory / "config.json").write_text(json.dumps(config | {"image_size": 32}))
    with pytest.raises(
        ValueError,
        match=r"config\.json says image_size=32, the weights are mvp-vits16 of another image size "
        r"\(backbone\.vit\.pos_embed is \(1, 17, 384\) in the file, \(1, 5, 384\) at image_size=32\)",
    ):
        TFDEncoder.from_pretrained(directory)
    (directory / "config.json").write_text(json.dumps(config | {"backbone": "mvp-vitb16", "image_size": 32}))
    with pytest.raises(
        ValueError, match=r"config\.json says mvp-vitb16, the weights are mvp-vits16 of another image size"
    ):
        TFDEncoder.from_pretrained(directory)


def test_a_frame_count_that_is_not_the_weights_is_named():
    """The TimeSformer's `temporal_embed` follows `num_frames` (its shapes only: a real file is 340 MB)."""
    have = _encoder_shapes("egovlp-timesformer", 32, 4)
    assert _fit_at_another_size(have, "egovlp-timesformer", 32, 8) == (
        ["num_frames"],
        "backbone.temporal_embed is (1, 4, 768) in the file, (1, 8, 768) at num_frames=8",
    )
    both = _fit_at_another_size(have, "egovlp-timesformer", 64, 8)
    assert both is not None and both[0] == ["image_size", "num_frames"]
    assert _fit_at_another_size(have, "mvp-vitb16", 32, 4) is None  # other keys: not the same backbone


def test_damaged_truncated_or_invalid_files_are_named(tmp_path, r18):
    """A saved encoder's weights carry their content hash: 4 KiB overwritten in place (same length, would load
    and give NaN) or a truncated file is refused naming the file; a config that is not JSON, or holds a bad
    value, is named too."""
    r18.save_pretrained(tmp_path / "enc")
    weights, config_path = tmp_path / "enc" / "model.safetensors", tmp_path / "enc" / "config.json"
    config = json.loads(config_path.read_text())
    assert config["weights_sha256"] == sha256_file(weights)
    good = weights.read_bytes()

    weights.write_bytes(good[: len(good) // 2] + b"\xff" * 4096 + good[len(good) // 2 + 4096 :])
    assert weights.stat().st_size == len(good)
    with pytest.raises(
        IntegrityError, match=r"model\.safetensors: its content .* is not what .*config\.json records"
    ):
        TFDEncoder.from_pretrained(tmp_path / "enc")
    weights.write_bytes(good[: len(good) - 1000])
    with pytest.raises(IntegrityError, match=r"model\.safetensors: its content .* damaged or incomplete"):
        TFDEncoder.from_pretrained(tmp_path / "enc")
    del config["weights_sha256"]  # without a hash, a truncated file still names itself
    config_path.write_text(json.dumps(config))
    with pytest.raises(IntegrityError, match=r"model\.safetensors: not a readable safetensors file"):
        TFDEncoder.from_pretrained(tmp_path / "enc")
    weights.write_bytes(good)

    config_path.write_text('{"backbone": "r3m-resnet18", "image_size": ')
    with pytest.raises(IntegrityError, match=r"config\.json: this TFDEncoder config is not valid JSON"):
        TFDEncoder.from_pretrained(tmp_path / "enc")
    config_path.write_text(json.dumps(config | {"image_size": "abc"}))
    with pytest.raises(ValueError, match=r"config\.json: `image_size` must be a positive integer, got 'abc'"):
        TFDEncoder.from_pretrained(tmp_path / "enc")


def test_bad_values_are_refused():
    for bad in (0, -32, "abc", 1.5, True):
        with pytest.raises(ValueError, match=r"`image_size` must be a positive integer"):
            TFDEncoder.from_backbone("r3m-resnet18", image_size=bad)
    enc = TFDEncoder.from_backbone("r3m-resnet18", image_size=32)
    x = torch.rand(2, 3, 32, 32)
    x[1, 0, 3, 3] = float("nan")
    with pytest.raises(ValueError, match=r"`images` contain NaN values"):
        enc(x)
    with pytest.raises(ValueError, match=r"`images` is an empty batch \(shape \(0, 3, 32, 32\)\)"):
        enc(torch.rand(0, 3, 32, 32))
    with pytest.raises(ValueError, match=r"`images` have 0 pixels \(shape \(2, 3, 0, 32\)\)"):
        enc(torch.rand(2, 3, 0, 32))
    with pytest.raises(ValueError, match=r"`clips` is an empty batch"):
        enc.encode_clips(torch.rand(1, 0, 3, 32, 32))


def test_not_an_encoder_directory(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="has no config.json"):
        TFDEncoder.from_pretrained(tmp_path / "empty")
    (tmp_path / "empty" / "config.json").write_text("{}")
    with pytest.raises(FileNotFoundError, match="has no model.safetensors"):
        TFDEncoder.from_pretrained(tmp_path / "empty")


def _offline_env(cache: Path) -> dict:
    env = dict(os.environ, HF_HUB_OFFLINE="1", HF_HUB_CACHE=str(cache), HF_HOME=str(cache.parent / "hf_home"))
    env["PYTHONPATH"] = str(REPO_ROOT)
    return env


def test_load_by_hub_id_offline_from_the_local_cache(tmp_path, r18):
    r18.save_pretrained(tmp_path / "enc")
    cache = tmp_path / "hub"
    snapshot = add_to_hub_cache(cache, "tfd-test/r3m18-tiny", tmp_path / "enc")
    assert (snapshot / "model.safetensors").is_symlink()
    x = torch.rand(2, 3, 64, 64)
    torch.save(x, tmp_path / "x.pt")
    code = (
        "import sys, torch; from lerobot_tfd import TFDEncoder\n"
        "e = TFDEncoder.from_pretrained('tfd-test/r3m18-tiny')\n"
        f"torch.save(e(torch.load({str(tmp_path / 'x.pt')!r})), {str(tmp_path / 'y.pt')!r})\n"
        "try:\n"
        "    TFDEncoder.from_pretrained('tfd-test/not-cached')\n"
        "except FileNotFoundError as err:\n"
        "    print('MISSING:', err)\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=_offline_env(cache), cwd=tmp_path
    )
    assert out.returncode == 0, out.stderr
    with torch.no_grad():
        assert torch.equal(torch.load(tmp_path / "y.pt"), r18(x))
    assert "MISSING:" in out.stdout and "tfd-test/not-cached" in out.stdout


def test_push_to_hub_uploads_config_weights_and_card(tmp_path, monkeypatch, r18):
    calls = {}

    def fake_create_repo(self, repo_id, **kwargs):
        calls["create"] = repo_id

        class _Url:
            pass

        url = _Url()
        url.repo_id = repo_id
        return url

    def fake_upload_folder(self, *, repo_id, folder_path, **kwargs):
        folder = Path(folder_path)
        calls["upload"] = (repo_id, {p.name: p.read_bytes() for p in folder.iterdir()}, kwargs)
        return "https://huggingface.co/tfd-test/pushed/commit/abc"

    monkeypatch.setattr(HfApi, "create_repo", fake_create_repo)
    monkeypatch.setattr(HfApi, "upload_folder", fake_upload_folder)
    r18.push_to_hub("tfd-test/pushed", commit_message="encoder")

    assert calls["create"] == "tfd-test/pushed"
    repo_id, files, kwargs = calls["upload"]
    assert repo_id == "tfd-test/pushed" and kwargs["commit_message"] == "encoder"
    assert sorted(files) == ["README.md", "config.json", "model.safetensors"]
    assert json.loads(files["config.json"])["backbone"] == "r3m-resnet18"
    assert b"library_name: lerobot_tfd" in files["README.md"]
    (tmp_path / "uploaded").mkdir()
    for name, data in files.items():
        (tmp_path / "uploaded" / name).write_bytes(data)
    again = TFDEncoder.from_pretrained(tmp_path / "uploaded")
    for key, value in r18.state_dict().items():
        assert torch.equal(again.state_dict()[key], value)


def test_neither_directory_nor_hub_id(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"neither an existing directory nor a valid Hub repo id"):
        TFDEncoder.from_pretrained(str(tmp_path / "no" / "such" / "dir"))
