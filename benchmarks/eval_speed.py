"""The evaluation loop, step by step: where a `lerobot-eval` step goes (physics / render / policy / other),
and how `tfd_metaworld` compares with LeRobot's own `metaworld` env under the same policy.

    .venv/bin/python benchmarks/eval_speed.py [--task drawer-open-v3] [--quick]

Every measurement runs in its own process (with two MuJoCo renderers alive in one process, LeRobot's env steps
about twice as fast as it does alone, so a ratio measured in one process would be an artefact), through
LeRobot's own eval loop (`eval_policy_all`, as `lerobot-eval` runs it) on full 500-step episodes. The policy
is a `tfd_bc` over r3m-resnet18 for one 224x224 camera (untrained, its encoder randomly initialised on
purpose: speed depends on neither skill nor weights); LeRobot's env renders 480x480 with MuJoCo's full
settings, which the policy resizes to 224.

The breakdown is per env step of the vector env (one step of every env in it): physics = MetaWorld's
`step`, render = the camera frames, policy = `select_action` (the batched encoder call), other = the rest of
the loop (LeRobot's observation conversion and processors, the vector env, the package's env wrapper).

Rows: `before` is the loop as it was before the lean-loop work (encoder in the standard memory layout);
`after` is the default now (channels-last encoder at evaluation); `after + bf16` adds
`--policy.eval_autocast=bfloat16` (opt-in: bf16 precision). Targets: other <= 25 % of a step at batch 1;
one 500-step episode >= 6x faster than LeRobot's env with the same policy; episodes per minute at
`--eval.batch_size=10` against 1, sync and async envs.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import subprocess
import sys
import time
from collections import defaultdict

import torch

SIZE = 224


def make_policy(channels_last: bool, autocast: str | None):  # noqa: ANN201
    from lerobot.configs import FeatureType, PolicyFeature

    from lerobot_tfd.policies.tfd_bc import TFDBCConfig, TFDBCPolicy, make_tfd_bc_pre_post_processors

    cfg = TFDBCConfig(
        device="cpu",
        push_to_hub=False,
        encoder="r3m-resnet18",  # named: tfd_bc's default is the EfficientNet-Lite0
        encoder_weights="random",
        eval_channels_last=channels_last,
        eval_autocast=autocast,
        input_features={
            "observation.image": PolicyFeature(FeatureType.VISUAL, (3, SIZE, SIZE)),
            "observation.state": PolicyFeature(FeatureType.STATE, (4,)),
        },
        output_features={"action": PolicyFeature(FeatureType.ACTION, (4,))},
    )
    policy = TFDBCPolicy(cfg).eval()
    pre, post = make_tfd_bc_pre_post_processors(cfg, None)
    return policy, pre, post


class Timers:
    """Seconds spent inside wrapped methods, by category (the outermost call only: nesting is not counted
    twice)."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = defaultdict(float)
        self._active: set[str] = set()

    def wrap(self, owner: type, name: str, key: str) -> None:
        original = getattr(owner, name)

        @functools.wraps(original)
        def timed(*args, **kwargs):  # noqa: ANN002, ANN003, ANN202
            if key in self._active:
                return original(*args, **kwargs)
            self._active.add(key)
            t = time.perf_counter()
            try:
                return original(*args, **kwargs)
            finally:
                self.seconds[key] += time.perf_counter() - t
                self._active.discard(key)

        setattr(owner, name, timed)


def worker(args: argparse.Namespace) -> dict:
    """One measurement, in this process: `args.episodes` episodes of `args.env` at `args.batch` envs."""
    # torchvision (through the policy) before MuJoCo: with MUJOCO_GL=osmesa, torchvision 0.29 imported after
    # PyOpenGL's OSMesa segfaults (seen with torch 2.14.1 here)
    policy, pre, post = make_policy(args.channels_last, args.autocast)
    from gymnasium.envs.mujoco.mujoco_env import MujocoEnv
    from lerobot.envs.factory import make_env, make_env_pre_post_processors
    from lerobot.scripts.lerobot_eval import eval_policy_all
    from metaworld.sawyer_xyz_env import SawyerXYZEnv

    from lerobot_tfd.compat import metaworld_env_config_class
    from lerobot_tfd.envs.configs import TFDMetaworldEnvConfig
    from lerobot_tfd.envs.metaworld_sim import CameraRenderer
    from lerobot_tfd.policies.tfd_bc import TFDBCPolicy

    if args.env == "lerobot":
        env_cfg = metaworld_env_config_class()(task=args.task)
    else:
        env_cfg = TFDMetaworldEnvConfig(task=args.task, camera="left", image_size=SIZE)
    timers = Timers()
    if not args.async_envs:  # in-process envs: their parts can be timed
        timers.wrap(SawyerXYZEnv, "step", "physics")
        timers.wrap(MujocoEnv, "render", "render")  # LeRobot's env renders through gymnasium
        timers.wrap(CameraRenderer, "render", "render")  # the package's env through its own renderer
    timers.wrap(TFDBCPolicy, "select_action", "policy")
    envs = make_env(env_cfg, n_envs=args.batch, use_async_envs=args.async_envs)
    env_pre, env_post = make_env_pre_post_processors(env_cfg, policy.config)
    t = time.perf_counter()
    with torch.no_grad():
        eval_policy_all(envs, policy, env_pre, env_post, pre, post, args.episodes, start_seed=1000)
    total = time.perf_counter() - t
    vector_steps = 500 * -(-args.episodes // args.batch)
    parts = {k: 1000 * v / vector_steps for k, v in timers.seconds.items()}
    step_ms = 1000 * total / vector_steps
    if not args.async_envs:
        parts["other"] = step_ms - sum(parts.values())
    return {"seconds": total, "episodes": args.episodes, "step_ms": step_ms, "parts_ms": parts}


def measure(
    task: str,
    env: str,
    batch: int,
    episodes: int,
    channels_last: bool = True,
    autocast: str | None = None,
    async_envs: bool = False,
) -> dict:
    cmd = [sys.executable, __file__, "--_worker", "--task", task, "--env", env, "--batch", str(batch)]
    cmd += ["--episodes", str(episodes), "--channels_last", str(int(channels_last))]
    if autocast:
        cmd += ["--autocast", autocast]
    if async_envs:
        cmd.append("--async_envs")
    env_vars = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "osmesa"))
    done = subprocess.run(cmd, capture_output=True, text=True, env=env_vars)
    if done.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed:\n{done.stderr[-3000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def breakdown(name: str, r: dict) -> str:
    p = r["parts_ms"]
    other = p.get("other")
    share = f" ({100 * other / r['step_ms']:.0f} % other)" if other is not None else ""
    cells = " | ".join(f"{k} {p[k]:.1f}" for k in ("physics", "render", "policy", "other") if k in p)
    per_episode = r["seconds"] / r["episodes"]
    return f"  {name:<34} {per_episode:6.1f} s/episode  {r['step_ms']:6.1f} ms/step: {cells}{share}"


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--task", default="drawer-open-v3")
    parser.add_argument("--quick", action="store_true", help="skip the batch-10 rows")
    parser.add_argument("--_worker", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--env", default="ours", help=argparse.SUPPRESS)
    parser.add_argument("--batch", type=int, default=1, help=argparse.SUPPRESS)
    parser.add_argument("--episodes", type=int, default=1, help=argparse.SUPPRESS)
    parser.add_argument("--channels_last", type=int, default=1, help=argparse.SUPPRESS)
    parser.add_argument("--autocast", default=None, help=argparse.SUPPRESS)
    parser.add_argument("--async_envs", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args._worker:
        print(json.dumps(worker(args)))
        return

    print(
        f"torch {torch.__version__}, {torch.get_num_threads()} threads; {args.task}; tfd_bc r3m-resnet18 at "
        f"{SIZE} px; each row its own process, 500-step episodes"
    )
    rows = {
        "LeRobot metaworld (480 px, full)": measure(args.task, "lerobot", 1, 1),
        "tfd_metaworld before": measure(args.task, "ours", 1, 1, channels_last=False),
        "tfd_metaworld after": measure(args.task, "ours", 1, 1),
        "tfd_metaworld after + bf16": measure(args.task, "ours", 1, 1, autocast="bfloat16"),
        "LeRobot metaworld + bf16": measure(args.task, "lerobot", 1, 1, autocast="bfloat16"),
    }
    print("batch 1 (physics / render / policy / other, ms per env step):")
    for name, r in rows.items():
        print(breakdown(name, r))
    lr = rows["LeRobot metaworld (480 px, full)"]["seconds"]
    for name, base in (("after", lr), ("after + bf16", rows["LeRobot metaworld + bf16"]["seconds"])):
        ours = rows[f"tfd_metaworld {name}"]
        other = 100 * ours["parts_ms"]["other"] / ours["step_ms"]
        ratio = base / ours["seconds"]
        print(
            f"  {name}: {ratio:.1f}x faster than LeRobot's env with the same policy (target >= 6x: "
            f"{'met' if ratio >= 6 else 'MISSED'}); other {other:.0f} % of a step (target <= 25 %: "
            f"{'met' if other <= 25 else 'MISSED'})"
        )
        # what the env side can reach at all: the policy's own step time bounds the ratio, whatever the env
        # costs
        lr_row = rows["LeRobot metaworld (480 px, full)" if name == "after" else "LeRobot metaworld + bf16"]
        no_policy = (lr_row["step_ms"] - lr_row["parts_ms"]["policy"]) / (
            ours["step_ms"] - ours["parts_ms"]["policy"]
        )
        bound = lr_row["step_ms"] / ours["parts_ms"]["policy"]
        print(
            f"    the policy's share: {ours['parts_ms']['policy']:.1f} ms a step, so no env can be more than "
            f"{bound:.1f}x faster than LeRobot's with it; everything but the policy (physics + render + "
            f"other): {no_policy:.1f}x faster than LeRobot's"
        )
    before = rows["tfd_metaworld before"]["seconds"]
    after = rows["tfd_metaworld after"]["seconds"]
    print(f"  before -> after: {before / after:.2f}x; LeRobot's env / before: {lr / before:.1f}x")
    if args.quick:
        return
    one = 60 / rows["tfd_metaworld after"]["seconds"]
    print("episodes per minute (tfd_metaworld, default policy settings):")
    print(f"  --eval.batch_size=1:              {one:.2f}")
    for async_envs in (False, True):
        r = measure(args.task, "ours", 10, 10, async_envs=async_envs)
        per_min = 60 * r["episodes"] / r["seconds"]
        kind = "async" if async_envs else "sync"
        print(f"  --eval.batch_size=10 ({kind} envs):  {per_min:.2f}  ({per_min / one:.2f}x batch 1)")
        if not async_envs:
            print(breakdown("batch 10, sync", r))


if __name__ == "__main__":
    main()
