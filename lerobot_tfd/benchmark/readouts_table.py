"""The representation readouts of the benchmark (`--heldout_demos`, with `--embed`): what each encoder's
frozen embedding of the held-out demonstration frames says without a rollout -- beside success, on the same
frames for every encoder, so the frames' difficulty cancels in every difference.

* **State probe**: held-out R^2 of a ridge probe from the embedding to the simulator's hand and object
  positions (`observation.environment_state`, recorded with the held-out demonstrations; `analysis.readouts`),
  folds by episode; its paired difference to the first encoder resamples the same episodes for both.
* **CKA to the first encoder** (linear CKA: 1 = the same representation up to rotation and scale), on at most
  `CKA_FRAMES` frames spread evenly over the episodes (frames next to each other are near copies).

Each (task, view) gets its own row; an encoder's summary is the mean over (task, view) with a stratified
bootstrap interval (episodes resampled within each (task, view)). The readouts are of the encoder as given --
the policy's training does not change it (`tfd_bc` trains on its frozen embedding) -- so they have no training
seed. A backbone with `random` weights is another network for every seed and has no readout (named).
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from lerobot_tfd.analysis import readouts
from lerobot_tfd.benchmark.config import BenchmarkConfig
from lerobot_tfd.benchmark.stages import demo_root, embedded_root, fixed_weights
from lerobot_tfd.envs import metaworld_sim as mw
from lerobot_tfd.errors import UserInputError
from lerobot_tfd.policies.embeddings import read_embeddings_record

logger = logging.getLogger("lerobot_tfd.benchmark")

ENV_STATE = "observation.environment_state"
CKA_FRAMES = 1000
N_BOOT = 1000


class ReadoutInputError(UserInputError):
    """Held-out embeddings that cannot be read out: no simulator state, or not the frames of the others."""


def heldout_embeddings(root: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[str]]:
    """(embedding (N, d), probe targets (N, k), episode (N,), target names) of an embedded held-out dataset;
    refused, naming the key, when it has no simulator state."""
    record = read_embeddings_record(root)
    if record is None:
        raise ReadoutInputError(f"{root}: not a lerobot-tfd-embed dataset (no meta/tfd_embeddings.json)")
    keys = [c["embedding_key"] for c in record["cameras"].values()]
    dataset = LeRobotDataset(f"local/{root.name}", root=root)
    features = dataset.meta.features
    if ENV_STATE not in features:
        raise ReadoutInputError(
            f"{root}: the held-out demonstrations have no `{ENV_STATE}` (the simulator's state): the state "
            "probe needs them recorded with lerobot-tfd-record --environment_state=true"
        )
    table = dataset.hf_dataset.with_format("numpy")
    embedding = np.concatenate([np.asarray(table[k]).reshape(len(table), -1) for k in keys], axis=1)
    state = np.asarray(table[ENV_STATE], dtype=np.float64).reshape(len(table), -1)
    names = list(features[ENV_STATE].get("names") or [f"state_{i}" for i in range(state.shape[1])])
    probe_all = not set(mw.PROBE_NAMES) <= set(names)
    cols = list(range(len(names))) if probe_all else [names.index(n) for n in mw.PROBE_NAMES]
    return embedding, state[:, cols], np.asarray(table["episode_index"]).reshape(-1), [names[c] for c in cols]


def _spread(n: int, most: int) -> np.ndarray:
    return np.unique(np.linspace(0, n - 1, min(n, most)).round().astype(np.int64))


def readout_summary(cfg: BenchmarkConfig) -> dict:
    """{"per_task_view": {"<task> <view>": {label: row}}, "encoders": {label: summary}, "skipped": {label:
    why}} from the embedded held-out demonstrations in `cfg.data_dir`; empty when the benchmark has none."""
    if not (cfg.heldout_demos and cfg.embed):
        return {}
    arms = [a for a in cfg.arms() if fixed_weights(a)]
    skipped = {a.label: "random weights: another network for every seed" for a in cfg.arms() if a not in arms}
    if not arms:
        return {"skipped": skipped}
    per_tv: dict[str, dict] = {}
    parts: dict[str, list] = {a.label: [] for a in arms}  # per (task, view): (targets, episodes, probe)
    for task in cfg.tasks:
        for view in cfg.views:
            _, demos, _ = demo_root(cfg, task, view, heldout=True)
            rows, first = {}, None
            for arm in arms:
                _, root = embedded_root(cfg, arm, demos)
                emb, targets, episodes, names = heldout_embeddings(root)
                probe = readouts.state_probe(emb, targets, episodes, n_boot=N_BOOT)
                row = {"state_probe_r2": probe["r2"], "ci95": probe["ci95"], "frames": probe["frames"]}
                row["targets"], row["embedding_dims"] = names, int(emb.shape[1])
                if first is None:
                    first = (arm.label, emb, targets, episodes, probe)
                else:
                    if not np.array_equal(episodes, first[3]) or not np.array_equal(targets, first[2]):
                        raise ReadoutInputError(
                            f"{root}: not the frames {first[0]}'s held-out embeddings hold (episodes or "
                            "states differ): the paired readouts need the same frames"
                        )
                    diff = readouts.paired_probe_difference(probe, first[4], targets, episodes, n_boot=N_BOOT)
                    row["difference_to_first"] = diff
                    pick = _spread(len(emb), CKA_FRAMES)
                    cka = readouts.cka_with_interval(first[1][pick], emb[pick], episodes[pick])
                    row["cka_to_first"] = cka | {"frames": len(pick)}
                rows[arm.label] = row
                parts[arm.label].append((targets, episodes, probe))
            per_tv[f"{task} {view}"] = rows
    encoders = {}
    base = arms[0].label
    for arm in arms:
        rows = [per_tv[tv][arm.label] for tv in per_tv]
        summary = {"state_probe_r2": float(np.mean([r["state_probe_r2"] for r in rows]))}
        summary["embedding_dims"] = rows[0]["embedding_dims"]
        if arm.label != base:
            value, ci = _pooled_difference(parts[arm.label], parts[base])
            summary["difference_to_first"] = {"value": value, "ci95": ci, "against": base}
            summary["cka_to_first"] = float(np.mean([r["cka_to_first"]["value"] for r in rows]))
        encoders[arm.label] = summary
    return {"per_task_view": per_tv, "encoders": encoders, "skipped": skipped, "cka_frames": CKA_FRAMES}


def _pooled_difference(mine: list, theirs: list, n_boot: int = N_BOOT, seed: int = 0) -> tuple[float, list]:
    """Mean over (task, view) of the R^2 difference of two probes, with a 95 % interval resampling episodes
    within each (task, view) (stratified: every (task, view) stays in every resample)."""
    rng = np.random.default_rng(seed)
    parts = []
    for (targets, episodes, a), (_, _, b) in zip(mine, theirs, strict=True):
        ids = np.unique(episodes)
        members = [np.flatnonzero(episodes == e) for e in ids]
        parts.append((targets, a["predictions"], b["predictions"], members))

    def r2_diff(targets: np.ndarray, pa: np.ndarray, pb: np.ndarray, index: np.ndarray) -> float:
        return readouts.r2(pa[index], targets[index]) - readouts.r2(pb[index], targets[index])

    value = float(np.mean([r2_diff(t, pa, pb, np.concatenate(m)) for t, pa, pb, m in parts]))
    draws = []
    for _ in range(n_boot):
        means = []
        for t, pa, pb, m in parts:
            index = np.concatenate([m[i] for i in rng.integers(0, len(m), len(m))])
            means.append(r2_diff(t, pa, pb, index))
        draws.append(np.mean(means))
    lo, hi = np.nanpercentile(draws, [2.5, 97.5])
    return value, [float(lo), float(hi)]


def readout_lines(cfg: BenchmarkConfig, summary: dict) -> list[str]:
    """The markdown of `readout_summary`."""
    if not summary:
        return []
    if not summary.get("encoders"):
        why = "; ".join(f"{label}: {reason}" for label, reason in summary["skipped"].items())
        return ["", f"_No representation readout: {why}._"]
    base = next(iter(summary["encoders"]))
    lines = [
        "",
        f"**Representation readouts on {cfg.heldout_demos} held-out demonstrations per task and view** "
        "(frozen embeddings; state probe: held-out R^2 of a ridge probe to the hand and object positions, "
        f"higher is better; CKA to {base}: 1 = the same representation):",
        "",
        f"| encoder | task, view | state-probe R^2 [95 % CI] | R^2 - {base}'s [95 % CI] "
        f"| CKA to {base} [95 % CI] |",
        "|---|---|---|---|---|",
    ]

    def interval(value: float, ci: list, sign: str = "") -> str:
        return f"{value:{sign}.3f} [{ci[0]:{sign}.3f}, {ci[1]:{sign}.3f}]"

    for label, enc in summary["encoders"].items():
        for tv, rows in summary["per_task_view"].items():
            row = rows[label]
            diff, cka = row.get("difference_to_first"), row.get("cka_to_first")
            cells = [
                interval(row["state_probe_r2"], row["ci95"]),
                interval(diff["r2_difference"], diff["ci95"], "+") if diff else "-",
                interval(cka["value"], cka["ci95"]) if cka else "1 (itself)",
            ]
            lines.append(f"| {label} | {tv} | " + " | ".join(cells) + " |")
        diff = enc.get("difference_to_first")
        mean_diff = interval(diff["value"], diff["ci95"], "+") if diff else "-"
        cka = f"{enc['cka_to_first']:.3f}" if "cka_to_first" in enc else "1 (itself)"
        lines.append(f"| **{label}** | mean | {enc['state_probe_r2']:.3f} | {mean_diff} | {cka} |")
    dims = {label: enc.get("embedding_dims") for label, enc in summary["encoders"].items()}
    if len(set(dims.values())) > 1:
        sizes = ", ".join(f"{label} {d}" for label, d in dims.items())
        lines.append(
            f"\n_Embedding sizes differ ({sizes}): each probe is fitted on its encoder's own embedding and "
            "CKA compares the frames' similarity structure, so both are defined across sizes; the probes' "
            "capacity differs with the size._"
        )
    for label, why in summary.get("skipped", {}).items():
        lines.append(f"\n_{label}: no readout ({why})._")
    return lines
