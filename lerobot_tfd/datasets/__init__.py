"""Demonstrations as LeRobotDatasets: the MetaWorld expert recorder (and, later, the Fanuc converter)."""
