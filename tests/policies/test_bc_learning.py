"""The honest learning check at a small budget: BC on drawer-open-v3 demos beats the mean action on held-out
episodes (benchmarks/bc_learning_check.py runs it at full size and prints the numbers)."""

from __future__ import annotations

import pytest

from benchmarks.bc_learning_check import run_learning_check

pytestmark = pytest.mark.slow


def test_bc_beats_the_mean_action_on_held_out_demos(tmp_path):
    result = run_learning_check(tmp_path, demos=10, size=48, steps=400, use_proprio=True)
    print(result)
    assert result["frames"] > 100 and result["episodes"] == [8, 9]
    assert result["policy_mse"] < 0.8 * result["mean_action_mse"]
