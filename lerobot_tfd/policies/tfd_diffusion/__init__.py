"""The `tfd_diffusion` LeRobot policy: LeRobot's Diffusion Policy with a TFDEncoder as its vision backbone."""

from lerobot_tfd.policies.tfd_diffusion.configuration_tfd_diffusion import TFDDiffusionConfig
from lerobot_tfd.policies.tfd_diffusion.modeling_tfd_diffusion import TFDDiffusionPolicy
from lerobot_tfd.policies.tfd_diffusion.processor_tfd_diffusion import make_tfd_diffusion_pre_post_processors

__all__ = ["TFDDiffusionConfig", "TFDDiffusionPolicy", "make_tfd_diffusion_pre_post_processors"]
