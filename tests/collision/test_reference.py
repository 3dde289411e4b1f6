"""The engine against an independent reference: dense, certified sampling with open3d.

The reference knows nothing of fcl.  The probe (tip sphere, stylus) is
described as points along its axis with radii: the tip is the ball of radius
``r_tip`` about the tip centre and the stylus is, as a solid, the capsule of
radius ``r_stylus`` about its axis (its end caps lie inside the tip sphere and
the body, so the union of the parts is the same).  Its clearance is therefore
``min over (t, s) of dist(a + t d + s u, mesh) - r``, with exact point-to-mesh
distances from open3d's RaycastingScene.  That function is 1-Lipschitz in
the point, so sampling (t along the move, s along the stylus) on a grid that
is refined wherever a cell's bound ``f(centre) - half-diagonal`` could still
beat the best value gives the minimum to 0.002 mm: a dense sampling (cells
refined below 0.02 mm where they matter) with a proof that nothing between
the samples is closer.  A move is a collision when that minimum is <= 0 or
the probe starts inside the solid (open3d occupancy).  A plain fixed-step
(0.02 mm) sampling of the tip backs it up.

The body is kept far away (a 120 mm stylus, parts 60 mm high, A <= 30 deg),
and the table far below, so the tip and stylus are what the parts can reach.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import open3d as o3d
import pytest
import trimesh

from cmmvision.collision.engine import Engine
from cmmvision.collision.probe import ProbeSpec, head_direction
from cmmvision.collision.scene import Safety, load_mesh
from cmmvision.collision.world import World, WorldObject
from cmmvision.frames import RigidTransform
from cmmvision.monitor.policy import status_of

ROOT = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.usefixtures("engine_backend")
PROBE = ProbeSpec(tip_diameter_mm=4.0, stylus_length_mm=120.0, stylus_diameter_mm=2.5,
                  body_length_mm=60.0, body_diameter_mm=25.0)
THIN_Y_MM = 60.0
_TENSOR: Any = o3d.core.Tensor  # (open3d's stubs do not know numpy arrays)


def _parts_world() -> tuple[World, trimesh.Trimesh]:
    bracket = load_mesh(ROOT / "models" / "parts" / "bracket.stl")
    thin = load_mesh(ROOT / "models" / "parts" / "thin-plate.stl")
    pose_thin = RigidTransform(np.eye(3), np.array([0.0, THIN_Y_MM, 0.0]))
    world = World([WorldObject("bracket", "mesh", bracket, RigidTransform.identity()),
                   WorldObject("thin", "mesh", thin, pose_thin)],
                  probe=PROBE, safety=Safety(clearance_mm=5.0, stop_mm=0.0),
                  table_z_mm=-1000.0)
    combined = trimesh.util.concatenate([bracket, thin.copy().apply_translation(
        [0.0, THIN_Y_MM, 0.0])])
    assert isinstance(combined, trimesh.Trimesh)
    return world, combined


class Reference:
    """Certified minimum clearance of the tip + stylus over a move (see module docstring)."""

    def __init__(self, mesh: trimesh.Trimesh) -> None:
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(_TENSOR(mesh.vertices.astype(np.float32)),
                                 _TENSOR(mesh.faces.astype(np.uint32)))

    def dist(self, pts: np.ndarray) -> np.ndarray:
        q = _TENSOR(pts.astype(np.float32))
        return self.scene.compute_distance(q).numpy().astype(np.float64)

    def inside(self, p: np.ndarray) -> bool:
        q = _TENSOR(p.reshape(1, 3).astype(np.float32))
        return bool(self.scene.compute_occupancy(q, nsamples=5).numpy()[0] > 0.5)

    def min_clearance(self, a: np.ndarray, b: np.ndarray, u: np.ndarray,
                      tol: float = 2e-3) -> float:
        d = b - a
        length = float(np.linalg.norm(d))
        best = np.inf
        # (segment length, radius): the tip (a point) and the stylus axis
        for seg_len, radius in ((0.0, PROBE.tip_radius_mm),
                                (PROBE.stylus_length_mm, 0.5 * PROBE.stylus_diameter_mm)):
            nt = max(1, int(np.ceil(length / 1.0)))
            ns = max(1, int(np.ceil(seg_len / 1.0)))
            t0 = np.repeat(np.arange(nt) / nt, ns)
            s0 = np.tile(np.arange(ns) / ns * seg_len, nt)
            cells = (t0, s0, np.full(t0.shape, 1.0 / nt), np.full(t0.shape, seg_len / ns))
            while len(cells[0]):
                t, s, dt, ds = cells
                tc, sc = t + dt / 2, s + ds / 2
                pts = a + tc[:, None] * d + sc[:, None] * u
                f = self.dist(pts) - radius
                best = min(best, float(f.min()))
                if best <= 0.0:  # touching: the verdict is known
                    return best
                half = 0.5 * (dt * length + ds)
                keep = f - half < best - tol
                if not np.any(keep):
                    break
                t, s, dt, ds = t[keep], s[keep], dt[keep], ds[keep]
                # split each kept cell in its longer direction (in mm)
                along_t = dt * length >= ds
                t2 = np.concatenate([t, np.where(along_t, t + dt / 2, t)])
                s2 = np.concatenate([s, np.where(along_t, s, s + ds / 2)])
                dt2 = np.tile(np.where(along_t, dt / 2, dt), 2)
                ds2 = np.tile(np.where(along_t, ds, ds / 2), 2)
                cells = (t2, s2, dt2, ds2)
        if self.inside(a):
            return min(best, 0.0)
        return best


def _random_moves(rng: np.random.Generator, n: int, ref: Reference | None = None):
    """Moves near the parts; with ``ref``, starting clear of them (so crossings decide)."""
    lo = np.array([-75.0, -55.0, -5.0])
    hi = np.array([75.0, 75.0, 75.0])
    made = 0
    while made < n:
        a = rng.uniform(lo, hi)
        if ref is not None and ref.min_clearance(a, a, np.array([0.0, 0.0, 1.0])) <= 0.0:
            continue
        made += 1
        direction = rng.normal(size=3)
        direction /= np.linalg.norm(direction)
        b = a + direction * rng.uniform(0.5, 60.0)
        # a tilted stylus (never parallel to the parts' faces: a flat distance
        # field would make the certified refinement explode); A = 0 is covered
        # by the fixed-step and clearance tests
        head = (float(rng.uniform(10.0, 30.0)), float(rng.uniform(-180, 180)))
        yield a, b, head


@pytest.fixture(scope="module")
def setup(engine_backend):
    world, mesh = _parts_world()
    return Engine(world, backend=engine_backend), Reference(mesh)


def test_engine_moves_agree_with_certified_dense_reference(setup):
    engine, ref = setup
    rng = np.random.default_rng(20261213)
    missed = false_alarms = collisions = near = 0
    worst = 0.0
    for a, b, head in _random_moves(rng, 300, ref):
        u = head_direction(head)
        truth = ref.min_clearance(a, b, u)
        check = engine.check_move(a, b, head)
        if truth <= 0.0:
            collisions += 1
            missed += status_of(check, engine.safety) != "collision"
            continue
        if status_of(check, engine.safety) == "collision":
            # only a graze within the circumscribed prisms' sagitta may be flagged
            false_alarms += truth > engine.sagitta_mm + 1e-4
            continue
        near += truth < 1.0
        err = check.min_clearance_mm - truth
        worst = max(worst, abs(err))
        assert err <= 1e-4 + 1e-6 * truth, (a, b, head, check.min_clearance_mm, truth)
        assert abs(err) <= 0.01, (a, b, head, check.min_clearance_mm, truth)
    assert missed == 0
    assert false_alarms == 0
    assert collisions >= 60 and near >= 10  # the sample really exercises contact and grazes
    assert worst <= 0.01


def test_engine_tip_moves_agree_with_fixed_step_sampling(setup):
    engine, ref = setup
    rng = np.random.default_rng(7)
    short = ProbeSpec(tip_diameter_mm=4.0, stylus_length_mm=120.0, stylus_diameter_mm=0.5,
                      body_length_mm=60.0, body_diameter_mm=25.0)
    engine.set_probe(short)
    try:
        for a, b, _ in _random_moves(rng, 40):
            length = float(np.linalg.norm(b - a))
            t = np.linspace(0.0, 1.0, int(np.ceil(length / 0.02)) + 1)  # step <= 0.02 mm
            tip = ref.dist(a + t[:, None] * (b - a)) - short.tip_radius_mm
            check = engine.check_move(a, b, (0.0, 0.0))
            sampled = float(tip.min())
            if sampled <= 0.0 or ref.inside(a):
                assert status_of(check, engine.safety) == "collision"
            elif status_of(check, engine.safety) != "collision":
                # the engine also sees the (thin) stylus, so it can only be closer
                assert check.min_clearance_mm <= sampled + 1e-4
                if check.closest is not None and check.closest.probe_part == "tip":
                    assert check.min_clearance_mm == pytest.approx(sampled, abs=0.01)
    finally:
        engine.set_probe(PROBE)


def test_engine_clearance_agrees_with_reference(setup):
    engine, ref = setup
    rng = np.random.default_rng(99)
    for _ in range(150):
        p = rng.uniform([-75.0, -55.0, -5.0], [75.0, 75.0, 75.0])
        head = (float(rng.choice([0.0, 20.0])), float(rng.uniform(-180, 180)))
        truth = ref.min_clearance(p, p, head_direction(head))
        c = engine.clearance(p, head)
        if truth <= 0.0:
            assert status_of(c, engine.safety) == "collision" and c.in_contact
        else:
            assert not c.in_contact
            assert c.min_clearance_mm == pytest.approx(truth, abs=2e-4)


def test_thin_wall_between_samples_is_caught(setup):
    engine, _ = setup
    # the 1 mm wall of the thin plate spans y = 59.5 .. 60.5; samples every 1 mm
    # (y = 57.9, 58.9, ... 62.9) keep the tip (r = 2) 0.6 mm off it at the nearest
    a = np.array([0.0, 56.9, 30.0])
    b = np.array([0.0, 63.9, 30.0])
    for y in np.arange(a[1], b[1] + 1e-9, 1.0):
        assert engine.clearance([0.0, y, 30.0], (0.0, 0.0)).min_clearance_mm > 0.0 or \
            abs(y - THIN_Y_MM) < 2.5
    check = engine.check_move(a, b, (0.0, 0.0))
    assert status_of(check, engine.safety) == "collision" and check.contact is not None
    assert check.contact.object == "thin" and check.contact.probe_part == "tip"
    # first contact when the tip's front reaches y = 59.5: (59.5 - 2 - 56.9) / 7
    assert check.contact.fraction == pytest.approx(0.6 / 7.0, abs=1e-4)
    assert check.contact.point_mm[1] == pytest.approx(59.5, abs=1e-3)
    # and the bracket's own 1 mm wall (x = -60 .. -59) on a long horizontal move
    c2 = engine.check_move([-80.0, 0.0, 40.0], [-30.0, 0.0, 40.0], (0.0, 0.0))
    assert status_of(c2, engine.safety) == "collision" and c2.contact.object == "bracket"
    assert c2.contact.fraction == pytest.approx((-60.0 - 2.0 + 80.0) / 50.0, abs=1e-4)
