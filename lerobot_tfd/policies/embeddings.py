"""The embeddings record: `meta/tfd_embeddings.json` of a dataset whose frames `lerobot-tfd-embed` encoded.

    write_embeddings_record(root, encoder=..., cameras=..., ...)    # the one writer (lerobot-tfd-embed)
    record = read_embeddings_record(root)                           # None for a dataset without one
    adopt_embeddings(config, record, root)                          # a policy trains from the embeddings ...
    check_embedding_identity(record, encoder.identity(), root)      # ... only if its encoder made them

The record holds the identity of the encoder that made the embeddings (`TFDEncoder.identity()`: backbone,
image size, preprocessing, a hash of the weights, plus how the command named it: `encoder`, and
`encoder_weights` when given), and per camera its embedding key and image shape. A policy whose encoder has
another identity is refused naming both sides; at evaluation the policy encodes the env's frames as always.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from lerobot.configs import FeatureType, PolicyFeature

from lerobot_tfd.errors import UserInputError
from lerobot_tfd.integrity import read_json
from lerobot_tfd.rundir import atomic_write_json

EMBEDDINGS_FILE = Path("meta") / "tfd_embeddings.json"
EMBEDDINGS_PREFIX = "observation.embeddings."
TOOL = "lerobot-tfd-embed"
# Keys of the record's `encoder` that say how the command named the encoder, not what it computes.
NAMING_KEYS = ("encoder", "encoder_weights")


def embedding_key(camera_key: str) -> str:
    """`observation.images.main` -> `observation.embeddings.main`; `observation.image` ->
    `observation.embeddings.image`."""
    if camera_key.startswith("observation.images."):
        return EMBEDDINGS_PREFIX + camera_key.removeprefix("observation.images.")
    return EMBEDDINGS_PREFIX + camera_key.removeprefix("observation.")


class EmbeddingsMismatchError(UserInputError):
    """Embeddings that cannot stand in for what a policy's encoder would compute: another encoder, missing
    cameras, or a record that does not fit the dataset. The message names the dataset, the camera and both
    sides."""


def write_embeddings_record(
    root: str | Path,
    *,
    encoder: dict[str, Any],
    cameras: dict[str, list[int]],
    images_kept: bool,
    source: dict[str, Any],
    frames_per_s: float | None,
) -> dict[str, Any]:
    """Write `meta/tfd_embeddings.json` into the dataset at `root`, whole or not at all; returns the record.

    Args:
        encoder: the encoder's identity and how it was named (`identity() | {"encoder": ...}`).
        cameras: {camera key: image shape (C, H, W)}; each gets its embedding key.
        images_kept: whether the dataset still holds the images.
        source: the dataset the embeddings were made from (repo_id, root, frames, episodes).
        frames_per_s: the speed of the embedding pass (None when nothing was encoded in this run).
    """
    record = {
        "tool": TOOL,
        "encoder": encoder,
        "cameras": {c: {"embedding_key": embedding_key(c), "shape": list(s)} for c, s in cameras.items()},
        "images_kept": images_kept,
        "source": source,
        "frames_per_s": frames_per_s,
    }
    atomic_write_json(Path(root) / EMBEDDINGS_FILE, record)
    return record


def read_embeddings_record(root: str | Path) -> dict | None:
    """`meta/tfd_embeddings.json` of a dataset (None when it has none), checked for the fields it must
    hold."""
    path = Path(root) / EMBEDDINGS_FILE
    if not path.is_file():
        return None
    record = read_json(path, "lerobot-tfd-embed record")
    if record.get("tool") != TOOL or not isinstance(record.get("cameras"), dict) or "encoder" not in record:
        raise EmbeddingsMismatchError(f"{path}: not a {TOOL} record (needs `tool`, `encoder` and `cameras`)")
    return record


def identity_differences(theirs: dict, ours: dict) -> list[str]:
    """The fields in which two encoder identities (`TFDEncoder.identity()`) differ, as `field: a vs b`."""
    keys = sorted(set(theirs) | set(ours))
    return [f"{k}: {theirs.get(k)!r} vs {ours.get(k)!r}" for k in keys if theirs.get(k) != ours.get(k)]


def adopt_embeddings(config: Any, record: dict, root: Any) -> None:
    """Train from a `lerobot-tfd-embed` dataset: each camera's embedding key goes into
    `config.embedding_keys`, and out of the input features (LeRobot must neither normalise them nor look for
    them in an env); the cameras go (back) in, as the images the policy encodes at evaluation. A camera the
    policy uses without an embedding, or an encoder that is not frozen, is refused. `config`: a policy config
    with `input_features`, `camera_keys`, `freeze_encoder` and `embedding_keys`."""
    cameras = record["cameras"]
    if not cameras:
        raise EmbeddingsMismatchError(f"dataset {root}: its {EMBEDDINGS_FILE} names no camera")
    features = {k: v for k, v in (config.input_features or {}).items() if not k.startswith(EMBEDDINGS_PREFIX)}
    for camera, entry in cameras.items():
        features.setdefault(camera, PolicyFeature(type=FeatureType.VISUAL, shape=tuple(entry["shape"])))
    config.input_features = features
    missing = [k for k in config.camera_keys if k not in cameras]
    if missing:
        raise EmbeddingsMismatchError(
            f"dataset {root} has embeddings of cameras {sorted(cameras)} but not of {missing}, which the "
            "policy uses; embed them all with lerobot-tfd-embed, or pick cameras with --policy.image_keys"
        )
    if not config.freeze_encoder:
        raise EmbeddingsMismatchError(
            f"dataset {root} holds precomputed embeddings, which stand for a frozen encoder; "
            "--policy.freeze_encoder=false fine-tunes the encoder: train it on the images instead"
        )
    config.embedding_keys = {k: cameras[k]["embedding_key"] for k in config.camera_keys}


def check_embedding_identity(record: dict, ours: dict, root: Any) -> None:
    """Refuse embeddings that another encoder, image size, preprocessing or set of weights made."""
    theirs = {k: v for k, v in record["encoder"].items() if k not in NAMING_KEYS}
    differ = identity_differences(theirs, ours)
    if differ:
        raise EmbeddingsMismatchError(
            f"dataset {root}: its embeddings were made by encoder {record['encoder'].get('encoder')!r} "
            f"({theirs.get('backbone')} at {theirs.get('image_size')} px), not by this policy's encoder "
            f"({ours.get('backbone')} at {ours.get('image_size')} px); they differ in "
            + "; ".join(differ)
            + ". Embed the dataset with the policy's encoder (lerobot-tfd-embed --encoder=...), or train on "
            "the images"
        )
