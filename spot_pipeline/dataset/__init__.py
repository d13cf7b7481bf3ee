"""Trajectory datasets on disk: the native Parquet layout and the LeRobot v3.0 layout."""
