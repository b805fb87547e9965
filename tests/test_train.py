"""The fusion trainer: exact resume, a 2-process CPU run, a non-finite loss, clear refusals, the saved
encoder."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from lerobot_tfd import TFDEncoder, train_checkpoints
from lerobot_tfd import train as train_mod
from lerobot_tfd.encoders import MissingWeightsError
from lerobot_tfd.fusion import FusionConfig
from lerobot_tfd.train import DataConfig, NonFiniteLossError, TrainConfig, run
from lerobot_tfd.train_curves import validation_curve
from lerobot_tfd.train_progress import EpochSampler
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


def tiny_cfg(root: Path, out: Path, tasks: str = "all", **kw) -> TrainConfig:
    decoder = FusionConfig(
        tasks=tasks, num_frames=4, d_model=32, num_heads=4, num_layers=2, dim_feedforward=64
    )
    args = dict(
        encoder="r3m-resnet18",
        encoder_weights="random",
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
    run(tiny_cfg(fho_root, straight, eval_freq=2))

    real_save = train_mod.save_checkpoint

    def crash_after_step_3(out, step, *args, **kwargs):
        path = real_save(out, step, *args, **kwargs)
        if step == 3:
            raise KeyboardInterrupt("simulated interruption")
        return path

    interrupted = tmp_path / "interrupted"
    monkeypatch.setattr(train_mod, "save_checkpoint", crash_after_step_3)
    with pytest.raises(KeyboardInterrupt):
        run(tiny_cfg(fho_root, interrupted, eval_freq=2))
    monkeypatch.setattr(train_mod, "save_checkpoint", real_save)
    assert (interrupted / "checkpoints" / "last").resolve().name == "000003"
    assert not (interrupted / "encoder").exists()  # nothing looks finished

    run(tiny_cfg(fho_root, interrupted, resume=True, eval_freq=2))
    a, b = weights(straight / "checkpoints" / "000006"), weights(interrupted / "checkpoints" / "000006")
    assert a.keys() == b.keys()
    assert all(torch.equal(a[k], b[k]) for k in a), [k for k in a if not torch.equal(a[k], b[k])][:5]
    # it trained
    assert not all(torch.equal(a[k], weights(straight / "checkpoints" / "000003")[k]) for k in a)
    state = json.loads((interrupted / "checkpoints" / "000006" / "training_state.json").read_text())
    assert state["step"] == 6 and "sigmas" in state
    # the learning curve: validation at steps 2 and 4 and at the end, the resumed run's curve whole
    curves = [
        validation_curve(json.loads((d / "train_summary.json").read_text())["history"])
        for d in (straight, interrupted)
    ]
    assert [r["step"] for r in curves[0]] == [2, 4, 6] and curves[0] == curves[1]
    assert {"oscc_accuracy", "pnr_error_official_s", "scod_ap50"} <= set(curves[0][0])
    assert (interrupted / "learning_curves.png").stat().st_size > 10_000


def test_saved_encoder_is_a_plain_tfd_encoder_with_its_story(fho_root, tmp_path):
    out = tmp_path / "run"
    encoder_dir = run(tiny_cfg(fho_root, out, steps=2, save_freq=2))
    enc = TFDEncoder.from_pretrained(encoder_dir)
    assert enc.backbone_name == "r3m-resnet18" and enc.image_size == 32
    info = enc.fine_tuning
    assert info["tasks"] == "all" and info["steps"] == 2 and set(info["sigmas"]) == {"oscc", "pnr", "scod"}
    assert info["train_clips"] == {"oscc_pnr_clips": 4, "positives": 2, "scod_frames": 6}
    assert "oscc_accuracy" in info["validation"]
    assert {"majority class: oscc_accuracy", "centre frame: pnr_error_official_s"} <= set(
        info["validation_baselines"]
    )
    card = (encoder_dir / "README.md").read_text()
    assert "Fine-tuned with the Task Fusion Decoder" in card and "| tasks | all |" in card
    summary = json.loads((out / "train_summary.json").read_text())
    assert summary["steps"] == 2 and summary["validation"]["oscc_clips"] == 2
    # where it was made: fine-tuning is bitwise reproducible on one CPU type, not across them
    assert summary["machine"]["torch"] == torch.__version__.split("+")[0]
    assert summary["machine"]["cpu_capability"] == torch.backends.cpu.get_cpu_capability()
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
    from lerobot_tfd.fusion import TFDCriterion

    real_forward = TFDCriterion.forward
    calls = {"n": 0}

    def poisoned(self, out, batch):
        calls["n"] += 1
        loss, terms = real_forward(self, out, batch)
        return (loss * float("nan"), terms) if calls["n"] == 4 else (loss, terms)

    monkeypatch.setattr(TFDCriterion, "forward", poisoned)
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
    # a backbone with no weights is fine-tuned only when a random start is asked for by name
    with pytest.raises(
        MissingWeightsError, match=r"'r3m-resnet18' has no pretrained weights.*--encoder_weights"
    ):
        tiny_cfg(fho_root, tmp_path / "x", encoder_weights=None)
    assert not (tmp_path / "x").exists()
    assert TrainConfig().encoder == "imagenet-efficientnet-lite0"  # the default has its weights installed


def _torchrun(args: list[str], cwd: Path) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(REPO_ROOT), OMP_NUM_THREADS="1")
    cmd = [
        str(Path(sys.executable).parent / "torchrun"),
        "--nproc_per_node=2",
        "--standalone",  # a free port of its own: another test may run torchrun at the same time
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
            "--encoder_weights=random",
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
    # each validation clip counted once over the two processes' shards (2 OSCC clips, 2 x 3 SCOD frames)
    assert summary["validation"]["oscc_clips"] == 2 and summary["validation"]["scod_frames"] == 6


def test_eval_fho_reproduces_the_trainers_validation(fho_root, tmp_path):
    from lerobot_tfd.eval_fho import EvalFHOConfig, evaluate, load_run

    out = tmp_path / "run"
    run(tiny_cfg(fho_root, out, steps=2, save_freq=2))
    summary = json.loads((out / "train_summary.json").read_text())
    result = evaluate(EvalFHOConfig(run=str(out), split="val", num_workers=0))
    for key in ("oscc_accuracy", "pnr_error_official_s", "pnr_error_exact_s", "scod_ap50"):
        assert result[key] == pytest.approx(summary["validation"][key], nan_ok=True), key
    assert (out / "eval_val.json").is_file()
    model, saved, ckpt = load_run(out)
    assert ckpt.name == "000002" and model.config.tasks == "all" and saved["data"]["root"] == str(fho_root)
    assert model.encoder.backbone_name == "r3m-resnet18" and not model.training
    with pytest.raises(FileNotFoundError, match="no TFD checkpoint"):
        load_run(tmp_path)


def test_eval_fho_scores_the_baselines_and_the_frozen_base_decoder_on_the_same_clips(fho_root, tmp_path):
    from lerobot_tfd.data.baselines import OSCC_BASELINE, SCOD_BASELINE
    from lerobot_tfd.eval_fho import FROZEN, RUN, EvalFHOConfig, comparison_table, evaluate

    out, frozen = tmp_path / "run", tmp_path / "frozen"
    run(tiny_cfg(fho_root, out, steps=2, save_freq=2))
    run(tiny_cfg(fho_root, frozen, steps=2, save_freq=2, freeze_encoder=True))
    cfg = EvalFHOConfig(run=str(out), split="val", num_workers=0, frozen_base_run=str(frozen), resamples=50)
    result = evaluate(dataclasses.replace(cfg, scod_resamples=20))
    assert set(result["compared"]) == {FROZEN, OSCC_BASELINE, "mean keyframe", "centre frame", SCOD_BASELINE}
    # the frozen-base decoder's numbers are its own evaluation's
    alone = evaluate(EvalFHOConfig(run=str(frozen), split="val", num_workers=0, baselines=False))
    assert result["compared"][FROZEN]["oscc_accuracy"] == alone["oscc_accuracy"]
    table = result["intervals"]
    for key in ("oscc_accuracy", "pnr_error_official_s", "scod_ap50"):
        lo, hi = table[RUN][key]["ci95"]
        assert lo <= table[RUN][key]["value"] <= hi, key
    diff = table["differences"][OSCC_BASELINE]["oscc_accuracy"]
    assert diff["value"] == pytest.approx(
        result["oscc_accuracy"] - result["compared"][OSCC_BASELINE]["oscc_accuracy"]
    )
    assert f"| oscc_accuracy | {table[RUN]['oscc_accuracy']['value']:.3f}" in comparison_table(table)
    with pytest.raises(ValueError, match="that run fine-tuned its encoder"):
        evaluate(dataclasses.replace(cfg, frozen_base_run=str(out)))
    # on other clips (--data_root: a held-out set), the baselines are still those of the run's own training
    # split: majority class 0 there (2 of 4 positive), 1 in the other set's training split (all positive)
    other = tmp_path / "other"
    write_fixture(other, "train", fmt="jpeg", include_real_row=False, n_pos=3, n_neg=0)
    write_fixture(other, "val", fmt="jpeg", include_real_row=False, n_pos=1, n_neg=3)
    held_out = evaluate(EvalFHOConfig(run=str(out), split="val", data_root=str(other), num_workers=0))
    assert held_out["data_root"] == str(other) and held_out["oscc_clips"] == 4
    assert held_out["baselines_fitted_on"] == f"{fho_root}:train"
    assert held_out["compared"][OSCC_BASELINE]["oscc_accuracy"] == 0.75


def test_unreadable_clips_are_skipped_counted_and_reported(tmp_path):
    """With skip_bad an unreadable clip is left out -- in training and in validation, never replaced by
    another clip -- and the run's summary counts it by split and reason; validation metrics cover the readable
    clips."""
    root = tmp_path / "fho"
    write_fixture(root, "train", fmt="video", n_pos=3, n_neg=2, with_scod=False, include_real_row=False)
    write_fixture(root, "val", fmt="video", n_pos=2, n_neg=2, with_scod=False, include_real_row=False)
    (root / "full_scale" / "video_pos1_train.mp4").write_bytes(b"not a video")
    (root / "full_scale" / "video_neg0_val.mp4").unlink()
    data = DataConfig(root=str(root), image_size=32, num_workers=0, skip_bad=True)
    out = tmp_path / "run"
    run(tiny_cfg(root, out, tasks="time", steps=4, save_freq=4, eval_freq=2, data=data))
    summary = json.loads((out / "train_summary.json").read_text())
    assert summary["unreadable_clips"] == {
        "train": {"unreadable frames": {"clips": 1, "ids": ["pos1_train"]}},
        "val": {"missing frames": {"clips": 1, "ids": ["neg0_val"]}},
    }
    assert summary["validation"]["oscc_clips"] == 3  # the 3 readable validation clips, each once
    assert summary["val_counts"]["oscc_pnr_clips"] == 4
    with pytest.raises(Exception, match=r"clip pos1_train: .*video_pos1_train.mp4: cannot decode frames"):
        run(
            tiny_cfg(
                root,
                tmp_path / "strict",
                tasks="time",
                steps=4,
                data=DataConfig(root=str(root), image_size=32, num_workers=0, val_split=None),
            )
        )


def test_an_empty_validation_split_with_skip_bad_trains_without_validation(tmp_path, caplog):
    root = tmp_path / "fho"
    write_fixture(root, "train", fmt="jpeg", n_pos=2, n_neg=2, with_scod=False, include_real_row=False)
    rows = write_fixture(root, "val", fmt="jpeg", n_pos=1, n_neg=1, with_scod=False, include_real_row=False)
    from lerobot_tfd.data.fho_writer import write_annotations

    write_annotations(
        root, "oscc-pnr", "val", [{k: v for k, v in r.items() if k != "video_uid"} for r in rows["oscc"]]
    )
    strict = DataConfig(root=str(root), image_size=32, num_workers=0)
    with pytest.raises(
        ValueError, match=r"fho_oscc-pnr_val.json: clip pos0_val: missing fields \['video_uid'\]"
    ):
        run(tiny_cfg(root, tmp_path / "strict", tasks="time", steps=2, data=strict))
    data = DataConfig(root=str(root), image_size=32, num_workers=0, skip_bad=True)
    with caplog.at_level("WARNING", logger="lerobot_tfd.train"):
        run(tiny_cfg(root, tmp_path / "run", tasks="time", steps=2, save_freq=2, data=data))
    assert "TRAINING WITHOUT VALIDATION" in caplog.text and "split 'val' is empty" in caplog.text
    summary = json.loads((tmp_path / "run" / "train_summary.json").read_text())
    assert summary["validation"] == {} and summary["val_counts"] is None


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


def test_learning_rates_per_part_and_the_schedules(fho_root, tmp_path):
    from lerobot_tfd.train import build_trainable, lr_lambda

    cfg = tiny_cfg(fho_root, tmp_path / "lr", lr=1e-3, encoder_lr=1e-5, decoder_lr=1e-4, steps=10)
    trainable = build_trainable(cfg)
    decoder_group, encoder_group = trainable.optimizer.param_groups
    assert decoder_group["lr"] == 1e-4 and encoder_group["lr"] == 1e-5
    assert {id(p) for p in encoder_group["params"]} == {id(p) for p in trainable.model.encoder.parameters()}
    assert {id(p) for p in trainable.criterion.parameters()} <= {id(p) for p in decoder_group["params"]}
    assert trainable.scheduler.optimizer is trainable.optimizer

    constant = lr_lambda(tiny_cfg(fho_root, tmp_path / "c", scheduler="constant", warmup_steps=2, steps=10))
    assert [constant(s) for s in (0, 1, 2, 9)] == [0.5, 1.0, 1.0, 1.0]
    cosine = lr_lambda(tiny_cfg(fho_root, tmp_path / "k", scheduler="cosine", steps=10))
    assert cosine(0) == 1.0 and cosine(5) == pytest.approx(0.5) and cosine(10) == pytest.approx(0.0)
    with pytest.raises(ValueError, match="`scheduler` must be 'cosine' or 'constant'"):
        tiny_cfg(fho_root, tmp_path / "x", scheduler="step")


# ---------------------------------------------------------------------------------------------- epochs
def _record_epoch_order(monkeypatch) -> list[tuple[int, int]]:
    """(epoch, index) of every training sample the dataset makes, in order (its RNG is keyed by both)."""
    from lerobot_tfd.data.fho_dataset import FHODataset

    seen: list[tuple[int, int]] = []
    real = FHODataset._rng

    def spy(self, index):
        if self.train:
            seen.append((self.epoch, index))
        return real(self, index)

    monkeypatch.setattr(FHODataset, "_rng", spy)
    return seen


def _expected_orders(size: int, seed: int, epochs: int) -> list[list[int]]:
    sampler = EpochSampler(size, seed)
    orders = []
    for epoch in range(epochs):
        sampler.set_epoch(epoch)
        orders.append(list(sampler))
    return orders


def test_every_epoch_has_its_own_order_and_augmentation(fho_root, tmp_path, monkeypatch):
    """Through Accelerate's prepared loader (what `run` iterates), epoch e draws the permutation of (seed, e)
    and the dataset's augmentation is seeded with e -- not epoch 0's again."""
    seen = _record_epoch_order(monkeypatch)
    run(tiny_cfg(fho_root, tmp_path / "run", steps=12, save_freq=12))  # 10 clips, batch 2: 5 steps an epoch
    by_epoch = [[i for e, i in seen if e == epoch] for epoch in range(3)]
    expected = _expected_orders(10, 7, 3)
    assert by_epoch[0] == expected[0] and by_epoch[1] == expected[1]
    # Epoch 2 ran 2 steps; Accelerate's loader loads one batch ahead, so 4 or 6 of its clips were made.
    assert len(by_epoch[2]) in (4, 6) and by_epoch[2] == expected[2][: len(by_epoch[2])]
    assert len({tuple(o) for o in expected}) == 3  # three different orders
    assert [e for e, _ in seen] == [0] * 10 + [1] * 10 + [2] * len(by_epoch[2])


def test_interrupted_in_a_later_epoch_resumes_exactly(fho_root, tmp_path, monkeypatch):
    """Killed after the checkpoint of step 7 (epoch 1, batch 2 of 5), and again while writing the one of step
    9: the resumed run ends with the weights of an uninterrupted one, bit for bit, and the half-written
    checkpoint folder is removed when the run starts again."""
    straight = tmp_path / "straight"
    run(tiny_cfg(fho_root, straight, steps=12, save_freq=1, keep_checkpoints=2))
    assert sorted(p.name for p in (straight / "checkpoints").iterdir()) == ["000011", "000012", "last"]

    real_save, real_save_file = train_mod.save_checkpoint, train_checkpoints.save_file
    interrupted = tmp_path / "interrupted"

    def crash_after_step_7(out, step, *args, **kwargs):
        path = real_save(out, step, *args, **kwargs)
        if step == 7:
            raise KeyboardInterrupt("simulated kill after step 7")
        return path

    monkeypatch.setattr(train_mod, "save_checkpoint", crash_after_step_7)
    with pytest.raises(KeyboardInterrupt):
        run(tiny_cfg(fho_root, interrupted, steps=12, save_freq=1, keep_checkpoints=2))
    monkeypatch.setattr(train_mod, "save_checkpoint", real_save)
    state = json.loads((interrupted / "checkpoints" / "last" / "training_state.json").read_text())
    assert (state["step"], state["epoch"], state["batch_in_epoch"]) == (7, 1, 2)

    calls = {"n": 0}

    def crash_inside_the_checkpoint_of_step_9(tensors, filename, *a, **k):
        if ".000009.tmp-" in str(filename):
            calls["n"] += 1
            real_save_file(tensors, filename, *a, **k)
            raise KeyboardInterrupt("simulated kill while writing checkpoint 9")
        return real_save_file(tensors, filename, *a, **k)

    monkeypatch.setattr(train_checkpoints, "save_file", crash_inside_the_checkpoint_of_step_9)
    with pytest.raises(KeyboardInterrupt):
        run(tiny_cfg(fho_root, interrupted, steps=12, save_freq=1, keep_checkpoints=2, resume=True))
    monkeypatch.setattr(train_checkpoints, "save_file", real_save_file)
    ckpts = interrupted / "checkpoints"
    assert calls["n"] == 1 and (ckpts / "last").resolve().name == "000008"
    assert [p.name for p in ckpts.glob(".000009.tmp-*")] and not (ckpts / "000009").exists()

    run(tiny_cfg(fho_root, interrupted, steps=12, save_freq=1, keep_checkpoints=2, resume=True))
    assert not list(ckpts.glob(".*.tmp-*"))  # the half-written checkpoint is gone
    a, b = weights(straight / "checkpoints" / "000012"), weights(ckpts / "000012")
    assert all(torch.equal(a[k], b[k]) for k in a), [k for k in a if not torch.equal(a[k], b[k])][:5]


def test_every_epoch_has_its_own_order_on_two_processes(fho_root, tmp_path):
    """Two CPU processes (gloo): in every epoch each process makes its shard of that epoch's permutation --
    rank r the batches r and r + 2 of it (Accelerate's sharding; the 5th batch is dropped) -- not epoch
    0's."""
    env = dict(os.environ, PYTHONPATH=str(REPO_ROOT), OMP_NUM_THREADS="1")
    torchrun = str(Path(sys.executable).parent / "torchrun")
    cmd = [torchrun, "--standalone", "--nproc_per_node=2", "-m", "tests.train_epoch_order"]
    result = subprocess.run(
        [*cmd, str(fho_root), str(tmp_path)],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert result.returncode == 0, result.stderr[-4000:]
    expected = _expected_orders(10, 7, 3)
    assert len({tuple(o) for o in expected}) == 3
    for rank in (0, 1):
        seen = json.loads((tmp_path / f"rank{rank}.json").read_text())
        for epoch in (0, 1, 2):
            order = expected[epoch]
            want = order[2 * rank : 2 * rank + 2] + order[2 * rank + 4 : 2 * rank + 6]
            assert [i for e, i in seen if e == epoch] == want, (rank, epoch)
        assert [e for e, _ in seen][:12] == [0] * 4 + [1] * 4 + [2] * 4


@pytest.mark.slow
def test_killed_with_sigkill_after_the_first_epoch_resumes_exactly(fho_root, tmp_path):
    """A real `kill -9` of `lerobot-tfd-train` once it has checkpointed in epoch 1, then `--resume=true`: the
    final weights equal an uninterrupted run's, bit for bit (both runs single-threaded, in subprocesses)."""
    import signal
    import time

    exe = str(Path(sys.executable).parent / "lerobot-tfd-train")
    env = dict(os.environ, PYTHONPATH=str(REPO_ROOT), OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")

    def args(out: Path) -> list[str]:
        data = [
            f"--data.root={fho_root}",
            "--data.image_size=32",
            "--data.num_workers=0",
            "--data.val_split=null",
        ]
        steps = ["--steps=13", "--batch_size=2", "--save_freq=1", "--keep_checkpoints=2", "--log_freq=13"]
        steps += ["--lr=1e-3", "--seed=7"]
        return [
            exe,
            "--encoder=r3m-resnet18",
            "--encoder_weights=random",
            *data,
            *TINY,
            *steps,
            f"--output_dir={out}",
        ]

    straight = subprocess.run(
        args(tmp_path / "straight"), env=env, capture_output=True, text=True, timeout=600
    )
    assert straight.returncode == 0, straight.stderr[-3000:]
    killed = tmp_path / "killed"
    proc = subprocess.Popen(args(killed), env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    last = killed / "checkpoints" / "last"
    try:
        deadline = time.monotonic() + 600
        while time.monotonic() < deadline and proc.poll() is None:
            if last.exists() and int(last.resolve().name) >= 7:  # 5 steps an epoch: inside epoch 1
                break
            time.sleep(0.02)
        assert proc.poll() is None, "the run ended before it could be killed"
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    finally:
        if proc.poll() is None:
            proc.kill()
    stopped_at = int(last.resolve().name)
    assert 7 <= stopped_at < 13 and not (killed / "encoder").exists()
    resumed = subprocess.run(
        [*args(killed), "--resume=true"], env=env, capture_output=True, text=True, timeout=600
    )
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert (
        f"resumed {(killed / 'checkpoints' / f'{stopped_at:06d}').resolve()} at step {stopped_at}"
        in resumed.stderr
    )
    assert not list((killed / "checkpoints").glob(".*.tmp-*"))  # a checkpoint the kill cut short is gone
    assert sorted(p.name for p in (killed / "checkpoints").iterdir()) == ["000012", "000013", "last"]
    a, b = (
        weights(tmp_path / "straight" / "checkpoints" / "000013"),
        weights(killed / "checkpoints" / "000013"),
    )
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
