"""Watchdog and camera defaults shared by the live monitor and the guard.

One value for one thing: the monitor goes blind, and the guard's world stale,
after the same frame timeout; both read a recorded or simulated camera at the
same rate.  :class:`cmmvision.monitor.policy.Watchdogs` and the CLI options of
``monitor`` and ``guard`` take their defaults from here.
"""

from __future__ import annotations

#: No camera frame (monitor) or no tracked frame (guard) for this long, s: blind / stale.
FRAME_TIMEOUT_S: float = 0.5
#: No CMM position for this long makes the monitor blind, s.
POSITION_TIMEOUT_S: float = 0.25
#: Frame rate of an image folder, a video without a rate or the simulated camera, 1/s.
CAMERA_FPS: float = 10.0
