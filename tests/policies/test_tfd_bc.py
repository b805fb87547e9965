"""tfd_bc as a LeRobot policy: head, loss masking, embedding cache, processors, errors, save/load."""

from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.policies.factory import get_policy_class, make_pre_post_processors
from torch import nn

from lerobot_tfd.encoders import MissingWeightsError, TFDEncoder
from lerobot_tfd.policies.embedding_cache import EmbeddingCache
from lerobot_tfd.policies.tfd_bc import TFDBCConfig, TFDBCPolicy, make_tfd_bc_pre_post_processors
from lerobot_tfd.policies.tfd_bc.modeling_tfd_bc import BCHead

REPO_ROOT = Path(__file__).resolve().parents[2]
SIZE = 64


def make_config(**overrides) -> TFDBCConfig:
    """A small fast policy: a randomly initialised ResNet-18 (on purpose) at 64 px, one camera, 4-d state."""
    inputs = {
        "observation.image": PolicyFeature(FeatureType.VISUAL, (3, SIZE, SIZE)),
        "observation.state": PolicyFeature(FeatureType.STATE, (4,)),
    }
    inputs |= overrides.pop("extra_inputs", {})
    for key in overrides.pop("drop_inputs", []):
        inputs.pop(key)
    kwargs = dict(
        device="cpu",
        encoder="r3m-resnet18",
        encoder_weights="random",
        encoder_image_size=SIZE,
        input_features=inputs,
        output_features={"action": PolicyFeature(FeatureType.ACTION, (4,))},
        push_to_hub=False,
    )
    kwargs |= overrides
    return TFDBCConfig(**kwargs)


def make_batch(b: int = 4, chunk: int = 1, index=None) -> dict:
    batch = {
        "observation.image": torch.rand(b, 3, SIZE, SIZE),
        "observation.state": torch.randn(b, 4),
        "action": torch.randn(b, chunk, 4),
        "action_is_pad": torch.zeros(b, chunk, dtype=torch.bool),
    }
    if index is not None:
        batch["index"] = torch.as_tensor(index)
    return batch


@pytest.mark.lerobot_compat
def test_registered_with_lerobot_by_name():
    assert get_policy_class("tfd_bc") is TFDBCPolicy
    assert TFDBCPolicy.name == "tfd_bc" and TFDBCConfig().type == "tfd_bc"


def test_head_is_r3ms_protocol():
    policy = TFDBCPolicy(make_config())
    head = policy.head
    assert isinstance(head.norm, nn.BatchNorm1d) and head.norm.num_features == 512 + 4  # [embedding, proprio]
    kinds = [type(m) for m in head.mlp] + [type(head.out)]
    assert kinds == [nn.Linear, nn.Tanh, nn.Linear, nn.Tanh, nn.Linear]
    assert [m.out_features for m in head.mlp if isinstance(m, nn.Linear)] == [256, 256]
    assert head.out.out_features == 4
    torch.manual_seed(1)
    scaled = BCHead(10, 3, [8], last_layer_scale=0.01)
    torch.manual_seed(1)
    plain = BCHead(10, 3, [8], last_layer_scale=1.0)
    assert torch.equal(scaled.out.weight, plain.out.weight * 0.01)
    assert torch.equal(scaled.out.bias, plain.out.bias * 0.01)
    relu = TFDBCPolicy(make_config(hidden_dims=[32, 16, 8], activation="relu"))
    assert [type(m) for m in relu.head.mlp] == [nn.Linear, nn.ReLU] * 3


def test_head_without_input_batchnorm_trains_and_predicts():
    policy = TFDBCPolicy(make_config(input_batchnorm=False)).train()
    assert not any(isinstance(m, nn.BatchNorm1d) for m in policy.head.modules())
    optimizer = policy.config.get_optimizer_preset().build(policy.get_optim_params())
    before = policy.head.out.weight.detach().clone()
    loss, _ = policy(make_batch())
    loss.backward()
    optimizer.step()
    assert torch.isfinite(loss) and not torch.equal(policy.head.out.weight, before)
    with torch.no_grad():
        assert policy.eval().predict_action_chunk(make_batch(b=1)).shape == (1, 1, 4)


def test_preset_is_adam_1e3():
    opt = make_config().get_optimizer_preset()
    assert type(opt).__name__ == "AdamConfig" and opt.lr == 1e-3 and opt.weight_decay == 0.0


def test_loss_is_masked_by_action_is_pad():
    policy = TFDBCPolicy(make_config(chunk_size=3, n_action_steps=3)).train()
    batch = make_batch(b=3, chunk=3)
    batch["action_is_pad"][0, 1:] = True  # episode ended after the first action of sample 0
    batch["action_is_pad"][2, 2] = True
    loss, info = policy(batch)
    per_sample, _ = policy(batch, reduction="none")
    assert per_sample.shape == (3,)

    changed = dict(batch, action=batch["action"].clone())
    changed["action"][0, 1:] += 100.0  # padded targets must not count
    changed["action"][2, 2] -= 50.0
    loss2, _ = policy(changed)
    torch.testing.assert_close(loss, loss2)
    # the mean is over valid elements: weight each sample by its number of valid steps
    valid = (~batch["action_is_pad"]).sum(1).float()
    torch.testing.assert_close(loss, (per_sample * valid).sum() / valid.sum())
    with torch.no_grad():
        pred = policy.predict_action_chunk(batch)
    expected0 = ((pred[0, 0] - batch["action"][0, 0]) ** 2).mean()
    torch.testing.assert_close(per_sample[0], expected0, rtol=1e-5, atol=1e-6)
    assert set(info) >= {"mse"} and isinstance(info["mse"], float)
    with pytest.raises(ValueError, match="`reduction` must be"):
        policy(batch, reduction="sum")


def test_forward_leaves_the_batch_unchanged():
    policy = TFDBCPolicy(make_config()).train()
    batch = make_batch(index=[0, 1, 2, 3])
    copy = {k: v.clone() for k, v in batch.items()}
    policy(batch)
    assert batch.keys() == copy.keys() and all(torch.equal(batch[k], copy[k]) for k in batch)


def test_frozen_encoder_stays_frozen_and_in_eval():
    policy = TFDBCPolicy(make_config())
    policy.train()
    assert policy.head.training and not policy.encoder.training
    assert not any(p.requires_grad for p in policy.encoder.parameters())
    params = policy.get_optim_params()
    assert {id(p) for p in params} == {id(p) for p in policy.head.parameters()}
    before = {k: v.clone() for k, v in policy.encoder.state_dict().items()}
    opt = torch.optim.Adam(params, lr=1e-2)
    loss, _ = policy(make_batch())
    loss.backward()
    opt.step()
    after = policy.encoder.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before)  # BN running stats included

    trainable = TFDBCPolicy(make_config(freeze_encoder=False, encoder_lr=1e-5))
    groups = trainable.get_optim_params()
    assert groups[1]["lr"] == 1e-5 and len(groups[1]["params"]) == len(list(trainable.encoder.parameters()))
    trainable.train()
    assert trainable.encoder.training and not trainable.cache_active


def test_embedding_cache_hit_miss_and_invalidation(caplog):
    policy = TFDBCPolicy(make_config()).train()
    batch = make_batch(b=4, index=[10, 11, 12, 13])
    with torch.no_grad():
        reference = policy.encoder(batch["observation.image"])
        first = policy.features(batch)
    assert policy.cache.misses == 4 and policy.cache.hits == 0 and len(policy.cache) == 4
    torch.testing.assert_close(first[:, :512], reference, rtol=0, atol=0)

    mixed = make_batch(b=4, index=[12, 13, 500, 11])  # three known frames, one new (and a larger index)
    mixed["observation.image"][:2] = batch["observation.image"][2:]
    mixed["observation.image"][3] = batch["observation.image"][1]
    calls = []
    handle = policy.encoder.register_forward_hook(lambda m, i, o: calls.append(i[0].shape[0]))
    with torch.no_grad():
        out = policy.features(mixed)
    handle.remove()
    assert calls == [1]  # only the new frame went through the encoder
    assert policy.cache.hits == 3 and policy.cache.misses == 5
    torch.testing.assert_close(out[:2, :512], reference[2:], rtol=0, atol=0)
    torch.testing.assert_close(out[3, :512], reference[1], rtol=0, atol=0)

    augmented = make_batch(b=4, index=[10, 11, 12, 13])  # same frames, other pixels: augmentation
    with caplog.at_level(logging.WARNING), torch.no_grad():
        out = policy.features(augmented)
        fresh = policy.encoder(augmented["observation.image"])
    torch.testing.assert_close(out[:, :512], fresh, rtol=0, atol=0)
    assert policy.cache.invalidations == 4 and not policy.cache_active and len(policy.cache) == 0
    assert "pixels of frame index 10" in caplog.text and "switched off" in caplog.text

    no_cache = TFDBCPolicy(make_config(embedding_cache=False))
    with torch.no_grad():
        no_cache.features(batch)
    assert len(no_cache.cache) == 0


def test_cache_fingerprint_sees_small_changes():
    cache = EmbeddingCache()
    images = torch.rand(2, 3, 224, 224)
    shifted = torch.roll(images, shifts=1, dims=-1)
    assert torch.equal(cache.fingerprint(images), cache.fingerprint(images.clone()))
    assert not torch.isclose(cache.fingerprint(images), cache.fingerprint(shifted), rtol=1e-6).any()
    assert not torch.isclose(cache.fingerprint(images), cache.fingerprint(images * 0.99), rtol=1e-6).any()


def test_select_action_and_chunks():
    policy = TFDBCPolicy(make_config(chunk_size=4, n_action_steps=2)).eval()
    obs = {k: v[:1] for k, v in make_batch().items() if k.startswith("observation")}
    with torch.no_grad():
        chunk = policy.predict_action_chunk(obs)
    assert chunk.shape == (1, 4, 4)
    a0 = policy.select_action(obs)
    a1 = policy.select_action(obs)
    assert a0.shape == (1, 4)
    torch.testing.assert_close(a0, chunk[:, 0])
    torch.testing.assert_close(a1, chunk[:, 1])
    assert len(policy._action_queue) == 0
    policy.reset()
    torch.testing.assert_close(policy.select_action(obs), chunk[:, 0])


def test_eval_autocast_casts_the_weights_once_with_autocasts_numbers():
    policy = TFDBCPolicy(make_config(eval_autocast="bfloat16")).eval()
    keys = set(policy.state_dict())
    obs = {k: v[:2] for k, v in make_batch().items() if k.startswith("observation")}

    def plain_autocast() -> torch.Tensor:  # autocast over the float32 encoder, casting weights every call
        policy.eval_encoder.set_layout(torch.channels_last)
        with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
            return policy.predict_action_chunk(obs)[:, 0].float()

    expected = plain_autocast()
    policy.eval_encoder.set_layout(torch.contiguous_format)
    with torch.inference_mode():  # as LeRobot's rollout selects actions (and the layout changes in it)
        action = policy.select_action(obs)
    assert torch.equal(action, expected)
    assert action.dtype == torch.float32 and not policy.eval_encoder.active
    assert not any(p.is_inference() for p in policy.encoder.parameters())  # still trainable, versioned
    lowp = policy.eval_encoder.lowp
    convs = [m for m in lowp.modules() if isinstance(m, nn.Conv2d)]
    assert convs and all(m.weight.dtype == torch.bfloat16 for m in convs)
    assert all(p.dtype == torch.float32 for p in policy.encoder.parameters())  # the policy's own: untouched
    assert set(policy.state_dict()) == keys  # the copy is no submodule: never saved
    with torch.inference_mode():
        assert torch.equal(policy.select_action(obs), expected)
    assert policy.eval_encoder.lowp is lowp  # made once per episode
    with torch.no_grad():  # the weights change in place (as load_state_dict changes them), mid-episode:
        next(policy.encoder.parameters()).mul_(0.5)  # a new copy, new actions
    expected = plain_autocast()
    with torch.inference_mode():
        action = policy.select_action(obs)
    assert policy.eval_encoder.lowp is not lowp and torch.equal(action, expected)
    lowp = policy.eval_encoder.lowp
    with torch.no_grad():  # a write through `.data` moves no version counter: seen at the next episode
        next(policy.encoder.parameters()).data.mul_(2.0)
    expected = plain_autocast()
    policy.reset()
    assert policy.eval_encoder.lowp is None
    with torch.inference_mode():
        assert torch.equal(policy.select_action(obs), expected)
    assert policy.eval_encoder.lowp is not lowp
    full = TFDBCPolicy(make_config()).eval()  # no eval_autocast: no copy
    full.load_state_dict(policy.state_dict())
    full.select_action(obs)
    assert full.eval_encoder.lowp is None


def test_other_camera_size_is_resized_with_one_warning(caplog):
    policy = TFDBCPolicy(make_config())
    with caplog.at_level(logging.WARNING):
        for _ in range(3):
            action = policy.select_action(
                {"observation.image": torch.rand(1, 3, 480, 480), "observation.state": torch.zeros(1, 4)}
            )
            policy.reset()
    assert action.shape == (1, 4)
    warnings = [
        r for r in caplog.records if "gives 480x480 images but the policy was trained on 64x64" in r.message
    ]
    assert len(warnings) == 1
    caplog.clear()
    with caplog.at_level(logging.WARNING):
        policy.select_action(
            {"observation.image": torch.rand(1, 3, 48, 96), "observation.state": torch.zeros(1, 4)}
        )
    assert "aspect ratio" not in caplog.text  # already warned for this camera
    wide = TFDBCPolicy(make_config()).fit_image("observation.image", torch.rand(1, 3, 48, 96))
    assert wide.shape == (1, 3, SIZE, SIZE)


def test_proprio_switch():
    assert TFDBCPolicy(make_config()).head.norm.num_features == 516
    assert TFDBCPolicy(make_config(use_proprio=False)).head.norm.num_features == 512
    no_state = TFDBCPolicy(make_config(drop_inputs=["observation.state"]))  # auto: absent -> not used
    assert no_state.head.norm.num_features == 512
    with pytest.raises(ValueError, match=r"`use_proprio=true` but the data has no `observation.state`"):
        TFDBCPolicy(make_config(use_proprio=True, drop_inputs=["observation.state"]))


def test_two_cameras_are_concatenated_in_order():
    extra = {"observation.images.wrist": PolicyFeature(FeatureType.VISUAL, (3, SIZE, SIZE))}
    policy = TFDBCPolicy(
        make_config(extra_inputs=extra, image_keys=["observation.images.wrist", "observation.image"])
    )
    assert policy.head.norm.num_features == 2 * 512 + 4
    batch = make_batch(b=2)
    batch["observation.images.wrist"] = torch.rand(2, 3, SIZE, SIZE)
    with torch.no_grad():
        feats = policy.features(batch)
        wrist = policy.encoder(batch["observation.images.wrist"])
    torch.testing.assert_close(feats[:, :512], wrist, rtol=0, atol=0)


@pytest.mark.parametrize(
    "overrides, match",
    [
        (
            {"image_keys": ["observation.images.top"]},
            r"`image_keys` names cameras the data does not have: \['observation.images.top'\]",
        ),
        (
            {
                "extra_inputs": {
                    "observation.images.depth": PolicyFeature(FeatureType.VISUAL, (1, SIZE, SIZE))
                },
                "image_keys": ["observation.images.depth"],
            },
            r"camera `observation.images.depth` has shape \(1, 64, 64\).*3 channels",
        ),
        ({"drop_inputs": ["observation.image"]}, r"needs at least one camera"),
        (
            {"encoder": "resnet-18", "encoder_weights": None},
            r"`encoder` 'resnet-18' is neither a backbone name .* nor a Hub repo id",
        ),
        ({"encoder": "r3m-resnet18", "encoder_weights": "/nope/model.pt"}, r"/nope/model.pt"),
    ],
    ids=["missing-camera", "one-channel", "no-camera", "bad-encoder", "missing-weights"],
)
def test_bad_configurations_are_named(overrides, match):
    with pytest.raises((ValueError, FileNotFoundError), match=match):
        TFDBCPolicy(make_config(**overrides))


def test_config_checks():
    with pytest.raises(ValueError, match=r"`n_action_steps` must be between 1 and `chunk_size`"):
        make_config(chunk_size=2, n_action_steps=3)
    with pytest.raises(ValueError, match=r"`activation` must be one of"):
        make_config(activation="sigmoid")
    from lerobot.configs import NormalizationMode

    with pytest.raises(ValueError, match=r"must be IDENTITY: the encoder normalises images itself"):
        make_config(normalization_mapping={"VISUAL": NormalizationMode.MEAN_STD})


def test_processors_keep_lerobots_step_names_and_round_trip(tmp_path):
    cfg = make_config()
    stats = {
        "observation.image": {"mean": torch.full((3, 1, 1), 0.5), "std": torch.full((3, 1, 1), 0.2)},
        "observation.state": {"mean": torch.ones(4), "std": torch.full((4,), 2.0)},
        "action": {"mean": torch.tensor([0.1, -0.2, 0.3, 0.0]), "std": torch.tensor([0.5, 0.5, 2.0, 1.0])},
    }
    pre, post = make_tfd_bc_pre_post_processors(cfg, dataset_stats=stats)
    names = [type(s).__name__ for s in pre.steps]
    assert names == [
        "RenameObservationsProcessorStep",
        "AddBatchDimensionProcessorStep",
        "DeviceProcessorStep",
        "NormalizerProcessorStep",
    ]
    assert [type(s).__name__ for s in post.steps] == ["UnnormalizerProcessorStep", "DeviceProcessorStep"]
    pre.save_pretrained(tmp_path)  # the saved registry names are what lerobot-eval's overrides address
    post.save_pretrained(tmp_path)
    saved = json.loads((tmp_path / "policy_preprocessor.json").read_text())
    assert [s["registry_name"] for s in saved["steps"]] == [
        "rename_observations_processor",
        "to_batch_processor",
        "device_processor",
        "normalizer_processor",
    ]
    saved_post = json.loads((tmp_path / "policy_postprocessor.json").read_text())
    assert [s["registry_name"] for s in saved_post["steps"]] == ["unnormalizer_processor", "device_processor"]

    image = torch.rand(3, SIZE, SIZE)
    out = pre(
        {
            "observation.image": image,
            "observation.state": torch.tensor([3.0, 1.0, 1.0, 1.0]),
            "action": torch.tensor([0.6, 0.3, 4.3, 1.0]),
        }
    )
    torch.testing.assert_close(out["observation.image"][0], image, rtol=0, atol=0)  # VISUAL untouched
    torch.testing.assert_close(out["observation.state"][0], torch.tensor([1.0, 0.0, 0.0, 0.0]))
    torch.testing.assert_close(out["action"][0], torch.tensor([1.0, 1.0, 2.0, 1.0]))
    torch.testing.assert_close(post(out["action"]), torch.tensor([[0.6, 0.3, 4.3, 1.0]]))

    pre2, post2 = make_pre_post_processors(
        cfg,
        pretrained_path=str(tmp_path),
        preprocessor_overrides={
            "device_processor": {"device": "cpu"},
            "rename_observations_processor": {"rename_map": {}},
        },
    )
    assert [type(s).__name__ for s in pre2.steps] == names
    torch.testing.assert_close(post2(out["action"]), torch.tensor([[0.6, 0.3, 4.3, 1.0]]))


@pytest.mark.lerobot_compat
def test_save_and_load_never_reread_the_encoder_source(tmp_path):
    """A saved policy rebuilds its encoder from config.json + model.safetensors alone: delete the original
    checkpoint, point `encoder` at a Hub id that is nowhere, and loading (offline) still gives the same
    weights."""
    import torchvision

    net = torchvision.models.resnet18(weights=None)
    torch.save(
        {"r3m": {f"module.convnet.{k}": v for k, v in net.state_dict().items() if not k.startswith("fc.")}},
        tmp_path / "model.pt",
    )
    policy = TFDBCPolicy(make_config(encoder_weights=str(tmp_path / "model.pt")))
    assert policy.config.resolved_encoder["source_checkpoint"] == str(tmp_path / "model.pt")
    torch.testing.assert_close(policy.encoder.backbone.convnet.conv1.weight, net.conv1.weight, rtol=0, atol=0)
    policy.save_pretrained(tmp_path / "policy")
    (tmp_path / "model.pt").unlink()
    config = json.loads((tmp_path / "policy" / "config.json").read_text())
    assert config["type"] == "tfd_bc" and config["resolved_encoder"]["backbone"] == "r3m-resnet18"
    config["encoder"] = "nobody/not-on-any-hub"
    (tmp_path / "policy" / "config.json").write_text(json.dumps(config))

    code = (
        "import torch, lerobot_tfd.policies\n"
        "from lerobot_tfd.policies.tfd_bc import TFDBCPolicy\n"
        f"p = TFDBCPolicy.from_pretrained({str(tmp_path / 'policy')!r})\n"
        f"torch.save(p.state_dict(), {str(tmp_path / 'loaded.pt')!r})\n"
    )
    env = dict(
        os.environ, HF_HUB_OFFLINE="1", HF_HUB_CACHE=str(tmp_path / "empty_cache"), PYTHONPATH=str(REPO_ROOT)
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
    assert out.returncode == 0, out.stderr
    loaded = torch.load(tmp_path / "loaded.pt")
    ours = policy.state_dict()
    assert loaded.keys() == ours.keys()
    assert all(torch.equal(loaded[k], ours[k]) for k in ours)


@pytest.mark.lerobot_compat
def test_saved_policy_integrity(tmp_path):
    """The weights' content hash is in config.json and checked at load: an overwritten or truncated
    model.safetensors is refused naming it; a config that lost what rebuilds the encoder exactly is refused
    saying which field and how to repair it (never rebuilt at another size); a config that is not JSON is
    named."""
    from lerobot_tfd.integrity import IntegrityError, sha256_file

    policy = TFDBCPolicy(make_config())
    policy.save_pretrained(tmp_path / "policy")
    weights, config_path = tmp_path / "policy" / "model.safetensors", tmp_path / "policy" / "config.json"
    config = json.loads(config_path.read_text())
    assert config["weights_sha256"] == sha256_file(weights)
    good = weights.read_bytes()
    loaded = TFDBCPolicy.from_pretrained(tmp_path / "policy")
    ours, theirs = policy.state_dict(), loaded.state_dict()
    assert ours.keys() == theirs.keys() and all(torch.equal(ours[k], theirs[k]) for k in ours)

    weights.write_bytes(good[:4096] + b"\x7f" * 4096 + good[8192:])
    with pytest.raises(IntegrityError, match=r"model\.safetensors: its content .* damaged or incomplete"):
        TFDBCPolicy.from_pretrained(tmp_path / "policy")
    weights.write_bytes(good[:-2048])
    with pytest.raises(IntegrityError, match=r"model\.safetensors: its content"):
        TFDBCPolicy.from_pretrained(tmp_path / "policy")
    config_path.write_text(json.dumps({k: v for k, v in config.items() if k != "weights_sha256"}))
    with pytest.raises(IntegrityError, match=r"model\.safetensors: not a readable safetensors file"):
        TFDBCPolicy.from_pretrained(tmp_path / "policy")
    weights.write_bytes(good)

    no_size = {"resolved_encoder": {**config["resolved_encoder"], "image_size": None}}
    for field, edit in (
        ("`resolved_encoder`", {"resolved_encoder": None}),
        ("`resolved_encoder.image_size`", no_size),
    ):
        config_path.write_text(json.dumps(config | edit | {"encoder_image_size": None}))
        with pytest.raises(
            ValueError, match=rf"has no {field}: its encoder cannot be rebuilt exactly.*Repair it"
        ):
            TFDBCPolicy.from_pretrained(tmp_path / "policy")
    config_path.write_text(json.dumps(config)[:-20])
    with pytest.raises(IntegrityError, match=r"config\.json: this tfd_bc policy config is not valid JSON"):
        TFDBCPolicy.from_pretrained(tmp_path / "policy")


def test_encoder_from_a_saved_directory(tmp_path):
    TFDEncoder.from_backbone("r3m-resnet18", image_size=SIZE).save_pretrained(tmp_path / "run" / "encoder")
    saved = {"encoder_weights": None}  # a saved encoder carries its weights
    policy = TFDBCPolicy(make_config(encoder=str(tmp_path / "run"), encoder_image_size=None, **saved))
    assert policy.encoder.image_size == SIZE and policy.config.encoder_image_size == SIZE
    with pytest.raises(ValueError, match=r"was saved at image_size=64; it cannot run at 128"):
        TFDBCPolicy(make_config(encoder=str(tmp_path / "run"), encoder_image_size=128, **saved))
    with pytest.raises(ValueError, match=r"holds no saved TFDEncoder"):
        TFDBCPolicy(make_config(encoder=str(tmp_path), **saved))


def test_model_card_names_the_encoder(monkeypatch):
    from huggingface_hub import ModelCard

    validated = []  # ModelCard.validate posts the card to the Hub: the network boundary, replaced here
    monkeypatch.setattr(ModelCard, "validate", lambda self, *a, **k: validated.append(self))
    policy = TFDBCPolicy(make_config())
    card = policy.generate_model_card("local/demo", "tfd_bc", None, None)
    text = str(card)
    assert (
        "## Visual encoder" in text
        and "`r3m-resnet18`" in text
        and "frozen during behaviour cloning: yes" in text
    )
    assert "library_name: lerobot" in text and len(validated) == 1


def test_a_backbone_without_weights_is_refused_naming_the_option():
    with pytest.raises(
        MissingWeightsError, match=r"'r3m-resnet18' has no pretrained weights installed"
    ) as err:
        TFDBCPolicy(make_config(encoder_weights=None))
    assert "--policy.encoder_weights=<its original checkpoint>" in str(err.value)
    assert "--policy.encoder_weights=random" in str(err.value)


def test_random_weights_on_purpose_are_recorded_and_a_saved_policy_reloads_without_them(
    tmp_path, monkeypatch
):
    from huggingface_hub import ModelCard

    monkeypatch.setattr(ModelCard, "validate", lambda self, *a, **k: None)  # the Hub's endpoint
    policy = TFDBCPolicy(make_config())
    assert policy.config.resolved_encoder["weights"] == "random"
    assert "tfd-encoder-random-weights" in policy.config.tags  # what LeRobot 0.7's pushed card shows
    card = str(policy.generate_model_card("local/demo", "tfd_bc", None, None))
    assert "- weights: randomly initialised, on purpose: --policy.encoder_weights=random" in card
    policy.save_pretrained(tmp_path / "policy")
    loaded = TFDBCPolicy.from_pretrained(tmp_path / "policy")
    assert loaded.config.resolved_encoder == policy.config.resolved_encoder
    # a policy saved before `encoder_weights` was required (no weights named, no record of random ones)
    config_path = tmp_path / "policy" / "config.json"
    config = json.loads(config_path.read_text())
    config["encoder_weights"] = None
    config["resolved_encoder"].pop("weights")
    config_path.write_text(json.dumps(config))
    old = TFDBCPolicy.from_pretrained(tmp_path / "policy")
    ours, theirs = policy.state_dict(), old.state_dict()
    assert all(torch.equal(ours[k], theirs[k]) for k in ours)
    assert "source checkpoint: `none`" in str(old.generate_model_card("local/demo", "tfd_bc", None, None))


@pytest.mark.lerobot_compat
def test_discovered_by_lerobot_cli_without_flags():
    out = subprocess.run(
        [str(Path(sys.executable).parent / "lerobot-train"), "--policy.type=tfd_bc", "--help"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.returncode == 0, out.stderr[-2000:]
    assert "--policy.encoder" in out.stdout and "--policy.freeze_encoder" in out.stdout
    from importlib.metadata import distribution

    dist = distribution("lerobot_policy_tfd")
    assert dist.metadata["Name"].startswith("lerobot_policy_")


@pytest.mark.lerobot_compat
def test_config_dtype_is_the_parameters_dtype():
    """LeRobot 0.7's `dtype` field (parameter storage): a bfloat16 tfd_bc trains a step and acts in bfloat16.
    LeRobot 0.6 has no such field; the policy stays in float32 there."""
    from lerobot_tfd.compat import LEROBOT_07

    if not LEROBOT_07:
        assert (
            not hasattr(make_config(), "dtype")
            and TFDBCPolicy(make_config()).head.out.weight.dtype == torch.float32
        )
        return
    policy = TFDBCPolicy(make_config(dtype=torch.bfloat16))
    assert {p.dtype for p in policy.parameters()} == {torch.bfloat16}
    loss, _ = policy.forward(make_batch())
    loss.backward()
    assert torch.isfinite(loss) and policy.head.out.weight.grad.dtype == torch.bfloat16
    action = policy.select_action({k: v for k, v in make_batch(b=2).items() if k.startswith("observation")})
    assert action.shape == (2, 4) and action.dtype == torch.bfloat16
