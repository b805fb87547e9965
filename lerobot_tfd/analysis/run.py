"""`lerobot-tfd-analyze`: Grad-CAM grid, t-SNE panels and the numbers behind them, for encoders side by side.

    lerobot-tfd-analyze --encoders='[r3m-resnet18, runs/tfd_time, runs/tfd_all]' \\
        --labels='[base, tfd-time, tfd-all]' --source=sim --output_dir=outputs/analysis
    lerobot-tfd-analyze gradcam --source=dataset --dataset.root=data/mw_drawer --encoders='[runs/tfd_all]'

Frames come from held-out simulated rollouts (`--source=sim`, exact boxes), an Ego4D-layout FHO directory
(`--source=fho --fho.root=...`) or a LeRobotDataset
(`--source=dataset --dataset.repo_id=... | --dataset.root=...`). Each encoder embeds every frame once; the
embeddings feed the t-SNE, the probe, the silhouette and the `before_after` CAM target
(`--cam.target=before_after`). Written to `output_dir`: `gradcam.png`, `tsne.png`, `tsne_points.csv`,
`cam_mass_frames.csv`, `metrics.json` and `metrics.md`.
"""

from __future__ import annotations

import csv
import dataclasses
import logging
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from lerobot_tfd.analysis import cam as cam_lib
from lerobot_tfd.analysis import plots, readouts, stats
from lerobot_tfd.analysis.sources import (
    AnalysisFrames,
    AnalysisInputError,
    fho_frames,
    lerobot_frames,
    simulated_episodes,
    spread,
)
from lerobot_tfd.cli import run_cli
from lerobot_tfd.encoders import BACKBONES, load_encoder, locate_encoder
from lerobot_tfd.envs import metaworld_sim as mw
from lerobot_tfd.rundir import (
    atomic_file,
    atomic_write_json,
    atomic_write_text,
    check_not_source,
    check_writable,
)

logger = logging.getLogger("lerobot_tfd.analysis")

ANALYSES = ("gradcam", "tsne", "state_probe")
DEFAULT_ANALYSES = ("gradcam", "tsne")  # `state_probe` needs frames with simulator state: asked for by name
SOURCES = ("sim", "fho", "dataset")


@dataclass
class SimSource:
    """Held-out simulated rollouts: tasks, rollouts per task, camera, frame side, seed (split `analysis`)."""

    tasks: list[str] = field(
        default_factory=lambda: [
            "drawer-open-v3",
            "button-press-topdown-v3",
            "door-open-v3",
            "window-open-v3",
        ]
    )
    episodes_per_task: int = 2
    camera: str = "corner2"
    image_size: int = 224
    seed: int = 0


@dataclass
class FHOSource:
    """An Ego4D-layout FHO directory: root, split, frame store (`auto`, `video` or `jpeg`)."""

    root: str | None = None
    split: str = "val"
    frames: str = "auto"


@dataclass
class DatasetSource:
    """A LeRobotDataset: repo id and/or local root, episodes (default all), camera key, split key."""

    repo_id: str | None = None
    root: str | None = None
    episodes: list[int] | None = None
    image_key: str | None = None
    split_key: str | None = None


@dataclass
class CamOptions:
    """Args: method (`gradcam`, `gradcam++`, `eigencam`); target (`norm` or `before_after`, see
    `lerobot_tfd.analysis.cam`); scenes: rows of the grid; batch_size of the CAM passes."""

    method: str = "gradcam"
    target: str = "norm"
    scenes: int = 4
    batch_size: int = 16


@dataclass
class AnalyzeConfig:
    """`lerobot-tfd-analyze` options.

    Args:
        encoders: backbone names, TFDEncoder directories, `lerobot-tfd-train` outputs or Hub ids.
        labels: display names (default: derived from `encoders`).
        encoder_weights: label -> original checkpoint to import into a backbone-name encoder.
        image_size: side that backbone-name encoders run at (default: theirs); saved encoders keep their own.
        analyses: which pictures (`gradcam`, `tsne`); the numbers of both are always computed when possible;
            `state_probe` adds a ridge probe from each embedding to the simulator's hand and object positions
            (a LeRobotDataset with `observation.environment_state`: `lerobot-tfd-record
            --environment_state=true`), held-out R^2 by episode.
        source: `sim`, `fho` or `dataset`, with the options of `sim`, `fho` or `dataset`.
        max_frames: frames analysed in all (spread evenly over the episodes).
        cam: the Grad-CAM options. tsne_perplexity: t-SNE's perplexity (capped at (N - 1) / 3).
        n_boot: bootstrap resamples for the intervals. seed: of t-SNE, bootstraps and random-init encoders.
        output_dir: where the figures and tables go; overwrite: replace a previous analysis there.
        device: `cpu`, `cuda` or null for auto.
    """

    encoders: list[str] = field(default_factory=lambda: ["r3m-resnet18"])
    labels: list[str] | None = None
    encoder_weights: dict[str, str] = field(default_factory=dict)
    image_size: int | None = None
    analyses: list[str] = field(default_factory=lambda: list(DEFAULT_ANALYSES))
    source: str = "sim"
    sim: SimSource = field(default_factory=SimSource)
    fho: FHOSource = field(default_factory=FHOSource)
    dataset: DatasetSource = field(default_factory=DatasetSource)
    max_frames: int = 200
    cam: CamOptions = field(default_factory=CamOptions)
    tsne_perplexity: float = 30.0
    n_boot: int = 2000
    seed: int = 0
    output_dir: str = "outputs/analysis"
    overwrite: bool = False
    device: str | None = None

    def __post_init__(self) -> None:
        if not self.encoders:
            raise ValueError("`encoders` must name at least one encoder")
        for spec in self.encoders:  # a missing path or a directory without an encoder, before any work
            locate_encoder(spec)
        if self.labels is None:
            self.labels = [Path(e).name if Path(e).exists() else e for e in self.encoders]
        if len(self.labels) != len(self.encoders):
            raise ValueError(f"{len(self.labels)} `labels` for {len(self.encoders)} `encoders`")
        if len(set(self.labels)) != len(self.labels):
            raise ValueError(f"encoder labels must be distinct, got {self.labels}; pass --labels")
        unknown = set(self.encoder_weights) - set(self.labels)
        if unknown:
            raise ValueError(
                f"`encoder_weights` names {sorted(unknown)}, which are not among the labels {self.labels}"
            )
        bad = [a for a in self.analyses if a not in ANALYSES]
        if bad or not self.analyses:
            raise ValueError(
                f"`analyses` must be a non-empty subset of {list(ANALYSES)}, got {self.analyses}"
            )
        if self.source not in SOURCES:
            raise ValueError(f"`source` must be one of {list(SOURCES)}, got {self.source!r}")
        if self.cam.method not in cam_lib.cam_methods():
            raise ValueError(
                f"`cam.method` must be one of {list(cam_lib.cam_methods())}, got {self.cam.method!r}"
            )
        if self.cam.target not in cam_lib.CAM_TARGETS:
            raise ValueError(
                f"`cam.target` must be one of {list(cam_lib.CAM_TARGETS)}, got {self.cam.target!r}"
            )
        if self.max_frames < 4:
            raise ValueError(f"`max_frames` must be at least 4, got {self.max_frames}")


def load_frames(cfg: AnalyzeConfig) -> AnalysisFrames:
    if cfg.source == "sim":
        s = cfg.sim
        return simulated_episodes(
            s.tasks, s.episodes_per_task, cfg.max_frames, s.seed, s.camera, s.image_size
        )
    if cfg.source == "fho":
        if cfg.fho.root is None:
            raise AnalysisInputError("`--source=fho` needs `--fho.root` (an Ego4D-layout FHO directory)")
        return fho_frames(cfg.fho.root, cfg.fho.split, cfg.max_frames, cfg.fho.frames)
    d = cfg.dataset
    return lerobot_frames(d.repo_id, d.root, d.episodes, d.image_key, d.split_key, cfg.max_frames)


def load_analysis_encoder(cfg: AnalyzeConfig, spec: str, label: str, device: torch.device) -> torch.nn.Module:
    if spec in BACKBONES:
        torch.manual_seed(cfg.seed)  # a random-init backbone is the same on every run
        encoder = load_encoder(spec, cfg.encoder_weights.get(label), cfg.image_size)
    else:
        encoder = load_encoder(spec)
    return encoder.to(device).eval()


def scene_rows(frames: AnalysisFrames, n: int) -> np.ndarray:
    """The grid's scenes, chosen by rule, not by eye: episodes spread evenly, and in each the
    after-state-change frame (with boxes when there are any) nearest the middle of its after part."""
    episodes = np.unique(frames.episode)
    rows = []
    for e in episodes[spread(len(episodes), n)]:
        idx = np.flatnonzero((frames.episode == e) & frames.after)
        with_boxes = [i for i in idx if frames.boxes[i]]
        idx = np.array(with_boxes) if with_boxes else idx
        if len(idx):
            rows.append(int(idx[len(idx) // 2]))
    return np.array(rows, dtype=int)


def _fmt(value: float | None, ci: list[float] | None = None) -> str:
    if value is None:
        return "--"
    return f"{value:.3f} [{ci[0]:.3f}, {ci[1]:.3f}]" if ci else f"{value:.3f}"


def metrics_table(result: dict) -> str:
    lines = [
        "| encoder | CAM mass in boxes, after the change [95% CI] | uniform floor | frames | "
        "probe balanced acc. [95% CI] | silhouette [95% CI] | linear CKA to the first [95% CI] |",
        "|---|---|---|---|---|---|---|",
    ]
    for label, r in result["encoders"].items():
        mass, sep, cka = r.get("cam_mass"), r["separability"], r.get("cka_to_first")
        lines.append(
            f"| {label} | {_fmt(mass['mean'], mass['ci95']) if mass else '--'} | "
            f"{_fmt(mass['floor']) if mass else '--'} | {mass['frames'] if mass else 0} | "
            f"{_fmt(sep['probe_balanced_accuracy'], sep['probe_ci95'])} | "
            f"{_fmt(sep['silhouette'], sep['silhouette_ci95'])} | "
            f"{_fmt(cka['value'], cka['ci95']) if cka else '1 (itself)'} |"
        )
    c = result["frames"]
    notes = [
        "",
        f"Frames: {c['frames']} ({c['before']} before, {c['after']} after the state change) of "
        f"{c['episodes']} episodes -- {result['source']}.",
        f"CAM: {result['cam']['method']} on the embedding's `{result['cam']['target']}` scalar "
        f"({cam_lib.__name__}); mass = share of map energy inside the union of the gripper/hand and object "
        "boxes, averaged over after-state-change frames; floor = the boxes' share of the "
        "image (a uniform map's value).",
        f"Probe: logistic regression on standardised embeddings, {result['probe_folds']}-fold "
        "cross-validation by episode, balanced accuracy (0.5 = chance). Silhouette: Euclidean, in embedding "
        f"space. Intervals: percentile bootstrap over episodes ({result['n_boot']} resamples). Linear CKA: "
        "of each encoder's embeddings with the first's on the same frames (1 = the same representation up to "
        "rotation and scale; defined across embedding sizes; at most 200 resamples).",
    ]
    return "\n".join(lines + notes) + "\n"


@dataclass
class CamRows:
    """The frames that get a CAM: the grid's `scenes`, and the after-state-change frames with boxes (`mass`,
    the CAM mass); `cam` is their union (empty without the `gradcam` analysis)."""

    scenes: np.ndarray
    mass: np.ndarray
    cam: np.ndarray

    @classmethod
    def of(cls, cfg: AnalyzeConfig, frames: AnalysisFrames) -> CamRows:
        none = np.zeros(0, dtype=int)
        want_cam = "gradcam" in cfg.analyses
        scenes = scene_rows(frames, cfg.cam.scenes) if want_cam else none
        mass = np.array([i for i in np.flatnonzero(frames.after) if frames.boxes[i]], dtype=int)
        return cls(scenes, mass, np.union1d(mass, scenes).astype(int) if want_cam else none)


@dataclass
class Figures:
    """What the figures and per-frame tables need, gathered encoder by encoder."""

    tsne_points: dict[str, np.ndarray] = field(default_factory=dict)
    grid_cams: dict[str, list[np.ndarray]] = field(default_factory=dict)
    mass_rows_csv: list[tuple] = field(default_factory=list)


def run_analysis(cfg: AnalyzeConfig) -> dict:
    """Run the analysis of `cfg`; returns what `metrics.json` holds."""
    t_start = time.perf_counter()
    out = Path(cfg.output_dir).expanduser()
    if (out / "metrics.json").exists() and not cfg.overwrite:
        raise FileExistsError(
            f"{out} already holds an analysis (metrics.json); pass --overwrite=true to replace it"
        )
    sources = {"--fho.root": cfg.fho.root, "--dataset.root": cfg.dataset.root}
    check_not_source(out, sources, what="analysis output", option="--output_dir")
    check_writable(
        out,
        overwrite=cfg.overwrite,
        what="analysis output",
        hint="it holds no analysis (no metrics.json): choose another --output_dir, or pass --overwrite=true "
        "to write the analysis among its files",
    )
    out.mkdir(parents=True, exist_ok=True)
    device = torch.device(cfg.device or ("cuda" if torch.cuda.is_available() else "cpu"))
    frames = _checked_frames(cfg)
    probe_targets = _probe_targets(cfg, frames)
    t_frames = time.perf_counter() - t_start
    rows = CamRows.of(cfg, frames)
    result: dict = {
        "source": frames.source,
        "frames": frames.counts(),
        "cam": {"method": cfg.cam.method, "target": cfg.cam.target, "layers": {}},
        "n_boot": cfg.n_boot,
        "encoders": {},
        "timings_s": {"frames": round(t_frames, 2)},
        "config": dataclasses.asdict(cfg),
    }
    figures = Figures()
    first: tuple[str, np.ndarray, dict | None] | None = None
    for spec, label in zip(cfg.encoders, cfg.labels, strict=True):
        entry, layer, emb = analyse_encoder(cfg, spec, label, device, frames, rows, figures)
        if probe_targets is not None:
            probe = readouts.state_probe(emb, probe_targets[0], frames.episode, n_boot=cfg.n_boot)
            entry["state_probe"] = {k: probe[k] for k in ("r2", "ci95", "frames")} | {
                "targets": probe_targets[1]
            }
        if first is None:
            first = (label, emb, probe if probe_targets is not None else None)
        else:  # how far this encoder's representation is from the first's, on the same frames
            cka = readouts.cka_with_interval(first[1], emb, frames.episode, n_boot=min(cfg.n_boot, 200))
            entry["cka_to_first"] = cka | {"against": first[0]}
            if probe_targets is not None:
                diff = readouts.paired_probe_difference(probe, first[2], probe_targets[0], frames.episode)
                entry["state_probe"]["difference_to_first"] = diff | {"against": first[0]}
        result["probe_folds"] = entry["separability"]["probe_folds"]
        if layer is not None:
            result["cam"]["layers"][label] = layer
        result["encoders"][label] = entry
    _write_outputs(cfg, out, frames, result, figures, rows.scenes)
    result["timings_s"]["total"] = round(time.perf_counter() - t_start, 2)
    atomic_write_json(out / "metrics.json", result)
    return result


def _probe_targets(cfg: AnalyzeConfig, frames: AnalysisFrames) -> tuple[np.ndarray, list[str]] | None:
    """(targets, their names) of the state probe -- MetaWorld's hand and object positions where the state
    names them, else every column -- or None when the probe is not asked for; refused, naming the key, for
    frames without simulator state (never a probe on something else)."""
    if "state_probe" not in cfg.analyses:
        return None
    if frames.state is None:
        raise AnalysisInputError(
            f"--analyses asks for state_probe, but the frames ({frames.source}) carry no simulator state: "
            "the probe reads `observation.environment_state` of a LeRobotDataset (--source=dataset; "
            "MetaWorld demonstrations recorded with lerobot-tfd-record --environment_state=true)"
        )
    names = frames.state_names or [f"state_{i}" for i in range(frames.state.shape[1])]
    if set(mw.PROBE_NAMES) <= set(names):
        cols = [names.index(n) for n in mw.PROBE_NAMES]
        return frames.state[:, cols], list(mw.PROBE_NAMES)
    return frames.state, names


def _checked_frames(cfg: AnalyzeConfig) -> AnalysisFrames:
    """The source's frames, of at least 2 episodes (the probe is cross-validated by episode)."""
    frames = load_frames(cfg)
    logger.info("frames: %s -- %s", frames.counts(), frames.source)
    if frames.num_episodes < 2:
        raise AnalysisInputError(
            "the analysis needs at least 2 episodes (the probe is cross-validated by episode); the source "
            f"gave {frames.num_episodes}"
        )
    return frames


def analyse_encoder(
    cfg: AnalyzeConfig,
    spec: str,
    label: str,
    device: torch.device,
    frames: AnalysisFrames,
    rows: CamRows,
    figures: Figures,
) -> tuple[dict, str | None, np.ndarray]:
    """One encoder's `metrics.json` entry (embedding, separability, CAM mass, timings), its CAM layer (None
    without CAMs) and its embeddings of the frames; its t-SNE points and grid maps go to `figures`."""
    t0 = time.perf_counter()
    encoder = load_analysis_encoder(cfg, spec, label, device)
    emb = cam_lib.embed_frames(encoder, frames.images)
    timings = {"load_and_embed": round(time.perf_counter() - t0, 2)}
    entry: dict = {
        "spec": spec,
        "backbone": encoder.backbone_name,
        "image_size": encoder.image_size,
        "embed_dim": int(emb.shape[1]),
        "separability": stats.separability(
            emb, frames.after, frames.episode, seed=cfg.seed, n_boot=cfg.n_boot
        ),
    }
    if "tsne" in cfg.analyses:
        t1 = time.perf_counter()
        figures.tsne_points[label] = tsne_2d(emb, cfg.tsne_perplexity, cfg.seed)
        timings["tsne"] = round(time.perf_counter() - t1, 2)
    layer = None
    if "gradcam" in cfg.analyses and len(rows.cam):
        t1 = time.perf_counter()
        layer = _encoder_cams(cfg, encoder, emb, label, frames, rows, entry, figures)
        timings["cam"] = round(time.perf_counter() - t1, 2)
    entry["timings_s"] = timings
    return entry, layer, emb


def _encoder_cams(
    cfg: AnalyzeConfig,
    encoder: torch.nn.Module,
    emb: np.ndarray,
    label: str,
    frames: AnalysisFrames,
    rows: CamRows,
    entry: dict,
    figures: Figures,
) -> str:
    """The CAMs of `rows.cam`: CAM mass into `entry`, the grid's maps into `figures`; returns the layer."""
    direction = (
        cam_lib.before_after_direction(emb, frames.after) if cfg.cam.target == "before_after" else None
    )
    cams = cam_lib.compute_cams(
        encoder, frames.images[rows.cam], cfg.cam.method, cfg.cam.target, direction, cfg.cam.batch_size
    )
    _, _, layer_name = cam_lib.cam_layer(encoder)
    geometry = cam_lib.InputGeometry.of(encoder, *frames.images.shape[1:3])
    by_row = dict(zip(rows.cam.tolist(), cams, strict=True))
    if len(rows.mass):
        entry["cam_mass"] = _cam_mass(cfg, label, frames, rows.mass, by_row, geometry, figures)
    else:
        entry["cam_mass"] = None
        entry["cam_mass_note"] = "the source has no boxes for after-state-change frames"
    figures.grid_cams[label] = [geometry.to_original(by_row[i]) for i in rows.scenes]
    return f"{layer_name} ({encoder.grid_size[0]}x{encoder.grid_size[1]} grid)"


def _cam_mass(
    cfg: AnalyzeConfig,
    label: str,
    frames: AnalysisFrames,
    mass_rows: np.ndarray,
    by_row: dict[int, np.ndarray],
    geometry: cam_lib.InputGeometry,
    figures: Figures,
) -> dict:
    """Share of CAM energy inside the boxes over `mass_rows`, with its bootstrap interval over episodes and
    the uniform floor; the per-frame values go to `figures.mass_rows_csv`."""
    masks = np.stack([geometry.mask(frames.boxes[i]) for i in mass_rows])
    fractions = stats.cam_mass(np.stack([by_row[i] for i in mass_rows]), masks)
    floors = masks.mean(axis=(1, 2))
    groups = frames.episode[mass_rows]
    figures.mass_rows_csv += [
        (label, frames.episode_names[frames.episode[i]], int(frames.frame_index[i]), float(f), float(fl))
        for i, f, fl in zip(mass_rows, fractions, floors, strict=True)
    ]
    return {
        "mean": float(fractions.mean()),
        "ci95": list(stats.bootstrap_ci(fractions, groups, None, cfg.n_boot, cfg.seed)),
        "floor": float(floors.mean()),
        "frames": int(len(mass_rows)),
        "zero_maps": int(sum(float(by_row[i].sum()) == 0.0 for i in mass_rows)),
    }


def tsne_2d(embeddings: np.ndarray, perplexity: float, seed: int) -> np.ndarray:
    from sklearn.manifold import TSNE

    n = len(embeddings)
    perp = float(min(perplexity, max(1.0, (n - 1) / 3)))
    return TSNE(
        n_components=2, perplexity=perp, init="pca", learning_rate="auto", random_state=seed
    ).fit_transform(np.asarray(embeddings, dtype=np.float64))


def _write_outputs(
    cfg: AnalyzeConfig, out: Path, frames: AnalysisFrames, result: dict, figures: Figures, scenes: np.ndarray
) -> None:
    """The figures, the per-frame tables and `metrics.md`; `result["files"]` names what was written."""
    files = {}
    if figures.tsne_points:
        _write_tsne(out, frames, result, figures.tsne_points)
        files.update(tsne="tsne.png", tsne_points="tsne_points.csv")
    if figures.grid_cams and len(scenes):
        _write_gradcam(cfg, out, frames, result, figures.grid_cams, scenes)
        files["gradcam"] = "gradcam.png"
    if figures.mass_rows_csv:
        with atomic_file(out / "cam_mass_frames.csv") as tmp, open(tmp, "w", newline="") as f:
            writer = csv.writer(f)
            writer.writerow(["encoder", "episode", "frame_index", "cam_mass", "uniform_floor"])
            writer.writerows([(a, b, c, f"{d:.5f}", f"{e:.5f}") for a, b, c, d, e in figures.mass_rows_csv])
        files["cam_mass_frames"] = "cam_mass_frames.csv"
    atomic_write_text(out / "metrics.md", metrics_table(result))
    files.update(metrics="metrics.json", table="metrics.md")
    result["files"] = files


def _write_tsne(out: Path, frames: AnalysisFrames, result: dict, tsne_points: dict[str, np.ndarray]) -> None:
    """`tsne.png` (one panel per encoder) and its points, `tsne_points.csv`."""
    notes = {
        label: "probe {:.2f}, silhouette {:.2f}".format(
            result["encoders"][label]["separability"]["probe_balanced_accuracy"],
            result["encoders"][label]["separability"]["silhouette"],
        )
        for label in tsne_points
    }
    plots.tsne_panels(
        out / "tsne.png",
        tsne_points,
        frames.after,
        f"t-SNE of per-frame embeddings, {len(frames)} frames of {frames.num_episodes} episodes",
        notes,
    )
    with atomic_file(out / "tsne_points.csv") as tmp, open(tmp, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["encoder", "episode", "frame_index", "after_state_change", "x", "y"])
        for label, xy in tsne_points.items():
            for i in range(len(frames)):
                writer.writerow(
                    [
                        label,
                        frames.episode_names[frames.episode[i]],
                        int(frames.frame_index[i]),
                        int(frames.after[i]),
                        f"{xy[i, 0]:.5f}",
                        f"{xy[i, 1]:.5f}",
                    ]
                )


def _write_gradcam(
    cfg: AnalyzeConfig,
    out: Path,
    frames: AnalysisFrames,
    result: dict,
    grid_cams: dict[str, list[np.ndarray]],
    scenes: np.ndarray,
) -> None:
    """`gradcam.png`: the scenes' frames and each encoder's maps, its CAM mass in the notes."""
    notes = {}
    for label, entry in result["encoders"].items():
        mass = entry.get("cam_mass")
        notes[label] = f"CAM mass {mass['mean']:.2f} (floor {mass['floor']:.2f})" if mass else ""
    plots.gradcam_grid(
        out / "gradcam.png",
        [frames.images[i] for i in scenes],
        [frames.boxes[i] for i in scenes],
        [f"{frames.episode_names[frames.episode[i]]}\nframe {frames.frame_index[i]} (after)" for i in scenes],
        grid_cams,
        notes,
        f"{cfg.cam.method} of the embedding's `{cfg.cam.target}` scalar at each encoder's last spatial layer",
        "Scenes: per episode (spread evenly), the after-state-change frame nearest the middle of the after "
        "part. Maps scaled to [0, 1] per frame; CAM mass = share of the map inside the dashed boxes, over "
        "all after-state-change frames.",
    )


def _analyze_and_print(cfg: AnalyzeConfig) -> None:
    result = run_analysis(cfg)
    print((Path(cfg.output_dir) / "metrics.md").read_text())
    print(
        f"took {result['timings_s']['total']} s; files in {cfg.output_dir}: "
        f"{sorted(result['files'].values())}"
    )


def main() -> None:
    """`lerobot-tfd-analyze`; `lerobot-tfd-analyze gradcam ...` / `tsne ...` runs that analysis alone."""
    argv = sys.argv[1:]
    if argv and argv[0] in ANALYSES:
        argv = [f"--analyses=[{argv[0]}]", *argv[1:]]
    run_cli(
        AnalyzeConfig,
        _analyze_and_print,
        prog="lerobot-tfd-analyze",
        user_errors=(AnalysisInputError, FileExistsError),
        argv=argv,
    )


if __name__ == "__main__":
    main()
