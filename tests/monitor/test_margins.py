"""Margins as grown solids: a sphere of radius R with margin m judges like a sphere R + m."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cmmvision.collision.engine import Engine
from cmmvision.collision.scene import scene_from_dict
from cmmvision.collision.world import World
from cmmvision.ippdme.program import parse_program
from cmmvision.monitor import margins
from cmmvision.monitor.pathcheck import check_program


def _world(radius_mm: float, margin_mm: float = 0.0) -> World:
    scene = scene_from_dict({
        "units": "mm", "safety": {"clearance_mm": 5.0, "stop_mm": 0.5},
        "object": [
            {"name": "ball", "sphere_mm": radius_mm, "translation_mm": [300.0, 300.0, 50.0]},
            {"name": "block", "box_mm": [40.0, 40.0, 40.0],
             "translation_mm": [100.0, 100.0, 20.0]}]}, file=Path("scene.toml"))
    world = World.from_scene(scene)
    if margin_mm:
        world.set_margin("ball", margin_mm)
    return world


MOVES = [  # tip moves past, towards and through the ball (its centre at z 50, r 20)
    ([240.0, 325.0, 50.0], [360.0, 325.0, 50.0]),   # 25 mm off the centre line: 3 mm gap
    ([240.0, 323.5, 50.0], [360.0, 323.5, 50.0]),   # 1.5 mm gap
    ([240.0, 300.0, 50.0], [360.0, 300.0, 50.0]),   # straight through
    ([300.0, 400.0, 50.0], [300.0, 330.0, 50.0]),   # head on, stops 8 mm short
]


@pytest.mark.parametrize("m", [0.7, 2.5])
@pytest.mark.parametrize("move", MOVES)
def test_margin_move_equals_the_grown_sphere(move, m):
    grown = Engine(_world(20.0 + m))
    inflated = Engine(_world(20.0, m))
    a, b = (np.array(p) for p in move)
    want = grown.check_move(a, b)
    got = margins.check_move(inflated, a, b)
    assert got.check.status == want.status
    assert got.check.min_clearance_mm == pytest.approx(want.min_clearance_mm, abs=1e-4)
    if want.status == "collision":
        assert got.check.contact is not None and want.contact is not None
        assert got.check.contact.object == want.contact.object == "ball"
        assert got.check.contact.fraction == pytest.approx(want.contact.fraction, abs=1e-5)
        np.testing.assert_allclose(got.check.contact.point_mm, want.contact.point_mm, atol=0.05)
        assert got.margin_mm == m
    else:
        assert got.check.closest is not None and want.closest is not None
        assert got.check.closest.object == want.closest.object


def test_margin_clearance_and_check_path_row_report_it():
    world = _world(20.0, 1.5)
    engine = Engine(world)
    c = engine.clearance([300.0, 300.0, 75.0], within_mm=5.0 + 1.5)
    got, m = margins.inflate_clearance(c, world.margins, world.safety)
    assert m == 1.5
    assert got.min_clearance_mm == pytest.approx(c.min_clearance_mm - 1.5, abs=1e-9)
    assert got.closest is not None and got.closest.object == "ball"
    # the same program: without a margin a warning, with it a refused move naming it
    prog = parse_program("GoTo(X(360), Y(324.9), Z(50))\n")  # 2.9 mm from the ball
    plain = check_program(Engine(_world(20.0)), prog, [240.0, 324.9, 50.0])
    row = plain.moves[0].to_json()
    assert row["status"] == "warn" and "margin_mm" not in row
    report = check_program(Engine(_world(20.0, 2.6)), prog, [240.0, 324.9, 50.0])
    row = report.moves[0].to_json()
    assert row["status"] == "collision" and row["margin_mm"] == 2.6
    assert row["contact"]["object"] == "ball"
    assert row["min_clearance_mm"] == pytest.approx(2.9 - 2.6, abs=1e-3)


def test_world_margin_rejects_bad_values_and_forgets_removed_objects():
    world = _world(20.0)
    for bad in (-1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="margin_mm"):
            world.set_margin("ball", bad)
    with pytest.raises(KeyError):
        world.set_margin("nothing", 1.0)
    assert world.set_margin("ball", 1.0) and not world.set_margin("ball", 1.0)
    v = world.margin_version
    world.remove("ball")
    assert world.margins == {} and world.margin_version == v + 1
