"""The benchmark as a plan of work units: the shared stages -- demonstrations per (task, view), then
embeddings per (encoder, task, view) (of the held-out demonstrations too, with `--heldout_demos`) -- and the
cells, (task, view, training seed) x every encoder. A cell
keeps a paired group whole: every encoder of one (task, view, seed) trains and evaluates in one cell, on the
same start states, so a grid stopped part-way leaves whole groups for `--table_only`.

    plan = make_plan(cfg)               # every unit of `cfg`, cells seed by seed within each (task, view)
    plan = plan.shard(1, 4)             # cells 1, 5, 9, ... and only the stages those cells need
    for stage in plan.stages(): run_stage(cfg, stage)
"""

from __future__ import annotations

from dataclasses import dataclass

from lerobot_tfd.benchmark.config import BenchmarkConfig
from lerobot_tfd.benchmark.stages import (
    demo_dataset,
    demo_root,
    embedded_dataset,
    embedded_root,
    fixed_weights,
)


@dataclass(frozen=True)
class Cell:
    """The runs of every encoder on one (task, view, training seed)."""

    task: str
    view: str
    seed: int

    @property
    def id(self) -> str:
        """A file name for the cell: its lease, record and log are named by it."""
        return f"{self.task}_{self.view}_seed{self.seed}"

    def describe(self) -> str:
        return f"{self.task} {self.view} seed {self.seed}"


@dataclass(frozen=True)
class Stage:
    """A shared stage: the demonstrations of (task, view) (`label` None), or the embeddings of them by the
    encoder `label`."""

    task: str
    view: str
    label: str | None = None
    heldout: bool = False

    @property
    def id(self) -> str:
        what = "demos" if self.label is None else "embed_" + self.label.replace("/", "_")
        if self.heldout:
            what = "heldout" if self.label is None else "heldout_" + what
        return f"{what}_{self.task}_{self.view}"

    def describe(self) -> str:
        what = "demonstrations" if self.label is None else f"embeddings by {self.label}"
        return f"{'held-out ' if self.heldout else ''}{what} of {self.task} {self.view}"


@dataclass(frozen=True)
class Plan:
    """The stages and cells of a benchmark, in the order they run (`demos` before `embeds` before `cells`)."""

    demos: tuple[Stage, ...]
    embeds: tuple[Stage, ...]
    cells: tuple[Cell, ...]

    def stages(self) -> list[Stage]:
        return [*self.demos, *self.embeds]

    def shard(self, index: int, count: int) -> Plan:
        """Cells `index::count`, with only the shared stages they need."""
        cells = self.cells[index::count]
        needed = {(c.task, c.view) for c in cells}
        return Plan(
            tuple(s for s in self.demos if (s.task, s.view) in needed),
            tuple(s for s in self.embeds if (s.task, s.view) in needed),
            cells,
        )


def make_plan(cfg: BenchmarkConfig) -> Plan:
    """Every stage and cell of `cfg`: per (task, view), the cells seed by seed."""
    pairs = [(task, view) for task in cfg.tasks for view in cfg.views]
    demos = tuple(Stage(task, view) for task, view in pairs)
    if cfg.heldout_demos:
        demos += tuple(Stage(task, view, heldout=True) for task, view in pairs)
    embeds = ()
    if cfg.embed:
        fixed = [arm for arm in cfg.arms() if fixed_weights(arm)]
        if cfg.trains_from_embeddings:
            embeds = tuple(Stage(task, view, arm.label) for task, view in pairs for arm in fixed)
        if cfg.heldout_demos:  # the representation readouts (`readouts_table`) read these
            embeds += tuple(
                Stage(task, view, arm.label, heldout=True) for task, view in pairs for arm in fixed
            )
    cells = tuple(Cell(task, view, seed) for task, view in pairs for seed in cfg.seeds)
    return Plan(demos, embeds, cells)


def run_stage(cfg: BenchmarkConfig, stage: Stage) -> str:
    """Make (or find made) the stage's dataset; returns its root. Safe to run twice and at once (the stages
    take an exclusive lease)."""
    repo_id, root = demo_dataset(cfg, stage.task, stage.view, stage.heldout)
    if stage.label is not None:
        (arm,) = [a for a in cfg.arms() if a.label == stage.label]
        repo_id, root = embedded_dataset(cfg, arm, repo_id, root)
    return str(root)


def stage_made(cfg: BenchmarkConfig, stage: Stage) -> bool:
    """Whether the stage's dataset is there already (made by an earlier run; `run_stage` checks it whole)."""
    _, root, _ = demo_root(cfg, stage.task, stage.view, stage.heldout)
    if stage.label is not None:
        (arm,) = [a for a in cfg.arms() if a.label == stage.label]
        _, root = embedded_root(cfg, arm, root)
    return root.exists()
