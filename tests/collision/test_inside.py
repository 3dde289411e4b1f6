"""Inside-the-solid decisions: pseudo-normal signs from fcl distances, the box rule,
and the reusable query shapes they run on."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import fcl
import numpy as np
import open3d as o3d
import pytest
import trimesh

from cmmvision.collision import shapes as shapes_mod
from cmmvision.collision import solids
from cmmvision.collision.backends import fcl_backend
from cmmvision.collision.backends.fcl_backend import Shapes as _Shapes
from cmmvision.collision.backends.fcl_backend import distance as _distance_tri
from cmmvision.collision.backends.fcl_backend import mesh as bvh_model
from cmmvision.collision.engine import Engine
from cmmvision.collision.probe import ProbeSpec
from cmmvision.collision.scene import Safety, load_mesh
from cmmvision.collision.shapes import quat_z as _quat_z
from cmmvision.collision.solids import _MeshSide
from cmmvision.collision.world import World, WorldObject
from cmmvision.frames import RigidTransform
from cmmvision.monitor.policy import status_of

ROOT = Path(__file__).resolve().parents[2]


def _occupancy(mesh: trimesh.Trimesh, pts: np.ndarray) -> np.ndarray:
    tensor: Any = o3d.core.Tensor  # (open3d's stubs do not know numpy arrays)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(tensor(mesh.vertices.astype(np.float32)),
                        tensor(mesh.faces.astype(np.uint32)))
    q = tensor(pts.astype(np.float32))
    return scene.compute_occupancy(q, nsamples=7).numpy() > 0.5


def _test_points(mesh: trimesh.Trimesh, rng: np.random.Generator) -> np.ndarray:
    """Random points in the box, and points just off vertices and edge midpoints."""
    lo, hi = mesh.bounds
    box = rng.uniform(lo - 2.0, hi + 2.0, size=(1500, 3))
    v = mesh.vertices[rng.integers(0, len(mesh.vertices), 800)]
    e = mesh.edges_unique[rng.integers(0, len(mesh.edges_unique), 800)]
    mid = mesh.vertices[e].mean(axis=1)
    scale = rng.choice([0.02, 0.2, 1.0], size=(1600, 1))
    near = np.vstack([v, mid]) + rng.normal(size=(1600, 3)) * scale
    return np.vstack([box, near])


@pytest.mark.parametrize("name", ["bracket", "thin-plate", "sphere"])
def test_pseudo_normal_sign_agrees_with_open3d_occupancy(name):
    if name == "sphere":
        mesh = trimesh.creation.icosphere(subdivisions=3, radius=30.0)
    else:
        mesh = load_mesh(ROOT / "models" / "parts" / f"{name}.stl")
    rng = np.random.default_rng(7)
    pts = _test_points(mesh, rng)
    bvh = fcl.CollisionObject(bvh_model(mesh.vertices, mesh.faces), fcl.Transform())
    side = _MeshSide(mesh)
    probe = fcl.CollisionObject(fcl.Sphere(1e-9))
    decided: list[bool | None] = []
    dists: list[float] = []
    for p in pts:
        probe.setTranslation(p)
        d, a, b, tri = _distance_tri(probe, bvh)  # a on the (point) sphere, b on the mesh
        decided.append(side.outside(p, b, tri))
        dists.append(d)
    truth = ~_occupancy(mesh, pts)
    ok = np.array([x is not None for x in decided])
    # float32 ray casting is unreliable within ~1e-3 mm of the surface: compare beyond
    far = np.array(dists) > 1e-3
    got = np.array([bool(x) for x in decided])
    assert ok[far].mean() > 0.99  # undecided (tangent) points are rare
    assert np.array_equal(got[ok & far], truth[ok & far])
    # the near-feature points did exercise edges and vertices
    assert far[1500:].sum() > 1000


def test_fcl_distance_names_the_mesh_triangle_in_b1():
    """The fact :func:`_distance_tri` relies on, for shapes in both argument orders."""
    mesh = trimesh.creation.icosphere(subdivisions=2, radius=10.0)
    rot = trimesh.transformations.rotation_matrix(0.3, [1, 2, 3])[:3, :3]
    t = np.array([1.0, 2.0, 3.0])
    mo = fcl.CollisionObject(bvh_model(mesh.vertices, mesh.faces), fcl.Transform(rot, t))
    for geom in (fcl.Sphere(1.0), fcl.Capsule(1.0, 3.0), fcl.Cylinder(1.0, 3.0)):
        shape = fcl.CollisionObject(geom, fcl.Transform(np.eye(3), np.array([16.0, 2.5, 3.5])))
        for o1, o2 in ((shape, mo), (mo, shape)):
            res = fcl.DistanceResult()
            fcl.distance(o1, o2, fcl.DistanceRequest(enable_nearest_points=True), res)
            assert res.b2 == -1
            _, pa, pb, tri = _distance_tri(o1, o2)
            q = (pb if o1 is shape else pa) - t
            q = rot.T @ q
            a, b, c = mesh.vertices[mesh.faces[tri]]
            n = np.cross(b - a, c - a)
            assert abs((q - a) @ n / np.linalg.norm(n)) < 1e-9  # q lies in that triangle's plane
            _, dist, _ = trimesh.proximity.closest_point(trimesh.Trimesh([a, b, c], [[0, 1, 2]]),
                                                         q[None])
            assert dist[0] < 1e-9


def test_quaternion_turns_z_onto_the_axis():
    rng = np.random.default_rng(3)
    o = fcl.CollisionObject(fcl.Capsule(1.0, 1.0))
    specials = [[0, 0, -1.0], [0, 0, 1.0], [1e-9, 0, -1.0], [0, -3e-8, -1.0]]
    for u in list(rng.normal(size=(50, 3))) + [np.array(x) for x in specials]:
        u = u / np.linalg.norm(u)
        q = _quat_z(*u)
        assert np.isclose(np.linalg.norm(q), 1.0)
        o.setQuatRotation(q)
        r = o.getRotation()
        np.testing.assert_allclose(r.T @ r, np.eye(3), atol=1e-12)
        np.testing.assert_allclose(r[:, 2], u, atol=1e-12)


def test_reused_shapes_answer_like_fresh_ones():
    """Re-sized, re-posed slot objects give the same collide / distance as new ones."""
    mesh = trimesh.creation.box([20.0, 20.0, 20.0])
    mo = fcl.CollisionObject(bvh_model(mesh.vertices, mesh.faces), fcl.Transform())
    shapes = _Shapes()
    rng = np.random.default_rng(5)
    for _ in range(200):
        p0 = rng.uniform(-20, 20, 3)
        p1 = p0 + rng.normal(size=3) * 5
        r = float(rng.uniform(0.5, 4.0))
        mine = shapes.capsule("t", "x", 0, p0, p1, r)
        length = float(np.linalg.norm(p1 - p0))
        z = (p1 - p0) / length
        x = np.cross([1.0, 0, 0] if abs(z[0]) < 0.9 else [0, 1.0, 0], z)
        x /= np.linalg.norm(x)
        rot = np.column_stack([x, np.cross(z, x), z])
        fresh = fcl.CollisionObject(fcl.Capsule(r, length),
                                    fcl.Transform(rot, 0.5 * (p0 + p1)))
        hit = fcl_backend.collide(mine, mo)
        assert hit == fcl_backend.collide(fresh, mo)
        if not hit:  # (libccd's GJK converges to ~1e-6 mm, differently per frame)
            assert _distance_tri(mine, mo)[0] == pytest.approx(_distance_tri(fresh, mo)[0],
                                                               abs=1e-5)
        box = shapes.box("t", "x", 0, rot, p0, np.array([r, 2 * r, 3 * r]))
        fresh_box = fcl.CollisionObject(fcl.Box(r, 2 * r, 3 * r), fcl.Transform(rot, p0))
        assert fcl_backend.collide(box, mo) == fcl_backend.collide(fresh_box, mo)


def _ring_world() -> World:
    # a thick ring (closed mesh, 400 mm tall) whose hole and material both hold a whole probe
    ring = trimesh.creation.annulus(r_min=50.0, r_max=200.0, height=400.0, sections=64)
    assert ring.is_watertight
    return World([WorldObject("ring", "mesh", ring, RigidTransform.identity())],
                 probe=ProbeSpec(), safety=Safety(clearance_mm=5.0, stop_mm=0.5),
                 table_z_mm=-1000.0)


@pytest.mark.usefixtures("engine_backend")
def test_probe_inside_a_large_solid_is_decided_by_the_measured_distance():
    world = _ring_world()
    solids._OCCUPANCY_CACHE.clear()
    e = Engine(world)
    key = world.get("ring").key
    # in the hole, inside the ring's box but outside the solid: clear
    c = e.clearance([0.0, 0.0, -100.0])
    assert status_of(c, e.safety) == "clear"
    assert c.min_clearance_mm == pytest.approx(50.0 - 12.5, abs=0.2)
    m = e.check_move([0.0, 0.0, -100.0], [10.0, 5.0, -90.0])
    assert status_of(m, e.safety) == "clear"
    # wholly inside the ring's material (the probe's box inside the ring's box): collision
    c = e.clearance([125.0, 0.0, -100.0])
    assert status_of(c, e.safety) == "collision" and {p.object for p in c.contacts} == {"ring"}
    m = e.check_move([125.0, 0.0, -100.0], [126.0, 3.0, -95.0])
    assert status_of(m, e.safety) == "collision"
    assert m.contact is not None and m.contact.fraction == 0.0
    # both decided from fcl's distance answers, without open3d's ray casting
    assert key not in solids._OCCUPANCY_CACHE
    # the verdict alone measures no distance there: the point test decides, the same way
    v = e.check_move([125.0, 0.0, -100.0], [126.0, 3.0, -95.0], clearance=False)
    assert status_of(v, e.safety) == "collision"
    v = e.check_move([0.0, 0.0, -100.0], [10.0, 5.0, -90.0], clearance=False)
    assert status_of(v, e.safety) == "clear"


def test_quad_faced_slab_answers_like_the_triangulated_one():
    """The swept capsule's slab (quad faces, corners in plain floats) = its triangulation."""
    mesh = trimesh.creation.icosphere(subdivisions=3, radius=20.0)
    mo = fcl.CollisionObject(bvh_model(mesh.vertices, mesh.faces), fcl.Transform())
    tri = [int(x) for f in shapes_mod._SLAB.faces for x in (3, *f)]
    rng = np.random.default_rng(11)
    hits = 0
    for _ in range(300):
        a, d = rng.normal(size=(2, 3)) * 10.0
        n = np.cross(a, d)
        n *= rng.uniform(0.5, 3.0) / np.linalg.norm(n)
        p0 = rng.normal(size=3) * 15.0
        v = p0 + shapes_mod._SLAB_COEF @ np.array([a, d, n])
        quad = fcl_backend.slab_object(*p0.tolist(), *a.tolist(), *d.tolist(), *n.tolist())
        ref = fcl.CollisionObject(fcl.Convex(v, len(shapes_mod._SLAB.faces), tri))
        hit = fcl_backend.collide(quad, mo)
        assert hit == fcl_backend.collide(ref, mo)
        hits += hit
        if not hit:
            assert _distance_tri(quad, mo)[0] == pytest.approx(_distance_tri(ref, mo)[0],
                                                               abs=1e-5)
    assert 30 < hits < 270  # both outcomes exercised


@pytest.mark.usefixtures("engine_backend")
def test_verdict_and_minimum_clearance_paths_agree_near_parts():
    """The verdict (clearance_mm pre-tests) and the minimum clearance (contact tests of
    stylus, body and machine deferred to the branch and bound) are two orders of the
    same tests: same status, same first contact, same clearance below clearance_mm."""
    bracket = load_mesh(ROOT / "models" / "parts" / "bracket.stl")
    thin = load_mesh(ROOT / "models" / "parts" / "thin-plate.stl")
    # a short stylus: the body (25 mm wide) reaches the parts too
    probe = ProbeSpec(tip_diameter_mm=4.0, stylus_length_mm=20.0, stylus_diameter_mm=2.5,
                      body_length_mm=60.0, body_diameter_mm=25.0)
    world = World([WorldObject("bracket", "mesh", bracket, RigidTransform.identity()),
                   WorldObject("thin", "mesh", thin,
                               RigidTransform(np.eye(3), np.array([0.0, 60.0, 0.0])))],
                  probe=probe, safety=Safety(clearance_mm=5.0, stop_mm=0.5),
                  table_z_mm=-1000.0)
    e = Engine(world)
    rng = np.random.default_rng(99)
    seen = {"clear": 0, "warn": 0, "collision": 0}
    parts = set()
    for _ in range(250):
        a = rng.uniform([-75.0, -55.0, 5.0], [75.0, 75.0, 95.0])
        u = rng.normal(size=3)
        b = a + u / np.linalg.norm(u) * rng.uniform(0.5, 40.0)
        head = (float(rng.uniform(0.0, 60.0)), float(rng.uniform(-180.0, 180.0)))
        full = e.check_move(a, b, head)
        verdict = e.check_move(a, b, head, clearance=False)
        assert status_of(full, e.safety) == status_of(verdict, e.safety)
        seen[status_of(full, e.safety)] += 1
        if status_of(full, e.safety) == "collision":
            assert full.contact is not None and verdict.contact is not None
            assert full.contact.fraction == pytest.approx(verdict.contact.fraction, abs=1e-6)
            assert full.contact.touching == verdict.contact.touching
            parts.add(full.contact.probe_part)
        elif status_of(full, e.safety) == "warn":
            assert full.min_clearance_mm == pytest.approx(verdict.min_clearance_mm, abs=1e-6)
    assert min(seen.values()) > 10
    assert {"tip", "body"} <= parts  # the deferred parts did make first contacts


def test_box_around_holds_the_inflated_sweep_of_a_cylinder_part():
    """The one-box first test of costly parts holds every point within ``m`` of the sweep."""
    world = World([], probe=ProbeSpec(), safety=Safety(5.0, 0.5), table_z_mm=-1000.0)
    e = Engine(world, backend="fcl")
    rng = np.random.default_rng(17)
    for head in [(0.0, 0.0), (35.0, 70.0), (90.0, -120.0)]:
        body = next(p for p in e._parts(head) if p.name == "body")
        u = body.axis()
        for _ in range(40):
            c0 = rng.normal(size=3) * 50.0
            pd = rng.normal(size=3) * rng.choice([0.01, 5.0, 30.0])
            if rng.random() < 0.2:
                pd = u * rng.normal() * 20.0  # along the axis
            m = float(rng.uniform(0.0, 6.0))
            box = e._box_around(body, c0, pd, m)
            rot, t = box.getRotation(), box.getTranslation()
            geom, obj = e._shapes._slots[("box", "around", "body", 0)]
            assert obj is box
            half = 0.5 * np.asarray(geom.side)
            # points of the cylinder's sweep, pushed out by up to m
            s = rng.uniform(body.local_z0, body.local_z1, 400)
            ang = rng.uniform(0.0, 2.0 * np.pi, 400)
            x = np.cross(u, [1.0, 0, 0] if abs(u[0]) < 0.9 else [0, 1.0, 0])
            x /= np.linalg.norm(x)
            y = np.cross(u, x)
            rad = body.radius_mm * np.sqrt(rng.uniform(0, 1, 400))
            pts = (c0 + rng.uniform(0, 1, (400, 1)) * pd + s[:, None] * u
                   + (rad * np.cos(ang))[:, None] * x + (rad * np.sin(ang))[:, None] * y)
            off = rng.normal(size=(400, 3))
            off *= (m * rng.uniform(0, 1, (400, 1))) / np.linalg.norm(off, axis=1, keepdims=True)
            local = (pts + off - t) @ rot
            assert np.all(np.abs(local) <= half + 1e-9)
