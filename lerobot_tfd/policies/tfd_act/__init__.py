"""The `tfd_act` LeRobot policy: LeRobot's ACT with a TFDEncoder as its vision backbone."""

from lerobot_tfd.policies.tfd_act.configuration_tfd_act import TFDACTConfig
from lerobot_tfd.policies.tfd_act.modeling_tfd_act import TFDACTPolicy
from lerobot_tfd.policies.tfd_act.processor_tfd_act import make_tfd_act_pre_post_processors

__all__ = ["TFDACTConfig", "TFDACTPolicy", "make_tfd_act_pre_post_processors"]
