"""Offline-RL homework kit: filtered BC, AWR and IQL on a PointMaze trajectory-stitching task."""

__version__ = "0.1.0"
