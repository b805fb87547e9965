"""The shared stages of a benchmark: the demonstrations of each (task, view) and each encoder's embeddings of
them (of the held-out ones too, with `--heldout_demos`: the representation readouts read those). Each is kept
in `data_dir` (shared between runs and benchmarks), made once under an exclusive lease (`lease.exclusive`): of
any number of drivers and cells that need it at once, one makes it and the others wait, then read it."""

from __future__ import annotations

import functools
import hashlib
import json
from pathlib import Path

from lerobot_tfd.benchmark.config import HELDOUT_SEED, Arm, BenchmarkConfig
from lerobot_tfd.benchmark.lease import exclusive
from lerobot_tfd.datasets.embed import EmbedConfig, embed_dataset
from lerobot_tfd.datasets.metaworld_record import RecordConfig, record_metaworld
from lerobot_tfd.datasets.minari_record import record_minari
from lerobot_tfd.datasets.writing import check_complete
from lerobot_tfd.encoders import available_backbones, load_encoder
from lerobot_tfd.encoders.tfd_encoder import RANDOM_WEIGHTS
from lerobot_tfd.envs import metaworld_sim as mw
from lerobot_tfd.envs import suites


def _lease_of(out: Path) -> Path:
    return out.with_name(f".{out.name}.lease")


def demo_root(cfg: BenchmarkConfig, task: str, view: str, heldout: bool = False) -> tuple[str, Path, int]:
    """(repo_id, root, steps the expert holds the goal) of the demonstrations of (task, view) -- or of its
    held-out demonstrations (`heldout`: `cfg.heldout_demos` episodes from `HELDOUT_SEED` on, recorded with the
    simulator's state for the representation readouts)."""
    count = f"{cfg.heldout_demos}heldout{HELDOUT_SEED}state" if heldout else f"{cfg.demos}demos"
    name = f"{cfg.suite}_{task}_{view}_{cfg.image_size}px_{count}_{cfg.render}"
    hold = 0
    if cfg.suite == "metaworld":
        # R3M's demonstrations are whole 500-step episodes: the expert goes on (holding the goal) after
        # success, which the final-step success of the evaluation needs; a shortened evaluation holds that
        # long
        hold = cfg.episode_length or mw.MAX_EPISODE_STEPS
        name += f"_hold{hold}"
    return f"local/{name}", Path(cfg.data_dir).expanduser() / name, hold


def demo_dataset(cfg: BenchmarkConfig, task: str, view: str, heldout: bool = False) -> tuple[str, Path]:
    """(repo_id, root) of the demonstrations of (task, view) (`heldout`: its held-out ones), recorded or
    converted on first use."""
    repo_id, root, hold = demo_root(cfg, task, view, heldout)
    name = root.name
    if root.exists():
        check_complete(root)
        return repo_id, root
    root.parent.mkdir(parents=True, exist_ok=True)
    with exclusive(_lease_of(root), f"recording {name}"):
        if root.exists():  # made by the holder this one waited for
            check_complete(root)
            return repo_id, root
        _record(cfg, task, view, repo_id, root, hold, heldout)
    return repo_id, root


def _record(
    cfg: BenchmarkConfig, task: str, view: str, repo_id: str, root: Path, hold: int, heldout: bool = False
) -> None:
    if cfg.suite == "metaworld":
        record_metaworld(
            RecordConfig(
                repo_id=repo_id,
                root=str(root),
                task=task,
                n_episodes=cfg.heldout_demos if heldout else cfg.demos,
                seed=HELDOUT_SEED if heldout else 0,
                cameras=[suites.metaworld_camera(view)],
                image_size=cfg.image_size,
                render=cfg.render,
                steps_after_success=hold,
                environment_state=heldout,
            )
        )
    else:
        record_minari(
            RecordConfig(
                repo_id=repo_id,
                root=str(root),
                suite=cfg.suite,
                task=task,
                n_episodes=cfg.demos,
                cameras=[view],
                image_size=cfg.image_size,
                render=cfg.render,
                minari_dataset=cfg.minari_datasets[task],
            )
        )


def embedded_dataset(cfg: BenchmarkConfig, arm: Arm, repo_id: str, root: Path) -> tuple[str, Path]:
    """(repo_id, root) of the demonstrations with `arm`'s embeddings (`lerobot-tfd-embed`), written once per
    (encoder identity, dataset) into `data_dir` and shared by every seed and benchmark."""
    size, out = embedded_root(cfg, arm, root)
    name = out.name
    if out.exists():
        return f"local/{name}", check_complete(out)
    with exclusive(_lease_of(out), f"embedding {name}"):
        if not out.exists():
            _embed(cfg, arm, repo_id, root, size, out, name)
    return f"local/{name}", check_complete(out)


def embedded_root(cfg: BenchmarkConfig, arm: Arm, root: Path) -> tuple[int | None, Path]:
    """(image size, root) of `arm`'s embeddings of the demonstrations in `root`."""
    size = _size_of(cfg, arm)
    name = f"{root.name}_emb_{_identity_digest(arm.encoder, arm.weights, size)}"
    return size, Path(cfg.data_dir).expanduser() / name


def encoder_digest(cfg: BenchmarkConfig, arm: Arm) -> str:
    """What `arm`'s runs were made with, as a resumed benchmark checks it: the 12-hex-digit digest of the
    encoder's identity (backbone, image size, preprocessing, a hash of every weight) -- the digest its
    embeddings are named by -- or `random` for a randomly initialised backbone (another network for every
    seed, by design). A saved encoder retrained in place, or another checkpoint under the same path, gets
    another digest."""
    if not fixed_weights(arm):
        return RANDOM_WEIGHTS
    return _identity_digest(arm.encoder, arm.weights, _size_of(cfg, arm))


def _size_of(cfg: BenchmarkConfig, arm: Arm) -> int | None:
    """The image size `arm`'s encoder is built at: the benchmark's for a backbone name, its own (None) for a
    saved encoder or a Hub id."""
    return cfg.image_size if arm.encoder in available_backbones() else None


def _embed(
    cfg: BenchmarkConfig, arm: Arm, repo_id: str, root: Path, size: int | None, out: Path, name: str
) -> None:
    embed = EmbedConfig(
        repo_id=repo_id,
        root=str(root),
        encoder=arm.encoder,
        encoder_weights=arm.weights,
        encoder_image_size=size,
        out_root=str(out),
        out_repo_id=f"local/{name}",
        num_workers=cfg.num_workers,
        device=cfg.device,
    )
    embed_dataset(embed)


def fixed_weights(arm: Arm) -> bool:
    """Whether `arm` has fixed weights (a saved encoder, a Hub id, a pretrained backbone, an imported
    checkpoint): a `random` backbone is another network for every seed, so it trains from the images instead
    of shared embeddings."""
    return not (arm.encoder in available_backbones() and arm.weights == RANDOM_WEIGHTS)


def _identity_digest(encoder: str, weights: str | None, size: int | None) -> str:
    """12 hex digits naming an encoder's identity (backbone, size, preprocessing, weights); computed once per
    process for each version of its files (a file rewritten since is read again)."""
    return _digest_of(encoder, weights, size, _files_stamp(encoder, weights))


@functools.cache
def _digest_of(encoder: str, weights: str | None, size: int | None, _stamp: tuple) -> str:
    identity = load_encoder(encoder, weights=weights, image_size=size).identity()
    return hashlib.sha256(json.dumps(identity, sort_keys=True).encode()).hexdigest()[:12]


def _files_stamp(encoder: str, weights: str | None) -> tuple:
    """(path, size, mtime) of every local file the encoder's weights are read from."""
    files = [Path(weights)] if weights not in (None, RANDOM_WEIGHTS) else []
    path = Path(encoder).expanduser()
    if path.is_dir():
        files += sorted(f for f in path.rglob("*") if f.is_file())
    return tuple((str(f), f.stat().st_size, f.stat().st_mtime_ns) for f in files)
