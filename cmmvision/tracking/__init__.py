"""Workspace tracking: fiducial markers, unknown obstacles, point clouds."""
