"""Simulators and LeRobot env plugins: the shared MetaWorld set-up and renderer (`metaworld_sim`)."""
