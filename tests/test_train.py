"""The fusion trainer: exact resume, a 2-process CPU run, a non-finite loss, clear refusals, the saved encoder."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from lerobot_tfd import TFDEncoder
from lerobot_tfd import train as train_mod
from lerobot_tfd.fusion import FusionConfig
from lerobot_tfd.train import DataConfig, NonFiniteLossError, TrainConfig, run
from tests.fho_fixtures import write_fixture

REPO_ROOT = Path(__file__).resolve().parents[1]
TINY = [
    "--decoder.num_frames=4",
    "--decoder.d_model=32",
    "--decoder.num_heads=4",
    "--decoder.num_layers=2",
    "--decoder.dim_feedforward=64",
]


@pytest.fixture(scope="module")
def fho_root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("fho")
    write_fixture(root, "train", fmt="jpeg", include_real_row=False)
    write_fixture(root, "val", fmt="jpeg", include_real_row=False, n_pos=1, n_neg=1)
    return root


def tiny_cfg(root: Path, out: Path, **kw) -> TrainConfig:
    decoder = FusionConfig(num_frames=4, d_model=32, num_heads=4, num_layers=2, dim_feedforward=64)
    args = dict(
        encoder="r3m-resnet18",
        decoder=decoder,
        data=DataConfig(root=str(root), image_size=32, num_workers=0),
        steps=6,
        batch_size=2,
        save_freq=3,
        log_freq=2,
        lr=1e-3,
        output_dir=str(out),
        seed=7,
    )
    return TrainConfig(**(args | kw))


def weights(ckpt: Path) -> dict[str, torch.Tensor]:
    return load_file(str(ckpt / "model.safetensors"))


def test_interrupted_and_resumed_run_equals_an_uninterrupted_one(fho_root, tmp_path, monkeypatch):
    straight = tmp_path / "straight"
    run(tiny_cfg(fho_root, straight))

    real_save = train_mod.save_checkpoint

    def crash_after_step_3(out, step, *args, **kwargs):
        path = real_save(out, step, *args, **kwargs)
        if step == 3:
            raise KeyboardInterrupt("simulated interruption")
        return path

    interrupted = tmp_path / "interrupted"
    monkeypatch.setattr(train_mod, "save_checkpoint", crash_after_step_3)
    with pytest.raises(KeyboardInterrupt):
        run(tiny_cfg(fho_root, interrupted))
    monkeypatch.setattr(train_mod, "save_checkpoint", real_save)
    assert (interrupted / "checkpoints" / "last").resolve().name == "000003"
    assert not (interrupted / "encoder").exists()  # nothing looks finished

    run(tiny_cfg(fho_root, interrupted, resume=True))
    a, b = weights(straight / "checkpoints" / "000006"), weights(interrupted / "checkpoints" / "000006")
    assert a.keys() == b.keys()
    assert all(torch.equal(a[k], b[k]) for k in a), [k for k in a if not torch.equal(a[k], b[k])][:5]
    assert not all(
        torch.equal(a[k], weights(straight / "checkpoints" / "000003")[k]) for k in a
    )  # it trained
    state = json.loads((interrupted / "checkpoints" / "000006" / "training_state.json").read_text())
    assert state["step"] == 6 and "sigmas" in state


def test_saved_encoder_is_a_plain_tfd_encoder_with_its_story(fho_root, tmp_path):
    out = tmp_path / "run"
    encoder_dir = run(tiny_cfg(fho_root, out, steps=2, save_freq=2))
    enc = TFDEncoder.from_pretrained(encoder_dir)
    assert enc.backbone_name == "r3m-resnet18" and enc.image_size == 32
    info = enc.fine_tuning
    assert info["tasks"] == "all" and info["steps"] == 2 and set(info["sigmas"]) == {"oscc", "pnr", "scod"}
    assert info["train_clips"] == {"oscc_pnr_clips": 4, "positives": 2, "scod_frames": 6}
    assert "oscc_accuracy" in info["validation"]
    card = (encoder_dir / "README.md").read_text()
    assert "Fine-tuned with the Task Fusion Decoder" in card and "| tasks | all |" in card
    summary = json.loads((out / "train_summary.json").read_text())
    assert summary["steps"] == 2 and summary["validation"]["oscc_clips"] == 2
    ckpt = weights(out / "checkpoints" / "last")
    assert not any(k.startswith("model.decoder") for k in load_file(str(encoder_dir / "model.safetensors")))
    assert any(k.startswith("model.decoder") for k in ckpt)


def test_time_only_run_has_no_scod_parts(fho_root, tmp_path):
    out = tmp_path / "time"
    run(tiny_cfg(fho_root, out, tasks="time", steps=2, save_freq=2))
    keys = weights(out / "checkpoints" / "last").keys()
    assert not [k for k in keys if "scod" in k or "spatial" in k or "cross_space" in k]
    summary = json.loads((out / "train_summary.json").read_text())
    assert set(summary["sigmas"]) == {"oscc", "pnr"}


def test_non_finite_loss_stops_with_step_and_clips_and_keeps_the_checkpoint(fho_root, tmp_path, monkeypatch):
    real_forward = train_mod.TFDCriterion.forward
    calls = {"n": 0}

    def poisoned(self, out, batch):
        calls["n"] += 1
        loss, terms = real_forward(self, out, batch)
        return (loss * float("nan"), terms) if calls["n"] == 4 else (loss, terms)

    monkeypatch.setattr(train_mod.TFDCriterion, "forward", poisoned)
    out = tmp_path / "nan"
    with pytest.raises(
        NonFiniteLossError,
        match=r"step 4: non-finite loss .* on clips \[.*\]; weights were not updated.*000003",
    ):
        run(tiny_cfg(fho_root, out))
    assert (out / "checkpoints" / "last").resolve().name == "000003"
    assert (out / "checkpoints" / "000003" / "model.safetensors").is_file()


def test_refusals(fho_root, tmp_path):
    out = tmp_path / "exists"
    run(tiny_cfg(fho_root, out, steps=1, save_freq=1))
    with pytest.raises(FileExistsError, match=r"exists; pass --resume=true"):
        run(tiny_cfg(fho_root, out, steps=1))
    with pytest.raises(
        ValueError, match=r"settings differ from the interrupted run \(batch_size: saved 2, now 1\)"
    ):
        run(tiny_cfg(fho_root, out, steps=2, batch_size=1, resume=True))
    with pytest.raises(FileNotFoundError, match=r"has no checkpoint"):
        run(tiny_cfg(fho_root, tmp_path / "new", resume=True))
    with pytest.raises(
        FileNotFoundError, match=r"split 'train' has no fho_oscc-pnr_train.json and fho_scod_train.json"
    ):
        run(tiny_cfg(tmp_path, tmp_path / "nodata"))
    with pytest.raises(ValueError, match=r"`push_to_hub=true` needs `--repo_id"):
        tiny_cfg(fho_root, tmp_path / "x", push_to_hub=True)


def _torchrun(args: list[str], cwd: Path) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(REPO_ROOT), OMP_NUM_THREADS="1")
    cmd = [
        str(Path(sys.executable).parent / "torchrun"),
        "--nproc_per_node=2",
        "--master_port=29533",
        "-m",
        "lerobot_tfd.train",
        *args,
    ]
    return subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=600)


def test_two_cpu_processes_keep_identical_weights(fho_root, tmp_path):
    out = tmp_path / "ddp"
    result = _torchrun(
        [
            "--encoder=r3m-resnet18",
            f"--data.root={fho_root}",
            "--data.image_size=32",
            "--data.num_workers=0",
            *TINY,
            "--steps=3",
            "--batch_size=2",
            "--save_freq=3",
            "--lr=1e-3",
            f"--output_dir={out}",
        ],
        tmp_path,
    )
    assert result.returncode == 0, result.stderr[-4000:]
    summary = json.loads((out / "train_summary.json").read_text())
    assert summary["processes"] == 2
    a, b = summary["rank_checksums"]
    assert a == b


def test_eval_fho_reproduces_the_trainers_validation(fho_root, tmp_path):
    from lerobot_tfd.eval_fho import EvalFHOConfig, evaluate, load_run

    out = tmp_path / "run"
    run(tiny_cfg(fho_root, out, steps=2, save_freq=2))
    summary = json.loads((out / "train_summary.json").read_text())
    result = evaluate(EvalFHOConfig(run=str(out), split="val", num_workers=0))
    for key in ("oscc_accuracy", "pnr_error_official_s", "pnr_error_exact_s", "scod_ap50"):
        assert result[key] == pytest.approx(summary["validation"][key], nan_ok=True), key
    assert (out / "eval_val.json").is_file()
    model, cfg, ckpt = load_run(out)
    assert ckpt.name == "000002" and cfg.tasks == "all" and model.encoder.backbone_name == "r3m-resnet18"
    with pytest.raises(FileNotFoundError, match="no TFD checkpoint"):
        load_run(tmp_path)


def test_unreadable_clips_are_skipped_counted_and_reported(tmp_path):
    root = tmp_path / "fho"
    write_fixture(root, "train", fmt="video", n_pos=3, n_neg=2, with_scod=False, include_real_row=False)
    (root / "full_scale" / "video_pos1_train.mp4").write_bytes(b"not a video")
    data = DataConfig(root=str(root), image_size=32, num_workers=0, val_split=None, skip_bad=True)
    out = tmp_path / "run"
    run(tiny_cfg(root, out, tasks="time", steps=4, save_freq=4, data=data))
    summary = json.loads((out / "train_summary.json").read_text())
    assert summary["skipped_unreadable_clips"] >= 1
    with pytest.raises(Exception, match=r"video_pos1_train.mp4: cannot decode frames"):
        run(
            tiny_cfg(
                root,
                tmp_path / "strict",
                tasks="time",
                steps=4,
                data=DataConfig(root=str(root), image_size=32, num_workers=0, val_split=None),
            )
        )


def test_push_to_hub_uploads_the_encoder(fho_root, tmp_path, monkeypatch):
    from huggingface_hub import CommitInfo, HfApi

    uploads = []

    class _Repo:
        repo_id = "tfd-test/encoder"

    monkeypatch.setattr(HfApi, "create_repo", lambda self, repo_id, **kw: _Repo())

    def upload_folder(self, *, repo_id, folder_path, **kwargs):
        uploads.append((repo_id, sorted(p.name for p in Path(folder_path).iterdir())))
        return CommitInfo(
            commit_url=f"https://huggingface.co/{repo_id}/commit/{'0' * 40}",
            commit_message="",
            commit_description="",
            oid="0" * 40,
        )

    monkeypatch.setattr(HfApi, "upload_folder", upload_folder)
    run(
        tiny_cfg(
            fho_root, tmp_path / "run", steps=1, save_freq=1, push_to_hub=True, repo_id="tfd-test/encoder"
        )
    )
    assert uploads == [("tfd-test/encoder", ["README.md", "config.json", "model.safetensors"])]
