"""`lerobot-tfd-embed`: a LeRobotDataset with each camera's embedding precomputed, for BC over a frozen encoder.

    lerobot-tfd-embed --repo_id=local/drawer_open --root=data/drawer_open --encoder=outputs/tfd_lite0 \\
        --out_root=data/drawer_open_tfd_lite0
    lerobot-train --policy.type=tfd_bc --policy.encoder=outputs/tfd_lite0 \\
        --dataset.repo_id=local/drawer_open_tfd_lite0 --dataset.root=data/drawer_open_tfd_lite0

With a frozen encoder a `tfd_bc` training step is an MLP step, but `lerobot-train` still loads and decodes every
image of every batch. This command encodes every frame of every camera once, in batches, and writes a new
LeRobotDataset (the source is untouched) in which each camera key `observation.image` /
`observation.images.<name>` also has its embedding as a float feature `observation.embeddings.<name>`
(`image` for the single-camera key) -- with LeRobot's own dataset editing (`dataset_tools.modify_features`).
The images are dropped by default (`--keep_images=true` keeps them), which makes the copy small and means the
loader has nothing to decode.

`meta/tfd_embeddings.json` records which encoder made the embeddings -- its identity: backbone, image size,
preprocessing and a hash of its weights (`TFDEncoder.identity`) -- and, per camera, the embedding key and the
image shape. A `tfd_bc` policy trains from the embeddings only when its own encoder has that identity; any other
encoder, image size, preprocessing or weights is refused naming both (`lerobot_tfd.policies.tfd_bc`). At
evaluation the policy encodes the env's frames as always.

The pass is resumable: finished chunks of embeddings are kept beside the output (`.<name>.embed-work/`, with
the encoder and the source they belong to) until the dataset is written; an interrupted run continues where
it stopped, one with another encoder or source starts over. The dataset itself is written atomically (it
appears complete or not at all) and never looks finished before it is.
"""

from __future__ import annotations

import json
import logging
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from lerobot_tfd.datasets.writing import atomic_dataset_dir
from lerobot_tfd.integrity import read_json

logger = logging.getLogger(__name__)

EMBEDDINGS_FILE = Path("meta") / "tfd_embeddings.json"
EMBEDDINGS_PREFIX = "observation.embeddings."
TOOL = "lerobot-tfd-embed"


def embedding_key(camera_key: str) -> str:
    """`observation.images.main` -> `observation.embeddings.main`; `observation.image` -> `...embeddings.image`."""
    if camera_key.startswith("observation.images."):
        return EMBEDDINGS_PREFIX + camera_key.removeprefix("observation.images.")
    return EMBEDDINGS_PREFIX + camera_key.removeprefix("observation.")


class EmbeddingsMismatchError(ValueError):
    """Embeddings that cannot stand in for what a policy's encoder would compute: another encoder, missing
    cameras, or a record that does not fit the dataset. The message names the dataset, the camera and both sides."""


def read_embeddings_record(root: str | Path) -> dict | None:
    """`meta/tfd_embeddings.json` of a dataset (None when it has none), checked for the fields it must hold."""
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


@dataclass
class EmbedConfig:
    """`lerobot-tfd-embed` options.

    Args:
        repo_id, root: the source LeRobotDataset (a local root, or a Hub id read from LeRobot's cache).
        encoder: the encoder: a backbone name, a saved TFDEncoder directory / `lerobot-tfd-train` output, or a
            Hub id -- the one the `tfd_bc` policy will use (`--policy.encoder`).
        encoder_weights: an original checkpoint for a backbone name (as `--policy.encoder_weights`).
        encoder_image_size: the side the encoder runs at, for a backbone name (as `--policy.encoder_image_size`).
        out_repo_id, out_root: the new dataset (default: `<repo_id>_emb` next to the source).
        keep_images: also copy the camera images (default: drop them; nothing is left to decode).
        batch_size, num_workers: the embedding pass's DataLoader.
        chunk_frames: frames per resumable chunk of the pass.
        device: where the encoder runs (default: cuda when available).
        overwrite: replace an existing `out_root` (atomically).
        push_to_hub: publish the new dataset (as `out_repo_id`).
    """

    repo_id: str = "local/dataset"
    root: str | None = None
    encoder: str = "imagenet-efficientnet-lite0"
    encoder_weights: str | None = None
    encoder_image_size: int | None = None
    out_repo_id: str | None = None
    out_root: str | None = None
    keep_images: bool = False
    batch_size: int = 64
    num_workers: int = 2
    chunk_frames: int = 2048
    device: str | None = None
    overwrite: bool = False
    push_to_hub: bool = False

    def __post_init__(self) -> None:
        if self.batch_size < 1 or self.chunk_frames < 1 or self.num_workers < 0:
            raise ValueError(
                f"`batch_size` and `chunk_frames` must be >= 1 and `num_workers` >= 0, got {self.batch_size}, "
                f"{self.chunk_frames}, {self.num_workers}"
            )
        if self.out_repo_id is None:
            self.out_repo_id = f"{self.repo_id}_emb"


def check_rgb(features: dict, cameras: list[str], dataset: str) -> dict:
    """The cameras' policy features (channels first), or a refusal naming the dataset and every camera that is
    not a 3-channel image (the encoder takes RGB)."""
    from lerobot.utils.feature_utils import dataset_to_policy_features

    visual = dataset_to_policy_features({c: features[c] for c in cameras})
    not_rgb = {c: tuple(f.shape) for c, f in visual.items() if len(f.shape) != 3 or f.shape[0] != 3}
    if not_rgb:
        raise EmbeddingsMismatchError(
            f"dataset {dataset}: cameras {not_rgb} are not RGB images (3, H, W); the encoder takes 3-channel images"
        )
    return visual


# ---------------------------------------------------------------------------------------------- the pass
class EmbeddingWork:
    """The resumable part: chunks of embeddings (`chunk-<start>.safetensors`, {camera: (n, D), `index`: (n,)})
    in a folder beside the output, valid for one encoder identity and one source dataset (`manifest.json`)."""

    def __init__(self, out_root: Path, manifest: dict) -> None:
        self.dir = out_root.with_name(f".{out_root.name}.embed-work")
        self.manifest = manifest
        saved = self.dir / "manifest.json"
        if self.dir.exists() and (
            not saved.is_file() or read_json(saved, "embedding work manifest") != manifest
        ):
            logger.warning("%s holds the work of another encoder or source dataset: starting over", self.dir)
            shutil.rmtree(self.dir)
        self.dir.mkdir(parents=True, exist_ok=True)
        (self.dir / "manifest.json").write_text(json.dumps(manifest, indent=2))

    def path(self, start: int) -> Path:
        return self.dir / f"chunk-{start:09d}.safetensors"

    def done(self, start: int) -> bool:
        return self.path(start).is_file()

    def save(self, start: int, tensors: dict[str, torch.Tensor]) -> None:
        from safetensors.torch import save_file

        tmp = self.path(start).with_suffix(".tmp")
        save_file({k: v.contiguous() for k, v in tensors.items()}, str(tmp))
        tmp.replace(self.path(start))  # a chunk is there whole or not at all

    def load_all(self, cameras: list[str], total: int) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """(dataset index of each row, {camera: (total, D) embeddings}) from every chunk."""
        from safetensors.torch import load_file

        parts = [load_file(str(p)) for p in sorted(self.dir.glob("chunk-*.safetensors"))]
        index = torch.cat([p["index"] for p in parts]).numpy()
        if len(index) != total or len(np.unique(index)) != total:
            raise RuntimeError(f"{self.dir}: the chunks hold {len(np.unique(index))} of {total} frames")
        return index, {c: torch.cat([p[c] for p in parts]).numpy() for c in cameras}


def _embed_chunk(
    dataset: Any, encoder: Any, cameras: list[str], start: int, stop: int, cfg: EmbedConfig
) -> dict[str, torch.Tensor]:
    loader = torch.utils.data.DataLoader(
        torch.utils.data.Subset(dataset, range(start, stop)),
        batch_size=cfg.batch_size,
        num_workers=cfg.num_workers,
        shuffle=False,
    )
    out: dict[str, list[torch.Tensor]] = {c: [] for c in cameras} | {"index": []}
    with torch.inference_mode():
        for batch in loader:
            out["index"].append(batch["index"].reshape(-1).long())
            for camera in cameras:
                images = batch[camera].to(encoder.device, non_blocking=True)
                out[camera].append(encoder(images).float().cpu())
    return {k: torch.cat(v) for k, v in out.items()}


def embed_dataset(cfg: EmbedConfig) -> Path:
    """Write the embedded copy of `cfg`'s dataset; returns its root (see the module docstring)."""
    from lerobot.datasets.dataset_tools import modify_features
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.utils.constants import HF_LEROBOT_HOME
    from tqdm import tqdm

    from lerobot_tfd.encoders import load_encoder

    source = LeRobotDataset(cfg.repo_id, root=cfg.root)
    cameras = list(source.meta.camera_keys)
    if not cameras:
        raise EmbeddingsMismatchError(f"dataset {cfg.repo_id} ({source.root}) has no camera to embed")
    done_already = [c for c in cameras if embedding_key(c) in source.meta.features]
    if done_already:
        raise EmbeddingsMismatchError(
            f"dataset {cfg.repo_id} ({source.root}) already has embeddings of {done_already}; embed its source instead"
        )
    visual = check_rgb(source.meta.features, cameras, f"{cfg.repo_id} ({source.root})")
    device = cfg.device or ("cuda" if torch.cuda.is_available() else "cpu")
    encoder = load_encoder(cfg.encoder, weights=cfg.encoder_weights, image_size=cfg.encoder_image_size)
    encoder = encoder.to(device).eval()
    identity = encoder.identity() | {"encoder": cfg.encoder}
    out_root = Path(cfg.out_root).expanduser() if cfg.out_root else HF_LEROBOT_HOME / cfg.out_repo_id
    total = source.meta.total_frames
    manifest = {
        "encoder": identity,
        "source": str(Path(source.root).resolve()),
        "frames": total,
        "cameras": cameras,
    }
    work = EmbeddingWork(out_root.resolve(), manifest)

    t0, encoded = time.perf_counter(), 0
    bar = tqdm(total=total, desc=f"embedding {len(cameras)} camera(s)", unit="frame")
    for start in range(0, total, cfg.chunk_frames):
        stop = min(total, start + cfg.chunk_frames)
        if not work.done(start):
            work.save(start, _embed_chunk(source, encoder, cameras, start, stop, cfg))
            encoded += stop - start
        bar.update(stop - start)
    bar.close()
    seconds = time.perf_counter() - t0
    if encoded:
        logger.info("embedded %d frames x %d cameras in %.1f s (%.1f frames/s)", encoded, len(cameras), seconds,
                    encoded / max(seconds, 1e-9))  # fmt: skip
    index, embeddings = work.load_all(cameras, total)
    row_of = {int(i): r for r, i in enumerate(index)}

    def values(camera: str) -> Any:
        table = embeddings[camera]
        return lambda row, _episode, _frame: table[row_of[int(row["index"])]]

    features = {
        embedding_key(c): (values(c), {"dtype": "float32", "shape": [encoder.embed_dim], "names": None})
        for c in cameras
    }
    with atomic_dataset_dir(out_root, overwrite=cfg.overwrite, what="embedded dataset output") as tmp:
        modify_features(
            source,
            add_features=features,
            remove_features=None if cfg.keep_images else cameras,
            output_dir=tmp,
            repo_id=cfg.out_repo_id,
        )
        for name in ("tfd_record.json",):  # the recorder's view record: the policy's view check reads it
            if (Path(source.root) / "meta" / name).is_file():
                shutil.copy2(Path(source.root) / "meta" / name, tmp / "meta" / name)
        record = {
            "tool": TOOL,
            "encoder": identity,
            "cameras": {
                c: {"embedding_key": embedding_key(c), "shape": list(visual[c].shape)} for c in cameras
            },
            "images_kept": cfg.keep_images,
            "source": {
                "repo_id": cfg.repo_id,
                "root": str(Path(source.root).resolve()),
                "frames": total,
                "episodes": source.meta.total_episodes,
            },  # fmt: skip
            "frames_per_s": round(encoded / seconds, 2) if encoded and seconds else None,
        }
        (tmp / EMBEDDINGS_FILE).write_text(json.dumps(record, indent=2))
    shutil.rmtree(work.dir)
    logger.info("embedded dataset written to %s", out_root)
    if cfg.push_to_hub:
        LeRobotDataset(cfg.out_repo_id, root=out_root).push_to_hub()
    return out_root


def main() -> None:
    """`lerobot-tfd-embed` entry point."""
    from lerobot_tfd.cli import run_cli

    def body(cfg: EmbedConfig) -> None:
        print(f"embedded dataset written to {embed_dataset(cfg)}")

    run_cli(
        EmbedConfig,
        body,
        prog=TOOL,
        user_errors=(EmbeddingsMismatchError, FileExistsError, NotADirectoryError),
    )


if __name__ == "__main__":
    main()
