"""Frames to analyse, each with its episode, whether the state change has happened, and (when known) boxes.

Three sources, one result (`AnalysisFrames`):

* `simulated_episodes` -- held-out MetaWorld rollouts made by the same code as `lerobot-tfd-synth`
  (`sim_fho.simulate`), with seeds drawn for the split `analysis`, so they are never the rollouts of a
  `train` or `val` split. Exact per-frame boxes of the gripper and of the moving part of the object; the
  split before / after is the rollout's PNR (the first step where the object has moved `pnr_fraction` of its
  largest displacement).
* `fho_frames` -- an Ego4D-layout FHO directory (Ego4D itself or `lerobot-tfd-synth` output): the frames of
  every OSCC/PNR window with a state change, before / after its PNR frame; boxes where the SCOD annotation
  has a keyframe.
* `lerobot_frames` -- episodes of a LeRobotDataset; the split comes from a per-frame key (`state_change`,
  or the first `next.success` of a MetaWorld recording). No boxes.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from lerobot_tfd.datasets.writing import check_local_root
from lerobot_tfd.errors import UserInputError

logger = logging.getLogger(__name__)

SPLIT_KEYS = ("state_change", "next.success", "success")


class AnalysisInputError(UserInputError):
    """Frames that cannot be analysed as asked (no annotation for the split, too few episodes, ...)."""


@dataclass
class AnalysisFrames:
    """N frames of E episodes.

    Attributes:
        images: (N, H, W, 3) uint8.
        episode: (N,) episode index (0..E-1) of every frame; `episode_names[e]` names it.
        after: (N,) bool -- the frame is at or after the state change.
        frame_index: (N,) the frame's index (or simulator step) within its episode.
        boxes: per frame, the (x, y, width, height) pixel boxes of the interaction region (gripper / hand and
            the object of change); None where they are not known.
        source: a one-line description of where the frames came from.
        state: (N, k) privileged simulator state of every frame (a LeRobotDataset's
            `observation.environment_state`), None where the source has none; `state_names` its columns.
    """

    images: np.ndarray
    episode: np.ndarray
    after: np.ndarray
    frame_index: np.ndarray
    episode_names: list[str]
    boxes: list[list[tuple[float, float, float, float]] | None] = field(default_factory=list)
    source: str = ""
    state: np.ndarray | None = None
    state_names: list[str] | None = None

    def __post_init__(self) -> None:
        n = len(self.images)
        if not self.boxes:
            self.boxes = [None] * n
        for name, value in (
            ("episode", self.episode),
            ("after", self.after),
            ("frame_index", self.frame_index),
        ):
            if len(value) != n:
                raise ValueError(f"`{name}` has {len(value)} entries for {n} images")
        if len(self.boxes) != n:
            raise ValueError(f"`boxes` has {len(self.boxes)} entries for {n} images")
        if self.state is not None and len(self.state) != n:
            raise ValueError(f"`state` has {len(self.state)} rows for {n} images")

    def __len__(self) -> int:
        return len(self.images)

    @property
    def num_episodes(self) -> int:
        return len(np.unique(self.episode))

    def subset(self, index: np.ndarray) -> AnalysisFrames:
        index = np.asarray(index)
        return AnalysisFrames(
            images=self.images[index],
            episode=self.episode[index],
            after=self.after[index],
            frame_index=self.frame_index[index],
            episode_names=self.episode_names,
            boxes=[self.boxes[i] for i in index],
            source=self.source,
            state=None if self.state is None else self.state[index],
            state_names=self.state_names,
        )

    def counts(self) -> dict[str, int]:
        return {
            "frames": len(self),
            "episodes": self.num_episodes,
            "before": int((~self.after).sum()),
            "after": int(self.after.sum()),
            "with_boxes": sum(b is not None and len(b) > 0 for b in self.boxes),
        }


def spread(n: int, k: int) -> np.ndarray:
    """`k` indices spread evenly over range(n) (all of them when k >= n)."""
    if k >= n:
        return np.arange(n)
    return np.unique(np.linspace(0, n - 1, k).round().astype(int))


def _cap(frames: AnalysisFrames, max_frames: int | None) -> AnalysisFrames:
    """Keep at most `max_frames`, the same share of every episode, evenly spread over each episode."""
    if max_frames is None or len(frames) <= max_frames:
        return frames
    keep = []
    episodes = np.unique(frames.episode)
    per_episode = max(1, max_frames // len(episodes))
    for e in episodes:
        idx = np.flatnonzero(frames.episode == e)
        keep.append(idx[spread(len(idx), per_episode)])
    return frames.subset(np.concatenate(keep))


def _join(
    images: list[np.ndarray],
    after: list[np.ndarray],
    frame_index: list[np.ndarray],
    names: list[str],
    boxes: list,
    source: str,
    max_frames: int | None,
) -> AnalysisFrames:
    """One `AnalysisFrames` from per-episode arrays (episode e = the e-th entry), capped at `max_frames`."""
    frames = AnalysisFrames(
        images=np.concatenate(images),
        episode=np.concatenate([np.full(len(x), e) for e, x in enumerate(images)]),
        after=np.concatenate(after),
        frame_index=np.concatenate(frame_index),
        episode_names=names,
        boxes=boxes,
        source=source,
    )
    return _cap(frames, max_frames)


# ------------------------------------------------------------------------------------------ simulated
def simulated_episodes(
    tasks: list[str],
    episodes_per_task: int = 2,
    max_frames: int | None = 200,
    seed: int = 0,
    camera: str = "corner2",
    image_size: int = 224,
) -> AnalysisFrames:
    """Held-out simulated rollouts (see the module docstring), rendered every k-th step to give about
    `max_frames` frames in all; rollouts the expert fails are replaced by the next seed."""
    from lerobot_tfd.data import sim_fho

    cfg = sim_fho.SynthConfig(
        out="unused",
        tasks=list(tasks),
        camera=camera,
        image_size=image_size,
        train_rollouts=0,
        val_rollouts=0,
    )
    total_steps_guess = 190  # wander (60-90) + expert (~70) + post (24): only sets the render stride
    n_episodes = len(cfg.tasks) * episodes_per_task
    stride = 1 if max_frames is None else max(1, (n_episodes * total_steps_guess) // max_frames)
    images, after, frame_index, boxes, names = [], [], [], [], []
    for task in cfg.tasks:
        made, attempt = 0, 0
        while made < episodes_per_task:
            if attempt >= 4 * episodes_per_task + 4:
                raise AnalysisInputError(
                    f"the MetaWorld expert changed the state of {task!r} in only {made} of {attempt} "
                    "held-out rollouts"
                )
            job = sim_fho.RolloutJob(
                task, "analysis", attempt, False, sim_fho.job_seed(seed, task, "analysis", attempt)
            )
            attempt += 1
            result = sim_fho.simulate(job, cfg, stride=stride)
            if "discard" in result:
                logger.info("held-out rollout %s discarded: %s", job.video_uid, result["discard"])
                continue
            names.append(job.video_uid)
            steps = result["steps"]
            images.append(result["frames"])
            after.append(steps >= result["pnr"])
            frame_index.append(steps)
            boxes += [[tuple(b[1:]) for b in found] for found in result["frame_boxes"]]
            made += 1
    source = (
        f"{len(names)} held-out simulated rollouts ({', '.join(cfg.tasks)}; camera {camera}, {image_size}px, "
        f"every {stride} steps; split `analysis`, seed {seed}); before/after = the rollout's PNR"
    )
    return _join(images, after, frame_index, names, boxes, source, max_frames)


ENV_STATE = "observation.environment_state"  # LeRobot's key for privileged simulator state


# ------------------------------------------------------------------------------------------------ FHO
def fho_frames(
    root: str | Path, split: str = "val", max_frames: int | None = 200, source: str = "auto"
) -> AnalysisFrames:
    """The state-change windows of an Ego4D-layout FHO directory (see the module docstring)."""
    from lerobot_tfd.data.annotations import read_oscc_pnr, read_scod
    from lerobot_tfd.data.fho_dataset import annotation_path
    from lerobot_tfd.data.frames import open_store

    root = Path(root).expanduser()
    oscc_path = annotation_path(root, "oscc-pnr", split)
    if oscc_path is None:
        raise AnalysisInputError(
            f"{root} has no OSCC/PNR annotation for split {split!r}: the before/after split is read from "
            f"annotations/fho_oscc-pnr_{split}.json (the PNR frame of each window)"
        )
    clips, _ = read_oscc_pnr(oscc_path)
    clips = [c for c in clips if c.state_change]
    if not clips:
        raise AnalysisInputError(
            f"{oscc_path} has no window with a state change (every `state_change` is false)"
        )
    scod_boxes: dict[tuple[str, int], list[tuple[float, float, float, float]]] = {}
    scod_path = annotation_path(root, "scod", split)
    if scod_path is not None:
        for frame in read_scod(scod_path)[0]:
            scod_boxes[(frame.video_uid, frame.frame_number)] = [
                (b.x, b.y, b.width, b.height) for b in frame.boxes
            ]
    store = open_store(root, source)
    per_clip = None if max_frames is None else max(2, max_frames // len(clips))
    images, after, frame_index, boxes, names = [], [], [], [], []
    for clip in clips:
        wanted = list(range(clip.start_frame, clip.end_frame + 1))
        if per_clip is not None:
            wanted = [wanted[i] for i in spread(len(wanted), per_clip)]
        pixels, shown = store.read_oscc(clip, wanted)  # OSCC frames are read exactly: shown == wanted
        images.append(pixels)
        names.append(clip.unique_id)
        after.append(np.array(wanted) >= clip.pnr_frame)
        frame_index.append(np.array(wanted))
        boxes += [scod_boxes.get((clip.video_uid, f)) for f in wanted]
    source = f"{len(clips)} state-change windows of {oscc_path}; before/after = the window's PNR frame"
    return _join(images, after, frame_index, names, boxes, source, max_frames)


# ------------------------------------------------------------------------------------------ LeRobot
def lerobot_frames(
    repo_id: str | None,
    root: str | Path | None,
    episodes: list[int] | None = None,
    image_key: str | None = None,
    split_key: str | None = None,
    max_frames: int | None = 200,
) -> AnalysisFrames:
    """Whole episodes of a LeRobotDataset, split at the first frame where `split_key` is true."""
    import torch
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    if repo_id is None and root is None:
        raise AnalysisInputError("give `dataset.repo_id` or `dataset.root` for the LeRobotDataset source")
    if root is not None:
        root = check_local_root(root, "--dataset.root")
    ds = LeRobotDataset(repo_id or Path(root).name, root=root, episodes=episodes)
    features = ds.meta.features
    cameras = [k for k, f in features.items() if f["dtype"] in ("image", "video")]
    if image_key is None:
        if not cameras:
            raise AnalysisInputError(f"dataset {ds.repo_id} has no image or video feature")
        image_key = cameras[0]
    elif image_key not in cameras:
        raise AnalysisInputError(
            f"`dataset.image_key` {image_key!r} is not a camera of {ds.repo_id}: {cameras}"
        )
    keys = [split_key] if split_key else list(SPLIT_KEYS)
    found = next((k for k in keys if k in features), None)
    if found is None:
        raise AnalysisInputError(
            f"dataset {ds.repo_id} has no state-change annotation for the before/after split: looked for the "
            f"per-frame key(s) {keys} in meta/info.json `features` (true from the state change on; "
            "`next.success` of a MetaWorld recording counts from its first success)"
        )
    hf = ds.hf_dataset.with_format(None)
    ep_col = np.asarray(hf["episode_index"])
    flags = np.asarray([np.asarray(v).reshape(-1)[0] for v in hf[found]], dtype=bool)
    frame_idx = np.asarray(hf["frame_index"])
    chosen = sorted(set(ep_col.tolist()))
    per_episode = None if max_frames is None else max(2, max_frames // len(chosen))
    rows, after = [], []
    for ep in chosen:
        idx = np.flatnonzero(ep_col == ep)
        first = np.flatnonzero(flags[idx])
        if first.size == 0:
            raise AnalysisInputError(
                f"episode {ep} of {ds.repo_id} never has `{found}` true, so it has "
                "no after-state-change frames"
            )
        pick = idx if per_episode is None else idx[spread(len(idx), per_episode)]
        rows += pick.tolist()
        after += (frame_idx[pick] >= frame_idx[idx[first[0]]]).tolist()
    images = []
    for i in rows:
        img = ds[i][image_key]  # (3, H, W) float in [0, 1]
        images.append((img.clamp(0, 1) * 255).round().to(torch.uint8).permute(1, 2, 0).numpy())
    state = state_names = None
    if ENV_STATE in features:
        state = np.stack([np.asarray(hf[int(i)][ENV_STATE], dtype=np.float64).reshape(-1) for i in rows])
        state_names = features[ENV_STATE].get("names")
    return AnalysisFrames(
        state=state,
        state_names=list(state_names) if state_names else None,
        images=np.stack(images),
        episode=np.array([chosen.index(int(ep_col[i])) for i in rows]),
        after=np.array(after, dtype=bool),
        frame_index=frame_idx[rows],
        episode_names=[f"episode {ep}" for ep in chosen],
        source=f"LeRobotDataset {ds.repo_id} ({image_key}), episodes {chosen}; "
        f"before/after = first `{found}`",
    )
