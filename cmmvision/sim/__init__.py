"""Simulators that produce ground truth: sphere images, sessions, workspace frames."""
