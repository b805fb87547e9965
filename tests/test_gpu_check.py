"""scripts/gpu_check.sh on a machine without a GPU (the table, its files, exit 0), the agreement rule on
hand-made tensors, and the fine-tuning row's code on the CPU at a tiny size (the code a GPU runs)."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
from pathlib import Path

import pytest
import torch

from benchmarks.gpu_check import (
    BF16,
    CHECKS,
    NO_GPU,
    QUICK,
    Row,
    agreement,
    checked,
    embedding_agreement,
    fine_tuning,
    main,
    markdown,
)

REPO_ROOT = Path(__file__).resolve().parents[1]


def test_the_check_without_a_gpu_says_no_gpu_skipped_prints_every_row_and_exits_0(tmp_path):
    env = dict(os.environ, OUT=str(tmp_path / "out"), CUDA_VISIBLE_DEVICES="")  # no GPU, also on a GPU box
    done = subprocess.run(
        [str(REPO_ROOT / "scripts" / "gpu_check.sh")], capture_output=True, text=True, env=env, timeout=300
    )
    assert done.returncode == 0, done.stderr[-3000:]
    lines = done.stdout.splitlines()
    assert "no GPU: skipped" in lines
    table = [ln for ln in lines if ln.startswith("| ")]
    assert table[0] == "| check | result | status |"
    assert table[1:] == [f"| {check} | {NO_GPU} | skipped |" for check in CHECKS]
    assert any(ln.startswith("- device: none (torch sees no GPU); torch ") for ln in lines)
    assert (tmp_path / "out" / "gpu_check.md").read_text() == done.stdout
    record = json.loads((tmp_path / "out" / "gpu_check.json").read_text())
    assert record["gpu"] is False and [r["check"] for r in record["rows"]] == list(CHECKS)
    assert {r["status"] for r in record["rows"]} == {"skipped"}


def test_agreement_passes_within_the_relative_tolerance_and_fails_beyond_it():
    reference = torch.tensor([[3.0, 4.0, 0.0], [0.0, 0.0, 10.0]], dtype=torch.float64)  # row norms 5, 10
    assert agreement(reference, reference.clone())["status"] == "PASS"
    near = reference + torch.tensor([[0.0, 0.004, 0.0], [0.0, 0.0, 0.0]])  # rel 0.004 / 5 = 8e-4
    a = agreement(reference, near, rtol=1e-3)
    assert a["status"] == "PASS" and a["rel"] == pytest.approx(8e-4) and a["max_abs"] == pytest.approx(0.004)
    far = reference + torch.tensor([[0.0, 0.0, 0.0], [0.0, 0.02, 0.0]])  # rel 0.02 / 10 = 2e-3
    b = agreement(reference, far, rtol=1e-3)
    assert b["status"] == "FAIL" and b["rel"] == pytest.approx(2e-3)


def test_agreement_is_judged_by_the_worst_embedding_not_the_batch_as_a_whole():
    # the small row is off by 2e-3 of its norm; against the whole batch's scale it would be ~2e-6
    reference = torch.tensor([[1.0, 0.0], [1000.0, 0.0]])
    other = reference + torch.tensor([[0.002, 0.0], [0.0, 0.0]])
    assert agreement(reference, other, rtol=1e-3)["status"] == "FAIL"


def test_agreement_fails_a_non_finite_embedding_and_refuses_mismatched_shapes():
    reference = torch.ones(2, 4)
    broken = reference.clone()
    broken[1, 2] = float("nan")
    a = agreement(reference, broken)
    assert a["status"] == "FAIL" and a["rel"] == float("inf")
    with pytest.raises(ValueError, match=r"\(2, 4\) and \(2, 3\)"):
        agreement(reference, torch.ones(2, 3))


def test_a_row_that_raises_is_a_fail_row_naming_the_error_and_the_table_says_it_failed():
    row = checked("a check", lambda: {}["missing key"])
    assert row.status == "FAIL" and row.result == "KeyError: 'missing key'"
    head = dict.fromkeys(("device", "torch", "cuda", "cudnn", "python", "commit", "date"), "x")
    text = markdown(head, [row, Row("another", "fine", "ok")], gpu=True, seconds=1.0)
    assert "| a check | KeyError: 'missing key' | FAIL |" in text
    assert text.rstrip().endswith("FAILED: 1 row(s): a check")


def test_the_bf16_fine_tuning_row_runs_on_the_cpu_with_a_finite_loss():
    one_step = dataclasses.replace(QUICK, train_warmup=0, train_steps=1)
    row = checked(BF16, lambda: fine_tuning(torch.device("cpu"), one_step, bf16=True))
    assert row.status == "ok", row.result
    assert row.data["timed_steps"] == 1 and len(row.data["losses"]) == 1
    assert torch.isfinite(torch.tensor(row.data["losses"])).all() and row.data["steps_per_s"] > 0


def test_the_agreement_row_compares_cpu_embeddings_with_the_devices():
    row = checked("agree", lambda: embedding_agreement("r3m-resnet18", torch.device("cpu"), QUICK))
    assert row.status == "PASS" and row.data["rel"] == 0.0  # the CPU against itself: the same numbers
    assert row.data["rel_default_precision"] == 0.0 and "not judged" in row.result


def test_an_out_that_is_a_file_is_refused_naming_it(tmp_path, capsys):
    taken = tmp_path / "taken"
    taken.write_text("")
    with pytest.raises(SystemExit) as exit_:
        main(["--out", str(taken)])
    assert exit_.value.code == 2
    assert (
        f"--out {taken} (OUT for scripts/gpu_check.sh) is a file; name a directory" in capsys.readouterr().err
    )
