"""Simulators and LeRobot env plugins: the shared MetaWorld set-up and renderer (`metaworld_sim`), the
downstream suites (`suites`) and their LeRobot env types `tfd_metaworld`, `franka_kitchen`, `adroit`
(`configs`, registered on import)."""

from lerobot_tfd.envs import configs  # noqa: F401  (registers the env types with LeRobot)
