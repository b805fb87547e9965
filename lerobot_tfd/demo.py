"""`lerobot-tfd-demo`: the whole paper pipeline from nothing, with a report.

    lerobot-tfd-demo --output_dir=outputs/tfd_demo                  # ~10 min on a 2-core CPU
    lerobot-tfd-demo --output_dir=outputs/tfd_demo --resume=true     # continue after a failure or Ctrl-C
    lerobot-tfd-demo --output_dir=/data/tfd_full --budget=full --fho_root=/data/ego4d/v2   # paper scale

Each step runs the package's (or LeRobot's) real command line as a subprocess, logs to `logs/<step>.log` and
marks itself done in `steps/<step>.json`:

1. `synth`     -- `lerobot-tfd-synth`: simulated FHO clips (skipped when `--fho_root` gives real Ego4D FHO);
2. `finetune`  -- `lerobot-tfd-train --tasks=all`: fusion fine-tuning of `r3m-resnet18`, saving a TFDEncoder;
3. `record`    -- `lerobot-tfd-record`: MetaWorld expert demonstrations as a LeRobotDataset;
4. `bc_base`, `bc_tfd` -- `lerobot-train --policy.type=tfd_bc` on the base and on the fine-tuned encoder
   (same seed, same data);
5. `eval_base`, `eval_tfd` -- `lerobot-eval --env.type=tfd_metaworld` on held-out seeds;
6. `analysis`  -- `lerobot-tfd-analyze` on held-out simulated episodes;
7. `report`    -- `report.md`, a self-contained `report.html` and `report.json` (the headline numbers).

The base encoder is `r3m-resnet18` as the machine has it: random init (seeded) unless `--base_weights` names an
original R3M checkpoint, which the fine-tuning then starts from too.
"""

# No `from __future__ import annotations`: LeRobot's `parser.wrap` reads the config class off the annotation.

import dataclasses
import json
import logging
import os
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

logger = logging.getLogger("lerobot_tfd.demo")

# Per budget: what each step runs. `tiny` is for the tests; `default` fits ~15 min on a 2-core CPU; `full` is
# the paper's scale (a GPU, and real Ego4D FHO through --fho_root).
BUDGETS: dict[str, dict] = {
    "tiny": {
        "synth": {"tasks": ["drawer-open-v3"], "train_rollouts": 2, "val_rollouts": 1, "train_perturbed": 1,
                  "val_perturbed": 1, "image_size": 64, "window": 16, "wander_steps": [20, 30], "post_steps": 8},
        "finetune": {"image_size": 64, "num_frames": 4, "steps": 6, "batch_size": 2, "lr": 1e-4, "log_freq": 2},
        "record": {"n_episodes": 3, "image_size": 64},
        "bc": {"steps": 30, "batch_size": 16, "log_freq": 10},
        "eval": {"n_episodes": 2, "batch_size": 2, "episode_length": 20},
        "analysis": {"tasks": ["drawer-open-v3"], "episodes_per_task": 2, "max_frames": 40, "n_boot": 200},
        "disk_gb": 0.6,
    },
    "default": {
        "synth": {"tasks": ["drawer-open-v3", "button-press-topdown-v3", "door-open-v3", "window-open-v3"],
                  "train_rollouts": 4, "val_rollouts": 2, "train_perturbed": 1, "val_perturbed": 1,
                  "image_size": 112, "window": 32},
        "finetune": {"image_size": 112, "num_frames": 8, "steps": 250, "batch_size": 4, "lr": 1e-4, "log_freq": 25},
        "record": {"n_episodes": 10, "image_size": 112},
        "bc": {"steps": 1000, "batch_size": 32, "log_freq": 100},
        "eval": {"n_episodes": 10, "batch_size": 5, "episode_length": None},
        "analysis": {"tasks": ["drawer-open-v3", "button-press-topdown-v3", "door-open-v3", "window-open-v3"],
                     "episodes_per_task": 2, "max_frames": 200, "n_boot": 2000},
        "disk_gb": 1.5,
    },
    "full": {
        "synth": {"tasks": ["drawer-open-v3", "drawer-close-v3", "door-open-v3", "button-press-topdown-v3",
                            "faucet-open-v3", "window-open-v3", "lever-pull-v3", "handle-press-v3",
                            "coffee-button-v3"],
                  "train_rollouts": 50, "val_rollouts": 10, "train_perturbed": 10, "val_perturbed": 3,
                  "image_size": 224, "window": 48},
        "finetune": {"image_size": 224, "num_frames": 16, "steps": 20000, "batch_size": 8, "lr": 3e-5, "log_freq": 100,
                     "save_freq": 1000},
        "record": {"n_episodes": 25, "image_size": 224},
        "bc": {"steps": 20000, "batch_size": 32, "log_freq": 500},
        "eval": {"n_episodes": 50, "batch_size": 10, "episode_length": None},
        "analysis": {"tasks": ["drawer-open-v3", "button-press-topdown-v3", "door-open-v3", "window-open-v3"],
                     "episodes_per_task": 5, "max_frames": 1000, "n_boot": 2000},
        "disk_gb": 50.0,
    },
}  # fmt: skip

STEPS = ["synth", "finetune", "record", "bc_base", "bc_tfd", "eval_base", "eval_tfd", "analysis", "report"]
EVAL_SEED = 100_000  # held-out environment seeds (the demonstrations use seeds from 0)


class DemoError(RuntimeError):
    """A demo that cannot start or a step that failed; the message says what to do next."""


@dataclass
class DemoConfig:
    """`lerobot-tfd-demo` options.

    Args:
        output_dir: where every step writes (must be empty or a previous demo with the same settings).
        budget: `tiny` (tests), `default` (~15 min on a 2-core CPU) or `full` (paper scale, GPU).
        task: the MetaWorld task of the policy (demonstrations and evaluation); camera: its view.
        seed: one seed for every step (data, fine-tuning, BC training).
        fho_root: real Ego4D FHO (annotations + clips) to fine-tune on instead of simulated clips.
        base_weights: an original R3M ResNet-18 checkpoint for the base encoder (default: random init).
        resume: continue a demo in `output_dir`: finished steps are skipped when their outputs exist.
        device: `cpu`, `cuda` or null (auto) for the policy steps.
        steps: run only these steps (default: all, in order); their inputs must exist.
    """

    output_dir: str = "outputs/tfd_demo"
    budget: str = "default"
    task: str = "drawer-open-v3"
    camera: str = "left"
    seed: int = 0
    fho_root: str | None = None
    base_weights: str | None = None
    resume: bool = False
    device: str | None = None
    steps: list[str] | None = None

    def __post_init__(self) -> None:
        if self.budget not in BUDGETS:
            raise ValueError(f"`budget` must be one of {list(BUDGETS)}, got {self.budget!r}")
        bad = [s for s in self.steps or [] if s not in STEPS]
        if bad:
            raise ValueError(f"unknown `steps` {bad}; the steps are {STEPS}")
        from lerobot_tfd.envs.metaworld_sim import check_task
        from lerobot_tfd.envs.suites import metaworld_camera

        check_task(self.task)
        metaworld_camera(self.camera)

    def settings(self) -> dict:
        """What must match for `--resume` to continue a run."""
        d = dataclasses.asdict(self)
        for transient in ("resume", "device", "steps", "output_dir"):
            d.pop(transient)
        return d


# ---------------------------------------------------------------------------------------------- the steps
def _bin(name: str) -> str:
    here = Path(sys.executable).parent / name
    if here.exists():
        return str(here)
    found = shutil.which(name)
    if found is None:
        raise DemoError(f"the command `{name}` is not installed next to {sys.executable} nor on PATH")
    return found


@dataclass
class Step:
    name: str
    title: str
    argv: list[str]
    output: Path  # the step's output (a directory, or the file the step writes)
    done_when: Path  # exists once the step has finished
    resumable: bool = False  # the command resumes itself from its own checkpoints

    def command(self) -> str:
        """The command as a person types it (the program by name, as it is installed on PATH)."""
        return " ".join(_quote(a) for a in [Path(self.argv[0]).name, *self.argv[1:]])


def _quote(arg: str) -> str:
    import shlex

    return shlex.quote(arg)


def plan(cfg: DemoConfig) -> list[Step]:
    """The steps of `cfg`, each with the exact command it runs."""
    b = BUDGETS[cfg.budget]
    out = Path(cfg.output_dir).expanduser().resolve()
    s, f, r, bc, ev, an = b["synth"], b["finetune"], b["record"], b["bc"], b["eval"], b["analysis"]
    data = Path(cfg.fho_root).expanduser().resolve() if cfg.fho_root else out / "sim_fho"
    steps = []
    if not cfg.fho_root:
        steps.append(
            Step(
                "synth",
                "simulated FHO clips",
                [
                    _bin("lerobot-tfd-synth"),
                    f"--out={data}",
                    f"--tasks={json.dumps(s['tasks'])}",
                    *[f"--{k}={v}" for k, v in s.items() if k not in ("tasks", "wander_steps")],
                    *([f"--wander_steps={json.dumps(s['wander_steps'])}"] if "wander_steps" in s else []),
                    f"--seed={cfg.seed}",
                    "--preview=true",
                    "--overwrite=true",
                ],
                data,
                data / "meta.json",
            )
        )
    ft = out / "finetune"
    steps.append(
        Step(
            "finetune",
            "fusion fine-tuning of r3m-resnet18 (tasks: all)",
            [
                _bin("lerobot-tfd-train"),
                "--encoder=r3m-resnet18",
                *([f"--encoder_weights={cfg.base_weights}"] if cfg.base_weights else []),
                "--tasks=all",
                f"--data.root={data}",
                f"--data.image_size={f['image_size']}",
                f"--decoder.num_frames={f['num_frames']}",
                f"--steps={f['steps']}",
                f"--batch_size={f['batch_size']}",
                f"--lr={f['lr']}",
                f"--log_freq={f['log_freq']}",
                f"--save_freq={f.get('save_freq', f['steps'])}",
                f"--seed={cfg.seed}",
                f"--output_dir={ft}",
            ],
            ft,
            ft / "train_summary.json",
            resumable=True,
        )
    )
    demos = out / "demos"
    steps.append(
        Step(
            "record",
            f"MetaWorld expert demonstrations ({cfg.task})",
            [
                _bin("lerobot-tfd-record"),
                f"--task={cfg.task}",
                f"--n_episodes={r['n_episodes']}",
                f"--cameras={json.dumps([_raw_camera(cfg.camera)])}",
                f"--image_size={r['image_size']}",
                "--render=fast",
                "--steps_after_success=20",
                f"--seed={cfg.seed}",
                f"--root={demos}",
                f"--repo_id=local/tfd_demo_{cfg.task}",
                "--overwrite=true",
            ],
            demos,
            demos / "meta" / "info.json",
        )
    )
    encoders = {"base": "r3m-resnet18", "tfd": str(ft / "encoder")}
    for label, encoder in encoders.items():
        run_dir = out / f"bc_{label}"
        extra = [f"--policy.encoder_image_size={f['image_size']}"] if label == "base" else []
        if label == "base" and cfg.base_weights:
            extra.append(f"--policy.encoder_weights={cfg.base_weights}")
        steps.append(
            Step(
                f"bc_{label}",
                f"tfd_bc on the {'base' if label == 'base' else 'fine-tuned'} encoder (lerobot-train)",
                [
                    _bin("lerobot-train"),
                    "--policy.type=tfd_bc",
                    f"--policy.encoder={encoder}",
                    *extra,
                    *([f"--policy.device={cfg.device}"] if cfg.device else []),
                    "--policy.push_to_hub=false",
                    f"--dataset.repo_id=local/tfd_demo_{cfg.task}",
                    f"--dataset.root={demos}",
                    f"--steps={bc['steps']}",
                    f"--batch_size={bc['batch_size']}",
                    f"--log_freq={bc['log_freq']}",
                    f"--save_freq={bc['steps']}",
                    "--num_workers=0",
                    f"--seed={cfg.seed}",
                    f"--output_dir={run_dir}",
                ],
                run_dir,
                run_dir / "checkpoints" / "last" / "pretrained_model" / "model.safetensors",
            )
        )
    for label in encoders:
        eval_dir = out / f"eval_{label}"
        steps.append(
            Step(
                f"eval_{label}",
                f"{'base' if label == 'base' else 'fine-tuned'} policy in LeRobot's eval loop (lerobot-eval)",
                [
                    _bin("lerobot-eval"),
                    f"--policy.path={out / f'bc_{label}' / 'checkpoints' / 'last' / 'pretrained_model'}",
                    *([f"--policy.device={cfg.device}"] if cfg.device else []),
                    "--env.type=tfd_metaworld",
                    f"--env.task={cfg.task}",
                    f"--env.camera={cfg.camera}",
                    f"--env.image_size={r['image_size']}",
                    *([f"--env.episode_length={ev['episode_length']}"] if ev["episode_length"] else []),
                    f"--eval.n_episodes={ev['n_episodes']}",
                    f"--eval.batch_size={ev['batch_size']}",
                    f"--seed={EVAL_SEED + cfg.seed}",
                    f"--output_dir={eval_dir}",
                ],
                eval_dir,
                eval_dir / "eval_info.json",
            )
        )
    analysis = out / "analysis"
    steps.append(
        Step(
            "analysis",
            "Grad-CAM, t-SNE, CAM mass and separability on held-out simulated episodes",
            [
                _bin("lerobot-tfd-analyze"),
                f"--encoders={json.dumps(list(encoders.values()))}",
                f"--labels={json.dumps(list(encoders))}",
                f"--image_size={f['image_size']}",
                *(
                    [f"--encoder_weights={json.dumps({'base': cfg.base_weights})}"]
                    if cfg.base_weights
                    else []
                ),
                "--source=sim",
                f"--sim.tasks={json.dumps(an['tasks'])}",
                f"--sim.episodes_per_task={an['episodes_per_task']}",
                f"--sim.image_size={s['image_size'] if not cfg.fho_root else f['image_size']}",
                f"--sim.seed={cfg.seed}",
                f"--max_frames={an['max_frames']}",
                f"--n_boot={an['n_boot']}",
                f"--seed={cfg.seed}",
                *([f"--device={cfg.device}"] if cfg.device else []),
                f"--output_dir={analysis}",
                "--overwrite=true",
            ],
            analysis,
            analysis / "metrics.json",
        )
    )
    return steps


def _raw_camera(view: str) -> str:
    from lerobot_tfd.envs.suites import metaworld_camera

    return metaworld_camera(view)


# ---------------------------------------------------------------------------------------------- running
def _check_output_dir(cfg: DemoConfig, out: Path) -> None:
    marker = out / "demo.json"
    if marker.exists():
        previous = json.loads(marker.read_text())["settings"]
        if not cfg.resume:
            raise DemoError(
                f"{out} holds a demo run already; pass --resume=true to continue it, or choose another --output_dir"
            )
        if previous != cfg.settings():
            diff = {k: (previous.get(k), v) for k, v in cfg.settings().items() if previous.get(k) != v}
            raise DemoError(
                f"{out} holds a demo run with other settings ({', '.join(f'{k}: {a!r} there, {b!r} now' for k, (a, b) in diff.items())}); "
                "--resume continues a run only with the same settings"
            )
    elif out.exists() and any(out.iterdir()):
        raise DemoError(
            f"{out} is not empty and holds no demo run (no demo.json); choose an empty or new --output_dir"
        )


def _check_disk(cfg: DemoConfig, out: Path) -> None:
    need = BUDGETS[cfg.budget]["disk_gb"]
    probe = out
    while not probe.exists():
        probe = probe.parent
    free = shutil.disk_usage(probe).free / 1e9
    if free < need:
        raise DemoError(
            f"not enough disk for the `{cfg.budget}` budget: {free:.2f} GB free at {probe}, about {need} GB needed"
        )


def run_step(step: Step, log_path: Path, echo: bool = True) -> float:
    """Run one step's command, its output going to `log_path` (and the terminal); returns its seconds."""
    log_path.parent.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ)
    env.setdefault("MUJOCO_GL", "osmesa")
    env.setdefault("PYOPENGL_PLATFORM", "osmesa")
    env.setdefault("HF_HUB_OFFLINE", "1")  # nothing here needs the network
    env["PYTHONUNBUFFERED"] = "1"
    t0 = time.perf_counter()
    with open(log_path, "wb") as log:
        log.write(f"$ {step.command()}\n".encode())
        log.flush()
        proc = subprocess.Popen(step.argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env)
        assert proc.stdout is not None
        try:
            while chunk := proc.stdout.read1(65536):
                log.write(chunk)
                if echo:
                    sys.stdout.buffer.write(chunk)
                    sys.stdout.flush()
        except BaseException:
            proc.kill()
            proc.wait()
            raise
        code = proc.wait()
    seconds = time.perf_counter() - t0
    if code != 0:
        raise DemoError(
            f"step `{step.name}` ({step.title}) failed with exit code {code} after {seconds:.0f} s.\n"
            f"  its log: {log_path}\n  rerun the step alone: {step.command()}\n"
            f"  or continue the demo (finished steps are kept): lerobot-tfd-demo --output_dir={log_path.parents[1]} "
            "--resume=true (with the same other flags)"
        )
    if not step.done_when.exists():
        raise DemoError(
            f"step `{step.name}` exited cleanly but did not write {step.done_when}; its log: {log_path}"
        )
    return seconds


def run_demo(cfg: DemoConfig, echo: bool = True) -> dict:
    """Run (or continue) the demo; returns the report's headline numbers (`report.json`)."""
    from lerobot_tfd.report import write_report

    out = Path(cfg.output_dir).expanduser().resolve()
    _check_output_dir(cfg, out)
    _check_disk(cfg, out)
    out.mkdir(parents=True, exist_ok=True)
    marker = out / "demo.json"
    if not marker.exists():
        marker.write_text(json.dumps({"settings": cfg.settings(), "started": time.time()}, indent=2))
    steps = plan(cfg)
    wanted = set(cfg.steps or STEPS)
    done_dir = out / "steps"
    done_dir.mkdir(exist_ok=True)
    total = len(steps) + 1
    t_start = time.perf_counter()
    for k, step in enumerate(steps, start=1):
        record = done_dir / f"{step.name}.json"
        if step.name not in wanted:
            continue
        if record.exists() and step.done_when.exists():
            print(f"[{k}/{total}] {step.name}: done earlier, kept ({step.output})", flush=True)
            continue
        argv = list(step.argv)
        if step.output.exists() and step.output != Path(cfg.fho_root or "/nonexistent"):
            if step.resumable and (step.output / "checkpoints" / "last").exists():
                argv.append("--resume=true")  # continue from the step's own last checkpoint
            else:
                shutil.rmtree(step.output)  # the partial output of a step that never finished
        step = dataclasses.replace(step, argv=argv)
        print(f"\n[{k}/{total}] {step.name}: {step.title}\n    $ {step.command()}", flush=True)
        seconds = run_step(step, out / "logs" / f"{step.name}.log", echo)
        record.write_text(json.dumps({"command": step.command(), "seconds": round(seconds, 1)}, indent=2))
        print(f"[{k}/{total}] {step.name}: done in {seconds:.0f} s", flush=True)
    if "report" in wanted:
        print(f"\n[{total}/{total}] report", flush=True)
        headline = write_report(cfg, out, steps)
        (done_dir / "report.json").write_text(
            json.dumps({"seconds": round(time.perf_counter() - t_start, 1)})
        )
        print(f"report: {out / 'report.md'} and {out / 'report.html'}", flush=True)
        return headline
    return {}


def _parse_and_run() -> None:
    from lerobot.configs import parser

    @parser.wrap()
    def demo(cfg: DemoConfig) -> None:
        t0 = time.perf_counter()
        headline = run_demo(cfg)
        if headline:
            print(json.dumps(headline["success"], indent=2))
        print(f"lerobot-tfd-demo finished in {time.perf_counter() - t0:.0f} s")

    demo()


def main() -> None:
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(asctime)s %(name)s: %(message)s")
    try:
        _parse_and_run()
    except DemoError as exc:
        sys.exit(f"lerobot-tfd-demo: {exc}")


if __name__ == "__main__":
    main()
