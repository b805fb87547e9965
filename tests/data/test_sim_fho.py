"""The simulated FHO writer: files in the Ego4D layout that the reader reads back with consistent labels."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from lerobot_tfd.data.fho_dataset import FHODataset
from lerobot_tfd.data.sim_fho import SynthConfig, synthesize
from lerobot_tfd.envs import metaworld_sim as mw
from lerobot_tfd.rundir import host_name, unfinished


def tiny(out: Path, **kw) -> SynthConfig:
    args = dict(
        out=str(out),
        tasks=["button-press-topdown-v3"],
        train_rollouts=1,
        val_rollouts=1,
        train_perturbed=1,
        val_perturbed=1,
        image_size=64,
        window=32,
        wander_steps=[40, 50],
        post_steps=8,
        workers=1,
        format="both",
        preview=True,
    )
    return SynthConfig(**(args | kw))


@pytest.fixture(scope="module")
def sim_root(tmp_path_factory) -> Path:
    return synthesize(tiny(tmp_path_factory.mktemp("sim") / "fho"))


def test_layout_and_meta(sim_root):
    for name in (
        "fho_oscc-pnr_train.json",
        "fho_oscc-pnr_val.json",
        "fho_scod_train.json",
        "fho_scod_val.json",
    ):
        data = json.loads((sim_root / "annotations" / name).read_text())
        assert set(data) == {"version", "date", "description", "split", "clips"} and data["clips"]
    assert len(list((sim_root / "full_scale").glob("*.mp4"))) == 4
    assert (sim_root / "preview.png").stat().st_size > 1000
    meta = json.loads((sim_root / "meta.json").read_text())
    assert meta["counts"]["train"]["positives"] == 1 and meta["discarded"] == []
    assert unfinished(sim_root) is None


def test_pnr_inside_positives_and_outside_negatives(sim_root):
    rows = json.loads((sim_root / "annotations" / "fho_oscc-pnr_train.json").read_text())["clips"]
    pnr_of = {r["video_uid"]: r["parent_pnr_frame"] for r in rows if r["state_change"]}
    positives = [r for r in rows if r["state_change"]]
    negatives = [r for r in rows if not r["state_change"]]
    assert positives and negatives
    for r in positives:
        assert r["parent_start_frame"] < r["parent_pnr_frame"] < r["parent_end_frame"]
        assert r["parent_end_frame"] - r["parent_start_frame"] + 1 == 32
    for r in negatives:
        pnr = pnr_of.get(r["video_uid"])
        if pnr is not None:  # the pre-contact window of a positive rollout
            assert r["parent_end_frame"] < pnr
        assert r["parent_pnr_frame"] is None and r["pnr_frame"] is None
    assert any(r["video_uid"].endswith("neg000") for r in negatives)  # the perturbed rollout


@pytest.mark.parametrize("source", ["video", "jpeg"])
def test_reader_reads_it_back(sim_root, source):
    for split in ("train", "val"):
        ds = FHODataset(sim_root, split, num_frames=8, image_size=64, source=source)
        counts = ds.counts()
        assert counts["positives"] == 1 and counts["scod_frames"] == 3
        for i in range(len(ds)):
            sample = ds[i]
            assert sample["frames"].shape == (8, 3, 64, 64) and sample["frames"].float().std() > 5
            if sample["scod_mask"]:
                labels = sample["box_labels"][sample["box_mask"]].tolist()
                assert 0 in labels or 1 in labels


def test_projected_boxes_contain_the_projected_centres():
    env = mw.make_metaworld_env("drawer-open-v3")
    renderer = mw.CameraRenderer(env, ["corner2"], 96, 96, quality="fast")
    policy = mw.expert_policy("drawer-open-v3")
    obs = mw.reset_env(env, 11)
    checked = 0
    try:
        for t in range(80):
            if t % 10 == 0:
                for bodies in (mw.gripper_bodies(env.model), mw.object_bodies(env.model)):
                    box = renderer.box_of_bodies(bodies)
                    assert box is not None
                    centre = renderer.project(env.data.xipos[bodies].mean(0, keepdims=True))[0]
                    x, y, w, h = box
                    assert x <= centre[0] <= x + w and y <= centre[1] <= y + h, (t, box, centre)
                    checked += 1
                image = renderer.render()
                grip = renderer.box_of_bodies(mw.gripper_bodies(env.model))
                x, y, w, h = (int(v) for v in grip)
                patch = image[y : y + h + 1, x : x + w + 1].astype(float)
                assert patch.std() > 10  # the box sits on something with structure, not on flat background
            obs, *_ = env.step(np.clip(policy.get_action(obs), -1, 1).astype(np.float32))
    finally:
        renderer.close()
    assert checked == 16


def test_deterministic_whatever_the_number_of_workers(tmp_path):
    a = synthesize(tiny(tmp_path / "a", format="video", preview=False, val_rollouts=0, val_perturbed=1))
    b = synthesize(
        tiny(tmp_path / "b", format="video", preview=False, val_rollouts=0, val_perturbed=1, workers=2)
    )
    for name in ("fho_oscc-pnr_train.json", "fho_scod_train.json", "fho_oscc-pnr_val.json"):
        ja = json.loads((a / "annotations" / name).read_text())
        jb = json.loads((b / "annotations" / name).read_text())
        assert ja == jb
    da = FHODataset(a, "train", num_frames=4, image_size=64)
    db = FHODataset(b, "train", num_frames=4, image_size=64)
    assert all(np.array_equal(da[i]["frames"].numpy(), db[i]["frames"].numpy()) for i in range(len(da)))


def test_bad_inputs(tmp_path):
    with pytest.raises(ValueError, match=r"Unknown MetaWorld task 'drawer-open'"):
        SynthConfig(tasks=["drawer-open"])
    with pytest.raises(ValueError, match=r"`format` must be video, jpeg or both"):
        SynthConfig(format="png")
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x").write_text("x")
    with pytest.raises(FileExistsError, match="exists; choose another --out or pass --overwrite=true"):
        synthesize(tiny(tmp_path / "full"))
    (tmp_path / "a_file").write_text("x")
    with pytest.raises(NotADirectoryError, match=r"--out .*a_file is an existing file, not a directory"):
        synthesize(tiny(tmp_path / "a_file", overwrite=True))


def _tree_digest(root: Path) -> dict[str, str]:
    import hashlib

    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


@pytest.mark.slow
def test_killed_overwrite_keeps_the_old_output(sim_root, tmp_path):
    """`--overwrite=true` killed mid-run (kill -9) leaves the previous output exactly as it was; the next run
    removes the dead run's temporary folder and replaces the output."""
    import os
    import shutil
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "fho"
    shutil.copytree(sim_root, out)
    before = _tree_digest(out)
    args = [
        f"--out={out}",
        "--overwrite=true",
        "--tasks=[button-press-topdown-v3]",
        "--train_rollouts=3",
        "--val_rollouts=1",
        "--image_size=64",
        "--window=32",
        "--wander_steps=[40, 50]",
        "--post_steps=8",
        "--workers=1",
    ]
    exe = Path(sys.executable).parent / "lerobot-tfd-synth"
    proc = subprocess.Popen([str(exe), *args], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 180
    tmp = None
    try:
        while time.monotonic() < deadline and proc.poll() is None:  # wait until it has written a rollout
            tmp = unfinished(out)
            if tmp is not None and any((tmp / "full_scale").glob("*.mp4")):
                break
            time.sleep(0.05)
        assert proc.poll() is None, "the synthesiser ended before it could be killed mid-run"
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    finally:
        if proc.poll() is None:
            proc.kill()
    assert tmp is not None and tmp.name == f".fho.tmp-{host_name()}-{proc.pid}" and tmp.exists()
    assert _tree_digest(out) == before  # the old output, byte for byte

    synthesize(tiny(out, overwrite=True, train_rollouts=2))  # the next run cleans up after the dead one
    assert unfinished(out) is None and not tmp.exists()
    assert json.loads((out / "meta.json").read_text())["counts"]["train"]["positives"] == 2


def test_the_trainer_trains_on_it(sim_root, tmp_path):
    from lerobot_tfd.fusion import FusionConfig
    from lerobot_tfd.train import DataConfig, TrainConfig, run

    decoder = FusionConfig(num_frames=4, d_model=32, num_heads=4, num_layers=1, dim_feedforward=64)
    cfg = TrainConfig(
        encoder="r3m-resnet18",
        encoder_weights="random",
        decoder=decoder,
        steps=2,
        batch_size=2,
        save_freq=2,
        data=DataConfig(root=str(sim_root), image_size=64, num_workers=0),
        output_dir=str(tmp_path / "r"),
    )
    encoder_dir = run(cfg)
    summary = json.loads((tmp_path / "r" / "train_summary.json").read_text())
    assert summary["steps"] == 2 and (encoder_dir / "model.safetensors").is_file()
    assert summary["train_counts"]["positives"] == 1 and summary["validation"]["scod_frames"] == 3
