"""`lerobot-tfd-embed`: a LeRobotDataset with each camera's embedding precomputed (BC over a frozen encoder).

    lerobot-tfd-embed --repo_id=local/drawer_open --root=data/drawer_open --encoder=outputs/tfd_lite0 \\
        --out_root=data/drawer_open_tfd_lite0
    lerobot-train --policy.type=tfd_bc --policy.encoder=outputs/tfd_lite0 \\
        --dataset.repo_id=local/drawer_open_tfd_lite0 --dataset.root=data/drawer_open_tfd_lite0

With a frozen encoder a `tfd_bc` training step is an MLP step, but `lerobot-train` still loads and decodes
every image of every batch. This command encodes every frame of every camera once, in batches, and writes a
new LeRobotDataset (the source is untouched) in which each camera key `observation.image` /
`observation.images.<name>` also has its embedding as a float feature `observation.embeddings.<name>`
(`image` for the single-camera key) -- with LeRobot's own dataset editing (`dataset_tools.modify_features`).
The images are dropped by default (`--keep_images=true` keeps them), which makes the copy small and means the
loader has nothing to decode.

`meta/tfd_embeddings.json` records which encoder made the embeddings -- its identity: backbone, image size,
preprocessing and a hash of its weights (`TFDEncoder.identity`) -- and, per camera, the embedding key and the
image shape (`lerobot_tfd.policies.embeddings`, the record's contract). A `tfd_bc` policy trains from the
embeddings only when its own encoder has that identity; any other encoder, image size, preprocessing or
weights is refused naming both. At evaluation the policy encodes the env's frames as always.

Refused before anything is read or written: an `--out_root` that is the source, sits inside it or holds it
(whatever `--overwrite` says; the default out_root, `HF_LEROBOT_HOME/<out_repo_id>`, too), a `--root` that
does not exist (named as a missing local root, without asking the Hub), and a backbone with no weights
installed and no `--encoder_weights` (a random network's embeddings; `--encoder_weights=random` makes them on
purpose).

The pass is resumable: finished chunks of embeddings are kept beside the output (`.<name>.embed-work/`, with
the encoder and the source they belong to) until the dataset is written; an interrupted run continues where
it stopped, one with another encoder or source starts over. Every file of it, like the dataset itself, is
written atomically (it appears complete or not at all) and never looks finished before it is.
"""

from __future__ import annotations

import logging
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from lerobot.datasets.dataset_tools import modify_features
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.utils.constants import HF_LEROBOT_HOME
from lerobot.utils.feature_utils import dataset_to_policy_features
from safetensors.torch import load_file, save_file
from tqdm import tqdm

from lerobot_tfd.cli import run_cli
from lerobot_tfd.datasets.writing import atomic_dataset_dir, check_local_root
from lerobot_tfd.encoders import MissingWeightsError, TFDEncoder, load_encoder
from lerobot_tfd.encoders.tfd_encoder import RANDOM_WEIGHTS
from lerobot_tfd.envs import views
from lerobot_tfd.integrity import read_json
from lerobot_tfd.policies.embeddings import (
    TOOL,
    EmbeddingsMismatchError,
    embedding_key,
    write_embeddings_record,
)
from lerobot_tfd.rundir import atomic_file, atomic_write_json, check_not_source, clean_stale_in

logger = logging.getLogger(__name__)


@dataclass
class EmbedConfig:
    """`lerobot-tfd-embed` options.

    Args:
        repo_id, root: the source LeRobotDataset (a local root, or a Hub id read from LeRobot's cache).
        encoder: the encoder: a backbone name, a saved TFDEncoder directory / `lerobot-tfd-train` output, or
            a Hub id -- the one the `tfd_bc` policy will use (`--policy.encoder`).
        encoder_weights: an original checkpoint for a backbone name (as `--policy.encoder_weights`); needed
            for a backbone with no weights installed (R3M, MVP, EgoVLP), or `random` on purpose.
        encoder_image_size: the side the encoder runs at, for a backbone name (as
            `--policy.encoder_image_size`).
        out_repo_id, out_root: the new dataset (default: `<repo_id>_emb` in LeRobot's cache,
            `HF_LEROBOT_HOME`); never the source, nor inside it or holding it.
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
                "`batch_size` and `chunk_frames` must be >= 1 and `num_workers` >= 0, got "
                f"{self.batch_size}, {self.chunk_frames}, {self.num_workers}"
            )
        if self.out_repo_id is None:
            self.out_repo_id = f"{self.repo_id}_emb"


def check_rgb(features: dict, cameras: list[str], dataset: str) -> dict:
    """The cameras' policy features (channels first), or a refusal naming the dataset and every camera that
    is not a 3-channel image (the encoder takes RGB)."""
    visual = dataset_to_policy_features({c: features[c] for c in cameras})
    not_rgb = {c: tuple(f.shape) for c, f in visual.items() if len(f.shape) != 3 or f.shape[0] != 3}
    if not_rgb:
        raise EmbeddingsMismatchError(
            f"dataset {dataset}: cameras {not_rgb} are not RGB images (3, H, W); the encoder takes 3-channel "
            "images"
        )
    return visual


def output_root(cfg: EmbedConfig) -> Path:
    """Where the embedded copy goes; refused when it overlaps the source (`rundir.check_not_source`,
    whatever `--overwrite` says), and so is a `--root` that does not exist or holds no dataset -- a missing
    local root, which LeRobot would otherwise look for on the Hub."""
    if cfg.root is not None:
        source, option = check_local_root(cfg.root, "--root"), "--root"
    else:
        source, option = HF_LEROBOT_HOME / cfg.repo_id, "--repo_id (in LeRobot's cache)"
    if cfg.out_root is not None:
        out, choose = Path(cfg.out_root).expanduser(), "--out_root"
    else:
        out, choose = HF_LEROBOT_HOME / cfg.out_repo_id, "--out_root (or --out_repo_id)"
    check_not_source(out, {option: source}, what="embedded dataset output", option=choose)
    return out


def build_encoder(cfg: EmbedConfig) -> TFDEncoder:
    """The encoder of the pass; a backbone that would be randomly initialised without being asked to is
    refused (`MissingWeightsError`, naming `--encoder_weights`)."""
    encoder = load_encoder(
        cfg.encoder,
        weights=cfg.encoder_weights,
        image_size=cfg.encoder_image_size,
        require_weights=True,
        weights_option="encoder_weights",
    )
    if cfg.encoder_weights == RANDOM_WEIGHTS:
        logger.warning(
            "%s: randomly initialised, on purpose (--encoder_weights=random); a policy can train from these "
            "embeddings only with these very weights -- save the encoder and embed with its folder to reuse "
            "it",
            cfg.encoder,
        )
    return encoder


# ---------------------------------------------------------------------------------------------- the pass
class EmbeddingWork:
    """The resumable part: chunks of embeddings (`chunk-<start>.safetensors`, {camera: (n, D), `index`: (n,)})
    in a folder beside the output, valid for one encoder identity and one source dataset (`manifest.json`).
    Each file is written whole or not at all (`rundir.atomic_file`); a killed writer's partial file is
    removed when the work is taken up again."""

    def __init__(self, out_root: Path, manifest: dict) -> None:
        self.dir = out_root.with_name(f".{out_root.name}.embed-work")
        self.manifest = manifest
        saved = self.dir / "manifest.json"
        clean_stale_in(self.dir)
        if self.dir.exists() and (
            not saved.is_file() or read_json(saved, "embedding work manifest") != manifest
        ):
            logger.warning("%s holds the work of another encoder or source dataset: starting over", self.dir)
            shutil.rmtree(self.dir)
        self.dir.mkdir(parents=True, exist_ok=True)
        atomic_write_json(saved, manifest)

    def path(self, start: int) -> Path:
        return self.dir / f"chunk-{start:09d}.safetensors"

    def done(self, start: int) -> bool:
        return self.path(start).is_file()

    def save(self, start: int, tensors: dict[str, torch.Tensor]) -> None:
        with atomic_file(self.path(start)) as tmp:
            save_file({k: v.contiguous() for k, v in tensors.items()}, str(tmp))

    def load_all(self, cameras: list[str], total: int) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """(dataset index of each row, {camera: (total, D) embeddings}) from every chunk."""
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
    out_root = output_root(cfg)
    encoder = build_encoder(cfg)
    source = LeRobotDataset(cfg.repo_id, root=cfg.root)
    cameras = list(source.meta.camera_keys)
    if not cameras:
        raise EmbeddingsMismatchError(f"dataset {cfg.repo_id} ({source.root}) has no camera to embed")
    done_already = [c for c in cameras if embedding_key(c) in source.meta.features]
    if done_already:
        raise EmbeddingsMismatchError(
            f"dataset {cfg.repo_id} ({source.root}) already has embeddings of {done_already}; embed its "
            "source instead"
        )
    visual = check_rgb(source.meta.features, cameras, f"{cfg.repo_id} ({source.root})")
    device = cfg.device or ("cuda" if torch.cuda.is_available() else "cpu")
    encoder = encoder.to(device).eval()
    identity = encoder.identity() | {"encoder": cfg.encoder}
    if cfg.encoder_weights is not None:
        identity["encoder_weights"] = cfg.encoder_weights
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
        rate = encoded / max(seconds, 1e-9)
        logger.info(
            "embedded %d frames x %d cameras in %.1f s (%.1f frames/s)", encoded, len(cameras), seconds, rate
        )
    index, embeddings = work.load_all(cameras, total)
    row_of = {int(i): r for r, i in enumerate(index)}

    def values(camera: str) -> Any:
        table = embeddings[camera]
        return lambda row, _episode, _frame: table[row_of[int(row["index"])]]

    features = {
        embedding_key(c): (values(c), {"dtype": "float32", "shape": [encoder.embed_dim], "names": None})
        for c in cameras
    }
    hint = "choose another --out_root or pass --overwrite=true"
    with atomic_dataset_dir(
        out_root, overwrite=cfg.overwrite, what="embedded dataset output", hint=hint
    ) as tmp:
        modify_features(
            source,
            add_features=features,
            remove_features=None if cfg.keep_images else cameras,
            output_dir=tmp,
            repo_id=cfg.out_repo_id,
        )
        views.copy_record(source.root, tmp)  # the recorder's view record: the policy's view check reads it
        write_embeddings_record(
            tmp,
            encoder=identity,
            cameras={c: list(visual[c].shape) for c in cameras},
            images_kept=cfg.keep_images,
            source={
                "repo_id": cfg.repo_id,
                "root": str(Path(source.root).resolve()),
                "frames": total,
                "episodes": source.meta.total_episodes,
            },
            frames_per_s=round(encoded / seconds, 2) if encoded and seconds else None,
        )
    shutil.rmtree(work.dir)
    logger.info("embedded dataset written to %s", out_root)
    if cfg.push_to_hub:
        LeRobotDataset(cfg.out_repo_id, root=out_root).push_to_hub()
    return out_root


def main(argv: list[str] | None = None) -> None:
    """`lerobot-tfd-embed` entry point (`argv`: the arguments, default the command line's)."""

    def body(cfg: EmbedConfig) -> None:
        print(f"embedded dataset written to {embed_dataset(cfg)}")

    run_cli(
        EmbedConfig,
        body,
        prog=TOOL,
        # one line and exit status 1: the ValueErrors are bad settings, each naming the option to change
        # (an out_root that is the source, another encoder's embeddings, a backbone without weights, ...)
        user_errors=(
            EmbeddingsMismatchError,
            MissingWeightsError,
            FileExistsError,
            FileNotFoundError,
            NotADirectoryError,
            ValueError,
        ),
        argv=argv,
    )


if __name__ == "__main__":
    main()
