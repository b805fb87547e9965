"""The `tfd_bc` LeRobot policy: behaviour cloning over a frozen TFDEncoder (R3M's downstream protocol)."""

from lerobot_tfd.policies.tfd_bc.configuration_tfd_bc import TFDBCConfig
from lerobot_tfd.policies.tfd_bc.modeling_tfd_bc import TFDBCPolicy
from lerobot_tfd.policies.tfd_bc.processor_tfd_bc import make_tfd_bc_pre_post_processors

__all__ = ["TFDBCConfig", "TFDBCPolicy", "make_tfd_bc_pre_post_processors"]
