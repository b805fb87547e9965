"""Simulated FHO data (`lerobot-tfd-synth`): MetaWorld experts changing object states, written in the Ego4D
FHO layout so that `FHODataset` reads it exactly as it reads Ego4D.

Each *positive rollout* starts with the gripper wandering away from the object (random smooth motion, no
contact), then hands over to MetaWorld's scripted expert, which changes the object's state (opens the
drawer, presses the button, ...) and keeps going for a few steps after success. Each *perturbed rollout* runs
the expert on a shifted object position, so the gripper acts in empty space and the state never changes
(checked). One frame is rendered per environment step (fast settings: no shadows, reflections or
multisampling) and the frames are declared at 30 fps.

Labels, known exactly from the simulator:

* state: the positions of the object's hinge/slide joints; its displacement from the start of the rollout.
* PNR (point of no return): the first frame at which the displacement reaches `pnr_fraction` (default 0.25)
  of the largest displacement of the rollout -- the change is then clearly under way and the expert
  completes it. Rollouts whose object moves less than `min_change` or that never succeed are discarded.
* OSCC/PNR windows of `window` frames: per positive rollout one window containing the PNR (at a random
  position, not at its edges) and, when the pre-contact part is long enough, one negative window ending
  before the object starts to move; per perturbed rollout one negative window.
* SCOD: pre / pnr / post frames (PNR -+ window // 4) with boxes of the gripper (`right_hand`) and of the
  moving part of the object (`object_of_change`), from projecting their visible geoms' bounding boxes
  through the camera (with the renderer's image flip).

Output (`out/`): `annotations/fho_oscc-pnr_{train,val}.json`, `annotations/fho_scod_{train,val}.json`,
`full_scale/<video_uid>.mp4` (one video per rollout, `--format=video`), `frames_jpeg/<unique_id>/<frame>.jpeg`
(`--format=jpeg`), `pre_pnr_post_frames/<video_uid>/<frame>.jpg` (always), `meta.json`, and with
`--preview=true` `preview.png`. Deterministic by seed: every rollout has its own seed, so the output does not
depend on the number of worker processes.
"""

from __future__ import annotations

import hashlib
import json
import logging
import multiprocessing
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from lerobot_tfd.data.fho_writer import (
    VideoWriter,
    oscc_row,
    scod_frame,
    scod_row,
    write_annotations,
    write_jpeg,
)
from lerobot_tfd.rundir import atomic_dir

logger = logging.getLogger(__name__)

DEFAULT_TASKS = ["drawer-open-v3", "button-press-topdown-v3", "door-open-v3", "window-open-v3"]
STATE_TASKS = [
    "drawer-open-v3",
    "drawer-close-v3",
    "door-open-v3",
    "button-press-topdown-v3",
    "faucet-open-v3",
    "window-open-v3",
    "lever-pull-v3",
    "handle-press-v3",
    "coffee-button-v3",
]
# where the perturbed expert thinks the object is, relative to it
PERTURB_OFFSET = np.array([0.0, -0.18, 0.18])
WANDER_LOW, WANDER_HIGH = np.array([-0.25, 0.40, 0.20]), np.array([0.25, 0.55, 0.30])
MOVE_EPS = 1e-3  # joint displacement (m or rad) under which the object counts as unmoved


@dataclass
class SynthConfig:
    """`lerobot-tfd-synth` options.

    Args:
        out: output directory (must not exist unless `overwrite`).
        tasks: MetaWorld tasks whose object changes state (see `STATE_TASKS`).
        train_rollouts, val_rollouts: positive rollouts per task and split.
        train_perturbed, val_perturbed: perturbed (no state change) rollouts per task and split.
        camera: MetaWorld camera; image_size: square side of the frames.
        window: frames per OSCC/PNR window; fps: the frame rate the annotations declare.
        pnr_fraction: the PNR is where the object has moved this fraction of its largest displacement.
        min_change: smallest displacement (m or rad) for a rollout to count as a state change.
        wander_steps: range of steps of the initial wander before the expert starts.
        post_steps: steps recorded after the expert succeeds.
        format: `video` (full_scale MP4s), `jpeg` (frames_jpeg folders) or `both`.
        codec: video codec (`libx264`, or `libvpx-vp9` as Ego4D ships).
        seed: base seed; workers: parallel processes.
        preview: write `preview.png` with a few clips' boxes and PNR frames drawn.
        overwrite: replace an existing `out`.
    """

    out: str = "data/sim_fho"
    tasks: list[str] = field(default_factory=lambda: list(DEFAULT_TASKS))
    train_rollouts: int = 8
    val_rollouts: int = 3
    train_perturbed: int = 2
    val_perturbed: int = 1
    camera: str = "corner2"
    image_size: int = 224
    window: int = 48
    fps: float = 30.0
    pnr_fraction: float = 0.25
    min_change: float = 0.02
    wander_steps: list[int] = field(default_factory=lambda: [60, 90])
    post_steps: int = 24
    format: str = "video"
    codec: str = "libx264"
    seed: int = 0
    workers: int = 2
    preview: bool = False
    overwrite: bool = False

    def __post_init__(self) -> None:
        from lerobot_tfd.envs.metaworld_sim import check_task

        self.tasks = [check_task(t) for t in self.tasks]
        if not self.tasks:
            raise ValueError("`tasks` must name at least one MetaWorld task")
        if self.format not in ("video", "jpeg", "both"):
            raise ValueError(f"`format` must be video, jpeg or both; got {self.format!r}")
        if self.image_size % 2:
            raise ValueError(f"`image_size` must be even (yuv420p video), got {self.image_size}")
        if self.window < 4:
            raise ValueError(f"`window` must be >= 4 frames, got {self.window}")
        if not 0 < self.pnr_fraction < 1:
            raise ValueError(f"`pnr_fraction` must be in (0, 1), got {self.pnr_fraction}")
        if len(self.wander_steps) != 2 or not 0 <= self.wander_steps[0] <= self.wander_steps[1]:
            raise ValueError(f"`wander_steps` must be [min, max], got {self.wander_steps}")


@dataclass
class RolloutJob:
    task: str
    split: str
    index: int
    perturbed: bool
    seed: int

    @property
    def video_uid(self) -> str:
        kind = "neg" if self.perturbed else "pos"
        return f"sim-{self.task}-{self.split}-{kind}{self.index:03d}"


def job_seed(base: int, *parts: Any) -> int:
    digest = hashlib.sha256(repr((base, *parts)).encode()).digest()
    return int.from_bytes(digest[:4], "little")


def make_jobs(cfg: SynthConfig) -> list[RolloutJob]:
    jobs = []
    for task in cfg.tasks:
        for split, n_pos, n_neg in (
            ("train", cfg.train_rollouts, cfg.train_perturbed),
            ("val", cfg.val_rollouts, cfg.val_perturbed),
        ):
            jobs += [
                RolloutJob(task, split, i, False, job_seed(cfg.seed, task, split, "pos", i))
                for i in range(n_pos)
            ]
            jobs += [
                RolloutJob(task, split, i, True, job_seed(cfg.seed, task, split, "neg", i))
                for i in range(n_neg)
            ]
    return jobs


# ---------------------------------------------------------------------------------------------- rollouts
_WORKER: dict[str, Any] = {}


def _sim(task: str, cfg: SynthConfig) -> tuple[Any, Any, Any]:
    from lerobot_tfd.envs import metaworld_sim as mw

    if _WORKER.get("task") != task:
        if "renderer" in _WORKER:
            _WORKER["renderer"].close()
        env = mw.make_metaworld_env(task)
        _WORKER.update(
            task=task,
            env=env,
            policy=mw.expert_policy(task),
            renderer=mw.CameraRenderer(env, [cfg.camera], cfg.image_size, cfg.image_size, quality="fast"),
        )
    return _WORKER["env"], _WORKER["policy"], _WORKER["renderer"]


def simulate(job: RolloutJob, cfg: SynthConfig, stride: int = 1) -> dict:
    """Run one rollout; returns its frames and per-step labels (or a reason it was discarded).

    `stride` > 1 renders (and boxes) only every `stride`-th step -- the physics and the labels still run at
    every step; `steps` holds the step of each frame and `frame_boxes` its boxes. The SCOD keyframe boxes
    (`boxes`) need every step and are only made with `stride=1`.
    """
    from lerobot_tfd.envs import metaworld_sim as mw

    env, policy, renderer = _sim(job.task, cfg)
    rng = np.random.default_rng(job.seed)
    obs = mw.reset_env(env, job.seed % (2**31))
    model = env.model
    start_state = mw.object_state(model, env.data)
    gripper, obj = mw.gripper_bodies(model), mw.object_bodies(model)
    frames, steps, disp, boxes, success_at = [], [], [], [], None
    wander = int(rng.integers(cfg.wander_steps[0], cfg.wander_steps[1] + 1))
    target, post_left = None, cfg.post_steps
    for t in range(mw.MAX_EPISODE_STEPS):
        disp.append(float(np.abs(mw.object_state(model, env.data) - start_state).max(initial=0.0)))
        if t % stride == 0:
            frames.append(renderer.render())
            steps.append(t)
        if not job.perturbed and t % stride == 0:
            found = [
                (label, *box)
                for label, bodies in (("right_hand", gripper), ("object_of_change", obj))
                if (box := renderer.box_of_bodies(bodies)) is not None
            ]
            boxes.append(found)
        if t < wander:
            if target is None or t % 15 == 0:
                target = rng.uniform(WANDER_LOW, WANDER_HIGH)
            action = np.append(np.clip(10.0 * (target - obs[:3]), -1, 1) * 0.5, -1.0)
        else:
            view = obs.copy()
            if job.perturbed:
                view[4:7] = obs[4:7] + PERTURB_OFFSET
            action = policy.get_action(view)
        obs, _, _, truncated, info = env.step(np.clip(action, -1, 1).astype(np.float32))
        if info.get("success") and success_at is None and not job.perturbed:
            success_at = t
        if success_at is not None:
            post_left -= 1
            if post_left <= 0:
                break
        if truncated or (job.perturbed and t >= wander + cfg.window * 2):
            break
    disp_arr = np.array(disp)
    result = {
        "job": job,
        "frames": np.stack(frames),
        "steps": np.array(steps),
        "disp": disp_arr,
        "wander": wander,
        "frame_boxes": boxes,
    }
    if job.perturbed:
        if disp_arr.max() > MOVE_EPS:
            result["discard"] = f"perturbed rollout moved the object by {disp_arr.max():.3f}"
        return result
    if success_at is None or disp_arr.max() < cfg.min_change:
        result["discard"] = (
            f"expert did not change the state (success {success_at}, change {disp_arr.max():.3f})"
        )
        return result
    result["pnr"] = int(np.argmax(disp_arr >= cfg.pnr_fraction * disp_arr.max()))
    result["contact"] = int(np.argmax(disp_arr > MOVE_EPS))
    if stride != 1:
        return result
    result["boxes"] = {
        kind: (frame, boxes[frame])
        for kind, frame in _scod_frames(result["pnr"], len(frames), cfg.window).items()
    }
    return result


def _scod_frames(pnr: int, n: int, window: int) -> dict[str, int]:
    d = max(1, window // 4)
    return {"pre_frame": max(0, pnr - d), "pnr_frame": pnr, "post_frame": min(n - 1, pnr + d)}


# ---------------------------------------------------------------------------------------------- writing
def _windows(result: dict, cfg: SynthConfig, rng: np.random.Generator) -> list[tuple[int, int, int | None]]:
    """(start, end, pnr or None) of the OSCC/PNR windows of a rollout."""
    n, w = len(result["frames"]), cfg.window
    if n < w:
        return []
    if result["job"].perturbed:
        start = int(rng.integers(0, n - w + 1))
        return [(start, start + w - 1, None)]
    pnr, contact = result["pnr"], result["contact"]
    margin = max(1, w // 8)
    lo, hi = max(0, pnr - w + 1 + margin), min(pnr - margin, n - w)
    out = []
    if hi >= lo:
        start = int(rng.integers(lo, hi + 1))
        out.append((start, start + w - 1, pnr))
    gap = 4
    if contact - gap >= w:  # a window that ends before the object starts to move
        start = int(rng.integers(0, contact - gap - w + 1))
        out.append((start, start + w - 1, None))
    return out


def write_rollout(result: dict, cfg: SynthConfig, out: Path) -> dict:
    """Write one rollout's files; returns its annotation rows."""
    job = result["job"]
    frames = result["frames"]
    rng = np.random.default_rng(job.seed + 1)
    if cfg.format in ("video", "both"):
        writer = VideoWriter(
            out / "full_scale" / f"{job.video_uid}.mp4",
            cfg.fps,
            cfg.image_size,
            cfg.image_size,
            codec=cfg.codec,
        )
        for frame in frames:
            writer.write(frame)
        writer.close()
    oscc = []
    for k, (start, end, pnr) in enumerate(_windows(result, cfg, rng)):
        uid = f"{job.video_uid}_w{k}_{start}_{end}"
        oscc.append(oscc_row(uid, job.video_uid, start, end, cfg.fps, pnr, clip_id=job.task))
        if cfg.format in ("jpeg", "both"):
            for f in range(start, end + 1):
                write_jpeg(out / "frames_jpeg" / uid / f"{f}.jpeg", frames[f])
    scod = []
    if not job.perturbed:
        entries = {}
        for kind, (frame, boxes) in result["boxes"].items():
            entries[kind] = scod_frame(frame, cfg.image_size, cfg.image_size, boxes)
            write_jpeg(out / "pre_pnr_post_frames" / job.video_uid / f"{frame}.jpg", frames[frame])
        if any(e["bbox"] for e in entries.values()):
            scod.append(
                scod_row(
                    job.video_uid,
                    f"{job.video_uid}_scod",
                    entries["pre_frame"],
                    entries["pnr_frame"],
                    entries["post_frame"],
                    cfg.fps,
                    clip_id=job.task,
                )
            )
    return {"oscc": oscc, "scod": scod, "frames": len(frames), "pnr": result.get("pnr")}


def _work(job: RolloutJob, cfg: SynthConfig, out: str) -> dict:
    result = simulate(job, cfg)
    if "discard" in result:
        return {"job": asdict(job), "discard": result["discard"]}
    rows = write_rollout(result, cfg, Path(out))
    if cfg.preview and not job.perturbed and job.split == "val" and job.index == 0:
        rows["preview"] = {k: (f, b, result["frames"][f]) for k, (f, b) in result["boxes"].items()}
    return {"job": asdict(job), **rows}


def synthesize(cfg: SynthConfig) -> Path:
    """Write the simulated FHO set; returns its root."""
    out = Path(cfg.out).expanduser()
    with atomic_dir(
        out, overwrite=cfg.overwrite, what="--out", hint="choose another --out or pass --overwrite=true"
    ) as tmp:
        counts, elapsed = _synthesize_into(tmp, cfg)
    logger.info("simulated FHO written to %s in %.0f s: %s", out, elapsed, counts)
    return out


def _synthesize_into(tmp: Path, cfg: SynthConfig) -> tuple[dict, float]:
    """Every rollout, annotation file, meta.json and the preview, written into `tmp`."""
    jobs = make_jobs(cfg)
    t0 = time.perf_counter()
    results = []
    bar = tqdm(total=len(jobs), desc="simulated FHO rollouts", unit="rollout")
    if cfg.workers > 1:
        ctx = multiprocessing.get_context("spawn")  # fresh OpenGL state in each worker
        with ProcessPoolExecutor(cfg.workers, mp_context=ctx) as pool:
            futures = [pool.submit(_work, job, cfg, str(tmp)) for job in jobs]
            for fut in as_completed(futures):
                results.append(fut.result())
                bar.update(1)
    else:
        for job in jobs:
            results.append(_work(job, cfg, str(tmp)))
            bar.update(1)
    bar.close()
    results.sort(
        key=lambda r: (r["job"]["task"], r["job"]["split"], r["job"]["perturbed"], r["job"]["index"])
    )
    counts: dict[str, dict] = {}
    discarded = [r for r in results if "discard" in r]
    for split in ("train", "val"):
        kept = [r for r in results if r["job"]["split"] == split and "discard" not in r]
        oscc = [row for r in kept for row in r["oscc"]]
        scod = [row for r in kept for row in r["scod"]]
        if not oscc:
            raise RuntimeError(
                f"no {split} window was produced (discarded: {[r['discard'] for r in discarded]})"
            )
        write_annotations(
            tmp, "oscc-pnr", split, oscc, description="lerobot_tfd simulated FHO (MetaWorld experts)"
        )
        write_annotations(
            tmp, "scod", split, scod, description="lerobot_tfd simulated FHO (MetaWorld experts)"
        )
        counts[split] = {
            "oscc_pnr_clips": len(oscc),
            "positives": sum(r["state_change"] for r in oscc),
            "scod_clips": len(scod),
            "rollouts": len(kept),
            "frames": sum(r["frames"] for r in kept),
        }
    elapsed = time.perf_counter() - t0
    meta = {
        "generator": "lerobot-tfd-synth",
        "config": asdict(cfg),
        "counts": counts,
        "seconds": round(elapsed, 1),
        "discarded": [{"job": r["job"], "reason": r["discard"]} for r in discarded],
        "labels": {
            "pnr": f"first frame with object-joint displacement >= {cfg.pnr_fraction} x its maximum",
            "boxes": "projected bounding boxes of the visible geoms of the gripper / moving object part",
            "fps": cfg.fps,
        },
    }
    (tmp / "meta.json").write_text(json.dumps(meta, indent=2))
    if cfg.preview:
        previews = [r["preview"] for r in results if "preview" in r]
        if previews:
            write_preview(
                tmp / "preview.png", previews, [r["job"]["task"] for r in results if "preview" in r]
            )
    if discarded:
        logger.warning("%d rollouts discarded: %s", len(discarded), [r["discard"] for r in discarded][:5])
    return counts, elapsed


def write_preview(path: Path, previews: list[dict], tasks: list[str]) -> None:
    """One row per clip: its pre / PNR / post frames with the gripper (red) and object (cyan) boxes drawn."""
    from PIL import Image, ImageDraw

    size = next(iter(previews[0].values()))[2].shape[0]
    sheet = Image.new("RGB", (3 * size, len(previews) * (size + 14)), "white")
    colours = {"right_hand": (255, 40, 40), "left_hand": (255, 40, 40), "object_of_change": (0, 230, 255)}
    for row, (preview, task) in enumerate(zip(previews, tasks, strict=True)):
        for col, kind in enumerate(("pre_frame", "pnr_frame", "post_frame")):
            frame, boxes, pixels = preview[kind]
            img = Image.fromarray(pixels)
            draw = ImageDraw.Draw(img)
            for label, x, y, w, h in boxes:
                draw.rectangle([x, y, x + w, y + h], outline=colours.get(label, (255, 255, 0)), width=2)
            y0 = row * (size + 14)
            sheet.paste(img, (col * size, y0 + 14))
            ImageDraw.Draw(sheet).text(
                (col * size + 3, y0 + 1), f"{task} {kind.split('_')[0]} f{frame}", fill=(0, 0, 0)
            )
    sheet.save(path)


def _synthesize_and_print(cfg: SynthConfig) -> None:
    print(f"simulated FHO data written to {synthesize(cfg)}")


def main() -> None:
    """`lerobot-tfd-synth` entry point."""
    from lerobot_tfd.cli import run_cli

    run_cli(
        SynthConfig,
        _synthesize_and_print,
        prog="lerobot-tfd-synth",
        user_errors=(FileExistsError, NotADirectoryError),
    )
