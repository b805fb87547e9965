"""`lerobot-tfd-embed` and `tfd_bc` on its datasets: the embeddings are the encoder's, training from them equals
training from the images with the cache, the loader decodes nothing, other encoders are refused, an interrupted
pass resumes, and a policy trained on embeddings acts like one trained on images."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from lerobot_tfd import TFDEncoder
from lerobot_tfd.datasets import embed as embed_mod
from lerobot_tfd.datasets.embed import EmbedConfig, EmbeddingsMismatchError, embed_dataset
from lerobot_tfd.datasets.metaworld_record import RecordConfig, record_metaworld

SIZE = 48
BIN = Path(sys.executable).parent


@pytest.fixture(scope="module")
def demos(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("demos") / "drawer"
    return record_metaworld(
        RecordConfig(repo_id="local/drawer", root=str(root), n_episodes=2, image_size=SIZE, render="fast")
    )


@pytest.fixture(scope="module")
def encoder_dir(tmp_path_factory) -> Path:
    """A fixed encoder (saved once), so that the embedding pass and every policy use the very same weights."""
    torch.manual_seed(3)
    path = tmp_path_factory.mktemp("enc") / "encoder"
    TFDEncoder.from_backbone("r3m-resnet18", image_size=SIZE).save_pretrained(path)
    return path


@pytest.fixture(scope="module")
def embedded(demos, encoder_dir, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("emb") / "drawer_emb"
    return embed_dataset(
        EmbedConfig(
            repo_id="local/drawer",
            root=str(demos),
            encoder=str(encoder_dir),
            out_root=str(out),
            out_repo_id="local/drawer_emb",
            num_workers=0,
            batch_size=16,
        )  # fmt: skip
    )


def _dataset(repo_id: str, root: Path):  # noqa: ANN202
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    return LeRobotDataset(repo_id, root=root, delta_timestamps={"action": [0.0]})


@pytest.mark.lerobot_compat
def test_the_embeddings_are_the_encoders_and_the_images_are_gone(demos, encoder_dir, embedded):
    source, emb = _dataset("local/drawer", demos), _dataset("local/drawer_emb", embedded)
    assert emb.meta.camera_keys == [] and "observation.image" not in emb.meta.features  # nothing to decode
    assert tuple(emb.meta.features["observation.embeddings.image"]["shape"]) == (512,)
    assert (emb.num_frames, emb.num_episodes) == (source.num_frames, source.num_episodes)
    record = json.loads((embedded / "meta" / "tfd_embeddings.json").read_text())
    encoder = TFDEncoder.from_pretrained(encoder_dir)
    assert record["encoder"] == encoder.identity() | {"encoder": str(encoder_dir)}
    assert record["cameras"] == {
        "observation.image": {"embedding_key": "observation.embeddings.image", "shape": [3, SIZE, SIZE]}
    }
    assert (embedded / "meta" / "tfd_record.json").is_file()  # the view record travels with the copy
    with torch.inference_mode():
        for i in (0, 7, emb.num_frames - 1):
            want = encoder(source[i]["observation.image"][None])[0]
            torch.testing.assert_close(emb[i]["observation.embeddings.image"], want, rtol=1e-5, atol=1e-5)
            for key in ("observation.state", "action", "index", "episode_index"):
                torch.testing.assert_close(emb[i][key], source[i][key])


def _train(
    repo_id: str, root: Path, encoder: str, steps: int = 30, seed: int = 0
) -> tuple[list[float], object]:
    """LeRobot's own training step on the dataset, as `lerobot-train` takes it (same seed: same init, same batches)."""
    from accelerate import Accelerator
    from lerobot.policies.factory import make_policy
    from lerobot.scripts.lerobot_train import update_policy

    from lerobot_tfd.benchmark import train_tracker
    from lerobot_tfd.policies.tfd_bc import TFDBCConfig, make_tfd_bc_pre_post_processors

    dataset = _dataset(repo_id, root)
    torch.manual_seed(seed)
    policy = make_policy(TFDBCConfig(encoder=encoder, device="cpu", push_to_hub=False), ds_meta=dataset.meta)
    pre, _ = make_tfd_bc_pre_post_processors(policy.config, dataset.meta.stats)
    optimizer = policy.config.get_optimizer_preset().build(policy.get_optim_params())
    tracker = train_tracker(8, dataset)
    loader = torch.utils.data.DataLoader(
        dataset, batch_size=8, shuffle=True, drop_last=True, generator=torch.Generator().manual_seed(seed)
    )
    losses, batches = [], iter(loader)
    accelerator = Accelerator(cpu=True)
    for _ in range(steps):
        try:
            batch = next(batches)
        except StopIteration:
            batches = iter(loader)
            batch = next(batches)
        tracker, _ = update_policy(tracker, policy, pre(batch), optimizer, 10.0, accelerator=accelerator)
        losses.append(float(tracker.loss.val))
    return losses, policy


@pytest.mark.lerobot_compat
def test_training_from_embeddings_equals_training_from_images_with_the_cache(demos, encoder_dir, embedded):
    """Same seed, same batches: the loss curve from the embedded copy is the one from the images (the cache
    fills on the first pass), to float tolerance -- and the two policies then act alike on the same frames."""
    from_images, image_policy = _train("local/drawer", demos, str(encoder_dir))
    from_embeddings, emb_policy = _train("local/drawer_emb", embedded, str(encoder_dir))
    assert (
        image_policy.cache.hits > 0 and len(from_images) == len(from_embeddings) == 30
    )  # 23 batches an epoch
    assert from_embeddings == pytest.approx(from_images, rel=1e-4, abs=1e-6)
    assert emb_policy.config.embedding_keys == {"observation.image": "observation.embeddings.image"}
    assert set(emb_policy.config.input_features) == set(image_policy.config.input_features)
    # at evaluation a policy trained on embeddings encodes the env's frames: same weights, same actions
    emb_policy.load_state_dict(image_policy.state_dict())
    frames = {"observation.image": torch.rand(3, 3, SIZE, SIZE), "observation.state": torch.randn(3, 4)}
    image_policy.reset(), emb_policy.reset()
    torch.testing.assert_close(
        emb_policy.select_action(frames), image_policy.select_action(frames), rtol=0, atol=0
    )


def test_embeddings_of_another_encoder_or_edited_are_refused(demos, encoder_dir, embedded, tmp_path):
    from lerobot.policies.factory import make_policy

    from lerobot_tfd.policies.tfd_bc import TFDBCConfig

    meta = _dataset("local/drawer_emb", embedded).meta

    def build(**kw):  # noqa: ANN202
        return make_policy(TFDBCConfig(device="cpu", push_to_hub=False, **kw), ds_meta=meta)

    with pytest.raises(
        EmbeddingsMismatchError, match=rf"dataset {embedded}: its embeddings were made by encoder"
    ):
        build(encoder="r3m-resnet18", encoder_image_size=SIZE)  # another (random) set of weights
    with pytest.raises(EmbeddingsMismatchError, match=r"image_size: 48 vs 64"):
        build(encoder="r3m-resnet18", encoder_image_size=64)
    with pytest.raises(
        EmbeddingsMismatchError, match=r"--policy.freeze_encoder=false fine-tunes the encoder"
    ):
        build(encoder=str(encoder_dir), freeze_encoder=False)

    edited = tmp_path / "edited"
    shutil.copytree(embedded, edited)
    record_path = edited / "meta" / "tfd_embeddings.json"
    record = json.loads(record_path.read_text())
    record["encoder"]["weights_sha256"] = "0" * 64  # the record no longer matches the weights
    record_path.write_text(json.dumps(record))
    edited_meta = _dataset("local/drawer_emb", edited).meta
    with pytest.raises(EmbeddingsMismatchError, match=r"weights_sha256: '0000"):
        make_policy(
            TFDBCConfig(encoder=str(encoder_dir), device="cpu", push_to_hub=False), ds_meta=edited_meta
        )
    record["encoder"]["weights_sha256"] = json.loads((embedded / "meta" / "tfd_embeddings.json").read_text())[
        "encoder"
    ]["weights_sha256"]
    record["cameras"] = {}
    record_path.write_text(json.dumps(record))
    with pytest.raises(
        EmbeddingsMismatchError, match=r"edited: its meta/tfd_embeddings.json names no camera"
    ):
        make_policy(
            TFDBCConfig(encoder=str(encoder_dir), device="cpu", push_to_hub=False), ds_meta=edited_meta
        )


def test_embeddings_of_some_cameras_only_are_refused_naming_the_camera():
    from lerobot.configs import FeatureType, PolicyFeature

    from lerobot_tfd.policies.tfd_bc import TFDBCConfig
    from lerobot_tfd.policies.tfd_bc.modeling_tfd_bc import adopt_embeddings

    cameras = {"observation.images.main": PolicyFeature(FeatureType.VISUAL, (3, SIZE, SIZE)),
               "observation.images.wrist": PolicyFeature(FeatureType.VISUAL, (3, SIZE, SIZE))}  # fmt: skip
    cfg = TFDBCConfig(device="cpu", push_to_hub=False, input_features=dict(cameras),
                      output_features={"action": PolicyFeature(FeatureType.ACTION, (4,))})  # fmt: skip
    record = {"cameras": {"observation.images.main": {"embedding_key": "observation.embeddings.main",
                                                      "shape": [3, SIZE, SIZE]}}}  # fmt: skip
    with pytest.raises(
        EmbeddingsMismatchError,
        match=r"dataset ds has embeddings of cameras \['observation.images.main'\] but not of "
        r"\['observation.images.wrist'\], which the policy uses",
    ):
        adopt_embeddings(cfg, record, "ds")
    cfg.image_keys = ["observation.images.main"]  # the camera it has: fine
    adopt_embeddings(cfg, record, "ds")
    assert cfg.embedding_keys == {"observation.images.main": "observation.embeddings.main"}


def test_an_interrupted_pass_resumes_and_never_looks_complete(
    demos, encoder_dir, embedded, tmp_path, monkeypatch
):
    out = tmp_path / "resumed"
    cfg = EmbedConfig(repo_id="local/drawer", root=str(demos), encoder=str(encoder_dir), out_root=str(out),
                      num_workers=0, chunk_frames=64)  # fmt: skip
    real, calls = embed_mod._embed_chunk, []

    def crash_on_the_third(*args, **kwargs):  # noqa: ANN202
        calls.append(args[3])
        if len(calls) == 3:
            raise KeyboardInterrupt("simulated interruption")
        return real(*args, **kwargs)

    monkeypatch.setattr(embed_mod, "_embed_chunk", crash_on_the_third)
    with pytest.raises(KeyboardInterrupt):
        embed_dataset(cfg)
    work = out.with_name(f".{out.name}.embed-work")
    assert not out.exists() and sorted(p.name for p in work.glob("chunk-*")) == [
        "chunk-000000000.safetensors",
        "chunk-000000064.safetensors",
    ]
    calls.clear()
    monkeypatch.setattr(embed_mod, "_embed_chunk", lambda *a, **k: (calls.append(a[3]), real(*a, **k))[1])
    embed_dataset(cfg)
    assert calls[0] == 128 and not work.exists()  # only the chunks that were missing were encoded
    a, b = _dataset("x", out), _dataset("y", embedded)
    for i in range(0, a.num_frames, 37):
        torch.testing.assert_close(a[i]["observation.embeddings.image"], b[i]["observation.embeddings.image"])
    with pytest.raises(
        FileExistsError, match=r"already exists; choose another --root or pass --overwrite=true"
    ):
        embed_dataset(cfg)


def test_fanuc_two_cameras_and_a_hub_id_read_from_lerobots_cache(tmp_path, monkeypatch, encoder_dir):
    """The Fanuc conversion (two cameras + state) embeds both cameras; the source named by its Hub id alone is
    read offline from LeRobot's cache (HF_LEROBOT_HOME/<repo_id>), where a Hub download puts it."""
    from lerobot_tfd.datasets.fanuc import FanucConfig, convert
    from tests.fanuc_fixtures import REAL_FIXTURE

    home = tmp_path / "lerobot_home"
    converted, _ = convert(FanucConfig(src=str(REAL_FIXTURE), repo_id="user/fanuc", root=str(home / "user" / "fanuc"),
                                       video=False))  # fmt: skip
    code = (
        "from lerobot_tfd.datasets.embed import EmbedConfig, embed_dataset\n"
        f"embed_dataset(EmbedConfig(repo_id='user/fanuc', encoder={str(encoder_dir)!r}, num_workers=0))\n"
    )
    env = dict(
        os.environ, HF_LEROBOT_HOME=str(home), HF_HUB_OFFLINE="1", PYTHONPATH=str(Path(__file__).parents[2])
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    emb_root = home / "user" / "fanuc_emb"
    record = json.loads((emb_root / "meta" / "tfd_embeddings.json").read_text())
    assert sorted(record["cameras"]) == ["observation.images.main", "observation.images.wrist"]
    info = json.loads((emb_root / "meta" / "info.json").read_text())["features"]
    assert (
        info["observation.embeddings.main"]["shape"] == info["observation.embeddings.wrist"]["shape"] == [512]
    )
    assert "observation.images.main" not in info and info["observation.state"]["shape"] == [7]
    assert converted.exists()


def test_the_cli_refuses_what_it_cannot_embed(tmp_path, demos):
    env = dict(os.environ, HF_HUB_OFFLINE="1")
    args = [str(BIN / "lerobot-tfd-embed"), "--repo_id=local/drawer", f"--root={demos}", "--encoder=mvp-vits16",
            "--encoder_image_size=40", f"--out_root={tmp_path / 'x'}"]  # fmt: skip
    out = subprocess.run(args, capture_output=True, text=True, env=env, timeout=300)
    assert out.returncode != 0 and "`image_size` must be a multiple of the patch size 16" in out.stderr
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    features = dict(LeRobotDatasetMetadata("local/drawer", root=demos).features)
    features["observation.image"] = dict(
        features["observation.image"], shape=[SIZE, SIZE, 1]
    )  # a depth camera
    with pytest.raises(
        EmbeddingsMismatchError,
        match=r"dataset d: cameras \{'observation.image': \(1, 48, 48\)\} are not RGB",
    ):
        embed_mod.check_rgb(features, ["observation.image"], "d")
