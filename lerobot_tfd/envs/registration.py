"""The Gymnasium ids of the three suites: `lerobot_policy_tfd/<task>` for every task.

LeRobot builds an env of a config from `gym.make(f"{config.package_name}/{config.task}", **config.gym_kwargs)`
(0.6's `EnvConfig.create_envs`, 0.7's `gym` simulator integration) and, when the id is not registered in the
process -- a fresh worker of an async vector env -- imports the module named before the slash. That module is
the package's LeRobot plugin, `lerobot_policy_tfd`, whose import runs `register_envs()`.
"""

from __future__ import annotations

import gymnasium as gym

GYM_NAMESPACE = "lerobot_policy_tfd"
_SUITE_ENVS = {
    "metaworld": "lerobot_tfd.envs.suites:TFDMetaworldEnv",
    "kitchen": "lerobot_tfd.envs.suites:FrankaKitchenEnv",
    "adroit": "lerobot_tfd.envs.suites:AdroitEnv",
}


def gym_id(task: str) -> str:
    return f"{GYM_NAMESPACE}/{task}"


def suite_tasks() -> dict[str, list[str]]:
    """Every task of every suite, by suite (MetaWorld: all MT50 tasks LeRobot knows)."""
    from lerobot_tfd.envs import metaworld_sim, suites

    return {
        "metaworld": metaworld_sim.metaworld_tasks(),
        "kitchen": list(suites.KITCHEN_TASKS),
        "adroit": list(suites.ADROIT_TASKS),
    }


def register_envs() -> None:
    """Register `lerobot_policy_tfd/<task>` for every task (once per process); a task name two suites share is
    an error rather than one suite's env standing in for the other's."""
    seen: dict[str, str] = {}
    for suite, tasks in suite_tasks().items():
        for task in tasks:
            if task in seen:
                raise RuntimeError(
                    f"task name {task!r} belongs to both the {seen[task]} and the {suite} suites"
                )
            seen[task] = suite
            if gym_id(task) not in gym.registry:
                gym.register(gym_id(task), entry_point=_SUITE_ENVS[suite], kwargs={"task": task})
