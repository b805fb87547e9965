"""LeRobot's plugin entry for lerobot_tfd.

LeRobot (`lerobot.utils.import_utils.register_third_party_plugins`, run by `lerobot-train`, `lerobot-eval`,
...) imports every installed distribution whose name starts with `lerobot_policy_`, by that name. This
distribution is `lerobot_policy_tfd`, so this module is what LeRobot imports; it registers the `tfd_bc`
policy (and the package's env plugins) by importing them. The code lives in `lerobot_tfd`.
"""

import lerobot_tfd.compat  # noqa: F401  (refuses an unsupported LeRobot version first, naming it)
import lerobot_tfd.envs  # noqa: F401  (registers env types and their Gymnasium ids)
import lerobot_tfd.policies  # noqa: F401  (registers policy type `tfd_bc`)
from lerobot_tfd import __version__

__all__ = ["__version__"]
