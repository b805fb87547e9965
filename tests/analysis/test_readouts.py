"""The readouts that need no rollout: the state probe and linear CKA, on synthetic embeddings whose answers
are known."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import ortho_group

from lerobot_tfd.analysis.readouts import cka_with_interval, linear_cka, paired_probe_difference, state_probe


def _episodes(n_episodes: int = 10, frames: int = 30) -> np.ndarray:
    return np.repeat(np.arange(n_episodes), frames)


def test_the_state_probe_recovers_a_linear_map_and_finds_nothing_in_shuffled_targets():
    rng = np.random.default_rng(0)
    episodes = _episodes()
    x = rng.normal(size=(len(episodes), 16))
    state = x @ rng.normal(size=(16, 6)) + 0.01 * rng.normal(size=(len(episodes), 6))
    known = state_probe(x, state, episodes, n_boot=200)
    assert known["r2"] > 0.999 and known["ci95"][0] > 0.99 and known["dims"] == 6
    shuffled = state_probe(x, rng.permutation(state), episodes, n_boot=200)
    assert abs(shuffled["r2"]) < 0.1 and shuffled["ci95"][0] < 0.05  # held out: no better than the mean
    diff = paired_probe_difference(known, shuffled, state, episodes, n_boot=200)
    assert diff["r2_difference"] > 0.9 and diff["ci95"][0] > 0.8  # the same frames, clearly apart
    with pytest.raises(ValueError, match="at least 2 episodes"):
        state_probe(x, state, np.zeros(len(x)))


def test_linear_cka_is_one_for_the_same_representation_rotated_and_scaled_and_low_for_another():
    rng = np.random.default_rng(1)
    x = rng.normal(size=(300, 12))
    assert linear_cka(x, x) == pytest.approx(1.0)
    rotated = 3.7 * x @ ortho_group.rvs(12, random_state=2)
    assert linear_cka(x, rotated) == pytest.approx(1.0)
    assert linear_cka(x, rng.normal(size=(300, 20))) < 0.15  # another size, unrelated: defined, near 0
    with pytest.raises(ValueError, match="same frames"):
        linear_cka(x, x[:10])


def test_the_cka_interval_resamples_episodes_and_is_one_for_the_same_representation():
    rng = np.random.default_rng(3)
    episodes = _episodes(8, 20)
    x = rng.normal(size=(len(episodes), 10))
    same = cka_with_interval(x, 2.0 * x, episodes, n_boot=50)
    assert same["value"] == pytest.approx(1.0) and same["ci95"] == pytest.approx([1.0, 1.0])
    noisy = cka_with_interval(x, x + rng.normal(size=x.shape), episodes, n_boot=50)
    assert noisy["ci95"][0] <= noisy["value"] <= noisy["ci95"][1] < 1.0 and noisy["dims"] == [10, 10]
