"""The Fanuc Manipulation demonstrations (Open-X-Embodiment `berkeley_fanuc_manipulation`, RLDS / TFDS 0.1.0)
as a LeRobotDataset v3 that `tfd_bc` trains on (`lerobot-tfd-fanuc`).

    lerobot-tfd-fanuc --src=~/tensorflow_datasets/berkeley_fanuc_manipulation/0.1.0 \\
        --repo_id=<you>/berkeley_fanuc_manipulation --root=data/fanuc [--push_to_hub=true]

Reading needs no TensorFlow: the builder directory's `dataset_info.json` names the shards and `features.json`
the feature layout; each shard is a TFRecord of one flattened `tf.train.Example` per episode (RLDS steps as
`steps/<feature>` lists, booleans as int64, images as PNG bytes, text as bytes). Episodes are streamed one at
a time (memory bounded by one episode) and checked: every feature present, lengths agreeing, finite values,
`is_first` only at the first step and `is_last` only at the last.

Written features (the paper imitates **joint velocities** from joint angles + image, section 4.4):

    observation.images.main / .wrist   (224, 224, 3)  main and wrist cameras (video; PNG with --video=false)
    observation.state                  (7,)   6 joint angles (rad) + gripper open status, = RLDS state[0:7]
    observation.joint_velocities       (6,)   recorded joint velocities, RLDS state[7:13]
    observation.end_effector_pose      (7,)   xyz + quaternion, RLDS end_effector_state
    action                             (7,)   joint-velocity target (6) + gripper command (1), see below
    teleop_action                      (6,)   the recorded operational-space teleop command, RLDS action (a
                                              key LeRobot does not treat as an action or an observation)

Action derivation, per episode: the joint-velocity target is the recorded velocity `state[7:13]` when those
are not all zero and agree with the joint angles; otherwise (the release is reported to store zeros there) the
forward difference of the joint angles at 10 Hz, `(q[t+1] - q[t]) * 10`, with 0 at the last step (the arm
stops at the end of a demonstration). `--velocity_source` forces either. The gripper command is the next
step's gripper open status (the last step keeps its own). Images are kept as stored (RGB); `--swap_rb` flips
channel order for copies that stored BGR.
"""

from __future__ import annotations

import io
import json
import logging
import re
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from lerobot_tfd.cli import run_cli
from lerobot_tfd.datasets.tfrecord import TFRecordError, parse_example, read_records
from lerobot_tfd.datasets.writing import atomic_dataset_dir, mark_in_progress
from lerobot_tfd.errors import UserInputError
from lerobot_tfd.rundir import check_not_source

logger = logging.getLogger(__name__)

FPS = 10
ROBOT_TYPE = "fanuc_lrmate_200id_7l"
CARD_TEMPLATE = Path(__file__).resolve().parents[2] / "datasets_cards" / "berkeley_fanuc_manipulation.md"
REQUIRED = {
    "steps/observation/image": ("image", (224, 224, 3)),
    "steps/observation/wrist_image": ("image", (224, 224, 3)),
    "steps/observation/state": ("tensor", (13,)),
    "steps/observation/end_effector_state": ("tensor", (7,)),
    "steps/action": ("tensor", (6,)),
    "steps/is_first": ("tensor", ()),
    "steps/is_last": ("tensor", ()),
    "steps/language_instruction": ("text", ()),
}


class FanucConversionError(UserInputError):
    """A source problem, with the shard and episode in the message."""


@dataclass
class FanucConfig:
    """`lerobot-tfd-fanuc` options.

    Args:
        src: TFDS builder directory (dataset_info.json, features.json and the .tfrecord shards).
        repo_id: dataset id, also its Hub repo when pushed.
        root: output directory (default: LeRobot's cache, $HF_LEROBOT_HOME/<repo_id>); must not exist unless
            `overwrite`.
        overwrite: replace an existing `root` -- atomically: the old dataset stays until the new one is
            complete.
        episodes: indices (in reading order, 0 .. episodes in the source - 1) of the episodes to convert
            (default: all); reading stops after the last one.
        video: store the cameras as video (LeRobot's default codec) instead of PNG in parquet.
        velocity_source: `auto`, `recorded` or `differenced` (see the module docstring).
        swap_rb: swap red and blue (for copies that stored BGR).
        skip_bad_episodes: skip and report bad episodes instead of stopping.
        push_to_hub: publish with the dataset card of `datasets_cards/` and LeRobot's `v3.0` tag.
        private: private Hub repo.
    """

    src: str = "berkeley_fanuc_manipulation/0.1.0"
    repo_id: str = "local/berkeley_fanuc_manipulation"
    root: str | None = None
    overwrite: bool = False
    episodes: list[int] | None = None
    video: bool = True
    velocity_source: str = "auto"
    swap_rb: bool = False
    skip_bad_episodes: bool = False
    push_to_hub: bool = False
    private: bool = False

    def __post_init__(self) -> None:
        if self.velocity_source not in ("auto", "recorded", "differenced"):
            raise ValueError(
                f"`velocity_source` must be auto, recorded or differenced; got {self.velocity_source!r}"
            )


@dataclass
class ConversionReport:
    episodes: int = 0
    frames: int = 0
    tasks: list[str] = field(default_factory=list)
    velocity_sources: dict[str, int] = field(default_factory=dict)
    skipped: list[dict] = field(default_factory=list)


# ---------------------------------------------------------------------------------------------- the builder
@dataclass
class Builder:
    path: Path
    name: str
    version: str
    shards: list[Path]
    features: dict[str, tuple[str, tuple[int, ...], str]]  # flat key -> (kind, shape, dtype)
    info: dict


def _flatten(node: dict, prefix: str, out: dict) -> None:
    """features.json (TFDS FeaturesDict as JSON) -> flat `steps/...` keys with (kind, shape, dtype)."""
    if "featuresDict" in node:
        for name, child in node["featuresDict"]["features"].items():
            _flatten(child, f"{prefix}{name}/" if prefix or name else name, out)
        return
    if "sequence" in node:  # tfds.features.Dataset (RLDS steps)
        _flatten(node["sequence"]["feature"], prefix, out)
        return
    key = prefix.rstrip("/")
    if "image" in node:
        dims = tuple(int(d) for d in node["image"]["shape"].get("dimensions", []))
        out[key] = ("image", dims, node["image"].get("dtype", "uint8"))
    elif "tensor" in node:
        dims = tuple(int(d) for d in node["tensor"]["shape"].get("dimensions", []))
        out[key] = ("tensor", dims, node["tensor"]["dtype"])
    elif "text" in node:
        out[key] = ("text", (), "string")
    else:
        out[key] = ("unknown", (), node.get("pythonClassName", "?"))


def read_builder(src: str | Path) -> Builder:
    """The builder's metadata and shards; a clear error when `src` is not a TFDS builder directory."""
    path = Path(src).expanduser()
    if not path.is_dir():
        raise FileNotFoundError(f"--src {path} is not a directory")
    missing = [n for n in ("dataset_info.json", "features.json") if not (path / n).is_file()]
    if missing:
        raise FanucConversionError(
            f"{path} is not a TFDS builder directory: it has no {' and no '.join(missing)} (expected e.g. "
            "~/tensorflow_datasets/berkeley_fanuc_manipulation/0.1.0)"
        )
    info = json.loads((path / "dataset_info.json").read_text())
    features: dict = {}
    _flatten(json.loads((path / "features.json").read_text()), "", features)
    name = info.get("name", "?")
    split = next((s for s in info.get("splits", []) if s.get("name") == "train"), None)
    if split is None:
        raise FanucConversionError(f"{path}/dataset_info.json lists no `train` split")
    n = len(split.get("shardLengths", []))
    fmt = info.get("fileFormat", "tfrecord")
    shards = [path / f"{name}-train.{fmt}-{i:05d}-of-{n:05d}" for i in range(n)]
    absent = [s.name for s in shards if not s.is_file()]
    if absent:
        raise FanucConversionError(
            f"{path}: dataset_info.json names {n} shards but {len(absent)} are missing (e.g. {absent[0]})"
        )
    wrong = {
        k: (features.get(k), want)
        for k, want in REQUIRED.items()
        if k not in features or features[k][0] != want[0] or features[k][1] != want[1]
    }
    if wrong:
        raise FanucConversionError(
            f"{path}/features.json does not describe berkeley_fanuc_manipulation: "
            f"{ {k: f'found {f}, expected {w}' for k, (f, w) in wrong.items()} }"
        )
    return Builder(path, name, info.get("version", "?"), shards, features, info)


# ---------------------------------------------------------------------------------------------- episodes
def _png(data: bytes, where: str, swap_rb: bool) -> np.ndarray:
    try:
        img = np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))
    except Exception as e:
        raise FanucConversionError(f"{where}: an image does not decode ({e})") from e
    return img[..., ::-1].copy() if swap_rb else img


def decode_episode(raw: dict, builder: Builder, where: str) -> dict:
    """Flat Example features -> arrays per step, checked (see the module docstring)."""
    missing = [k for k in REQUIRED if k not in raw]
    if missing:
        raise FanucConversionError(f"{where}: missing features {missing}")
    n = len(raw["steps/is_first"])
    if n == 0:
        raise FanucConversionError(f"{where}: the episode has no steps")
    out: dict[str, Any] = {"n": n}
    for key, (kind, shape, _) in builder.features.items():
        if not key.startswith("steps/") or key not in raw:
            continue
        value = raw[key]
        if kind in ("image", "text"):
            if len(value) != n:
                raise FanucConversionError(f"{where}: `{key}` has {len(value)} entries for {n} steps")
            out[key] = value
            continue
        width = int(np.prod(shape)) if shape else 1
        if value.size != n * width:
            raise FanucConversionError(
                f"{where}: `{key}` has {value.size} values, {n} steps x {width} expected"
            )
        arr = value.reshape((n, *shape)) if shape else value.reshape(n)
        if arr.dtype.kind == "f" and not np.isfinite(arr).all():
            raise FanucConversionError(f"{where}: `{key}` holds NaN or infinite values")
        out[key] = arr
    first, last = out["steps/is_first"].astype(bool), out["steps/is_last"].astype(bool)
    if not first[0] or first[1:].any() or not last[-1] or last[:-1].any():
        raise FanucConversionError(
            f"{where}: steps are not in order (is_first / is_last flags at {np.flatnonzero(first)}"
            f" / {np.flatnonzero(last)} of {n})"
        )
    meta = raw.get("episode_metadata/file_path")
    out["file_path"] = meta[0].decode() if isinstance(meta, list) and meta else None
    return out


def joint_velocity_target(state: np.ndarray, source: str) -> tuple[np.ndarray, str]:
    """(n, 6) joint-velocity targets from RLDS states (n, 13), and which source was used."""
    q, recorded = state[:, :6].astype(np.float64), state[:, 7:13].astype(np.float64)
    differenced = np.zeros_like(q)
    differenced[:-1] = (q[1:] - q[:-1]) * FPS
    if source == "auto":
        usable = np.abs(recorded).max() > 1e-6
        if usable and len(q) > 2:
            # recorded velocities must describe the same motion as the angles (they may lead or lag by a step)
            err = np.abs(recorded[:-1] - differenced[:-1]).mean()
            scale = np.abs(differenced[:-1]).mean() + 1e-9
            usable = err < 0.5 * scale
        source = "recorded" if usable else "differenced"
    return (recorded if source == "recorded" else differenced).astype(np.float32), source


def gripper_command(state: np.ndarray) -> np.ndarray:
    """The next step's gripper open status (the last step keeps its own)."""
    g = state[:, 6].astype(np.float32)
    return np.append(g[1:], g[-1])


def iter_episodes(
    builder: Builder, report: ConversionReport, skip_bad: bool, wanted: set[int] | None = None
) -> Any:
    """Yield (global index, shard, record, decoded episode), streaming shard by shard; with `wanted`, only
    those episodes are decoded, and no record after the last of them is read."""
    index = 0
    last = max(wanted) if wanted else None
    for shard in builder.shards:
        try:
            for record, data in enumerate(read_records(shard)):
                if wanted is None or index in wanted:
                    yield from _decoded(builder, report, skip_bad, shard, record, index, data)
                if index == last:
                    return
                index += 1
        except TFRecordError as e:
            if not skip_bad:
                raise FanucConversionError(str(e)) from e
            report.skipped.append({"shard": shard.name, "record": None, "index": index, "reason": str(e)})
            logger.warning("skipping the rest of %s: %s", shard.name, e)


def _decoded(
    builder: Builder,
    report: ConversionReport,
    skip_bad: bool,
    shard: Path,
    record: int,
    index: int,
    data: bytes,
) -> Any:
    """(index, shard, record, episode) of one record, or nothing when it is bad and `skip_bad` (reported)."""
    where = f"{shard.name} episode {record} (#{index})"
    try:
        episode = decode_episode(parse_example(data), builder, where)
    except FanucConversionError as e:
        if not skip_bad:
            raise
        report.skipped.append({"shard": shard.name, "record": record, "index": index, "reason": str(e)})
        logger.warning("skipping %s", e)
        return
    except Exception as e:  # a record that is not an Example at all
        if not skip_bad:
            raise FanucConversionError(f"{where}: not a readable tf.train.Example ({e})") from e
        report.skipped.append({"shard": shard.name, "record": record, "index": index, "reason": str(e)})
        return
    yield index, shard, record, episode


# ---------------------------------------------------------------------------------------------- writing
def features_spec(video: bool) -> dict:
    image = {
        "dtype": "video" if video else "image",
        "shape": (224, 224, 3),
        "names": ["height", "width", "channels"],
    }
    joints = [f"joint_{i}" for i in range(1, 7)]
    return {
        "observation.images.main": dict(image),
        "observation.images.wrist": dict(image),
        "observation.state": {"dtype": "float32", "shape": (7,), "names": joints + ["gripper_open"]},
        "observation.joint_velocities": {"dtype": "float32", "shape": (6,), "names": joints},
        "observation.end_effector_pose": {
            "dtype": "float32",
            "shape": (7,),
            "names": ["x", "y", "z", "qx", "qy", "qz", "qw"],
        },
        "action": {
            "dtype": "float32",
            "shape": (7,),
            "names": [f"{j}_velocity" for j in joints] + ["gripper"],
        },
        "teleop_action": {
            "dtype": "float32",
            "shape": (6,),
            "names": ["dx", "dy", "dz", "droll", "dpitch", "dyaw"],
        },
    }


def convert(cfg: FanucConfig) -> tuple[Path, ConversionReport]:
    """Convert (streaming, atomically); returns the dataset root and what was converted or skipped."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.utils.constants import HF_LEROBOT_HOME
    from tqdm import tqdm

    builder = read_builder(cfg.src)
    root = Path(cfg.root).expanduser() if cfg.root else HF_LEROBOT_HOME / cfg.repo_id
    check_not_source(root, {"--src": builder.path}, what="dataset output", option="--root")
    report = ConversionReport()
    total = sum(int(n) for s in builder.info["splits"] if s["name"] == "train" for n in s["shardLengths"])
    wanted = set(cfg.episodes) if cfg.episodes is not None else None
    outside = sorted(i for i in wanted or () if not 0 <= i < total)
    if outside:
        raise FanucConversionError(
            f"--episodes {outside} are not episodes of {builder.path}: its "
            f"{total} episodes are 0..{total - 1}"
        )
    with atomic_dataset_dir(root, overwrite=cfg.overwrite) as tmp:
        dataset = LeRobotDataset.create(
            repo_id=cfg.repo_id,
            fps=FPS,
            features=features_spec(cfg.video),
            root=tmp,
            robot_type=ROBOT_TYPE,
            use_videos=cfg.video,
            image_writer_threads=0 if cfg.video else 4,
        )
        mark_in_progress(tmp, "lerobot-tfd-fanuc")
        bar = tqdm(total=len(wanted) if wanted is not None else total, desc="Fanuc episodes", unit="ep")
        for index, shard, _record, ep in iter_episodes(builder, report, cfg.skip_bad_episodes, wanted):
            state = ep["steps/observation/state"]
            target, source = joint_velocity_target(state, cfg.velocity_source)
            action = np.concatenate([target, gripper_command(state)[:, None]], axis=1)
            where = f"{shard.name} #{index}"
            task = ep["steps/language_instruction"][0].decode().strip() or "Fanuc manipulation"
            for t in range(ep["n"]):
                dataset.add_frame(
                    {
                        "observation.images.main": _png(ep["steps/observation/image"][t], where, cfg.swap_rb),
                        "observation.images.wrist": _png(
                            ep["steps/observation/wrist_image"][t], where, cfg.swap_rb
                        ),
                        "observation.state": state[t, :7].astype(np.float32),
                        "observation.joint_velocities": state[t, 7:13].astype(np.float32),
                        "observation.end_effector_pose": ep["steps/observation/end_effector_state"][t].astype(
                            np.float32
                        ),
                        "action": action[t],
                        "teleop_action": ep["steps/action"][t].astype(np.float32),
                        "task": task,
                    }
                )
            dataset.save_episode()
            report.episodes += 1
            report.frames += ep["n"]
            report.velocity_sources[source] = report.velocity_sources.get(source, 0) + 1
            if task not in report.tasks:
                report.tasks.append(task)
            bar.update(1)
        bar.close()
        if report.episodes == 0:
            raise FanucConversionError(
                f"{cfg.src}: no episode was converted (skipped: {len(report.skipped)})"
            )
        dataset.finalize()
        meta = {
            "converter": "lerobot-tfd-fanuc",
            "source": str(builder.path),
            "source_version": builder.version,
            "config": asdict(cfg),
            "report": asdict(report),
        }
        (tmp / "meta" / "tfd_conversion.json").write_text(json.dumps(meta, indent=2))
        (tmp / "README.md").write_text(render_card(report, builder))
    if report.skipped:
        logger.warning(
            "%d episodes skipped: %s", len(report.skipped), [s["reason"] for s in report.skipped][:3]
        )
    if cfg.push_to_hub:
        push(cfg, root)
    return root, report


def render_card(
    report: ConversionReport, builder: Builder | None = None, template: Path = CARD_TEMPLATE
) -> str:
    """The dataset card with the counts of this conversion filled in."""
    text = template.read_text()
    values = {
        "episodes": f"{report.episodes:,}",
        "frames": f"{report.frames:,}",
        "tasks": f"{len(report.tasks):,}",
        "source_version": builder.version if builder else "0.1.0",
        "velocity_sources": ", ".join(
            f"{k}: {v} episodes" for k, v in sorted(report.velocity_sources.items())
        )
        or "-",
        "task_list": "\n".join(f"- {t}" for t in sorted(report.tasks)) or "-",
        "skipped": str(len(report.skipped)),
    }
    start, end = "<!-- counts:start -->", "<!-- counts:end -->"
    filled = re.sub(r"\{\{(\w+)\}\}", lambda m: values.get(m.group(1), m.group(0)), text)
    return filled.replace(start, "").replace(end, "")


def push(cfg: FanucConfig, root: Path) -> None:
    """Publish the dataset (LeRobot's upload, `v3.0` tag), then replace LeRobot's generic card by ours."""
    from huggingface_hub import HfApi
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    LeRobotDataset(cfg.repo_id, root=root).push_to_hub(
        private=cfg.private, tags=["fanuc", "tfd"], license="cc-by-4.0"
    )
    HfApi().upload_file(
        path_or_fileobj=str(root / "README.md"),
        path_in_repo="README.md",
        repo_id=cfg.repo_id,
        repo_type="dataset",
        commit_message="Dataset card (lerobot_tfd)",
    )


def _convert_and_print(cfg: FanucConfig) -> None:
    root, report = convert(cfg)
    print(
        f"{report.episodes} episodes, {report.frames} frames, {len(report.tasks)} tasks written to {root}; "
        f"joint-velocity source: {report.velocity_sources}; skipped: {len(report.skipped)}"
    )


def main() -> None:
    """`lerobot-tfd-fanuc` entry point."""
    run_cli(FanucConfig, _convert_and_print, prog="lerobot-tfd-fanuc", user_errors=(FanucConversionError,))


if __name__ == "__main__":
    main()
