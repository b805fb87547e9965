"""The numbers behind the pictures.

* `cam_mass`: the fraction of a map's energy inside a mask (the union of the gripper / hand and object
  boxes). A map with no energy at all says nothing about where the encoder looks and counts as uniform,
  i.e. it scores the mask's area share -- the floor `mask.mean()` that a uniform map gets.
* `separability`: a cross-validated linear probe (standardised features, logistic regression; folds by
  episode, so no episode is in both the fit and the test) separating before- from after-state-change
  frames, scored by balanced accuracy (0.5 = chance whatever the class balance), and the silhouette of the
  two groups in the embedding space itself (Euclidean; not in a t-SNE plane).
* Intervals are 95 % percentile bootstraps that resample whole episodes (frames of one episode are not
  independent).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from lerobot_tfd.analysis.sources import AnalysisInputError


def cam_mass(cams: np.ndarray, masks: np.ndarray) -> np.ndarray:
    """Per frame, the share of CAM energy inside the mask: cams, masks (N, h, w) -> (N,) in [0, 1]."""
    cams = np.asarray(cams, dtype=np.float64)
    masks = np.asarray(masks, dtype=bool)
    if cams.shape != masks.shape:
        raise ValueError(f"cams {cams.shape} and masks {masks.shape} differ in shape")
    if (cams < 0).any() or not np.isfinite(cams).all():
        raise ValueError("CAMs must be finite and non-negative")
    total = cams.sum(axis=(1, 2))
    inside = (cams * masks).sum(axis=(1, 2))
    floor = masks.mean(axis=(1, 2))
    return np.where(total > 0, inside / np.where(total > 0, total, 1.0), floor)


def bootstrap_ci(
    values: np.ndarray,
    groups: np.ndarray | None = None,
    statistic: Callable[[np.ndarray], float] | None = None,
    n_boot: int = 2000,
    seed: int = 0,
    level: float = 0.95,
) -> tuple[float, float]:
    """Percentile bootstrap interval of `statistic` (default: the mean) over `values`, resampling whole
    `groups` (e.g. episodes) when given, else single values. `values` may be (N,) or (N, k) rows."""
    values = np.asarray(values)
    statistic = statistic or (lambda v: float(np.mean(v)))
    rng = np.random.default_rng(seed)
    if groups is None:
        groups = np.arange(len(values))
    groups = np.asarray(groups)
    ids = np.unique(groups)
    members = [np.flatnonzero(groups == g) for g in ids]
    stats = []
    for _ in range(n_boot):
        pick = rng.integers(0, len(ids), len(ids))
        index = np.concatenate([members[i] for i in pick])
        s = statistic(values[index])
        if np.isfinite(s):
            stats.append(s)
    if not stats:
        return float("nan"), float("nan")
    alpha = (1 - level) / 2
    lo, hi = np.quantile(stats, [alpha, 1 - alpha])
    return float(lo), float(hi)


def _balanced_accuracy(rows: np.ndarray) -> float:
    """rows (n, 2) of (truth, prediction); nan when one class is missing."""
    truth, pred = rows[:, 0].astype(bool), rows[:, 1].astype(bool)
    if truth.all() or not truth.any():
        return float("nan")
    return float(((pred[truth]).mean() + (~pred[~truth]).mean()) / 2)


def separability(
    embeddings: np.ndarray,
    after: np.ndarray,
    episode: np.ndarray,
    folds: int = 5,
    seed: int = 0,
    n_boot: int = 2000,
) -> dict:
    """Linear-probe balanced accuracy (cross-validated by episode) and silhouette, with 95 % intervals."""
    from sklearn.linear_model import LogisticRegression
    from sklearn.metrics import silhouette_samples
    from sklearn.model_selection import GroupKFold
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler

    x = np.asarray(embeddings, dtype=np.float64)
    y = np.asarray(after, dtype=bool)
    groups = np.asarray(episode)
    n_groups = len(np.unique(groups))
    if n_groups < 2:
        raise AnalysisInputError(
            f"the before/after probe is cross-validated by episode and needs frames of at least 2 episodes; "
            f"got {n_groups}"
        )
    if y.all() or not y.any():
        raise AnalysisInputError(
            f"the frames are all {'after' if y.all() else 'before'} the state change: nothing to separate"
        )
    k = min(folds, n_groups)
    pred = np.zeros(len(y), dtype=bool)
    for fold, (train, test) in enumerate(GroupKFold(n_splits=k).split(x, y, groups)):
        if y[train].all() or not y[train].any():
            raise AnalysisInputError(
                f"probe fold {fold}: its training episodes hold only "
                f"{'after' if y[train].all() else 'before'}-state-change frames; give more episodes with "
                "both kinds of frames"
            )
        probe = make_pipeline(StandardScaler(), LogisticRegression(max_iter=5000))
        probe.fit(x[train], y[train])
        pred[test] = probe.predict(x[test])
    rows = np.stack([y, pred], axis=1)
    sil = silhouette_samples(x, y.astype(int))
    return {
        "probe_balanced_accuracy": _balanced_accuracy(rows),
        "probe_ci95": list(bootstrap_ci(rows, groups, _balanced_accuracy, n_boot, seed)),
        "probe_folds": k,
        "silhouette": float(sil.mean()),
        "silhouette_ci95": list(bootstrap_ci(sil, groups, None, n_boot, seed)),
        "frames": int(len(y)),
        "episodes": int(n_groups),
    }
