"""The live model of the cell: objects and their current poses in CMM coordinates.

A :class:`World` starts from a scene (:meth:`World.from_scene`) and is updated
at run time: tracking moves objects (:meth:`World.set_pose`), adds unknown
obstacles as a mesh or a convex hull of points (:meth:`World.add_obstacle`)
and removes them (:meth:`World.remove`).  Every change bumps
:attr:`World.version`, and each object carries its own ``revision``, so an
engine rebuilds only what changed.  The table (the solid below
``table_z_mm``) is implicit and named ``'table'``.

Each object may carry a safety margin (:meth:`World.set_margin`): ``k`` standard
deviations of the uncertainty of its pose, for objects a camera placed (tracked
markers, unknown obstacles; :mod:`cmmvision.collision.uncertainty` computes it).
An object whose pose comes from the scene file alone has none.  The engine
ignores margins (it measures the solids as they are); the policy
(:mod:`cmmvision.monitor.margins`) subtracts an object's margin from its
distances, which is the distance to the solid grown by the margin.

A World is not thread-safe; one writer (the tracking loop) and readers that
copy what they need is the intended use.
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Iterator
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import trimesh

from cmmvision.collision.machine import MachineModel
from cmmvision.collision.probe import ProbeSpec
from cmmvision.collision.scene import TABLE, Marker, Safety, Scene, primitive_mesh
from cmmvision.frames import RigidTransform, as_points

KINDS = ("mesh", "box", "cylinder", "sphere", "convex")


def mesh_key(mesh: trimesh.Trimesh) -> str:
    """A content hash of a mesh's vertices and faces (keys the engine's BVH cache)."""
    h = hashlib.blake2b(digest_size=16)
    h.update(np.ascontiguousarray(mesh.vertices, dtype=np.float64).tobytes())
    h.update(np.ascontiguousarray(mesh.faces, dtype=np.int64).tobytes())
    return h.hexdigest()


@dataclass(frozen=True)
class WorldObject:
    """One solid in the world.

    Parameters
    ----------
    name : str
    kind : str
        ``'mesh'`` (BVH of a watertight mesh), ``'convex'`` (a convex hull),
        ``'box'``, ``'cylinder'``, ``'sphere'`` (exact primitives, sizes in ``params``).
    mesh : trimesh.Trimesh
        The solid in its object frame.
    pose : RigidTransform
        ``object2cmm``, the current pose.
    params : tuple of float
        Primitive sizes (see :class:`~cmmvision.collision.scene.SceneObject`).
    origin : str
        ``'scene'`` or ``'obstacle'`` (added at run time).
    marker : Marker or None
    key : str
        Geometry content hash (same key, same BVH).
    revision : int
        Bumped whenever this object's pose or geometry changes.
    """

    name: str
    kind: str
    mesh: trimesh.Trimesh = field(repr=False)
    pose: RigidTransform
    params: tuple[float, ...] = ()
    origin: str = "scene"
    marker: Marker | None = None
    key: str = ""
    revision: int = 0

    def bounds_mm(self) -> np.ndarray:
        """World-frame axis-aligned bounds ``[[min], [max]]`` (conservative), shape (2, 3)."""
        lo, hi = self.mesh.bounds
        corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                            for z in (lo[2], hi[2])])
        w = self.pose.apply(corners)
        return np.vstack([w.min(axis=0), w.max(axis=0)])


class World:
    """Objects and their current poses in CMM coordinates, with a version counter.

    Parameters
    ----------
    objects : iterable of WorldObject
    probe : ProbeSpec
        The probe currently mounted (the engine may override it).
    safety : Safety
    machine : MachineModel or None
    table_z_mm : float
        The table is the solid below this plane.
    """

    def __init__(self, objects: Any = (), *, probe: ProbeSpec | None = None,
                 safety: Safety | None = None, machine: MachineModel | None = None,
                 table_z_mm: float = 0.0) -> None:
        self._objects: dict[str, WorldObject] = {}
        self._version = 0
        self._revision = 0
        self.probe = probe or ProbeSpec()
        self.safety = safety or Safety()
        self.machine = machine
        self.table_z_mm = float(table_z_mm)
        #: A scene's ``[machine] travel_mm`` (tip limits), ``home_mm`` and
        #: ``head_index_deg``, and its ``[[tool]]`` tables (see :class:`Scene`).
        self.travel_mm: np.ndarray | None = None
        self.home_mm: np.ndarray | None = None
        self.head_index_deg = 7.5
        self.tools: tuple[tuple[str, ProbeSpec], ...] = ()
        self._margins: dict[str, float] = {}
        self._margin_version = 0
        for obj in objects:
            self._put(obj)

    @classmethod
    def from_scene(cls, scene: Scene) -> World:
        """A world holding the scene's objects at their nominal poses."""
        objs = [WorldObject(o.name, o.kind, o.mesh, o.pose, o.params, "scene", o.marker,
                            _key(o.kind, o.mesh, o.params)) for o in scene.objects]
        world = cls(objs, probe=scene.probe, safety=scene.safety, machine=scene.machine,
                    table_z_mm=scene.table_z_mm)
        # the scene's own machine limits and named tools, for the motion model
        world.travel_mm = scene.travel_mm
        world.home_mm = scene.home_mm
        world.head_index_deg = scene.head_index_deg
        world.tools = scene.tools
        return world

    # ------------------------------------------------------------------ access
    @property
    def version(self) -> int:
        """Incremented by every change (pose, add, remove)."""
        return self._version

    @property
    def objects(self) -> tuple[WorldObject, ...]:
        return tuple(self._objects.values())

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(self._objects)

    @property
    def margins(self) -> dict[str, float]:
        """Safety margins by object name, mm (only objects with a margin > 0)."""
        return dict(self._margins)

    @property
    def margin_version(self) -> int:
        """Incremented whenever a margin changes."""
        return self._margin_version

    def margin_mm(self, name: str) -> float:
        """The safety margin of an object (0 when it has none), mm."""
        return self._margins.get(name, 0.0)

    def set_margin(self, name: str, margin_mm: float) -> bool:
        """Give an object a safety margin (0 removes it); True when it changed.

        Parameters
        ----------
        name : str
            An object of the world.
        margin_mm : float
            ``k`` sigma of the object's pose uncertainty, mm (finite, >= 0).

        Raises
        ------
        KeyError
            If there is no such object.
        ValueError
            If ``margin_mm`` is negative, NaN or infinite.
        """
        self.get(name)
        m = float(margin_mm)
        if not (m >= 0.0 and math.isfinite(m)):
            raise ValueError(f"margin_mm must be a finite number >= 0, got {margin_mm!r}")
        old = self._margins.get(name, 0.0)
        if m == old:
            return False
        if m > 0.0:
            self._margins[name] = m
        else:
            self._margins.pop(name, None)
        self._margin_version += 1
        return True

    def __contains__(self, name: object) -> bool:
        return name in self._objects

    def __iter__(self) -> Iterator[WorldObject]:
        return iter(tuple(self._objects.values()))

    def __len__(self) -> int:
        return len(self._objects)

    def get(self, name: str) -> WorldObject:
        """The object called ``name``.

        Raises
        ------
        KeyError
        """
        try:
            return self._objects[name]
        except KeyError:
            raise KeyError(f"no object named {name!r} in the world") from None

    # ----------------------------------------------------------------- updates
    def _put(self, obj: WorldObject) -> WorldObject:
        if obj.kind not in KINDS:
            raise ValueError(f"unknown object kind {obj.kind!r}")
        if obj.name == TABLE:
            raise ValueError("the name 'table' is reserved for the table")
        self._revision += 1
        obj = replace(obj, revision=self._revision, key=obj.key or _key(obj.kind, obj.mesh,
                                                                         obj.params))
        self._objects[obj.name] = obj
        self._version += 1
        return obj

    def set_pose(self, name: str, pose: RigidTransform) -> None:
        """Move an object to a new ``object2cmm`` pose.

        Raises
        ------
        KeyError
            If there is no such object.
        TypeError
            If ``pose`` is not a RigidTransform.
        """
        if not isinstance(pose, RigidTransform):
            raise TypeError(f"pose must be a RigidTransform, got {type(pose).__name__}")
        self._put(replace(self.get(name), pose=pose))

    def add_object(self, obj: WorldObject) -> WorldObject:
        """Add (or replace) an object; returns it with its revision set."""
        return self._put(obj)

    def add_obstacle(self, name: str, *, mesh: trimesh.Trimesh | None = None,
                     points: Any = None, pose: RigidTransform | None = None) -> WorldObject:
        """Add an unknown obstacle as a watertight mesh or as the convex hull of points.

        Parameters
        ----------
        name : str
            Unique name (an existing obstacle of that name is replaced).
        mesh : trimesh.Trimesh, optional
            A closed mesh in the obstacle's frame.
        points : array_like, shape (N, 3), mm, optional
            Points whose convex hull is the obstacle (N >= 4, not coplanar).
        pose : RigidTransform, optional
            ``object2cmm``; identity by default (points already in CMM coordinates).

        Raises
        ------
        ValueError
            Neither or both of mesh and points; a degenerate hull; an open mesh.
        """
        if (mesh is None) == (points is None):
            raise ValueError("give exactly one of mesh= or points=")
        pose = pose or RigidTransform.identity()
        if points is not None:
            pts = as_points(points, "points")
            if len(pts) < 4:
                raise ValueError(f"a convex hull needs at least 4 points, got {len(pts)}")
            spread = np.linalg.svd(pts - pts.mean(axis=0), compute_uv=False)
            if spread[2] <= 1e-9 * max(float(spread[0]), 1e-12):
                raise ValueError("the points are coplanar: the hull has no volume")
            try:
                hull = trimesh.convex.convex_hull(pts)
            except Exception as exc:  # qhull errors on degenerate input
                raise ValueError(f"degenerate point set for a convex hull ({exc})") from None
            if hull.volume <= 0 or len(hull.faces) < 4:
                raise ValueError("the points are coplanar: the hull has no volume")
            obj = WorldObject(name, "convex", hull, pose, origin="obstacle")
        else:
            assert mesh is not None
            if not mesh.is_watertight:
                raise ValueError(f"obstacle {name!r}: the mesh is not watertight")
            obj = WorldObject(name, "mesh", mesh, pose, origin="obstacle")
        return self._put(obj)

    def add_box(self, name: str, size_mm: Any, pose: RigidTransform | None = None,
                origin: str = "obstacle") -> WorldObject:
        """Add a box primitive (``size_mm`` (3,), centred at its pose)."""
        size = tuple(float(v) for v in np.asarray(size_mm, dtype=np.float64).reshape(3))
        if min(size) <= 0:
            raise ValueError(f"box sizes must be positive, got {size}")
        return self._put(WorldObject(name, "box", primitive_mesh("box", size),
                                     pose or RigidTransform.identity(), size, origin))

    def remove(self, name: str) -> None:
        """Remove an object (KeyError if absent)."""
        self.get(name)
        del self._objects[name]
        if self._margins.pop(name, None) is not None:
            self._margin_version += 1
        self._version += 1


def _key(kind: str, mesh: trimesh.Trimesh, params: tuple[float, ...]) -> str:
    if kind in ("box", "cylinder", "sphere"):
        return f"{kind}:{','.join(repr(p) for p in params)}"
    return f"{kind}:{mesh_key(mesh)}"
