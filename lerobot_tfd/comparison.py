"""Comparing two policies honestly: paired episodes, intervals on the difference, the sample it would take.

Both policies of a comparison are evaluated on the same start states -- the same environment seeds, episode
for episode -- so the episode-to-episode variance of the start state is paid once, not twice. The outcome of a
pair is the per-episode difference `d = success_b - success_a` (-1, 0 or 1); the difference in success rate is
its mean.

* One training seed: a **paired bootstrap** over episodes (resampling the pairs) for the 95 % interval, and
  the **exact McNemar test** (a two-sided binomial test on the discordant pairs) for "no difference".
* Several training seeds: a **hierarchical bootstrap** -- resample the seeds, then the episodes within each
  resampled seed -- because the seeds, not only the episodes, vary (each seed is a different policy).
* `sample_size`: from the measured variance components (between seeds, between episodes of a seed), how many
  seeds and episodes would resolve a given difference (e.g. the paper's 3 points on MetaWorld);
  `fewest_seeds`: below how many seeds no number of episodes can.

Outcomes are matched by environment seed (`pair_by_seed`): two runs with different seeds or episode counts are
refused, never silently compared unpaired; two policies trained for other tasks, views or action sizes are
refused too (`check_comparable`).
"""

from __future__ import annotations

import math
from collections.abc import Hashable, Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from lerobot_tfd.errors import UserInputError

Z95 = 1.959963984540054
Z80 = 0.8416212335729143  # one-sided 80 % power


class UnpairedError(UserInputError):
    """Two sets of episodes that are not the same start states (other seeds, or missing episodes)."""


class IncomparableError(UserInputError):
    """Two policies that do not do the same thing: trained for other tasks, views or action / input sizes."""


def _policy_facts(config: Any) -> dict[str, Any]:
    """What must agree between two compared policies, from a `tfd_bc` config (object or config.json dict)."""
    get = config.get if isinstance(config, Mapping) else lambda k, d=None: getattr(config, k, d)

    def shapes(features: Any, kinds: tuple[str, ...]) -> dict[str, list[int]]:
        out = {}
        for key, feat in (features or {}).items():
            kind = feat.get("type") if isinstance(feat, Mapping) else getattr(feat.type, "value", feat.type)
            shape = feat.get("shape") if isinstance(feat, Mapping) else feat.shape
            if str(kind).split(".")[-1] in kinds:
                out[key] = [int(x) for x in shape]
        return out

    from lerobot_tfd.envs.views import canonical_view

    suite = get("train_suite")
    views = {k: canonical_view(suite, v) if suite else v for k, v in (get("train_views") or {}).items()}
    return {
        "task": get("train_task"),
        "suite": suite,
        "views": views or None,
        "action": shapes(get("output_features"), ("ACTION",)),
        "inputs": shapes(get("input_features"), ("VISUAL", "STATE", "ENV")),
    }


def check_comparable(a: str, a_config: Any, b: str, b_config: Any) -> None:
    """Refuse (`IncomparableError`, naming both) to compare policies trained for other tasks, views, action
    sizes or inputs; facts one of them does not record (a dataset not written by `lerobot-tfd-record`) are
    not compared."""
    fa, fb = _policy_facts(a_config), _policy_facts(b_config)
    what = {
        "task": "tasks",
        "suite": "suites",
        "views": "views (image key -> camera)",
        "action": "action sizes",
        "inputs": "inputs (key -> shape)",
    }
    differ = [
        f"{what[k]}: {a} {fa[k]!r}, {b} {fb[k]!r}"
        for k in what
        if fa[k] is not None and fb[k] is not None and fa[k] != fb[k]
    ]
    if differ:
        raise IncomparableError(
            f"{a} and {b} cannot be compared on the same start states -- they were trained for different "
            + "; ".join(differ)
        )


def pair_by_seed(
    a: Mapping[Hashable, bool], b: Mapping[Hashable, bool], what: str = "the two policies"
) -> tuple[np.ndarray, np.ndarray]:
    """(a, b) as aligned 0/1 arrays over the environment seeds both were evaluated on -- which must be the
    same seeds; otherwise an `UnpairedError` naming the seeds one of them lacks."""
    only_a, only_b = sorted(set(a) - set(b)), sorted(set(b) - set(a))
    if only_a or only_b:
        raise UnpairedError(
            f"{what} were not evaluated on the same start states: seeds only in the first "
            f"{only_a[:10]}{' ...' if len(only_a) > 10 else ''}, only in the second "
            f"{only_b[:10]}{' ...' if len(only_b) > 10 else ''} -- resume the interrupted evaluation so that "
            "both have every episode"
        )
    seeds = sorted(a)
    return np.array([bool(a[s]) for s in seeds], float), np.array([bool(b[s]) for s in seeds], float)


def lerobot_eval_outcomes(eval_info: Mapping, start_seed: int) -> dict[Hashable, bool]:
    """{env seed: success} of a `lerobot-eval` result (`eval_info.json`, or `eval_policy_all`'s dict) run with
    `--seed=start_seed`; keyed by (task group, task id, seed) when it holds several tasks. LeRobot seeds each
    task's episodes `start_seed`, `start_seed + 1`, ...; LeRobot 0.7 also reports every episode's seed, which
    must agree."""
    tasks = eval_info["per_task"]
    out: dict[Hashable, bool] = {}
    for task in tasks:
        metrics = task["metrics"]
        successes = [bool(x) for x in metrics["successes"]]
        seeds = list(range(start_seed, start_seed + len(successes)))
        reported = [ep.get("seed") for ep in metrics.get("per_episode") or []]
        if reported and reported != seeds:
            raise UnpairedError(
                f"task {task.get('task_group')} {task.get('task_id')}: episodes ran on env seeds "
                f"{reported[:5]}..., not {start_seed}, {start_seed + 1}, ... -- was it evaluated with "
                f"--seed={start_seed}?"
            )
        for seed, ok in zip(seeds, successes, strict=True):
            out[seed if len(tasks) == 1 else (task.get("task_group"), task.get("task_id"), seed)] = ok
    return out


def _exact(x: float) -> float:
    """A mean of paired success differences is a fraction with a small denominator, but float sums leave dust
    on it: three seeds at -10/50, +8/50 and +2/50 average to -2.3e-18, not 0, and an interval ending there
    would read as excluding 0. Rounded to 12 decimals (far below any real difference), -0.0 made 0.0."""
    return float(np.round(x, 12)) + 0.0


def _percentile_interval(samples: np.ndarray, level: float) -> tuple[float, float]:
    lo, hi = np.quantile(samples, [(1 - level) / 2, 1 - (1 - level) / 2], method="inverted_cdf")
    return _exact(lo), _exact(hi)


def paired_bootstrap(
    a: Sequence[float], b: Sequence[float], n_boot: int = 10000, seed: int = 0, level: float = 0.95
) -> tuple[float, float, float]:
    """(mean(b - a), lower, upper): the difference in success rate of paired episodes and its percentile
    bootstrap interval, resampling the pairs."""
    d = np.asarray(b, float) - np.asarray(a, float)
    if d.ndim != 1 or len(d) == 0:
        raise ValueError(f"need one or more paired episodes, got shape {d.shape}")
    rng = np.random.default_rng(seed)
    means = d[rng.integers(0, len(d), (n_boot, len(d)))].mean(axis=1)
    return (_exact(d.mean()), *_percentile_interval(means, level))


def hierarchical_bootstrap(
    pairs: Sequence[tuple[Sequence[float], Sequence[float]]],
    n_boot: int = 10000,
    seed: int = 0,
    level: float = 0.95,
) -> tuple[float, float, float]:
    """(difference, lower, upper) over several training seeds, one (a, b) pair of episode arrays per seed: the
    mean over seeds of each seed's paired difference, and a bootstrap that resamples the seeds and then,
    within each drawn seed, its episodes."""
    diffs = [np.asarray(b, float) - np.asarray(a, float) for a, b in pairs]
    if not diffs or any(len(d) == 0 for d in diffs):
        raise ValueError("need one or more seeds, each with one or more paired episodes")
    rng = np.random.default_rng(seed)
    stats = np.empty(n_boot)
    for i in range(n_boot):
        picked = rng.integers(0, len(diffs), len(diffs))
        stats[i] = np.mean([diffs[k][rng.integers(0, len(diffs[k]), len(diffs[k]))].mean() for k in picked])
    return (_exact(np.mean([d.mean() for d in diffs])), *_percentile_interval(stats, level))


def mcnemar_exact(a: Sequence[float], b: Sequence[float]) -> dict:
    """Exact McNemar test of paired successes: the discordant pairs (a failed and b succeeded: `b_only`; the
    other way: `a_only`) and the two-sided binomial p-value of `b_only` among them at 1/2 (1.0 when none)."""
    from scipy.stats import binomtest

    a, b = np.asarray(a, bool), np.asarray(b, bool)
    b_only, a_only = int((~a & b).sum()), int((a & ~b).sum())
    n = a_only + b_only
    p = 1.0 if n == 0 else float(binomtest(b_only, n, 0.5, alternative="two-sided").pvalue)
    return {"a_only": a_only, "b_only": b_only, "p_value": p}


def reading(diff: float, lo: float, hi: float, a: str, b: str, episodes: int) -> str:
    """One honest sentence about a difference and its 95 % interval (in success-rate points)."""
    span = (
        f"{100 * diff:+.1f} points, 95 % interval [{100 * lo:+.1f}, {100 * hi:+.1f}], "
        f"{episodes} paired episodes"
    )
    if lo <= 0 <= hi:
        return f"No difference shown at this size: {b} - {a} = {span}; the interval includes 0."
    better = b if diff > 0 else a
    return f"{better} is better: {b} - {a} = {span}; the interval excludes 0."


@dataclass
class PairedComparison:
    """A paired difference `b - a` in success rate (fractions), its interval and test, for reports."""

    a: str
    b: str
    diff: float
    ci95: tuple[float, float]
    method: str
    seeds: int
    episodes: int
    mcnemar: dict | None
    sentence: str

    def to_json(self) -> dict:
        return asdict(self)


def compare(
    a: str,
    b: str,
    per_seed: Sequence[tuple[Mapping[Hashable, bool], Mapping[Hashable, bool]]],
    n_boot: int = 10000,
) -> PairedComparison:
    """The paired comparison of policies `a` and `b`: one (a outcomes, b outcomes) pair of {env seed: success}
    per training seed. One seed: paired bootstrap + exact McNemar; several: hierarchical bootstrap (McNemar
    on the pooled pairs, as context)."""
    pairs = [pair_by_seed(x, y, f"{a} and {b}") for x, y in per_seed]
    if len(pairs) == 1:
        diff, lo, hi = paired_bootstrap(*pairs[0], n_boot=n_boot)
        method = "paired bootstrap over episodes"
    else:
        diff, lo, hi = hierarchical_bootstrap(pairs, n_boot=n_boot)
        method = "hierarchical bootstrap (seeds, then episodes)"
    pooled_a, pooled_b = np.concatenate([p[0] for p in pairs]), np.concatenate([p[1] for p in pairs])
    episodes = len(pooled_a)
    mcnemar, sentence = mcnemar_exact(pooled_a, pooled_b), reading(diff, lo, hi, a, b, episodes)
    return PairedComparison(a, b, diff, (lo, hi), method, len(pairs), episodes, mcnemar, sentence)


# ---------------------------------------------------------------------------------------------- power
def variance_components(pairs: Sequence[tuple[Sequence[float], Sequence[float]]]) -> dict:
    """Method-of-moments estimates of the variance of a paired episode difference within a seed (`episode`)
    and of the seeds' true differences around the mean (`seed`, floored at 0), from measured pairs."""
    diffs = [np.asarray(b, float) - np.asarray(a, float) for a, b in pairs]
    within = (
        float(np.mean([d.var(ddof=1) for d in diffs if len(d) > 1]))
        if any(len(d) > 1 for d in diffs)
        else 0.0
    )
    means = np.array([d.mean() for d in diffs])
    n = float(np.mean([len(d) for d in diffs]))
    between = float(max(0.0, means.var(ddof=1) - within / n)) if len(means) > 1 else 0.0
    return {"episode": within, "seed": between, "seeds_measured": len(diffs), "episodes_per_seed": n}


SEED_COUNTS = (3, 5, 10, 20, 50)  # the numbers of training seeds a power report lists by default


def _variance_budget(delta: float) -> float:
    """The largest variance of an estimated difference at which a two-sided 5 % test detects a true `delta`
    with 80 % power: (delta / (1.96 + 0.84))^2."""
    return (delta / (Z95 + Z80)) ** 2


def sample_size(
    delta: float, episode_var: float, seed_var: float, seeds: Sequence[int] = SEED_COUNTS
) -> dict[int, int | None]:
    """For each number of seeds S, the episodes per seed N a two-sided 5 % test needs to detect a true
    difference `delta` with 80 % power: (1.96 + 0.84)^2 (seed_var / S + episode_var / (S N)) <= delta^2.
    None where S seeds cannot get there with any N (the between-seed variance alone is too large)."""
    budget = _variance_budget(delta)
    out: dict[int, int | None] = {}
    for s in seeds:
        room = budget - seed_var / s
        out[s] = None if room <= 0 else max(1, math.ceil(episode_var / (s * room)))
    return out


def fewest_seeds(delta: float, seed_var: float) -> int:
    """The fewest training seeds S with which `sample_size` finds any N for `delta`: the between-seed variance
    alone, seed_var / S, must fit under (delta / (1.96 + 0.84))^2 (1 when the seeds do not vary)."""
    if seed_var < 0:
        raise ValueError(f"a variance cannot be negative, got seed_var={seed_var}")
    return math.floor(seed_var / _variance_budget(delta)) + 1
