"""Which camera a policy was trained on, and which one it is evaluated on.

A BC policy over a frozen encoder does not transfer between views: trained on MetaWorld's `left` view and
evaluated on `top`, its success rate measures the view change, not the encoder. So the two ends are tagged:

* training: `lerobot-tfd-record` writes the suite and the camera of every image key into the dataset's
  `meta/tfd_record.json`; `tfd_bc` reads it from the dataset metadata LeRobot's `make_policy` passes and
  keeps it in its config (`train_suite`, `train_views`, saved in config.json);
* evaluation: the env plugins' processors (`get_env_processors`, which `lerobot-eval`, `lerobot-train`'s
  eval and `lerobot-tfd-benchmark` all build) add `info["tfd_view"]` -- suite, camera, image key -- to
  every observation; `tfd_bc`'s `select_action` compares it with what it was trained on and warns loudly
  (or raises, `--policy.view_mismatch=error`).

Views compare by the camera they render: MetaWorld's `left` and `corner2` are the same camera.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from lerobot.configs import PipelineFeatureType, PolicyFeature
from lerobot.processor import InfoProcessorStep, ProcessorStepRegistry

from lerobot_tfd.envs import suites
from lerobot_tfd.rundir import atomic_write_json

logger = logging.getLogger(__name__)

INFO_KEY = "tfd_view"
RECORDER = "lerobot-tfd-record"
RECORD_FILE = Path("meta") / "tfd_record.json"
SUITE_NAMES = {"metaworld": "MetaWorld", "kitchen": "Franka Kitchen", "adroit": "Adroit"}


def canonical_view(suite: str, camera: str) -> str:
    """The camera a view name renders (MetaWorld: `left` -> `corner2`); other suites' names are already so."""
    return suites.METAWORLD_VIEWS.get(camera, camera) if suite == "metaworld" else camera


def write_record(root: str | Path, *, suite: str, task: str, cameras: dict[str, str], **details: Any) -> None:
    """Write `meta/tfd_record.json` of a dataset `lerobot-tfd-record` made -- the one writer of that file (the
    MetaWorld and the Minari recorders both call it): the suite, the task, `{camera: image key}` and what
    else the recorder states (`details`: its config, episodes, ...). Atomic: whole or absent."""
    if suite not in SUITE_NAMES:
        raise ValueError(f"`suite` must be one of {', '.join(SUITE_NAMES)}, got {suite!r}")
    record = {"recorder": RECORDER, "suite": suite, "task": task, "cameras": dict(cameras), **details}
    (Path(root) / RECORD_FILE).parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(Path(root) / RECORD_FILE, record)


def copy_record(source_root: str | Path, target_root: str | Path) -> bool:
    """Copy a dataset's `meta/tfd_record.json` into a dataset derived from it (an embedded copy keeps its
    views); False when the source has none."""
    record = read_record(source_root)
    if record is None:
        return False
    (Path(target_root) / RECORD_FILE).parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(Path(target_root) / RECORD_FILE, record)
    return True


def read_record(root: str | Path) -> dict[str, Any] | None:
    """`meta/tfd_record.json` of a dataset (None when it has none, or holds another tool's record); a
    `ValueError` naming the file when it is not readable JSON."""
    path = Path(root) / RECORD_FILE
    if not path.is_file():
        return None
    try:
        meta = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ValueError(f"{path}: not a readable lerobot-tfd-record file ({err})") from err
    if not isinstance(meta, dict) or meta.get("recorder") != RECORDER:
        return None
    return meta


def dataset_views(root: str | Path) -> tuple[str | None, dict[str, str]]:
    """(suite, {image key: camera}) of a dataset written by `lerobot-tfd-record`; (None, {}) for others.

    Raises ValueError, naming the file, when `meta/tfd_record.json` exists but cannot be read as one.
    Records written before `write_record` existed (MetaWorld: the suite in `config`, `camera_keys`) are read
    too.
    """
    meta = read_record(root)
    if meta is None:
        return None, {}
    suite = meta.get("suite") or (meta.get("config") or {}).get("suite")
    cameras = meta.get("cameras") if "cameras" in meta else meta.get("camera_keys")
    if suite not in SUITE_NAMES or not isinstance(cameras, dict) or not cameras:
        raise ValueError(
            f"{Path(root) / RECORD_FILE}: expected a `suite` ({', '.join(SUITE_NAMES)}) and a {{camera: "
            f"image key}} map (`cameras` or `camera_keys`); got suite={suite!r}, cameras={cameras!r}"
        )
    return suite, {str(key): str(camera) for camera, key in cameras.items()}


def dataset_task(root: str | Path) -> str | None:
    """The task a `lerobot-tfd-record` dataset demonstrates; None for others."""
    meta = read_record(root)
    if meta is None:
        return None
    task = meta.get("task") or (meta.get("config") or {}).get("task")
    return str(task) if task else None


def view_mismatch(
    train_suite: str | None, train_views: dict[str, str] | None, evaluated: dict[str, Any]
) -> str | None:
    """A message when the evaluated view (an `info["tfd_view"]` entry) is not the trained one; else None."""
    if not train_suite or not train_views or not isinstance(evaluated, dict):
        return None
    key, suite, camera = evaluated.get("image_key"), evaluated.get("suite"), evaluated.get("camera")
    if key not in train_views or suite is None or camera is None:
        return None
    trained = train_views[key]
    if suite == train_suite and canonical_view(suite, camera) == canonical_view(train_suite, trained):
        return None

    def name(s: str, cam: str) -> str:
        raw = canonical_view(s, cam)
        return f"{SUITE_NAMES.get(s, s)} camera `{cam}`" + (f" ({raw})" if raw != cam else "")

    raw = canonical_view(train_suite, trained)
    flag = (
        next((v for v, c in suites.METAWORLD_VIEWS.items() if c == raw), trained)
        if train_suite == "metaworld"
        else trained
    )
    return (
        f"VIEW MISMATCH: this tfd_bc policy was trained on {name(train_suite, trained)} for `{key}` but is "
        f"evaluated on {name(suite, camera)}. A behaviour-cloning policy does not transfer between views, so "
        f"this success rate measures the view change, not the encoder. Evaluate with --env.camera={flag}."
    )


@ProcessorStepRegistry.register("tfd_env_view")
@dataclass
class EnvViewInfoStep(InfoProcessorStep):
    """Adds `info["tfd_view"]` = {suite, camera, image_key} to each observation of an env plugin."""

    suite: str = "metaworld"
    camera: str = "left"
    image_key: str = "observation.image"

    def info(self, info: dict[str, Any]) -> dict[str, Any]:
        return {**info, INFO_KEY: {"suite": self.suite, "camera": self.camera, "image_key": self.image_key}}

    def get_config(self) -> dict[str, Any]:
        return {"suite": self.suite, "camera": self.camera, "image_key": self.image_key}

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        """Unchanged. LeRobot 0.7's `lerobot-eval` reads this just before it checks a checkpoint's features
        against the env's, so the package says here which camera this env gives (and how to map another)."""
        if self.image_key in features.get(PipelineFeatureType.OBSERVATION, {}):
            logger.info(
                "%s env: camera `%s` is view `%s` (--env.camera picks another view); a policy trained on "
                "another camera key evaluates here with "
                '--rename_map=\'{"%s": "<its camera key>"}\'',
                SUITE_NAMES.get(self.suite, self.suite),
                self.image_key,
                self.camera,
                self.image_key,
            )
        return features
