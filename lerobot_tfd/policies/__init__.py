"""LeRobot policies of lerobot_tfd (importing this registers them with LeRobot)."""

from lerobot_tfd.policies.tfd_act import TFDACTConfig, TFDACTPolicy, make_tfd_act_pre_post_processors
from lerobot_tfd.policies.tfd_bc import TFDBCConfig, TFDBCPolicy, make_tfd_bc_pre_post_processors
from lerobot_tfd.policies.tfd_diffusion import (
    TFDDiffusionConfig,
    TFDDiffusionPolicy,
    make_tfd_diffusion_pre_post_processors,
)

__all__ = [
    "TFDACTConfig",
    "TFDACTPolicy",
    "TFDBCConfig",
    "TFDBCPolicy",
    "TFDDiffusionConfig",
    "TFDDiffusionPolicy",
    "make_tfd_act_pre_post_processors",
    "make_tfd_bc_pre_post_processors",
    "make_tfd_diffusion_pre_post_processors",
]
