"""Paired comparisons against cases computed by hand: the bootstrap intervals, exact McNemar, pairing by seed,
the honest sentence, and the sample-size arithmetic."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lerobot_tfd.comparison import (
    UnpairedError,
    _percentile_interval,
    compare,
    fewest_seeds,
    hierarchical_bootstrap,
    mcnemar_exact,
    pair_by_seed,
    paired_bootstrap,
    reading,
    sample_size,
    variance_components,
)


def test_all_equal_outcomes():
    a = b = [1, 0, 1, 1, 0, 0, 1, 0]
    assert paired_bootstrap(a, b, n_boot=500) == (0.0, 0.0, 0.0)  # every resample of d = 0 is 0
    assert mcnemar_exact(a, b) == {"a_only": 0, "b_only": 0, "p_value": 1.0}
    assert hierarchical_bootstrap([(a, b), (a, b)], n_boot=200) == (0.0, 0.0, 0.0)


def test_a_pair_that_differs_on_every_episode():
    a, b = [0] * 10, [1] * 10
    assert paired_bootstrap(a, b, n_boot=500) == (1.0, 1.0, 1.0)
    # exact two-sided binomial: P(X = 10 or X = 0 | n = 10, p = 1/2) = 2 / 2^10
    assert mcnemar_exact(a, b) == {"a_only": 0, "b_only": 10, "p_value": pytest.approx(2 / 1024, rel=1e-12)}
    assert mcnemar_exact(b, a)["p_value"] == pytest.approx(2 / 1024, rel=1e-12)


def test_a_mixed_case_by_hand():
    a = [1, 1, 0, 0, 1, 0]
    b = [1, 0, 1, 1, 1, 1]  # d = 0, -1, 1, 1, 0, 1: difference 2/6
    diff, lo, hi = paired_bootstrap(a, b, n_boot=20000)
    assert diff == pytest.approx(1 / 3)
    assert lo < diff < hi and -1 <= lo and hi <= 1
    # 3 discordant pairs for b, 1 for a: p = 2 * P(X <= 1 | n = 4) = 2 * 5/16
    assert mcnemar_exact(a, b) == {"a_only": 1, "b_only": 3, "p_value": pytest.approx(0.625)}


def test_bootstrap_interval_of_two_pairs_is_its_whole_support():
    # d = [0, 1]: resampled means are 0 (1/4), 1/2 (1/2), 1 (1/4) -> the 95 % percentile interval is [0, 1]
    assert paired_bootstrap([0, 0], [0, 1], n_boot=20000) == (0.5, 0.0, 1.0)
    # two seeds, one with no difference and one where b always wins: seed means {0, 1} -> [0, 1] around 0.5
    diff, lo, hi = hierarchical_bootstrap([([0, 0, 0], [0, 0, 0]), ([0, 0, 0], [1, 1, 1])], n_boot=20000)
    assert (diff, lo, hi) == (0.5, 0.0, 1.0)


def test_a_difference_that_is_exactly_zero_is_not_float_dust():
    # three seeds of 50 paired episodes: b loses 10, wins 8, wins 2 -> per-seed -0.2, +0.16, +0.04, mean
    # exactly 0; summed in floats it is -2.3e-18, and an interval ending there read as "excludes 0"
    def seed(k: int) -> tuple[list[int], list[int]]:
        a, b = [0] * 50, [0] * 50
        for i in range(abs(k)):
            (a if k < 0 else b)[i] = 1
        return a, b

    pairs = [seed(-10), seed(8), seed(2)]
    assert np.mean([np.mean(np.subtract(b, a)) for a, b in pairs]) != 0  # the dust this guards against
    diff, lo, hi = hierarchical_bootstrap(pairs, n_boot=2000)
    assert diff == 0.0 and math.copysign(1, diff) == 1 and lo < 0 < hi
    # an interval whose upper end is that zero (as on button-press-topdown: [-12.0, -0.0] from -2.3e-18)
    dust = np.mean([-10 / 50, 8 / 50, 2 / 50])
    assert dust != 0
    lo, hi = _percentile_interval(np.array([-0.2] * 90 + [dust] * 10), 0.95)
    assert (lo, hi) == (-0.2, 0.0) and math.copysign(1, hi) == 1
    assert reading(-0.18, lo, hi, "a", "b", 150).startswith("No difference shown")


def test_hierarchical_is_wider_than_pooling_when_seeds_disagree():
    rng = np.random.default_rng(0)
    pairs = []
    for p_b in (0.2, 0.5, 0.8):  # three seeds whose policies differ a lot
        a = rng.random(50) < 0.5
        b = rng.random(50) < p_b
        pairs.append((a.astype(float), b.astype(float)))
    _, lo_h, hi_h = hierarchical_bootstrap(pairs, n_boot=4000)
    _, lo_p, hi_p = paired_bootstrap(
        np.concatenate([p[0] for p in pairs]), np.concatenate([p[1] for p in pairs]), n_boot=4000
    )
    assert hi_h - lo_h > 1.5 * (hi_p - lo_p)


def test_pairing_by_seed_refuses_other_start_states():
    a = {100: True, 101: False, 102: True}
    x, y = pair_by_seed(a, {102: False, 100: True, 101: True})
    assert x.tolist() == [1, 0, 1] and y.tolist() == [1, 1, 0]  # aligned by seed, not by order
    with pytest.raises(UnpairedError, match=r"seeds only in the first \[102\], only in the second \[\]"):
        pair_by_seed(a, {100: True, 101: True})
    with pytest.raises(UnpairedError, match=r"only in the second \[7\]"):
        compare("base", "tfd", [(a, {100: 1, 101: 0, 102: 1, 7: 1})])


def test_compare_reads_the_interval_honestly():
    a = {s: s % 2 == 0 for s in range(40)}
    same = compare("base", "tfd", [(a, dict(a))])
    assert (
        same.diff == 0 and same.mcnemar["p_value"] == 1.0 and same.sentence.startswith("No difference shown")
    )
    better = compare("base", "tfd", [(dict.fromkeys(range(40), False), dict.fromkeys(range(40), True))])
    assert better.ci95 == (1.0, 1.0) and better.sentence.startswith("tfd is better")
    several = compare("base", "tfd", [(a, dict(a)), (a, dict(a))])
    assert several.method.startswith("hierarchical") and several.seeds == 2 and several.episodes == 80


def test_sample_size_arithmetic():
    # no seed variance: N = ((1.96 + 0.84) / delta)^2 * var / S
    z = (1.959963984540054 + 0.8416212335729143) ** 2
    need = sample_size(0.03, episode_var=0.2, seed_var=0.0, seeds=(3, 10))
    assert need[3] == math.ceil(z * 0.2 / (3 * 0.03**2)) and need[10] == math.ceil(z * 0.2 / (10 * 0.03**2))
    # with seed variance, few seeds cannot get there however many episodes
    assert sample_size(0.03, episode_var=0.2, seed_var=0.01, seeds=(3,))[3] is None
    # by hand: (0.03 / 2.8016)^2 = 1.1467e-4, and 0.01 / 1.1467e-4 = 87.2 -> 88 seeds at least
    assert fewest_seeds(0.03, 0.01) == 88 and fewest_seeds(0.03, 0.0) == 1
    edge = sample_size(0.03, episode_var=0.2, seed_var=0.01, seeds=(87, 88))
    assert edge[87] is None and edge[88] is not None
    comps = variance_components([([0, 1, 0, 1], [1, 1, 0, 1]), ([0, 0, 0, 0], [0, 0, 0, 0])])
    # within-seed variances of d: [0,0,0,...]: seed 1 d = [1, 0, 0, 0] -> var 0.25; seed 2 -> 0
    assert comps["episode"] == pytest.approx(0.125) and comps["seeds_measured"] == 2


def test_lerobot_eval_outcomes_by_seed():
    from lerobot_tfd.comparison import lerobot_eval_outcomes

    # LeRobot 0.6.1's eval_info: successes only, seeded start_seed, start_seed + 1, ...
    info_06 = {"per_task": [{"task_group": "t", "task_id": 0, "metrics": {"successes": [True, False, True]}}]}
    assert lerobot_eval_outcomes(info_06, 100) == {100: True, 101: False, 102: True}
    # LeRobot 0.7.1's also names each episode's seed, which must be the ones --seed gave
    per_episode = [{"seed": 100 + i, "success": s} for i, s in enumerate([True, False, True])]
    info_07 = {
        "per_task": [
            {
                "task_group": "t",
                "task_id": 0,
                "metrics": {"successes": [True, False, True], "per_episode": per_episode},
            }
        ]
    }
    assert lerobot_eval_outcomes(info_07, 100) == {100: True, 101: False, 102: True}
    with pytest.raises(UnpairedError, match=r"ran on env seeds \[100, 101, 102\].*--seed=7"):
        lerobot_eval_outcomes(info_07, 7)
    two = {
        "per_task": [
            info_06["per_task"][0],
            {"task_group": "t", "task_id": 1, "metrics": {"successes": [False]}},
        ]
    }
    assert lerobot_eval_outcomes(two, 5) == {
        ("t", 0, 5): True,
        ("t", 0, 6): False,
        ("t", 0, 7): True,
        ("t", 1, 5): False,
    }


def _config(task="drawer-open-v3", camera="corner2", action=4, image=(3, 64, 64)):
    return {
        "train_task": task,
        "train_suite": "metaworld",
        "train_views": {"observation.image": camera},
        "input_features": {
            "observation.image": {"type": "VISUAL", "shape": list(image)},
            "observation.state": {"type": "STATE", "shape": [4]},
        },
        "output_features": {"action": {"type": "ACTION", "shape": [action]}},
    }


def test_policies_for_other_tasks_views_or_actions_are_refused():
    from lerobot_tfd.comparison import IncomparableError, check_comparable

    check_comparable("base", _config(), "tfd", _config(camera="left"))  # `left` is MetaWorld's corner2
    with pytest.raises(IncomparableError, match=r"tasks: base 'drawer-open-v3', tfd 'hammer-v3'"):
        check_comparable("base", _config(), "tfd", _config(task="hammer-v3"))
    with pytest.raises(
        IncomparableError, match=r"views .*base \{'observation.image': 'corner2'\}, tfd .*topview"
    ):
        check_comparable("base", _config(), "tfd", _config(camera="top"))
    with pytest.raises(
        IncomparableError, match=r"action sizes: base \{'action': \[4\]\}, tfd \{'action': \[9\]\}"
    ):
        check_comparable("base", _config(), "tfd", _config(action=9))
    with pytest.raises(IncomparableError, match=r"inputs"):
        check_comparable("base", _config(), "tfd", _config(image=(3, 112, 112)))
    # a policy whose dataset did not record its task is compared on what both record
    check_comparable("base", _config() | {"train_task": None}, "tfd", _config(task="hammer-v3"))


def _offline_runs(diffs_by_seed: dict[int, list[float]]) -> list[dict]:
    def run(label: str, seed: int, mse: list[float]) -> dict:
        offline = {"episodes": list(range(len(mse))), "policy_mse": mse, "frames": [500] * len(mse)}
        offline["mean_action_mse"] = [0.03] * len(mse)
        return {"label": label, "task": "hammer-v3", "view": "left", "seed": seed, "offline": offline}

    runs = []
    for seed, diffs in diffs_by_seed.items():
        runs.append(run("a", seed, [0.01] * len(diffs)))
        runs.append(run("b", seed, [0.01 + d for d in diffs]))
    return runs


def test_offline_difference_interval_counts_the_episodes_not_only_the_seeds():
    from lerobot_tfd.benchmark import BenchmarkConfig
    from lerobot_tfd.benchmark.offline_table import offline_summary

    cfg = BenchmarkConfig(encoders=["a", "b"], tasks=["hammer-v3"], views=["left"], seeds=[0, 1])
    # two seeds whose mean differences agree (+0.001 each) over episodes that disagree (+0.006 / -0.004):
    # resampling the seeds alone would give [+0.001, +0.001]; the held-out episodes must widen it
    spread = [0.006, -0.004] * 5
    diff = offline_summary(cfg, _offline_runs({0: spread, 1: spread}))["b"]["difference_to_first"]
    assert diff["value"] == pytest.approx(0.001) and diff["pairs"] == 20
    assert diff["resampled"] == "training seeds, then held-out episodes"
    lo, hi = diff["ci95"]
    # a bootstrap of 20 episodes with standard deviation 0.005: standard error ~0.0011
    assert lo < 0 < 0.001 < hi and hi - lo == pytest.approx(4 * 0.005 / math.sqrt(20), rel=0.25)
    # seeds that disagree widen it further than episodes that agree within each seed
    apart = offline_summary(cfg, _offline_runs({0: [0.0] * 10, 1: [0.002] * 10}))["b"]["difference_to_first"]
    assert apart["value"] == pytest.approx(0.001) and apart["ci95"] == pytest.approx([0.0, 0.002])
    # one training seed: the paired episodes alone
    one = BenchmarkConfig(encoders=["a", "b"], tasks=["hammer-v3"], views=["left"], seeds=[0])
    single = offline_summary(one, _offline_runs({0: spread}))["b"]["difference_to_first"]
    assert single["resampled"] == "held-out episodes" and single["pairs"] == 10
    assert single["ci95"][0] < 0.001 < single["ci95"][1]
