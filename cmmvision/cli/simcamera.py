"""The simulated camera of ``cmmvision monitor --camera sim``.

Wired here, in the CLI, not in :mod:`cmmvision.monitor.sources`: the monitor
takes frames from any source and does not import the simulator
(:mod:`cmmvision.sim.workspace`).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable
from typing import TYPE_CHECKING, Any

import numpy as np

from cmmvision.monitor.defaults import CAMERA_FPS
from cmmvision.monitor.sources import FrameItem

if TYPE_CHECKING:
    from cmmvision.camera import Camera
    from cmmvision.collision.scene import Scene
    from cmmvision.frames import RigidTransform

__all__ = ["SimulatedCamera", "default_knock"]


def default_knock(angle_deg: float = 0.5) -> RigidTransform:
    """A knock of ``angle_deg`` about the camera's x axis (its image shifts along v)."""
    from cmmvision.frames import RigidTransform, rotvec_to_matrix

    return RigidTransform(rotvec_to_matrix(np.array([np.radians(angle_deg), 0.0, 0.0])),
                          np.zeros(3))


class SimulatedCamera:
    """Frames of the scene rendered with the machine at the current position.

    Parameters
    ----------
    scene : Scene
    camera : Camera
    cmm2camera : RigidTransform
    position : callable returning the tip position (3,) mm or None
        Usually ``lambda: monitor.last_position.tip_mm``.
    fps : float
        Frame rate of the timestamps ``i / fps`` (replay) or of a live driver.
    truth : dict of str to RigidTransform, optional
        True object poses (default: nominal).
    extra : sequence of Body, optional
        More solids (e.g. an unknown box on the table).
    cache_mm : float
        Positions are rounded to this for the frame cache.
    live : bool
        Stamp frames with the driver's clock instead of ``i / fps``.
    knock_at_s : float, optional
        From this frame time on (s; live: since the first frame) the camera is
        knocked: it renders from ``knock @ cmm2camera`` (a test of the monitor's
        self-check; the calibration still says ``cmm2camera``).
    knock : RigidTransform, optional
        The knock, in the camera frame (default :func:`default_knock`: 0.5 deg
        about the camera's x axis).
    """

    def __init__(self, scene: Scene, camera: Camera, cmm2camera: RigidTransform,
                 position: Callable[[], Any], *, fps: float = CAMERA_FPS,
                 truth: dict[str, Any] | None = None, extra: Iterable[Any] = (),
                 cache_mm: float = 1.0, live: bool = False, noise_sigma: float = 1.0,
                 knock_at_s: float | None = None, knock: RigidTransform | None = None) -> None:
        from cmmvision.sim.workspace import WorkspaceRenderer

        self.scene = scene
        self.renderer = WorkspaceRenderer(camera, cmm2camera)
        self.knock_at_s = None if knock_at_s is None else float(knock_at_s)
        self.knock = knock if knock is not None else default_knock()
        self.knocked_renderer = None if knock_at_s is None else WorkspaceRenderer(
            camera, self.knock @ cmm2camera)
        self._t_first: float | None = None
        self.position = position
        self.fps = float(fps)
        self.truth = dict(truth or {})
        self.extra = list(extra)
        self.cache_mm = float(cache_mm)
        self.live = bool(live)
        self.noise_sigma = float(noise_sigma)
        self._cache: dict[Any, np.ndarray] = {}
        self._i = 0
        self.renders = 0

    def empty_table(self) -> np.ndarray:
        """A reference image of the empty table (for the unknown-object search)."""
        return self.renderer.render([], [], rng=np.random.default_rng(99)).image

    def render_at(self, tip_mm: Any, knocked: bool = False) -> np.ndarray:
        """The frame with the tip at ``tip_mm`` (None: no machine drawn), cached;
        ``knocked``: from the knocked camera (needs ``knock_at_s``)."""
        from cmmvision.sim.workspace import Body, scene_bodies
        from cmmvision.tracking.tracker import machine_meshes

        renderer = self.renderer
        if knocked and self.knocked_renderer is not None:
            renderer = self.knocked_renderer
        key = (knocked, None if tip_mm is None else tuple(
            np.round(np.asarray(tip_mm, dtype=np.float64) / self.cache_mm).astype(int)))
        hit = self._cache.get(key)
        if hit is not None:
            return hit
        bodies, markers = scene_bodies(self.scene, self.truth)
        if tip_mm is not None:
            from cmmvision.collision.probe import head_rotation
            from cmmvision.frames import RigidTransform
            from cmmvision.monitor.loop import probe_meshes

            tip = np.asarray(tip_mm, dtype=np.float64)
            probe = self.scene.probe
            pose = RigidTransform(head_rotation(probe.head_angles_deg), tip)
            for name, mesh in probe_meshes(probe):
                bodies.append(Body(f"probe-{name}", mesh, pose, albedo=0.2))
            if self.scene.machine is not None:
                for k, m in enumerate(machine_meshes(self.scene.machine, probe.pivot_mm(tip))):
                    bodies.append(Body(f"machine-{k}", m, albedo=0.55))
        bodies.extend(self.extra)
        img = renderer.render(bodies, markers, noise_sigma=self.noise_sigma,
                                   rng=np.random.default_rng(len(self._cache))).image
        self.renders += 1
        if len(self._cache) > 256:
            self._cache.clear()
        self._cache[key] = img
        return img

    def knocked_at(self, t_s: float | None) -> bool:
        """Whether a frame of time ``t_s`` (None: now, live) shows the knocked camera."""
        if self.knock_at_s is None:
            return False
        if t_s is None:
            now = time.monotonic()
            if self._t_first is None:
                self._t_first = now
            t_s = now - self._t_first
        return t_s >= self.knock_at_s

    def read(self) -> FrameItem | None:
        t = None if self.live else self._i / self.fps
        self._i += 1
        knocked = self.knocked_at(t)
        return (t, lambda: self.render_at(self.position(), knocked))

    def close(self) -> None:
        self._cache.clear()
