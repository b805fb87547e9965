"""Readouts of a frozen encoder that need no rollout, on held-out demonstration frames.

* `state_probe`: ridge regression from the embedding to the simulator's ground-truth state (hand and object
  positions, LeRobot's `observation.environment_state`), cross-validated with folds by episode (no episode in
  both the fit and the test), scored by held-out R^2 (1 - SSE / SST of the standardised targets, averaged over
  the target dimensions); 95 % intervals resample whole episodes of the held-out predictions.
* `linear_cka`: linear centred kernel alignment between two embeddings of the same frames (Kornblith et al.,
  2019): 1 for the same representation up to an orthogonal transform and an isotropic scale, 0 for
  uncorrelated ones; defined for embeddings of different sizes.
* `paired_probe_difference`: the R^2 difference of two encoders' probes on the same frames, its interval
  resampling the same episodes for both.
"""

from __future__ import annotations

import numpy as np

from lerobot_tfd.analysis.stats import bootstrap_ci


def r2(pred: np.ndarray, target: np.ndarray) -> float:
    """R^2 averaged over the target dimensions (each standardised by its own variance); NaN without spread."""
    sst = ((target - target.mean(axis=0)) ** 2).sum(axis=0)
    sse = ((target - pred) ** 2).sum(axis=0)
    keep = sst > 1e-12
    return float(np.mean(1 - sse[keep] / sst[keep])) if keep.any() else float("nan")


def held_out_predictions(
    embeddings: np.ndarray, targets: np.ndarray, episodes: np.ndarray, alpha: float = 1.0, folds: int = 5
) -> np.ndarray:
    """Every frame's state as predicted by a ridge probe fitted on the other episodes' frames."""
    from sklearn.linear_model import Ridge
    from sklearn.model_selection import GroupKFold
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler

    x, y, groups = np.asarray(embeddings, np.float64), np.asarray(targets, np.float64), np.asarray(episodes)
    if x.ndim != 2 or y.ndim != 2 or not len(x) == len(y) == len(groups):
        raise ValueError(
            f"state probe: embeddings (N, d), targets (N, k) and episodes (N,) must agree, got {x.shape}, "
            f"{y.shape}, {groups.shape}"
        )
    n_groups = len(np.unique(groups))
    if n_groups < 2:
        raise ValueError(f"state probe: needs frames of at least 2 episodes to hold one out, got {n_groups}")
    pred = np.empty_like(y)
    for fit, test in GroupKFold(n_splits=min(folds, n_groups)).split(x, y, groups):
        probe = make_pipeline(StandardScaler(), Ridge(alpha=alpha)).fit(x[fit], y[fit])
        pred[test] = probe.predict(x[test])
    return pred


def state_probe(
    embeddings: np.ndarray,
    targets: np.ndarray,
    episodes: np.ndarray,
    alpha: float = 1.0,
    folds: int = 5,
    n_boot: int = 1000,
) -> dict:
    """Held-out R^2 of a ridge probe from `embeddings` (N, d) to `targets` (N, k), folds by `episodes`, with
    its 95 % interval over episodes; also the predictions (for paired differences)."""
    y = np.asarray(targets, np.float64)
    pred = held_out_predictions(embeddings, y, episodes, alpha, folds)
    rows = np.concatenate([pred, y], axis=1)
    k = y.shape[1]
    lo, hi = bootstrap_ci(rows, np.asarray(episodes), lambda r: r2(r[:, :k], r[:, k:]), n_boot=n_boot)
    return {"r2": r2(pred, y), "ci95": [lo, hi], "frames": len(y), "dims": k, "predictions": pred}


def paired_probe_difference(
    a: dict, b: dict, targets: np.ndarray, episodes: np.ndarray, n_boot: int = 1000
) -> dict:
    """R^2 of probe `a` minus probe `b` (`state_probe` results on the same frames), with a 95 % interval that
    resamples the same episodes for both."""
    y = np.asarray(targets, np.float64)
    k = y.shape[1]
    rows = np.concatenate([a["predictions"], b["predictions"], y], axis=1)

    def diff(r: np.ndarray) -> float:
        return r2(r[:, :k], r[:, 2 * k :]) - r2(r[:, k : 2 * k], r[:, 2 * k :])

    lo, hi = bootstrap_ci(rows, np.asarray(episodes), diff, n_boot=n_boot)
    return {"r2_difference": diff(rows), "ci95": [lo, hi]}


def linear_cka(x: np.ndarray, y: np.ndarray) -> float:
    """Linear CKA of two embeddings (N, d1) and (N, d2) of the same N frames: ||Yc^T Xc||_F^2 /
    (||Xc^T Xc||_F ||Yc^T Yc||_F) with column-centred Xc, Yc."""
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    if x.ndim != 2 or y.ndim != 2 or len(x) != len(y):
        raise ValueError(
            f"linear CKA: need (N, d1) and (N, d2) embeddings of the same frames, got {x.shape}, {y.shape}"
        )
    x, y = x - x.mean(axis=0), y - y.mean(axis=0)
    cross = np.linalg.norm(y.T @ x) ** 2
    norms = np.linalg.norm(x.T @ x) * np.linalg.norm(y.T @ y)
    if norms == 0:
        raise ValueError("linear CKA: an embedding is constant over the frames")
    return float(cross / norms)


def _centred_gram(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, np.float64)
    x = x - x.mean(axis=0)
    return x @ x.T


def _cka_of_grams(k: np.ndarray, l_: np.ndarray) -> float:
    n = len(k)
    h = np.eye(n) - 1.0 / n
    kc, lc = h @ k @ h, h @ l_ @ h
    denom = np.linalg.norm(kc) * np.linalg.norm(lc)
    return float((kc * lc).sum() / denom) if denom > 0 else float("nan")


def cka_with_interval(x: np.ndarray, y: np.ndarray, episodes: np.ndarray, n_boot: int = 200) -> dict:
    """`linear_cka(x, y)` with a 95 % interval that resamples whole episodes of the frames (through the
    frames' Gram matrices: a resample costs N^2, whatever the embedding sizes, which it also reports)."""
    value = linear_cka(x, y)
    k, l_ = _centred_gram(x), _centred_gram(y)
    index = np.arange(len(k))

    def statistic(rows: np.ndarray) -> float:
        pick = rows[:, 0].astype(np.int64)
        return _cka_of_grams(k[np.ix_(pick, pick)], l_[np.ix_(pick, pick)])

    lo, hi = bootstrap_ci(index[:, None], np.asarray(episodes), statistic, n_boot=n_boot)
    return {"value": value, "ci95": [lo, hi], "dims": [int(np.shape(x)[1]), int(np.shape(y)[1])]}
