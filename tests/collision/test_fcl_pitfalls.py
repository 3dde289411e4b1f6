"""Regression tests for the python-fcl behaviours the engine relies on (FCL_NOTES.md).

Pitfall 1 (continuousCollide segfaults on meshes) is deliberately not exercised.
"""

from __future__ import annotations

import fcl
import numpy as np
import pytest
import trimesh

from cmmvision.collision.backends.fcl_backend import _nearest_points, collide
from cmmvision.collision.backends.fcl_backend import convex as convex_geometry
from cmmvision.collision.backends.fcl_backend import mesh as bvh_model
from cmmvision.collision.sweep import cylinder_prism


def _box_bvh(size: float = 20.0):
    m = trimesh.creation.box([size, size, size])
    return bvh_model(m.vertices, m.faces)


def _tf(t, rot=None):
    return fcl.Transform(np.eye(3) if rot is None else rot, np.asarray(t, dtype=np.float64))


def test_fcl_collision_result_accumulates_unless_fresh():  # pitfall 2
    a = fcl.CollisionObject(fcl.Sphere(1.0), _tf([0, 0, 0]))
    b = fcl.CollisionObject(fcl.Sphere(1.0), _tf([1.5, 0, 0]))
    far = fcl.CollisionObject(fcl.Sphere(1.0), _tf([10, 0, 0]))
    req = fcl.CollisionRequest()
    shared = fcl.CollisionResult()
    fcl.collide(a, b, req, shared)
    fcl.collide(a, far, req, shared)
    assert shared.is_collision  # stale: the second pair does not touch
    fresh = fcl.CollisionResult()
    fcl.collide(a, far, req, fresh)
    assert not fresh.is_collision
    assert not collide(a, far) and collide(a, b)


def test_fcl_distance_of_penetrating_mesh_pair_is_garbage():  # pitfall 3
    mesh = fcl.CollisionObject(_box_bvh(), _tf([0, 0, 0]))
    sphere = fcl.CollisionObject(fcl.Sphere(2.0), _tf([9.0, 0, 0]))  # crosses the x = 10 face
    d = fcl.distance(sphere, mesh, fcl.DistanceRequest(), fcl.DistanceResult())
    assert collide(sphere, mesh)
    assert not (d < -0.9 and d > -1.1)  # no meaningful penetration depth (-1) either
    assert abs(d) < 1e-6 or d < 0  # a denormal or a negative sentinel, never a distance


def test_fcl_nearest_points_normalised_to_world_frame():  # pitfall 4
    rot = trimesh.transformations.euler_matrix(0.2, 0.4, 0.6)[:3, :3]
    mesh = fcl.CollisionObject(_box_bvh(), _tf([100, 0, 0], rot))
    prim = fcl.CollisionObject(fcl.Box(20, 20, 20), _tf([100, 0, 0], rot))
    for geom in (fcl.Sphere(2.0), fcl.Cylinder(2.0, 10.0), fcl.Capsule(2.0, 10.0),
                 convex_geometry(*_prism())):
        probe = fcl.CollisionObject(geom, _tf([70, 3, 4]))
        for other in (mesh, prim):
            for o1, o2 in ((probe, other), (other, probe)):
                res = fcl.DistanceResult()
                d = fcl.distance(o1, o2, fcl.DistanceRequest(enable_nearest_points=True), res)
                p1, p2 = _nearest_points(o1, o2, res, d)
                assert np.linalg.norm(p1 - p2) == pytest.approx(d, abs=1e-6)
                # the point on the probe side lies left of the obstacle (x < 100 - 10 ...)
                on_probe = p1 if o1 is probe else p2
                assert np.linalg.norm(on_probe - [70, 3, 4]) < 6.0
    # the raw sphere-vs-mesh answer really is in local frames (what we normalise)
    probe = fcl.CollisionObject(fcl.Sphere(2.0), _tf([70, 3, 4]))
    res = fcl.DistanceResult()
    fcl.distance(probe, mesh, fcl.DistanceRequest(enable_nearest_points=True), res)
    raw_mesh_point = np.asarray(res.nearest_points[0])
    assert np.all(np.abs(raw_mesh_point) <= 10.0 + 1e-9)  # inside the box's own frame


def _prism():
    p = cylinder_prism(2.0, -5.0, 5.0, 24)
    return p.vertices, p.faces


def test_fcl_mesh_is_a_surface_not_a_solid():  # pitfall 5
    mesh = fcl.CollisionObject(_box_bvh(), _tf([0, 0, 0]))
    inside = fcl.CollisionObject(fcl.Sphere(1.0), _tf([0, 0, 0]))
    assert not collide(inside, mesh)
    d = fcl.distance(inside, mesh, fcl.DistanceRequest(), fcl.DistanceResult())
    assert d == pytest.approx(9.0, abs=1e-6)


def test_fcl_transform_from_4_vector_is_a_quaternion():  # pitfall 9
    homogeneous = fcl.Transform(np.array([10.0, 0.0, 0.0, 1.0]))
    # read as a quaternion (w, x, y, z), not a translation
    assert np.allclose(homogeneous.getTranslation(), 0.0)
    assert not np.allclose(homogeneous.getRotation(), np.eye(3))
    tf = fcl.Transform(np.eye(3), np.array([10.0, 0.0, 0.0]))
    assert np.allclose(tf.getTranslation(), [10, 0, 0])


def test_fcl_cylinder_and_capsule_are_centred():  # pitfall 10
    for geom in (fcl.Cylinder(1.0, 10.0), fcl.Capsule(1.0, 10.0)):
        obj = fcl.CollisionObject(geom, _tf([0, 0, 0]))
        below = fcl.CollisionObject(fcl.Sphere(0.5), _tf([0, 0, -4.0]))
        assert collide(obj, below)  # half the length lies below the origin
    cap = fcl.CollisionObject(fcl.Capsule(1.0, 10.0), _tf([0, 0, 0]))
    assert collide(cap, fcl.CollisionObject(fcl.Sphere(0.1), _tf([0, 0, 5.9])))  # caps
    cyl = fcl.CollisionObject(fcl.Cylinder(1.0, 10.0), _tf([0, 0, 0]))
    assert not collide(cyl, fcl.CollisionObject(fcl.Sphere(0.1), _tf([0, 0, 5.3])))


def test_fcl_convex_with_face_counts_is_exact():  # pitfall 11
    v, f = _prism()
    conv = fcl.CollisionObject(convex_geometry(v, f), _tf([0, 0, 0]))
    touching = fcl.CollisionObject(fcl.Sphere(0.5), _tf([2.4, 0, 0]))
    apart = fcl.CollisionObject(fcl.Sphere(0.5), _tf([2.6, 0, 0]))
    assert collide(conv, touching) and not collide(conv, apart)
    d = fcl.distance(conv, apart, fcl.DistanceRequest(), fcl.DistanceResult())
    sagitta = 2.0 / np.cos(np.pi / 24) - 2.0
    assert 0.1 - sagitta - 1e-6 <= d <= 0.1 + 1e-6


def test_fcl_manager_misses_moves_without_update():  # pitfall 12
    obj = fcl.CollisionObject(fcl.Sphere(1.0), _tf([100, 0, 0]))
    mgr = fcl.DynamicAABBTreeCollisionManager()
    mgr.registerObjects([obj])
    mgr.setup()
    probe = fcl.CollisionObject(fcl.Sphere(1.0), _tf([0, 0, 0]))
    obj.setTranslation(np.array([0.5, 0.0, 0.0]))
    stale = fcl.CollisionData(request=fcl.CollisionRequest())
    mgr.collide(probe, stale, fcl.defaultCollisionCallback)
    assert not stale.result.is_collision  # the cached AABB still sits at x = 100
    mgr.update()
    fresh = fcl.CollisionData(request=fcl.CollisionRequest())
    mgr.collide(probe, fresh, fcl.defaultCollisionCallback)
    assert fresh.result.is_collision


def test_engine_distance_counts_fcl_penetration_answers_as_touching():  # pitfall 3
    from cmmvision.collision.backends.fcl_backend import distance

    v, f = _prism()
    conv = fcl.CollisionObject(convex_geometry(v, f), _tf([0, 0, 0]))
    inside = fcl.CollisionObject(fcl.Sphere(0.5), _tf([0.2, 0, 0]))
    raw = fcl.distance(conv, inside, fcl.DistanceRequest(), fcl.DistanceResult())
    assert raw < 0  # fcl's sentinel for a penetrating convex pair
    d, _, _, _ = distance(conv, inside)
    assert d == 0.0
    mesh = fcl.CollisionObject(_box_bvh(), _tf([0, 0, 0]))
    crossing = fcl.CollisionObject(fcl.Sphere(2.0), _tf([9.0, 0, 0]))
    assert distance(crossing, mesh)[0] == pytest.approx(0.0, abs=1e-300)
