"""The checkpoints of a `lerobot-tfd-train` run: their layout, and saving and loading them.

    <output_dir>/checkpoints/000500/
        model.safetensors      the model (`model.*`) and the criterion (`criterion.*`) weights
        train_config.json      the run's settings (`--resume` compares them)
        training_state.json    the run's position, the learned sigmas, the encoder's constructor arguments
        optimizer.pt, scheduler.json, rng_state.safetensors            (`lerobot_tfd.training_state`)
    <output_dir>/checkpoints/last -> the newest

A checkpoint folder is written whole or not at all (`rundir.atomic_dir`), then `last` is pointed at it in one
rename (`rundir.atomic_symlink`). `lerobot-tfd-eval-fho` reads a run through `find_checkpoint` / `load_model`.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import draccus
import torch
from accelerate import Accelerator
from safetensors.torch import save_file
from torch import nn

from lerobot_tfd.encoders import TFDEncoder
from lerobot_tfd.fusion import FusionConfig, TFDModel
from lerobot_tfd.integrity import load_safetensors, read_json
from lerobot_tfd.rundir import atomic_dir, atomic_remove, atomic_symlink
from lerobot_tfd.training_state import (
    STATE_FILE,
    load_training_state,
    read_training_state,
    save_training_state,
)

CHECKPOINTS = "checkpoints"
LAST = "last"
WEIGHTS_FILE = "model.safetensors"
CONFIG_FILE = "train_config.json"


@dataclass
class Trainable:
    """What the fusion trainer trains and a checkpoint saves: the model, its criterion (which holds the
    learned task weights), the optimizer over both and the learning-rate schedule. Under Accelerate `model`
    and `criterion` may be wrapped (`unwrapped` gives the plain modules)."""

    model: nn.Module
    criterion: nn.Module
    optimizer: torch.optim.Optimizer
    scheduler: torch.optim.lr_scheduler.LRScheduler

    def unwrapped(self, accelerator: Accelerator) -> Trainable:
        return dataclasses.replace(
            self,
            model=accelerator.unwrap_model(self.model),
            criterion=accelerator.unwrap_model(self.criterion),
        )


def save_checkpoint(out: Path, step: int, trainable: Trainable, state: dict[str, Any], config: dict) -> Path:
    """Write `checkpoints/<step>/` of the run in `out` (atomically), then point `checkpoints/last` at it.

    `trainable` holds the plain modules; `state` is the run's position (`TrainState.to_json`), to which the
    checkpoint adds the step, the learned sigmas and the encoder's constructor arguments; `config` is the
    run's settings as JSON."""
    ckpts = Path(out) / CHECKPOINTS
    final = ckpts / f"{step:06d}"
    model, criterion = trainable.model, trainable.criterion
    state = {
        **state,
        "step": step,
        "sigmas": criterion.weighting.sigmas(),
        "encoder_args": model.encoder.constructor_args(),
    }
    with atomic_dir(final, what="checkpoint") as tmp:
        weights = {f"model.{k}": v.contiguous() for k, v in model.state_dict().items()}
        weights |= {f"criterion.{k}": v.contiguous() for k, v in criterion.state_dict().items()}
        save_file(weights, str(tmp / WEIGHTS_FILE))
        save_training_state(tmp, trainable.optimizer, state, trainable.scheduler)
        (tmp / CONFIG_FILE).write_text(json.dumps(config, indent=2) + "\n")
    atomic_symlink(ckpts / LAST, final.name)
    return final


def prune_checkpoints(out: Path, keep: int) -> list[Path]:
    """Remove all but the newest `keep` checkpoints of the run in `out` (never the one `last` points at, which
    is the newest); returns the removed folders, each removed whole (`rundir.atomic_remove`): a kill midway
    leaves no half-removed folder under a checkpoint's name."""
    if keep < 1:
        raise ValueError(f"prune_checkpoints: keep must be >= 1, got {keep}")
    ckpts = Path(out) / CHECKPOINTS
    newest = last_checkpoint(out)
    numbered = sorted(p for p in ckpts.iterdir() if p.is_dir() and not p.is_symlink() and p.name.isdigit())
    removed = []
    for path in numbered[:-keep]:
        if newest is not None and path.resolve() == newest:
            continue
        atomic_remove(path)
        removed.append(path)
    return removed


def load_checkpoint(path: Path, trainable: Trainable) -> dict[str, Any]:
    """Load the checkpoint `path` into `trainable` (plain modules): weights, optimizer, scheduler and every
    generator; returns its `training_state.json`."""
    weights = load_safetensors(Path(path) / WEIGHTS_FILE)
    trainable.model.load_state_dict(_with_prefix(weights, "model."), strict=True)
    trainable.criterion.load_state_dict(_with_prefix(weights, "criterion."), strict=True)
    return load_training_state(path, trainable.optimizer, trainable.scheduler)


def last_checkpoint(out: Path) -> Path | None:
    """The newest checkpoint of the run in `out` (the target of `checkpoints/last`), None when it has none."""
    last = Path(out) / CHECKPOINTS / LAST
    return last.resolve() if last.exists() else None


def read_train_config(checkpoint: Path) -> dict[str, Any]:
    """The settings of the run that wrote `checkpoint` (`train_config.json`), as JSON."""
    return read_json(Path(checkpoint) / CONFIG_FILE, "training run's settings")


def find_checkpoint(run: str | Path) -> Path:
    """The checkpoint of `run` -- a `lerobot-tfd-train` output directory (its last checkpoint) or a checkpoint
    directory -- resolved; a `FileNotFoundError` naming what is missing otherwise."""
    path = Path(run).expanduser()
    ckpt = path / CHECKPOINTS / LAST if (path / CHECKPOINTS).is_dir() else path
    if not (ckpt / WEIGHTS_FILE).is_file() or not (ckpt / STATE_FILE).is_file():
        raise FileNotFoundError(f"{run}: no TFD checkpoint (expected {ckpt}/{WEIGHTS_FILE} and {STATE_FILE})")
    return ckpt.resolve()


def load_model(checkpoint: Path) -> TFDModel:
    """The fusion model saved in `checkpoint`, in eval mode -- built from the checkpoint alone, without the
    original encoder checkpoint or the network."""
    decoder = draccus.decode(FusionConfig, read_train_config(checkpoint)["decoder"])
    encoder = TFDEncoder(**read_training_state(checkpoint)["encoder_args"])
    model = TFDModel(encoder, decoder)
    model.load_state_dict(_with_prefix(load_safetensors(Path(checkpoint) / WEIGHTS_FILE), "model."))
    return model.eval()


def _with_prefix(weights: dict[str, torch.Tensor], prefix: str) -> dict[str, torch.Tensor]:
    return {k.removeprefix(prefix): v for k, v in weights.items() if k.startswith(prefix)}
