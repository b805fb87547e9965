"""The LeRobot versions this package works with, and the few places where they differ.

Supported: LeRobot 0.6.1 (previous) and 0.7.1 (current), both tested (`.ci/run` runs the suite on 0.7.1 and
a compatibility job on 0.6.1). Importing the LeRobot-facing parts of the package (the `tfd_bc` policy, the
env plugins, the dataset writers) with any other version raises an `ImportError` naming the installed and
the supported versions, instead of an AttributeError deep inside.

What differs between the two, and is bridged here (shared/reference/lerobot_integration.md section 11):

* LeRobot's own MetaWorld code moved from `lerobot.envs.metaworld` to `lerobot.sim.integrations.metaworld`,
  and its env config class from `MetaworldEnv` to `MetaworldEnvConfig`;
* `lerobot-train` logs to Trackio (on by default, pushing to the Hub) instead of Weights & Biases: a run
  that must stay offline passes `--trackio.enable=false` on 0.7 (`--wandb.enable=false` on 0.6);
* a policy's model card is made by `PreTrainedPolicy.generate_model_card` on 0.6 and rendered from the config
  by `lerobot.common.train_utils.generate_model_card` on 0.7 (`lerobot_model_card`);
* policy configs gained a `dtype` field (the parameters' storage dtype) on 0.7 (`config_dtype`).
"""

from __future__ import annotations

import importlib
import importlib.metadata
import json
from importlib.resources import files
from types import ModuleType
from typing import Any

from packaging.specifiers import SpecifierSet
from packaging.version import Version

SUPPORTED_RANGE = ">=0.6.1,<0.8"
SUPPORTED = SpecifierSet(SUPPORTED_RANGE)
TESTED = ("0.6.1", "0.7.1")


def check_lerobot_version(installed: str) -> Version:
    """`installed` as a Version, or an ImportError saying which versions are supported and how to get one."""
    version = Version(installed)
    if version not in SUPPORTED:
        raise ImportError(
            f"lerobot_tfd needs LeRobot {SUPPORTED_RANGE} (tested with {' and '.join(TESTED)}), but LeRobot "
            f"{installed} is installed: pip install 'lerobot[dataset,training,metaworld]=={TESTED[-1]}'"
        )
    return version


def _installed() -> str:
    try:
        return importlib.metadata.version("lerobot")
    except importlib.metadata.PackageNotFoundError:
        raise ImportError(
            f"lerobot_tfd needs LeRobot {SUPPORTED_RANGE}, and LeRobot is not installed: "
            f"pip install 'lerobot[dataset,training,metaworld]=={TESTED[-1]}'"
        ) from None


LEROBOT_VERSION = check_lerobot_version(_installed())
LEROBOT_07 = LEROBOT_VERSION >= Version("0.7")


def metaworld_module() -> ModuleType:
    """LeRobot's MetaWorld integration (`TASK_DESCRIPTIONS`, `TASK_POLICY_MAPPING`, `MetaworldEnv`)."""
    name = "lerobot.sim.integrations.metaworld" if LEROBOT_07 else "lerobot.envs.metaworld"
    return importlib.import_module(name)


def metaworld_task_names() -> list[str]:
    """The MetaWorld v3 task names LeRobot knows (MT50), read from its `metaworld_config.json` -- without
    importing MetaWorld."""
    package = "lerobot.sim.integrations" if LEROBOT_07 else "lerobot.envs"
    return sorted(json.loads((files(package) / "metaworld_config.json").read_text())["TASK_DESCRIPTIONS"])


def metaworld_env_config_class() -> type:
    """LeRobot's own `metaworld` env config class (`MetaworldEnvConfig` on 0.7, `MetaworldEnv` on 0.6)."""
    from lerobot.envs import configs  # deferred: LeRobot's env stack (keeps `compat` light)

    return configs.MetaworldEnvConfig if LEROBOT_07 else configs.MetaworldEnv


def offline_train_flags() -> list[str]:
    """`lerobot-train` flags that keep a run off the network's experiment trackers on this LeRobot."""
    return ["--trackio.enable=false"] if LEROBOT_07 else ["--wandb.enable=false"]


def config_dtype(config: Any) -> Any:
    """The parameters' storage dtype a policy config asks for: LeRobot 0.7's `dtype` field (e.g.
    `torch.bfloat16`; None: PyTorch's default); always None on LeRobot 0.6, which has no such field."""
    return config.dtype if LEROBOT_07 else None


def diffusion_resize_shape(config: Any) -> tuple[int, int] | None:
    """The side LeRobot 0.7's Diffusion Policy resizes images to before its crop (`resize_shape`; None: no
    resize); always None on LeRobot 0.6, whose `DiffusionConfig` has no such field."""
    return config.resize_shape if LEROBOT_07 else None


def lerobot_model_card(policy: Any, *args: Any, **kwargs: Any) -> Any:
    """LeRobot's model card of `policy` (a `huggingface_hub.ModelCard`), for the arguments LeRobot 0.6 passes
    to `PreTrainedPolicy.generate_model_card` (`dataset_repo_id, model_type, license, tags, cfg,
    dataset_meta`): on 0.6 that method's card; on 0.7, which renders the pushed card from the config alone
    with its own template, `lerobot.common.train_utils.generate_model_card` of the policy's config."""
    # deferred: LeRobot's policy and training stack, only needed when a card is made (and the 0.7 module
    # does not exist on 0.6)
    if LEROBOT_07:
        from lerobot.common.train_utils import generate_model_card

        cfg = args[4] if len(args) > 4 else kwargs.get("cfg")
        dataset_meta = args[5] if len(args) > 5 else kwargs.get("dataset_meta")
        return generate_model_card(policy.config, cfg=cfg, dataset_meta=dataset_meta)
    from lerobot.policies.pretrained import PreTrainedPolicy

    return PreTrainedPolicy.generate_model_card(policy, *args, **kwargs)
