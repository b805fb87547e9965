"""One BC run's typed state (`BCRunState`): in its checkpoint while it trains, as the run's `state.json` once
it has finished; both written whole or not at all."""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from lerobot_tfd.integrity import IntegrityError, read_json
from lerobot_tfd.rundir import atomic_write_json
from lerobot_tfd.training_state import STATE_FILE

logger = logging.getLogger("lerobot_tfd.benchmark")

RUN_STATE_FILE = "state.json"  # the finished run's state, in its run directory
CHECKPOINT = "checkpoint"  # the run's checkpoint folder; its state is `training_state.STATE_FILE`


@dataclass
class BCRunState:
    """Where one BC run (encoder, task, view, training seed) is -- one type, saved in two roles:

    * in the run's checkpoint as `training_state.json`, beside the weights, optimizer and RNG states it goes
      with (the folder is swapped in whole, so they always agree): where training and evaluation resume;
    * once the run has finished, as the run's own `state.json` (`done` true), which a resumed benchmark and
      `--table_only` read.

    Both are written whole or not at all. A `state.json` that is not JSON (a copy cut short) is rebuilt from
    the checkpoint; a file that is JSON but no run state is refused, naming it.

    Args:
        step: BC steps done.
        evals: the finished evaluations in order: step, success (%), train_loss, eval_s, n_episodes, and the
            per-episode env `seeds` and `successes`.
        pending_eval: the evaluation due at `step` (`step`, `train_loss`) until it has finished; its episodes
            so far are in `eval_step<step>.json`.
        train_s: seconds spent training (evaluations not counted).
        done: every step trained and every evaluation finished.
        policy_config: the trained policy's `config.json` (the paired comparison checks that runs compare).
        threads: torch's threads while the run trained and evaluated (`--threads_per_run`).
        offline: the trained policy's action error on the held-out demonstrations (`--heldout_demos`):
            per held-out episode its `policy_mse`, the `mean_action_mse` of the training demonstrations'
            mean action, and `frames` (None without held-out demonstrations).
    """

    step: int = 0
    evals: list[dict] = field(default_factory=list)
    pending_eval: dict | None = None
    train_s: float = 0.0
    done: bool = False
    policy_config: dict | None = None
    threads: int | None = None
    offline: dict | None = None

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_json(cls, data: dict[str, Any], source: Path) -> BCRunState:
        """The state in `data` (read from `source`); an `IntegrityError` naming `source` for anything else."""
        unknown = sorted(set(data) - {f.name for f in dataclasses.fields(cls)})
        if unknown:
            raise IntegrityError(f"{source}: not the state of a benchmark run (unknown keys {unknown})")
        state = cls(**data)
        if not isinstance(state.step, int) or not isinstance(state.evals, list):
            raise IntegrityError(
                f"{source}: not the state of a benchmark run (step {state.step!r}, evals of type "
                f"{type(state.evals).__name__})"
            )
        return state

    @classmethod
    def read(cls, path: Path) -> BCRunState:
        return cls.from_json(read_json(path, "benchmark run state"), path)

    def write(self, path: Path) -> None:
        atomic_write_json(path, self.to_json())


def finished_run(run_dir: Path) -> BCRunState | None:
    """The state of the finished run in `run_dir`, or None while it has not finished.

    A `state.json` that is not JSON is what a copy cut short leaves (this package writes it atomically): with
    the run's checkpoint present it is removed -- the run is finished again from the checkpoint, with no step
    trained and no episode evaluated twice -- and without one it is refused, naming it."""
    path = run_dir / RUN_STATE_FILE
    if not path.exists():
        return None
    try:
        data = read_json(path, "benchmark run state")
    except IntegrityError as e:
        if not (run_dir / CHECKPOINT / STATE_FILE).is_file():
            raise IntegrityError(
                f"{e}; the run has no checkpoint to rebuild it from: remove {run_dir} to run it again"
            ) from e
        logger.warning("%s; the run is finished again from its checkpoint", e)
        path.unlink()
        return None
    state = BCRunState.from_json(data, path)
    return state if state.done else None
