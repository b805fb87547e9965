"""What a resumed training run needs besides its weights: the optimizer, the learning-rate schedule, every
random number generator it draws from and the run's own state JSON -- saved into one checkpoint folder and
loaded back. Both trainers use it: `lerobot-tfd-train` (`lerobot_tfd.train_checkpoints`) and the benchmark's
BC runs.

    with atomic_dir(ckpts / "000500", what="checkpoint") as tmp:   # the folder is swapped in whole
        save_file(weights, str(tmp / "model.safetensors"))
        save_training_state(tmp, optimizer, state, scheduler)      # optimizer.pt, scheduler.json, rng, JSON
    ...
    state = load_training_state(ckpt, optimizer, scheduler)        # restores them all, returns the JSON

The generators are torch's CPU generator, every CUDA device's and numpy's global one (`np.random`). Python's
`random` is not saved: neither trainer, nor the LeRobot training and evaluation code they call, draws from it.
An evaluation between two stretches of training runs inside `forked_rng()`, so that it does not change what
training draws next.

Every file here is written into a checkpoint folder that is being made -- the temporary folder of a
`rundir.atomic_dir` -- so a reader sees all of them or none; `update_training_state` replaces the JSON of a
finished checkpoint on its own, atomically.
"""

from __future__ import annotations

import json
import logging
import pickle
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import save_file

from lerobot_tfd.integrity import IntegrityError, load_safetensors, read_json
from lerobot_tfd.rundir import atomic_write_json

logger = logging.getLogger(__name__)

OPTIMIZER_FILE = "optimizer.pt"
SCHEDULER_FILE = "scheduler.json"
RNG_FILE = "rng_state.safetensors"
STATE_FILE = "training_state.json"


# ---------------------------------------------------------------------------------------------- generators
def rng_state() -> dict[str, torch.Tensor]:
    """Every generator's state as tensors (what `RNG_FILE` holds): `torch`, `cuda_<i>` for each CUDA device,
    and numpy's MT19937 state as `numpy_keys`, `numpy_pos_gauss` (position, has-gauss flag) and
    `numpy_cached_gaussian`."""
    states = {"torch": torch.get_rng_state()}
    if torch.cuda.is_available():
        states |= {f"cuda_{i}": s for i, s in enumerate(torch.cuda.get_rng_state_all())}
    kind, keys, pos, has_gauss, cached_gaussian = np.random.get_state(legacy=True)
    if kind != "MT19937":
        raise RuntimeError(f"numpy's global generator is {kind}, not MT19937: its state cannot be saved")
    states["numpy_keys"] = torch.from_numpy(keys.astype(np.int64))
    states["numpy_pos_gauss"] = torch.tensor([pos, has_gauss], dtype=torch.int64)
    states["numpy_cached_gaussian"] = torch.tensor([cached_gaussian], dtype=torch.float64)
    return states


def set_rng_state(states: Mapping[str, torch.Tensor], source: str | Path = "saved state") -> None:
    """Restore the generators of `rng_state()`. A state saved with another number of CUDA devices restores the
    devices both have, with a warning (the run goes on, not bit for bit); a checkpoint written before numpy's
    state was saved leaves numpy's generator as it is."""
    torch.set_rng_state(states["torch"])
    saved_cuda = sum(1 for k in states if k.startswith("cuda_"))
    here = torch.cuda.device_count() if torch.cuda.is_available() else 0
    if saved_cuda != here:
        logger.warning(
            "%s: saved the generators of %d CUDA devices, this machine has %d: those of the first %d are "
            "restored, so the run does not continue exactly as it would have",
            source,
            saved_cuda,
            here,
            min(saved_cuda, here),
        )
    for i in range(min(saved_cuda, here)):
        torch.cuda.set_rng_state(states[f"cuda_{i}"], device=i)
    if "numpy_keys" in states:
        pos, has_gauss = states["numpy_pos_gauss"].tolist()
        keys = states["numpy_keys"].numpy().astype(np.uint32)
        np.random.set_state(("MT19937", keys, pos, has_gauss, float(states["numpy_cached_gaussian"][0])))


@contextmanager
def forked_rng() -> Iterator[None]:
    """Run the body on a copy of every generator: what it draws leaves the generators as they were."""
    saved = rng_state()
    try:
        yield
    finally:
        set_rng_state(saved, "forked_rng")


# ---------------------------------------------------------------------------------------------- checkpoints
def save_training_state(
    folder: Path, optimizer: torch.optim.Optimizer, state: Mapping[str, Any], scheduler: Any = None
) -> None:
    """Write the optimizer, the scheduler (when there is one), every generator and `state` (JSON) into
    `folder`, a checkpoint folder being made (the temporary folder of a `rundir.atomic_dir`)."""
    folder = Path(folder)
    torch.save(optimizer.state_dict(), folder / OPTIMIZER_FILE)
    if scheduler is not None:
        (folder / SCHEDULER_FILE).write_text(json.dumps(scheduler.state_dict()))
    save_file(rng_state(), str(folder / RNG_FILE))
    (folder / STATE_FILE).write_text(json.dumps(dict(state), indent=2) + "\n")


def update_training_state(folder: Path, state: Mapping[str, Any]) -> None:
    """Replace the state JSON of the finished checkpoint `folder` (atomically), its other files unchanged."""
    atomic_write_json(Path(folder) / STATE_FILE, dict(state))


def read_training_state(folder: Path, what: str = "checkpoint") -> dict[str, Any]:
    """The state JSON of the checkpoint `folder`; an `IntegrityError` naming the file when it is not JSON."""
    return read_json(Path(folder) / STATE_FILE, f"{what}'s training state")


def load_training_state(
    folder: Path, optimizer: torch.optim.Optimizer, scheduler: Any = None, *, what: str = "checkpoint"
) -> dict[str, Any]:
    """Restore the optimizer, the scheduler and every generator saved in `folder`; returns its state JSON.

    A file that is missing is a `FileNotFoundError`, one that is damaged an `IntegrityError`, each naming the
    file: the run cannot continue exactly from such a checkpoint."""
    folder = Path(folder)
    needed = [STATE_FILE, OPTIMIZER_FILE, RNG_FILE] + ([SCHEDULER_FILE] if scheduler is not None else [])
    missing = [name for name in needed if not (folder / name).is_file()]
    if missing:
        raise FileNotFoundError(
            f"{folder}: this {what} has no {', '.join(missing)}; it cannot be resumed -- remove it to start "
            "over"
        )
    state = read_training_state(folder, what)
    optimizer.load_state_dict(_load_torch(folder / OPTIMIZER_FILE, f"{what}'s optimizer state"))
    if scheduler is not None:
        scheduler.load_state_dict(read_json(folder / SCHEDULER_FILE, f"{what}'s scheduler state"))
    set_rng_state(load_safetensors(folder / RNG_FILE), folder / RNG_FILE)
    return state


def _load_torch(path: Path, what: str) -> Any:
    try:
        return torch.load(path, weights_only=True, map_location="cpu")
    except (RuntimeError, EOFError, pickle.UnpicklingError) as e:
        raise IntegrityError(f"{path}: this {what} is not readable ({e}); truncated or damaged?") from e
