"""Seconds per evaluation episode: `tfd_metaworld` (fast rendering) vs LeRobot's own `metaworld` env, same task and
same policy, both through LeRobot's eval loop (`eval_policy_all`), in one run.

    .venv/bin/python benchmarks/eval_speed.py [--task drawer-open-v3] [--episodes 1]

The policy is a `tfd_bc` over r3m-resnet18 for one 224x224 camera (untrained: the speed does not depend on its
skill); LeRobot's env renders 480x480 with MuJoCo's full settings, which the policy resizes. Both episodes run
500 steps (LeRobot's env would stop early only on success). Target: >= 3x faster.
"""

from __future__ import annotations

import argparse
import time

import torch


def make_policy(size: int = 224):  # noqa: ANN201
    from lerobot.configs import FeatureType, PolicyFeature

    from lerobot_tfd.policies.tfd_bc import TFDBCConfig, TFDBCPolicy, make_tfd_bc_pre_post_processors

    cfg = TFDBCConfig(
        device="cpu",
        push_to_hub=False,
        input_features={
            "observation.image": PolicyFeature(FeatureType.VISUAL, (3, size, size)),
            "observation.state": PolicyFeature(FeatureType.STATE, (4,)),
        },
        output_features={"action": PolicyFeature(FeatureType.ACTION, (4,))},
    )
    policy = TFDBCPolicy(cfg).eval()
    pre, post = make_tfd_bc_pre_post_processors(cfg, None)
    return policy, pre, post


def episode_seconds(env_cfg, policy, pre, post, episodes: int) -> float:  # noqa: ANN001
    from lerobot.envs.factory import make_env, make_env_pre_post_processors
    from lerobot.scripts.lerobot_eval import eval_policy_all

    envs = make_env(env_cfg, n_envs=1, use_async_envs=False)
    env_pre, env_post = make_env_pre_post_processors(env_cfg, policy.config)
    t = time.perf_counter()
    with torch.no_grad():
        eval_policy_all(envs, policy, env_pre, env_post, pre, post, episodes, start_seed=1000)
    return (time.perf_counter() - t) / episodes


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--task", default="drawer-open-v3")
    parser.add_argument("--episodes", type=int, default=1)
    args = parser.parse_args()
    from lerobot.envs.configs import MetaworldEnv

    from lerobot_tfd.envs.configs import TFDMetaworldEnvConfig

    policy, pre, post = make_policy()
    # LeRobot's env first: its gymnasium renderer must be done before another OpenGL context exists.
    lerobot_s = episode_seconds(MetaworldEnv(task=args.task), policy, pre, post, args.episodes)
    ours_s = episode_seconds(
        TFDMetaworldEnvConfig(task=args.task, camera="left", image_size=224), policy, pre, post, args.episodes
    )
    ratio = lerobot_s / ours_s
    print(
        f"torch {torch.__version__}, {torch.get_num_threads()} threads; {args.task}, tfd_bc r3m-resnet18, "
        f"{args.episodes} episode(s) of 500 steps each"
    )
    print(f"LeRobot metaworld env (480px, full render): {lerobot_s:.1f} s/episode")
    print(f"tfd_metaworld (224px, fast render):        {ours_s:.1f} s/episode")
    print(f"speed-up {ratio:.1f}x (target >= 3x: {'met' if ratio >= 3 else 'MISSED'})")


if __name__ == "__main__":
    main()
