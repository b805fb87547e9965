"""Every `lerobot-tfd-*` command fails the same way on the user errors it can meet -- an existing output, a
missing input, bad settings: one line `<prog>: <message>` naming the path or the option, exit status 1, and
nothing written. Each case runs the command's real `main()` (LeRobot's parser, the command's own checks) in
this process; one case runs as a real subprocess, for the stream and the exit status a shell sees."""

from __future__ import annotations

import importlib
import os
import shutil
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest

from tests.fanuc_fixtures import REAL_FIXTURE

BIN = Path(sys.executable).parent

# command -> the module whose `main()` is its console script (pyproject.toml's [project.scripts])
MODULES = {
    "lerobot-tfd-record": "lerobot_tfd.datasets.record",
    "lerobot-tfd-train": "lerobot_tfd.train",
    "lerobot-tfd-synth": "lerobot_tfd.data.sim_fho",
    "lerobot-tfd-eval-fho": "lerobot_tfd.eval_fho",
    "lerobot-tfd-benchmark": "lerobot_tfd.benchmark",
    "lerobot-tfd-fanuc": "lerobot_tfd.datasets.fanuc",
    "lerobot-tfd-analyze": "lerobot_tfd.analysis.run",
    "lerobot-tfd-demo": "lerobot_tfd.demo",
    "lerobot-tfd-embed": "lerobot_tfd.datasets.embed",
}


def _full(tmp: Path) -> Path:
    """A directory of someone else's: not empty, not an output of the command."""
    full = tmp / "someone_elses"
    full.mkdir(exist_ok=True)
    (full / "notes.txt").write_text("keep me")
    return full


# (command, kind, argv builder, what the one line must say)
Case = tuple[str, str, Callable[[Path], list[str]], str]
CASES: list[Case] = [
    # an existing output
    (
        "lerobot-tfd-record",
        "existing output",
        lambda t: [f"--root={_full(t)}", "--n_episodes=1"],
        "already exists; choose another --root or pass --overwrite=true",
    ),
    (
        "lerobot-tfd-train",
        "existing output",
        lambda t: [f"--output_dir={_full(t)}", "--encoder_weights=random", "--encoder=r3m-resnet18"],
        "exists; pass --resume=true to continue it, or another --output_dir",
    ),
    (
        "lerobot-tfd-synth",
        "existing output",
        lambda t: [f"--out={_full(t)}"],
        "already exists; choose another --out or pass --overwrite=true",
    ),
    (
        "lerobot-tfd-benchmark",
        "existing output",
        lambda t: [f"--output_dir={_full(t)}"],
        "exists; pass --resume=true to continue that benchmark, or another --output_dir",
    ),
    (
        "lerobot-tfd-fanuc",
        "existing output",
        lambda t: [f"--src={REAL_FIXTURE}", f"--root={_full(t)}"],
        "already exists",
    ),
    (
        "lerobot-tfd-analyze",
        "existing output",
        lambda t: [f"--output_dir={_full(t)}"],
        "holds no analysis (no metrics.json): choose another --output_dir",
    ),
    (
        "lerobot-tfd-demo",
        "existing output",
        lambda t: [f"--output_dir={_full(t)}"],
        "is not empty and holds no demo run",
    ),
    (
        "lerobot-tfd-embed",
        "existing output",
        lambda t: [f"--root={t / 'no_dataset'}", f"--out_root={_full(t)}"],
        "no_dataset",
    ),
    # a missing input
    (
        "lerobot-tfd-record",
        "missing input",
        lambda t: [
            "--suite=kitchen",
            "--task=sdoor_open",
            "--cameras=[left]",
            "--minari_dataset=local/none-v0",
            f"--root={t / 'out'}",
        ],
        "local/none-v0",
    ),
    (
        "lerobot-tfd-train",
        "missing input",
        lambda t: [f"--data.root={t / 'no_fho'}", f"--output_dir={t / 'out'}"],
        "no_fho",
    ),
    ("lerobot-tfd-eval-fho", "missing input", lambda t: [f"--run={t / 'no_run'}"], "no TFD checkpoint"),
    (
        "lerobot-tfd-benchmark",
        "missing input",
        lambda t: [f"--output_dir={t / 'no_bench'}", "--table_only=true"],
        "no benchmark here",
    ),
    (
        "lerobot-tfd-fanuc",
        "missing input",
        lambda t: [f"--src={t / 'no_tfds'}", f"--root={t / 'out'}"],
        "is not a directory",
    ),
    (
        "lerobot-tfd-analyze",
        "missing input",
        lambda t: [f"--encoders=[{t / 'no_encoder'}]", f"--output_dir={t / 'out'}"],
        "no_encoder",
    ),
    (
        "lerobot-tfd-demo",
        "missing input",
        lambda t: [f"--fho_root={t / 'no_ego4d'}", f"--output_dir={t / 'out'}"],
        "no_ego4d",
    ),
    (
        "lerobot-tfd-embed",
        "missing input",
        lambda t: [f"--root={t / 'no_dataset'}", f"--out_root={t / 'out'}"],
        "no_dataset",
    ),
    # bad settings (a config's own check, not draccus's wrapper)
    ("lerobot-tfd-record", "bad settings", lambda t: ["--task=drawer-opn-v3"], "Unknown MetaWorld task"),
    (
        "lerobot-tfd-train",
        "bad settings",
        lambda t: ["--steps=0"],
        "`steps`, `batch_size`, `grad_accum_steps`",
    ),
    ("lerobot-tfd-synth", "bad settings", lambda t: ["--window=2"], "`window` must be >= 4 frames, got 2"),
    ("lerobot-tfd-eval-fho", "bad settings", lambda t: ["--source=mp4"], "`source` must be"),
    (
        "lerobot-tfd-benchmark",
        "bad settings",
        lambda t: ["--steps=5", "--eval_every=10"],
        "need 1 <= eval_every <= steps",
    ),
    (
        "lerobot-tfd-fanuc",
        "bad settings",
        lambda t: ["--velocity_source=guessed"],
        "`velocity_source` must be",
    ),
    ("lerobot-tfd-analyze", "bad settings", lambda t: ["--max_frames=0"], "`max_frames` must be at least 4"),
    ("lerobot-tfd-demo", "bad settings", lambda t: ["--budget=huge"], "`budget` must be one of"),
    ("lerobot-tfd-embed", "bad settings", lambda t: ["--batch_size=0"], "`batch_size` and `chunk_frames`"),
]


def test_every_command_has_a_case_of_each_kind():
    kinds = {"existing output", "missing input", "bad settings"}
    have = {(prog, kind) for prog, kind, _, _ in CASES}
    # lerobot-tfd-eval-fho writes a result file that is its run's to replace; synth reads no input
    exempt = {("lerobot-tfd-eval-fho", "existing output"), ("lerobot-tfd-synth", "missing input")}
    assert have | exempt == {(prog, kind) for prog in MODULES for kind in kinds}
    scripts = (Path(__file__).parents[1] / "pyproject.toml").read_text()
    for prog, module in MODULES.items():
        assert f'{prog} = "{module}:main"' in scripts


@pytest.mark.parametrize(("prog", "kind", "argv", "says"), CASES, ids=[f"{c[0]}: {c[1]}" for c in CASES])
def test_a_user_error_is_one_line_with_status_1(prog, kind, argv, says, tmp_path, monkeypatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.chdir(tmp_path)  # a default output path lands here, never in the repository
    main = importlib.import_module(MODULES[prog]).main
    args = argv(tmp_path)
    before = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*"))
    monkeypatch.setattr(sys, "argv", [prog, *args])
    with pytest.raises(SystemExit) as exited:
        main()
    message = exited.value.code
    # sys.exit(str) prints the string on stderr and exits with status 1
    assert isinstance(message, str), f"{prog} exited with {message!r}, not a message"
    assert message.startswith(f"{prog}: ") and "\n" not in message, message
    assert says in message, message
    assert "Traceback" not in message and "Couldn't instantiate" not in message
    after = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*"))
    assert after == before, f"{prog} wrote {set(after) - set(before)} before refusing"
    if (tmp_path / "someone_elses").exists():
        assert (tmp_path / "someone_elses" / "notes.txt").read_text() == "keep me"


def test_a_real_command_prints_the_reason_of_a_config_error_on_stderr_and_exits_1(tmp_path):
    env = dict(os.environ, HF_HUB_OFFLINE="1")
    proc = subprocess.run(
        [str(BIN / "lerobot-tfd-benchmark"), "--steps=5", "--eval_every=10"],
        capture_output=True,
        text=True,
        env=env,
        cwd=tmp_path,
        timeout=300,
    )
    assert proc.returncode == 1
    last = proc.stderr.strip().splitlines()[-1]
    assert last == (
        "lerobot-tfd-benchmark: invalid settings: need 1 <= eval_every <= steps, got self.eval_every=10, "
        "self.steps=5"
    )
    assert "Traceback" not in proc.stderr and not list(tmp_path.iterdir())


def _dataset_root(tmp: Path) -> Path:
    """A folder that looks like a LeRobotDataset to a writer's first checks (`meta/info.json`)."""
    root = tmp / "source"
    (root / "meta").mkdir(parents=True)
    (root / "meta" / "info.json").write_text("{}")
    return root


def _fanuc_copy(tmp: Path) -> Path:
    copy = tmp / "source"
    shutil.copytree(REAL_FIXTURE, copy)
    return copy


# (command, the source it reads, argv writing over that source whatever --overwrite says)
OVER_SOURCE = [
    (
        "lerobot-tfd-embed",
        _dataset_root,
        lambda src: [f"--root={src}", f"--out_root={src}", "--overwrite=true"],
    ),
    (
        "lerobot-tfd-embed",
        _dataset_root,
        lambda src: [f"--root={src}", f"--out_root={src.parent}", "--overwrite=true"],
    ),
    ("lerobot-tfd-fanuc", _fanuc_copy, lambda src: [f"--src={src}", f"--root={src}", "--overwrite=true"]),
    (
        "lerobot-tfd-fanuc",
        _fanuc_copy,
        lambda src: [f"--src={src}", f"--root={src / 'out'}", "--overwrite=true"],
    ),
    (
        "lerobot-tfd-analyze",
        _dataset_root,
        lambda src: ["--source=dataset", f"--dataset.root={src}", f"--output_dir={src}", "--overwrite=true"],
    ),
]


@pytest.mark.parametrize(
    ("prog", "make_source", "argv"), OVER_SOURCE, ids=[f"{c[0]}-{i}" for i, c in enumerate(OVER_SOURCE)]
)
def test_no_writer_writes_over_its_source(prog, make_source, argv, tmp_path, monkeypatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    source = make_source(tmp_path)
    before = {p: p.read_bytes() for p in source.rglob("*") if p.is_file()}
    monkeypatch.setattr(sys, "argv", [prog, *argv(source)])
    with pytest.raises(SystemExit) as exited:
        importlib.import_module(MODULES[prog]).main()
    message = str(exited.value.code)
    assert message.startswith(f"{prog}: ") and "whatever --overwrite says; choose another" in message, message
    assert {p: p.read_bytes() for p in source.rglob("*") if p.is_file()} == before
