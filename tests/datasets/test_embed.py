"""`lerobot-tfd-embed` and `tfd_bc` on its datasets: the embeddings are the encoder's, training from them
equals training from the images with the cache, the loader decodes nothing, other encoders are refused, an
interrupted pass resumes, a policy trained on embeddings acts like one trained on images, and bad input (an
output over its source, a missing root, a backbone without weights) is refused before anything is touched."""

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
from lerobot_tfd.datasets.embed import EmbedConfig, embed_dataset
from lerobot_tfd.datasets.metaworld_record import RecordConfig, record_metaworld
from lerobot_tfd.encoders import MissingWeightsError
from lerobot_tfd.policies.embeddings import EmbeddingsMismatchError, adopt_embeddings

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
        )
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
    """LeRobot's own training step on the dataset, as `lerobot-train` takes it (same seed: same init, same
    batches)."""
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
    # 23 batches an epoch
    assert image_policy.cache.hits > 0 and len(from_images) == len(from_embeddings) == 30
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
        build(encoder="r3m-resnet18", encoder_weights="random", encoder_image_size=SIZE)  # other weights
    with pytest.raises(EmbeddingsMismatchError, match=r"image_size: 48 vs 64"):
        build(encoder="r3m-resnet18", encoder_weights="random", encoder_image_size=64)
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

    image = PolicyFeature(FeatureType.VISUAL, (3, SIZE, SIZE))
    cameras = {"observation.images.main": image, "observation.images.wrist": image}
    actions = {"action": PolicyFeature(FeatureType.ACTION, (4,))}
    cfg = TFDBCConfig(device="cpu", push_to_hub=False, input_features=dict(cameras), output_features=actions)
    main = {"embedding_key": "observation.embeddings.main", "shape": [3, SIZE, SIZE]}
    record = {"cameras": {"observation.images.main": main}}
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
    cfg = EmbedConfig(
        repo_id="local/drawer",
        root=str(demos),
        encoder=str(encoder_dir),
        out_root=str(out),
        num_workers=0,
        chunk_frames=64,
    )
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
        FileExistsError, match=r"already exists; choose another --out_root or pass --overwrite=true"
    ):
        embed_dataset(cfg)


def test_fanuc_two_cameras_and_a_hub_id_read_from_lerobots_cache(tmp_path, monkeypatch, encoder_dir):
    """The Fanuc conversion (two cameras + state) embeds both cameras; the source named by its Hub id alone
    is read offline from LeRobot's cache (HF_LEROBOT_HOME/<repo_id>), where a Hub download puts it."""
    from lerobot_tfd.datasets.fanuc import FanucConfig, convert
    from tests.fanuc_fixtures import REAL_FIXTURE

    home = tmp_path / "lerobot_home"
    fanuc = FanucConfig(
        src=str(REAL_FIXTURE), repo_id="user/fanuc", root=str(home / "user" / "fanuc"), video=False
    )
    converted, _ = convert(fanuc)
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
    args = [
        str(BIN / "lerobot-tfd-embed"),
        "--repo_id=local/drawer",
        f"--root={demos}",
        "--encoder=mvp-vits16",
        "--encoder_weights=random",
        "--encoder_image_size=40",
        f"--out_root={tmp_path / 'x'}",
    ]
    out = subprocess.run(args, capture_output=True, text=True, env=env, timeout=300)
    assert out.returncode == 1 and "Traceback" not in out.stderr, out.stderr[-3000:]
    last = out.stderr.strip().splitlines()[-1]
    assert (
        last.startswith("lerobot-tfd-embed: ")
        and "`image_size` must be a multiple of the patch size 16" in last
    )
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    features = dict(LeRobotDatasetMetadata("local/drawer", root=demos).features)
    # a depth camera
    features["observation.image"] = dict(features["observation.image"], shape=[SIZE, SIZE, 1])
    with pytest.raises(
        EmbeddingsMismatchError,
        match=r"dataset d: cameras \{'observation.image': \(1, 48, 48\)\} are not RGB",
    ):
        embed_mod.check_rgb(features, ["observation.image"], "d")


def _tree(root: Path) -> dict[str, int]:
    return {str(p.relative_to(root)): p.stat().st_size for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture
def no_dataset_read(monkeypatch) -> None:
    """Opening the source dataset fails the test: what is refused must be refused before that."""

    def refuse(*args, **kwargs):  # noqa: ANN002, ANN003, ANN202
        raise AssertionError(f"the source dataset was opened: {args}")

    monkeypatch.setattr(embed_mod, "LeRobotDataset", refuse)


def test_an_output_over_its_source_is_refused_whatever_overwrite_says(
    demos, tmp_path, monkeypatch, no_dataset_read
):
    before = _tree(demos)
    for out, relation in ((demos, "is"), (demos / "emb", "is inside"), (demos.parent, "contains")):
        cfg = EmbedConfig(repo_id="local/drawer", root=str(demos), out_root=str(out), overwrite=True)
        with pytest.raises(ValueError, match=rf"{relation} the source .*choose another --out_root$"):
            embed_dataset(cfg)
    # the default out_root, HF_LEROBOT_HOME/<out_repo_id>, over the source: named by the source's Hub id ...
    monkeypatch.setattr(embed_mod, "HF_LEROBOT_HOME", tmp_path / "home")
    cfg = EmbedConfig(repo_id="local/drawer", out_repo_id="local/drawer", overwrite=True)
    with pytest.raises(
        ValueError, match=r"\(--repo_id \(in LeRobot's cache\)\).*--out_root \(or --out_repo_id\)"
    ):
        embed_dataset(cfg)
    # ... or by its --root
    monkeypatch.setattr(embed_mod, "HF_LEROBOT_HOME", demos.parent)
    cfg = EmbedConfig(repo_id="local/drawer", root=str(demos), out_repo_id=demos.name, overwrite=True)
    with pytest.raises(ValueError, match=rf"output {demos} is the source {demos} \(--root\)"):
        embed_dataset(cfg)
    assert _tree(demos) == before


def test_a_missing_root_is_named_as_such_without_asking_the_hub(tmp_path, no_dataset_read):
    missing = tmp_path / "nope"
    with pytest.raises(FileNotFoundError, match=rf"--root {missing} does not exist: a missing local root"):
        embed_dataset(EmbedConfig(repo_id="local/drawer", root=str(missing), out_root=str(tmp_path / "out")))
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match=r"empty holds no LeRobotDataset \(no meta/info.json\)"):
        embed_dataset(EmbedConfig(repo_id="local/drawer", root=str(tmp_path / "empty")))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["empty"]


def test_a_backbone_without_weights_is_refused_before_anything_is_read_or_written(
    demos, tmp_path, no_dataset_read
):
    out = tmp_path / "out"
    cfg = EmbedConfig(repo_id="local/drawer", root=str(demos), encoder="r3m-resnet18", out_root=str(out))
    with pytest.raises(MissingWeightsError, match=r"'r3m-resnet18' has no pretrained weights") as err:
        embed_dataset(cfg)
    assert "--encoder_weights=<its original checkpoint>" in str(err.value)
    assert "--encoder_weights=random" in str(err.value)
    assert list(tmp_path.iterdir()) == []


def test_random_weights_on_purpose_are_embedded_and_recorded(demos, tmp_path):
    cfg = EmbedConfig(
        repo_id="local/drawer",
        root=str(demos),
        encoder="r3m-resnet18",
        encoder_weights="random",
        encoder_image_size=SIZE,
        out_root=str(tmp_path / "out"),
        num_workers=0,
    )
    record = json.loads((embed_dataset(cfg) / "meta" / "tfd_embeddings.json").read_text())
    assert (
        record["encoder"]["encoder_weights"] == "random" and record["encoder"]["backbone"] == "r3m-resnet18"
    )
    assert list(tmp_path.iterdir()) == [tmp_path / "out"]  # the resumable work is gone with it


def test_the_cli_prints_each_refusal_as_one_line(demos, tmp_path):
    """`main()` as the console script runs it: each bad input ends in `sys.exit("lerobot-tfd-embed: ...")` --
    one line on stderr and exit status 1 (the subprocess run above shows the status)."""
    cases = {
        "choose another --out_root": [f"--root={demos}", f"--out_root={demos}", "--overwrite=true"],
        "a missing local root": [f"--root={tmp_path / 'nope'}", f"--out_root={tmp_path / 'out'}"],
        "`--encoder_weights=random`": [
            f"--root={demos}",
            "--encoder=r3m-resnet18",
            f"--out_root={tmp_path / 'o'}",
        ],
    }
    for words, argv in cases.items():
        with pytest.raises(SystemExit) as done:
            embed_mod.main(["--repo_id=local/drawer", *argv])
        assert isinstance(done.value.code, str) and "\n" not in done.value.code, done.value.code
        assert done.value.code.startswith("lerobot-tfd-embed: ") and words in done.value.code
    assert not (tmp_path / "out").exists() and not (tmp_path / "o").exists()


def test_a_killed_writers_partial_chunk_is_never_read_and_is_cleaned(tmp_path):
    manifest = {"encoder": {"backbone": "x"}, "source": "s", "frames": 4, "cameras": ["observation.image"]}
    work = embed_mod.EmbeddingWork(tmp_path / "out", manifest)
    work.save(0, {"observation.image": torch.ones(2, 3), "index": torch.tensor([0, 1])})
    # a writer killed inside `rundir.atomic_file` leaves its partial file under a temporary name (its pid)
    partial = work.dir / ".chunk-000000002.safetensors.tmp-4194303"
    partial.write_bytes(b"\x00" * 100)
    assert work.done(0) and not work.done(2)
    again = embed_mod.EmbeddingWork(tmp_path / "out", manifest)  # the work taken up again
    assert not partial.exists() and again.done(0) and not again.done(2)
    assert json.loads((again.dir / "manifest.json").read_text()) == manifest
    again.save(2, {"observation.image": torch.zeros(2, 3), "index": torch.tensor([2, 3])})
    index, embeddings = again.load_all(["observation.image"], 4)
    assert index.tolist() == [0, 1, 2, 3] and embeddings["observation.image"].shape == (4, 3)
