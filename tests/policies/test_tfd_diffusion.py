"""`tfd_diffusion`: LeRobot's Diffusion Policy with a TFDEncoder as its backbone -- parity with stock
Diffusion, every backbone family's map, freeze semantics, the refused stock options and crops, saving."""

from __future__ import annotations

import json

import pytest
import torch
from huggingface_hub import ModelCard
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy
from safetensors.torch import load_file, save_file
from torchvision.transforms import v2

from lerobot_tfd.integrity import IntegrityError, sha256_file
from lerobot_tfd.policies import TFDDiffusionConfig, TFDDiffusionPolicy
from tests.policies.test_tfd_act import FAMILIES, IN_MEAN, IN_STD

pytestmark = pytest.mark.lerobot_compat

SMALL = dict(
    down_dims=(32, 64),
    horizon=8,
    n_action_steps=4,
    n_obs_steps=2,
    num_inference_steps=4,
    noise_scheduler_type="DDIM",
)


def features(size: int, cameras: int = 1) -> tuple[dict, dict]:
    inputs = {
        f"observation.images.cam{i}": PolicyFeature(FeatureType.VISUAL, (3, size, size))
        for i in range(cameras)
    }
    inputs["observation.state"] = PolicyFeature(FeatureType.STATE, (4,))
    return inputs, {"action": PolicyFeature(FeatureType.ACTION, (3,))}


def batch(size: int, cameras: int = 1, n: int = 2, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    b = {f"observation.images.cam{i}": torch.rand(n, 2, 3, size, size, generator=g) for i in range(cameras)}
    b["observation.state"] = torch.randn(n, 2, 4, generator=g)
    b["action"] = torch.randn(n, 8, 3, generator=g)
    b["action_is_pad"] = torch.zeros(n, 8, dtype=torch.bool)
    return b


def observations(b: dict) -> dict:
    return {k: v for k, v in b.items() if k.startswith("observation")}


def tfd_diffusion(size: int, encoder: str = "r3m-resnet18", cameras: int = 1, **kw) -> TFDDiffusionPolicy:
    inputs, outputs = features(size, cameras)
    kw = {"encoder_weights": "random", **SMALL, **kw}
    cfg = TFDDiffusionConfig(
        input_features=inputs, output_features=outputs, encoder=encoder, encoder_image_size=size, **kw
    )
    return TFDDiffusionPolicy(cfg)


def test_tfd_diffusion_with_a_stock_diffusion_resnet_gives_its_actions_and_loss():
    """Stock Diffusion (ImageNet-stat MEAN_STD images, no crop) and tfd_diffusion (IDENTITY images, the
    encoder's own normalisation), the same tensors: the same actions from the same noise (eval), the same
    training loss from the same seed."""
    torch.manual_seed(0)
    inputs, outputs = features(224)
    stock = DiffusionPolicy(
        DiffusionConfig(
            input_features=inputs,
            output_features=outputs,
            pretrained_backbone_weights=None,
            use_group_norm=False,
            crop_shape=None,
            **SMALL,
        )
    )
    ours = tfd_diffusion(224)
    # stock: nn.Sequential(*resnet.children()[:-2]), so conv1, bn1, relu, maxpool, layer1..4 by index
    names = ["conv1", "bn1", "relu", "maxpool", "layer1", "layer2", "layer3", "layer4"]
    mapped = {}
    for key, value in stock.state_dict().items():
        if ".backbone." in key:
            head, rest = key.split(".backbone.", 1)
            index, rest = rest.split(".", 1)
            key = f"{head}.backbone.encoder.backbone.convnet.{names[int(index)]}.{rest}"
        mapped[key] = value
    missing, unexpected = ours.load_state_dict(mapped, strict=False)
    assert not unexpected and all(k.endswith("num_batches_tracked") for k in missing), (missing, unexpected)

    b = batch(224)
    key = "observation.images.cam0"
    stock_b = dict(
        b, **{key: v2.functional.normalize(b[key].flatten(0, 1), IN_MEAN, IN_STD).unflatten(0, (2, 2))}
    )
    stock.eval(), ours.eval()
    noise = torch.randn(2, 8, 3)
    with torch.no_grad():
        a = stock.predict_action_chunk(observations(stock_b), noise=noise)
        c = ours.predict_action_chunk(observations(b), noise=noise)
    torch.testing.assert_close(c, a, atol=1e-5, rtol=0)
    torch.manual_seed(5)
    loss_a, _ = stock.forward(stock_b)
    torch.manual_seed(5)
    loss_c, _ = ours.forward(b)
    torch.testing.assert_close(loss_c, loss_a, atol=1e-5, rtol=0)


@pytest.mark.parametrize("backbone", list(FAMILIES))
def test_the_map_the_spatial_softmax_gets_is_the_encoders_own_dense_output(backbone):
    size = FAMILIES[backbone]
    torch.manual_seed(1)
    policy = tfd_diffusion(size, backbone).eval()
    seen = {}

    def keep_input(module: torch.nn.Module, args: tuple, out: torch.Tensor) -> None:
        seen["map"] = args[0]

    (rgb,) = policy.diffusion.rgb_encoder
    hook = rgb.pool.register_forward_hook(keep_input)
    b = batch(size)
    with torch.no_grad():
        policy.predict_action_chunk(observations(b), noise=torch.randn(2, 8, 3))
    hook.remove()
    (encoder,) = policy.encoders
    images = b["observation.images.cam0"].flatten(0, 1)  # (B * n_obs_steps, 3, H, W)
    with torch.no_grad():
        _, dense = encoder.encode_frames(images)
    h, w = encoder.grid_size
    assert torch.equal(seen["map"], dense.transpose(1, 2).reshape(len(images), encoder.embed_dim, h, w))


def test_a_frozen_encoder_is_one_for_every_camera_and_stays_as_it_was():
    torch.manual_seed(2)
    frozen = tfd_diffusion(64, cameras=2, freeze_encoder=True)
    assert len(frozen.encoders) == 1 and not frozen.config.use_separate_rgb_encoder_per_camera
    assert not frozen.get_optim_params()[1]["params"]
    before = {k: v.clone() for k, v in frozen.encoders[0].state_dict().items()}
    opt = torch.optim.Adam(frozen.get_optim_params()[0]["params"], lr=1e-3)
    frozen.train()
    for step in range(5):
        loss, _ = frozen.forward(batch(64, cameras=2, seed=step))
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert all(torch.equal(frozen.encoders[0].state_dict()[k], v) for k, v in before.items())

    trained = tfd_diffusion(64, cameras=2, optimizer_lr_backbone=3e-5)
    assert len(trained.encoders) == 2  # one per camera, as stock Diffusion
    group = trained.get_optim_params()[1]
    assert group["lr"] == 3e-5 and group["params"]
    stats = {k: v.clone() for k, v in trained.encoders[0].state_dict().items() if "running_" in k}
    opt = torch.optim.Adam(trained.get_optim_params(), lr=1e-3)
    trained.train()
    for step in range(3):
        loss, _ = trained.forward(batch(64, cameras=2, seed=step))
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert all(torch.equal(trained.encoders[0].state_dict()[k], v) for k, v in stats.items())


@pytest.mark.parametrize(
    ("option", "value"),
    [
        ("vision_backbone", "resnet34"),
        ("pretrained_backbone_weights", "ResNet18_Weights.IMAGENET1K_V1"),
        ("use_group_norm", True),
    ],
)
def test_diffusions_own_backbone_options_are_refused_naming_the_encoder_option(option, value):
    inputs, outputs = features(64)
    with pytest.raises(ValueError, match=rf"`{option}=.*--policy\.encoder"):
        TFDDiffusionConfig(input_features=inputs, output_features=outputs, **{option: value})


def test_a_crop_smaller_than_the_encoders_input_is_refused_naming_the_camera_and_sizes():
    with pytest.raises(
        ValueError, match=r"camera `observation.images.cam0`: the crop_shape is \(56, 56\).*64"
    ):
        tfd_diffusion(64, crop_shape=(56, 56))
    cropped = tfd_diffusion(64, crop_shape=(64, 64))
    assert cropped.diffusion.rgb_encoder[0].do_crop


def test_a_saved_policy_reloads_and_a_missing_encoder_tensor_is_refused(tmp_path, monkeypatch):
    torch.manual_seed(3)
    policy = tfd_diffusion(64).eval()
    policy.save_pretrained(tmp_path / "p")
    again = TFDDiffusionPolicy.from_pretrained(tmp_path / "p").eval()
    noise = torch.randn(2, 8, 3)
    obs = observations(batch(64))
    with torch.no_grad():
        assert torch.equal(
            policy.predict_action_chunk(obs, noise=noise), again.predict_action_chunk(obs, noise=noise)
        )
    monkeypatch.setattr(ModelCard, "validate", lambda self, *a, **k: None)  # posts to the Hub: the network
    assert "spatial softmax" in policy.generate_model_card("local/x", "tfd_diffusion", None, None).text

    weights = load_file(str(tmp_path / "p" / "model.safetensors"))
    dropped = next(k for k in weights if ".backbone." in k and "layer3" in k)
    del weights[dropped]
    save_file(weights, str(tmp_path / "p" / "model.safetensors"), metadata={"format": "pt"})
    cfg = json.loads((tmp_path / "p" / "config.json").read_text())
    cfg["weights_sha256"] = sha256_file(tmp_path / "p" / "model.safetensors")
    (tmp_path / "p" / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(IntegrityError, match="tensors are missing"):
        TFDDiffusionPolicy.from_pretrained(tmp_path / "p")
