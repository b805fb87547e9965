"""Every command in the README is checked: each `--flag` must be a field of the command's configuration
(choice types such as `--policy.type=tfd_bc` and `--env.type=tfd_metaworld` resolved as LeRobot resolves them)
and its value must decode to the field's type; scripts and benchmark files must exist; the Python examples
run."""

from __future__ import annotations

import dataclasses
import importlib
import importlib.metadata
import os
import re
import shlex
import subprocess
import sys
import types
import typing
from pathlib import Path

import draccus
import pytest
import yaml

REPO_ROOT = Path(__file__).resolve().parents[1]
README = (REPO_ROOT / "README.md").read_text()

CONFIGS = {
    "lerobot-tfd-synth": "lerobot_tfd.data.sim_fho:SynthConfig",
    "lerobot-tfd-train": "lerobot_tfd.train:TrainConfig",
    "lerobot-tfd-record": "lerobot_tfd.datasets.metaworld_record:RecordConfig",
    "lerobot-tfd-eval-fho": "lerobot_tfd.eval_fho:EvalFHOConfig",
    "lerobot-tfd-benchmark": "lerobot_tfd.benchmark:BenchmarkConfig",
    "lerobot-tfd-fanuc": "lerobot_tfd.datasets.fanuc:FanucConfig",
    "lerobot-tfd-analyze": "lerobot_tfd.analysis.run:AnalyzeConfig",
    "lerobot-tfd-demo": "lerobot_tfd.demo:DemoConfig",
    "lerobot-tfd-embed": "lerobot_tfd.datasets.embed:EmbedConfig",
    "demo.sh": "lerobot_tfd.demo:DemoConfig",  # scripts/demo.sh passes its arguments to lerobot-tfd-demo
    "lerobot-train": "lerobot.configs.train:TrainPipelineConfig",
    "lerobot-eval": "lerobot.configs.eval:EvalPipelineConfig",
}
MODULES = {"lerobot_tfd.train": "lerobot-tfd-train"}  # `accelerate launch -m <module>`


def _blocks(lang: str) -> list[str]:
    return re.findall(rf"```{lang}\n(.*?)```", README, flags=re.S)


def readme_commands() -> list[list[str]]:
    commands = []
    for block in _blocks("bash"):
        text = block.replace("\\\n", " ")
        for line in text.splitlines():
            tokens = shlex.split(line, comments=True)
            if tokens:
                commands.append(tokens)
    return commands


def _load(ref: str) -> type:
    from lerobot.utils.import_utils import register_third_party_plugins

    register_third_party_plugins()  # what LeRobot's CLIs do first: registers tfd_bc and the env types
    module, name = ref.split(":")
    return getattr(importlib.import_module(module), name)


def _unwrap(t: typing.Any) -> typing.Any:
    """X from X | None / Optional[X]."""
    if typing.get_origin(t) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(t) if a is not type(None)]
        if len(args) == 1:
            return args[0]
    return t


def field_type(cls: type, path: list[str], flags: dict[str, str]) -> typing.Any:
    """The type of field `path` of `cls` (a `--a.b.c` flag), or an AssertionError naming what is missing."""
    t: typing.Any = cls
    for i, part in enumerate(path):
        t = _unwrap(t)
        if hasattr(t, "get_choice_class"):  # a draccus ChoiceRegistry (LeRobot's policy / env configs)
            if part == "type":
                return str
            if part == "path" and i == len(path) - 1:
                return str  # LeRobot's `--policy.path`
            choice = flags.get(".".join(path[:i] + ["type"]))
            if choice is not None:
                t = t.get_choice_class(choice)
        assert dataclasses.is_dataclass(t), f"--{'.'.join(path)}: {path[i - 1]!r} is not a config group"
        names = {f.name for f in dataclasses.fields(t)}
        assert part in names, (
            f"--{'.'.join(path)}: {t.__name__} has no field {part!r} (fields: {sorted(names)})"
        )
        t = typing.get_type_hints(t)[part]
    return t


def check_flags(program: str, args: list[str]) -> int:
    """Check every `--key=value` of a command; returns how many were checked."""
    if program == "lerobot-tfd-analyze" and args and args[0] in ("gradcam", "tsne"):
        args = args[1:]
    cls = _load(CONFIGS[program])
    flags = {}
    for arg in args:
        assert arg.startswith("--") and "=" in arg, (
            f"{program}: argument {arg!r} is not of the form --key=value"
        )
        key, value = arg[2:].split("=", 1)
        flags[key] = value
    for key, value in flags.items():
        t = field_type(cls, key.split("."), flags)
        try:
            draccus.decode(t, yaml.safe_load(value))
        except Exception as exc:  # noqa: BLE001 -- reported with the flag
            raise AssertionError(f"{program} --{key}={value}: does not decode as {t}: {exc}") from exc
    return len(flags)


def test_readme_has_the_two_setup_commands_first():
    first = readme_commands()[:2]
    assert first == [["scripts/demo.sh"], ["scripts/test.sh"]]
    ci = (REPO_ROOT / ".ci" / "run").read_text()
    assert "scripts/test.sh" in ci
    for script in ("scripts/demo.sh", "scripts/test.sh", "scripts/setup.sh"):
        assert os.access(REPO_ROOT / script, os.X_OK), script


KNOB_SCRIPTS = ("paper_claim.sh", "act_comparison.sh")  # set up through environment variables


def test_every_readme_command_is_known_and_its_flags_parse():
    scripts = {ep.name for ep in importlib.metadata.entry_points(group="console_scripts")}
    checked, programs = 0, set()
    for tokens in readme_commands():
        env = {}
        while tokens and re.fullmatch(r"[A-Z_][A-Z0-9_]*=.*", tokens[0]):  # `VAR=value command ...`
            key, _, value = tokens.pop(0).partition("=")
            env[key] = value
        program = Path(tokens[0]).name
        if env and program not in KNOB_SCRIPTS:
            assert program.startswith("lerobot") or program.endswith(".sh"), tokens
        if program in KNOB_SCRIPTS:  # their knobs are environment variables, each named in the script
            text = (REPO_ROOT / "scripts" / program).read_text()
            assert all(re.search(rf"\b{k}\b", text) for k in env), (env, tokens)
            programs.add(program)
            continue
        if program == "sbatch":  # sbatch's own options, the script, then the script's arguments
            script = next(i for i, t in enumerate(tokens[1:], 1) if not t.startswith("-"))
            assert (REPO_ROOT / tokens[script]).is_file(), tokens
            assert tokens[script] == "scripts/train.sbatch", tokens  # lerobot-tfd-train as a job
            checked += check_flags("lerobot-tfd-train", tokens[script + 1 :])
            programs.add(program)
            continue
        if program == "accelerate":
            assert tokens[1] == "launch" and "-m" in tokens, tokens
            m = tokens.index("-m")
            program, args = MODULES[tokens[m + 1]], tokens[m + 2 :]
        elif program == "python":
            assert len(tokens) == 2 and (REPO_ROOT / tokens[1]).is_file(), tokens
            programs.add(tokens[1])
            continue
        elif program == "test.sh":
            assert all(t.startswith("-") or t == "not slow" for t in tokens[1:]), tokens
            programs.add(program)
            continue
        else:
            args = tokens[1:]
        assert program in CONFIGS, f"README command {' '.join(tokens)!r}: no check for {program!r}"
        if program.startswith("lerobot"):
            assert program in scripts, f"{program} is not an installed console script"
        checked += check_flags(program, args)
        programs.add(program)
    # the README documents every console script of the package
    ours = {s for s in scripts if s.startswith("lerobot-tfd-")}
    assert ours <= programs, ours - programs
    assert checked > 100


def test_flag_checker_catches_typos_and_bad_values():
    with pytest.raises(AssertionError, match="has no field 'encoderr'"):
        check_flags("lerobot-train", ["--policy.type=tfd_bc", "--policy.encoderr=r3m-resnet18"])
    with pytest.raises(AssertionError, match="does not decode"):
        check_flags("lerobot-tfd-train", ["--steps=many"])
    with pytest.raises(AssertionError, match="has no field 'episode_len'"):
        check_flags("lerobot-eval", ["--env.type=tfd_metaworld", "--env.episode_len=3"])
    assert check_flags("lerobot-eval", ["--env.type=tfd_metaworld", "--env.episode_length=3"]) == 2


def test_readme_python_examples_run(tmp_path):
    blocks = _blocks("python")
    assert blocks
    for block in blocks:
        proc = subprocess.run(
            [sys.executable, "-c", block], cwd=tmp_path, capture_output=True, text=True, timeout=300
        )
        assert proc.returncode == 0, proc.stderr[-3000:]
    assert (tmp_path / "outputs" / "my_encoder" / "model.safetensors").is_file()
