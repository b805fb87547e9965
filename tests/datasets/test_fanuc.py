"""The Fanuc RLDS converter: real TFDS records in, LeRobotDataset v3 out, action derivation, named errors."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from lerobot_tfd.compat import offline_train_flags
from lerobot_tfd.datasets.fanuc import (
    FanucConfig,
    FanucConversionError,
    convert,
    gripper_command,
    joint_velocity_target,
    read_builder,
)
from lerobot_tfd.datasets.writing import MARKER, check_complete
from lerobot_tfd.rundir import unfinished
from tests.fanuc_fixtures import REAL_FIXTURE, joint_angles, write_builder

BIN = Path(sys.executable).parent


@pytest.fixture(scope="module")
def converted(tmp_path_factory) -> tuple[Path, object]:
    root = tmp_path_factory.mktemp("fanuc") / "ds"
    return convert(FanucConfig(src=str(REAL_FIXTURE), repo_id="local/fanuc", root=str(root), video=False))


def test_reads_the_real_tfds_fixture():
    builder = read_builder(REAL_FIXTURE)
    assert (
        builder.name == "berkeley_fanuc_manipulation"
        and builder.version == "0.1.0"
        and len(builder.shards) == 1
    )
    assert builder.features["steps/observation/image"] == ("image", (224, 224, 3), "uint8")
    assert builder.features["steps/observation/state"] == ("tensor", (13,), "float32")
    assert builder.features["episode_metadata/file_path"][0] == "text"


def test_converted_values_equal_the_source(converted):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root, report = converted
    assert report.episodes == 3 and report.frames == 22 and report.skipped == []
    assert report.velocity_sources == {"differenced": 2, "recorded": 1}  # episodes 0, 1 store zero velocities
    ds = LeRobotDataset("local/fanuc", root=root)
    assert ds.meta.fps == 10 and ds.meta.robot_type == "fanuc_lrmate_200id_7l"
    assert ds.meta.camera_keys == ["observation.images.main", "observation.images.wrist"]
    cols = ds.hf_dataset.select_columns(
        ["episode_index", "observation.state", "observation.joint_velocities", "action", "teleop_action"]
    ).with_format("numpy")[:]
    lengths = {7: 0, 9: 1, 6: 2}  # make_fixture.py: episode i has 7, 9, 6 steps
    for ep in range(3):
        rows = np.flatnonzero(cols["episode_index"] == ep)
        i = lengths[len(rows)]
        q = joint_angles(i, len(rows))
        np.testing.assert_allclose(cols["observation.state"][rows][:, :6], q, atol=1e-6)
        grip = (np.arange(len(rows)) < len(rows) // 2).astype(np.float32)
        np.testing.assert_array_equal(cols["observation.state"][rows][:, 6], grip)
        np.testing.assert_allclose(
            cols["teleop_action"][rows], 0.01 * np.arange(1, len(rows) + 1)[:, None] * np.ones(6), atol=1e-6
        )
        expected_v = np.zeros_like(q)
        expected_v[:-1] = (q[1:] - q[:-1]) * 10
        if i == 2:  # recorded velocities: kept as recorded (the fixture repeats the last one)
            expected_v[-1] = expected_v[-2]
        np.testing.assert_allclose(cols["action"][rows][:, :6], expected_v, atol=1e-4)
        np.testing.assert_array_equal(cols["action"][rows][:, 6], np.append(grip[1:], grip[-1]))
    first = ds[0]
    assert first["observation.images.main"].shape == (3, 224, 224) and first["task"] in (
        "Push the box to the left.",
        "Close the laptop.",
    )


def test_action_derivation_on_a_hand_made_trajectory():
    q = np.array([[0.0] * 6, [0.1] * 6, [0.3] * 6, [0.3] * 6], dtype=np.float32)
    state = np.concatenate(
        [q, np.array([[1], [1], [0], [0]], np.float32), np.zeros((4, 6), np.float32)], axis=1
    )
    target, source = joint_velocity_target(state, "auto")
    assert source == "differenced"  # recorded velocities are all zero
    # (q[t+1]-q[t]) * 10 Hz, 0 at the end
    np.testing.assert_allclose(target[:, 0], [1.0, 2.0, 0.0, 0.0], atol=1e-6)
    np.testing.assert_array_equal(gripper_command(state), [1, 0, 0, 0])  # the next step's gripper status
    # velocities that agree with the angles
    state[:, 7:13] = np.array([[1.0], [2.0], [0.0], [0.0]]) * np.ones(6)
    assert joint_velocity_target(state, "auto")[1] == "recorded"
    state[:, 7:13] = -5.0  # velocities that contradict the angles
    assert joint_velocity_target(state, "auto")[1] == "differenced"
    assert joint_velocity_target(state, "recorded")[1] == "recorded"


def test_card_renders_with_the_counts(converted):
    root, report = converted
    card = (root / "README.md").read_text()
    assert card.startswith("---\nlicense: cc-by-4.0") and "- LeRobot" in card
    assert (
        "| episodes | 3 |" in card
        and "| frames | 22 |" in card
        and "| tasks (distinct instructions) | 2 |" in card
    )
    assert "differenced: 2 episodes, recorded: 1 episodes" in card and "- Close the laptop." in card
    assert "{{episodes}}" not in card and "{{frames}}" not in card and "FANUC LRMate 200iD/7L" in card
    assert "keyboard" in card


def test_streams_multiple_shards_and_selects_episodes(tmp_path):
    src = write_builder(tmp_path / "src", episodes=5, steps=4, shards=2)
    root, report = convert(
        FanucConfig(src=str(src), root=str(tmp_path / "ds"), video=False, episodes=[0, 3, 4])
    )
    # reading order is shard by shard: shard 0 holds episodes 0, 2, 4 and shard 1 episodes 1, 3
    assert (
        report.episodes == 3
        and report.frames == 12
        and report.tasks == ["Push the box to the left.", "Close the laptop."]
    )


def test_episodes_outside_the_source_and_reading_stops_after_the_last_wanted(tmp_path, monkeypatch):
    from lerobot_tfd.datasets import fanuc as fanuc_mod

    src = write_builder(tmp_path / "src", episodes=5, steps=4, shards=2)
    with pytest.raises(
        FanucConversionError, match=r"--episodes \[5, 99\] are not episodes of .*: its 5 episodes are 0\.\.4"
    ):
        convert(FanucConfig(src=str(src), root=str(tmp_path / "ds"), video=False, episodes=[0, 5, 99]))
    assert not (tmp_path / "ds").exists()

    real, read = fanuc_mod.read_records, []

    def counting(shard):
        for n, record in enumerate(real(shard)):
            read.append((shard.name[-14:], n))
            yield record

    monkeypatch.setattr(fanuc_mod, "read_records", counting)
    _, report = convert(FanucConfig(src=str(src), root=str(tmp_path / "ds"), video=False, episodes=[1]))
    assert report.episodes == 1
    assert read == [("00000-of-00002", 0), ("00000-of-00002", 1)]  # the second shard is never opened


def test_overwrite_replaces_atomically_and_the_cli_names_the_flag(tmp_path):
    import subprocess
    import sys

    src = write_builder(tmp_path / "src", episodes=3, steps=4, shards=1)
    root = tmp_path / "ds"
    convert(FanucConfig(src=str(src), root=str(root), video=False, episodes=[0]))
    exe = Path(sys.executable).parent / "lerobot-tfd-fanuc"
    args = [str(exe), f"--src={src}", f"--root={root}", "--video=false"]
    refused = subprocess.run(args, capture_output=True, text=True)
    assert refused.returncode == 1 and "Traceback" not in refused.stderr
    assert refused.stderr.strip().splitlines()[-1] == (
        f"lerobot-tfd-fanuc: dataset output {root.resolve()} already exists; choose another --root or pass "
        "--overwrite=true"
    )
    done = subprocess.run([*args, "--overwrite=true"], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr[-3000:]
    assert json.loads((root / "meta" / "info.json").read_text())["total_episodes"] == 3


@pytest.mark.parametrize(
    "damage, match",
    [
        ("truncate", r"tfrecord-00000-of-00001: record 1 is truncated"),
        ("flip", r"tfrecord-00000-of-00001: record 0 fails its data checksum"),
    ],
)
def test_damaged_shards_are_named(tmp_path, damage, match):
    src = write_builder(tmp_path / "src", episodes=2, steps=3, shards=1)
    shard = next(src.glob("*.tfrecord-*"))
    data = bytearray(shard.read_bytes())
    if damage == "truncate":
        data = data[: len(data) - 100]
    else:
        data[40] ^= 0xFF
    shard.write_bytes(bytes(data))
    with pytest.raises(FanucConversionError, match=match):
        convert(FanucConfig(src=str(src), root=str(tmp_path / "ds"), video=False))
    assert not (tmp_path / "ds").exists()


def test_bad_episodes_are_named_or_skipped(tmp_path):
    def edit(i, values):
        if i == 1:
            del values["steps/observation/wrist_image"]
        if i == 2:
            values["steps/observation/state"] = values["steps/observation/state"][:-1]  # one step short
        if i == 3:
            values["steps/observation/state"][2, 0] = np.nan
        return values

    src = write_builder(tmp_path / "src", episodes=5, steps=4, shards=1, edit=edit)
    with pytest.raises(
        FanucConversionError, match=r"episode 1 \(#1\): missing features \['steps/observation/wrist_image'\]"
    ):
        convert(FanucConfig(src=str(src), root=str(tmp_path / "ds"), video=False))
    root, report = convert(
        FanucConfig(src=str(src), root=str(tmp_path / "ds2"), video=False, skip_bad_episodes=True)
    )
    assert report.episodes == 2 and [s["index"] for s in report.skipped] == [1, 2, 3]
    reasons = " ".join(s["reason"] for s in report.skipped)
    assert (
        "missing features" in reasons
        and "has 39 values, 4 steps x 13 expected" in reasons
        and "NaN" in reasons
    )
    saved = json.loads((root / "meta" / "tfd_conversion.json").read_text())
    assert (
        len(saved["report"]["skipped"]) == 3
        and "| episodes skipped as invalid | 3 |" in (root / "README.md").read_text()
    )


def test_not_a_builder_and_existing_output(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(
        FanucConversionError, match=r"is not a TFDS builder directory: it has no dataset_info.json"
    ):
        convert(FanucConfig(src=str(tmp_path / "empty"), root=str(tmp_path / "ds")))
    (tmp_path / "ds").mkdir()
    with pytest.raises(FileExistsError, match="already exists"):
        convert(FanucConfig(src=str(REAL_FIXTURE), root=str(tmp_path / "ds")))


def test_interrupted_conversion_is_detected(tmp_path, monkeypatch):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    real = LeRobotDataset.save_episode
    calls = []

    def crash(self, *a, **k):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(self, *a, **k)

    monkeypatch.setattr(LeRobotDataset, "save_episode", crash)
    root = tmp_path / "ds"
    with pytest.raises(KeyboardInterrupt):
        convert(FanucConfig(src=str(REAL_FIXTURE), root=str(root), video=False))
    assert not root.exists() and (unfinished(root.resolve()) / MARKER).exists()
    with pytest.raises(RuntimeError, match="was not finished"):
        check_complete(root)


def test_push_uses_our_card_and_the_version_tag(tmp_path, monkeypatch):
    from huggingface_hub import CommitInfo, HfApi, RepoCard

    calls = []
    # the Hub's card validation endpoint
    monkeypatch.setattr(RepoCard, "validate", lambda self, *a, **k: None)

    def commit(*a, **k):
        return CommitInfo(
            commit_url=f"https://huggingface.co/datasets/x/y/commit/{'0' * 40}",
            commit_message="",
            commit_description="",
            oid="0" * 40,
        )

    monkeypatch.setattr(
        HfApi, "create_repo", lambda self, repo_id, **k: calls.append(("create_repo", repo_id))
    )
    monkeypatch.setattr(
        HfApi,
        "upload_folder",
        lambda self, **k: (
            calls.append(
                (
                    "upload_folder",
                    sorted(
                        str(p.relative_to(k["folder_path"]))
                        for p in Path(k["folder_path"]).rglob("*")
                        if p.is_file()
                    ),
                )
            )
            or commit()
        ),
    )

    def upload_file(self, *, path_or_fileobj, path_in_repo, **k):
        data = (
            Path(path_or_fileobj).read_text()
            if isinstance(path_or_fileobj, str) and Path(path_or_fileobj).exists()
            else (path_or_fileobj.decode() if isinstance(path_or_fileobj, bytes) else str(path_or_fileobj))
        )
        calls.append(("upload_file", path_in_repo, data))
        return commit()

    monkeypatch.setattr(HfApi, "upload_file", upload_file)
    import huggingface_hub.repocard

    # repocard holds `upload_file` bound to huggingface_hub's module-level HfApi instance: patch that one too
    monkeypatch.setattr(huggingface_hub.repocard, "upload_file", lambda **k: upload_file(None, **k))
    monkeypatch.setattr(
        HfApi, "create_tag", lambda self, repo_id, tag, **k: calls.append(("create_tag", tag))
    )
    monkeypatch.setattr(HfApi, "delete_tag", lambda self, repo_id, tag, **k: None)
    convert(
        FanucConfig(
            src=str(REAL_FIXTURE),
            repo_id="tfd-test/fanuc",
            root=str(tmp_path / "ds"),
            video=False,
            push_to_hub=True,
        )
    )
    kinds = [c[0] for c in calls]
    assert "upload_folder" in kinds and ("create_tag", "v3.0") in calls
    folder = next(c[1] for c in calls if c[0] == "upload_folder")
    assert "meta/info.json" in folder and any(f.startswith("data/") for f in folder)
    readmes = [c[2] for c in calls if c[0] == "upload_file" and c[1] == "README.md"]
    # ours, last
    assert readmes and "FANUC LRMate 200iD/7L" in readmes[-1] and "| episodes | 3 |" in readmes[-1]


@pytest.mark.slow
def test_lerobot_train_on_the_converted_dataset(converted, tmp_path):
    root, _ = converted
    env = dict(os.environ, HF_HUB_OFFLINE="1")
    out = subprocess.run(
        [
            str(BIN / "lerobot-train"),
            "--policy.type=tfd_bc",
            "--policy.device=cpu",
            "--policy.push_to_hub=false",
            "--policy.encoder_image_size=64",
            "--policy.use_proprio=true",
            '--policy.image_keys=["observation.images.main"]',
            "--dataset.repo_id=local/fanuc",
            f"--dataset.root={root}",
            "--steps=3",
            "--batch_size=4",
            "--num_workers=0",
            "--save_freq=3",
            *offline_train_flags(),
            f"--output_dir={tmp_path / 'train'}",
        ],
        capture_output=True,
        text=True,
        env=env,
        timeout=600,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    cfg = json.loads(
        (tmp_path / "train" / "checkpoints" / "last" / "pretrained_model" / "config.json").read_text()
    )
    assert cfg["output_features"]["action"]["shape"] == [7] and cfg["input_features"]["observation.state"][
        "shape"
    ] == [7]
