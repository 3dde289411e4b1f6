"""The virtual CMM: motion profiles, probing, collisions, limits, csy, tools and heads."""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from cmmvision.collision.probe import ProbeSpec, head_direction
from cmmvision.collision.scene import Scene, scene_from_dict
from cmmvision.ippdme.client import Client, IppError
from cmmvision.ippdme.protocol import String, enum, number, prop
from cmmvision.ippdme.server import IppServer
from cmmvision.ippdme.transport import MemoryNetwork
from cmmvision.virtualcmm.cmm import Motion, Trapezoid, VirtualCMM, default_machine

REPO = Path(__file__).resolve().parents[2]
PROBE = ProbeSpec(tip_diameter_mm=4.0, stylus_length_mm=50.0, stylus_diameter_mm=2.5,
                  body_length_mm=60.0, body_diameter_mm=25.0)
L_MM = PROBE.total_length_mm  # tip centre to pivot


def box_scene(tmp_path: Path) -> Scene:
    """A 100 mm cube centred at (200, 200, 50) on the table; probe as PROBE, no machine."""
    data = {"units": "mm", "probe": PROBE.to_dict(),
            "object": [{"name": "cube", "box_mm": [100.0, 100.0, 100.0],
                        "translation_mm": [200.0, 200.0, 50.0]}]}
    return scene_from_dict(data, file=tmp_path / "scene.toml")


#: Makes a virtual CMM over box_scene with the given keywords (the box_cmm fixture).
MakeCMM = Callable[..., VirtualCMM]


@pytest.fixture
def box_cmm(tmp_path: Path) -> MakeCMM:
    """A virtual CMM over :func:`box_scene`, the cell most of these tests drive
    (``speed_factor=200`` unless given; any other VirtualCMM keyword)."""
    def make(**kw: Any) -> VirtualCMM:
        return VirtualCMM(box_scene(tmp_path), **{"speed_factor": 200.0, **kw})
    return make


def run(coro_fn: Callable[..., Awaitable[Any]], cmm: VirtualCMM) -> Any:
    """Run ``coro_fn(client, cmm)`` against ``cmm`` behind a server on an in-memory network."""
    async def main() -> Any:
        net = MemoryNetwork()
        server = IppServer(cmm)
        await net.start_server(server.handle, "cmm")
        client = Client(await net.open_connection("cmm"), timeout=20.0)
        try:
            await client.start_session()
            return await coro_fn(client, cmm)
        finally:
            await client.close()
    return asyncio.run(asyncio.wait_for(main(), 60))


# ----------------------------------------------------------------- profiles
@pytest.mark.parametrize(("length", "speed", "accel"), [
    (100.0, 50.0, 500.0),    # trapezoid
    (1.0, 50.0, 500.0),      # triangle: too short to reach the speed
    (0.0, 10.0, 10.0),
])
def test_trapezoid_profile_is_consistent(length: float, speed: float, accel: float) -> None:
    prof = Trapezoid(length, speed, accel)
    if length == 0:
        assert prof.duration_s == 0 and prof.distance_at(1.0) == 0
        return
    v = min(speed, math.sqrt(length * accel))
    assert prof.duration_s == pytest.approx(length / v + v / accel)
    ts = np.linspace(0, prof.duration_s, 201)
    s = np.array([prof.distance_at(t) for t in ts])
    assert s[0] == 0 and s[-1] == pytest.approx(length)
    assert np.all(np.diff(s) >= -1e-12)                 # monotone
    speeds = np.diff(s) / np.diff(ts)
    assert speeds.max() <= v * (1 + 1e-6)               # never faster than the peak
    acc = np.diff(speeds) / np.diff(ts)[1:]
    assert np.abs(acc).max() <= accel * 1.01            # never harder than Accel
    for t in ts[1:-1]:                                   # time_at inverts distance_at
        assert prof.time_at(prof.distance_at(t)) == pytest.approx(t, abs=1e-9)


def test_motion_linear_stops_at_fraction() -> None:
    m = Motion.linear(np.zeros(3), np.array([100.0, 0, 0]), np.zeros(3), 50.0, 500.0, 0.25)
    assert m.stopped_early
    end, _ = m.state_at(1e9)
    assert end == pytest.approx([25.0, 0, 0])


def test_motion_rotation_keeps_the_pivot() -> None:
    pivot = np.array([10.0, 20.0, 300.0])
    m = Motion.rotation(pivot, L_MM, np.zeros(3), np.array([90.0, 90.0, 0.0]), 1.0)
    for t in (0.0, 0.3, 0.7, 1.0):
        tip, ang = m.state_at(t)
        assert tip + L_MM * head_direction(ang[:2]) == pytest.approx(pivot)
    tip, _ = m.state_at(1.0)
    assert tip == pytest.approx(pivot - L_MM * np.array([1.0, 0.0, 0.0]))


# ------------------------------------------------------------------- motion
def test_goto_takes_the_profile_time_on_the_straight_segment(box_cmm: MakeCMM) -> None:
    cmm = box_cmm(speed_factor=20.0)

    async def body(c: Client, cmm: VirtualCMM) -> None:
        await c.home()
        await c.goto(0, 0, 300)
        await c.set_prop({"Tool.GoToPar.Speed": 50.0, "Tool.GoToPar.Accel": 500.0})
        start = np.array([0.0, 0.0, 300.0])
        end = np.array([0.0, 100.0, 300.0])
        expected_s = Trapezoid(100.0, 50.0, 500.0).duration_s / 20.0
        t0 = time.perf_counter()
        tr = await c.send("GoTo", *[prop(k, v) for k, v in zip("XYZ", end)])
        samples = []
        while not tr.done.done():
            samples.append(cmm.tip_machine_mm())
            await asyncio.sleep(0.005)
        await tr.wait(10)
        elapsed = time.perf_counter() - t0
        assert elapsed >= expected_s * 0.95
        assert elapsed < expected_s + 5.0                # generous: a loaded machine
        # every sample on the segment; some strictly between the ends
        fs = np.array([(p - start) @ (end - start) / 100.0 ** 2 for p in samples])
        for p, f in zip(samples, fs):
            assert np.linalg.norm(start + f * (end - start) - p) < 1e-9
        assert np.any((fs > 0.05) & (fs < 0.95))
        assert np.all(np.diff(fs) >= -1e-12)             # never backwards
        assert await c.get_position() == pytest.approx(tuple(end))
    run(body, cmm)


def test_home_sets_homed_and_moves_to_the_home_position(box_cmm: MakeCMM) -> None:
    machine = default_machine(home_mm=(10.0, 20.0, 400.0))
    cmm = box_cmm(machine=machine, speed_factor=100.0)

    async def body(c: Client, cmm: VirtualCMM) -> None:
        assert not await c.is_homed()
        with pytest.raises(IppError) as exc:
            await c.goto(0, 0, 300)
        assert exc.value.error.code == 508               # not homed: bad context
        await c.clear_all_errors()
        await c.home()
        assert await c.is_homed()
        assert await c.get_position() == pytest.approx((10.0, 20.0, 400.0 - L_MM))
    run(body, cmm)


def test_goto_outside_travel_is_refused_without_moving(box_cmm: MakeCMM) -> None:
    cmm = box_cmm(speed_factor=100.0)

    async def body(c: Client, cmm: VirtualCMM) -> None:
        await c.home()
        before = await c.get_position()
        with pytest.raises(IppError) as exc:
            await c.goto(x=1e7)
        assert exc.value.error.code == 1008
        await c.clear_all_errors()
        assert await c.get_position() == before
    run(body, cmm)


# ---------------------------------------------------------------- collisions
def test_colliding_goto_stops_at_first_contact_with_2504(box_cmm: MakeCMM) -> None:
    cmm = box_cmm(speed_factor=100.0)

    async def body(c: Client, cmm: VirtualCMM) -> None:
        await c.home()
        await c.goto(200, 200, 300)
        with pytest.raises(IppError) as exc:
            await c.goto(200, 200, 50)                  # straight down into the cube
        assert exc.value.error.code == 2504
        assert exc.value.error.severity == 3
        assert cmm.last_collision == ("cube", "tip")
        assert await c.get_err_status()                 # error state until ClearAllErrors
        await c.clear_all_errors()
        x, y, z = await c.get_position()
        # stopped just above the top face (z = 100) plus the tip radius
        assert (x, y) == pytest.approx((200, 200))
        assert 102.0 < z < 102.0 + 0.01
        await c.goto(200, 200, 300)                     # it can back away
    run(body, cmm)


def test_moving_parts_collide_too(box_cmm: MakeCMM) -> None:
    """The stylus hits the cube's edge while the tip passes beside it."""
    cmm = box_cmm(speed_factor=100.0)

    async def body(c: Client, cmm: VirtualCMM) -> None:
        await c.home()
        await c.goto(145, 200, 90)                      # tip beside the -X face, below the top
        with pytest.raises(IppError) as exc:
            await c.goto(255, 200, 90)                  # drag the tip through the cube
        assert exc.value.error.code == 2504
        await c.clear_all_errors()
    run(body, cmm)


def test_rotation_into_an_object_is_a_collision(box_cmm: MakeCMM) -> None:
    cmm = box_cmm(speed_factor=100.0)

    async def body(c: Client, cmm: VirtualCMM) -> None:
        await c.home()
        await c.goto(140, 200, 60)                      # beside the cube, tip low
        with pytest.raises(IppError) as exc:            # swing the stylus toward +X into it
            await c.goto(a=90.0, b=-90.0)
        assert exc.value.error.code == 2504
        await c.clear_all_errors()
        a = (await c.get("Tool.A"))["Tool.A"]
        assert 0.0 <= float(a) < 90.0                   # stopped part-way  # type: ignore[arg-type]
    run(body, cmm)


# ------------------------------------------------------------------- probing
@pytest.mark.parametrize(("nominal", "ijk", "axis", "expected"), [
    ((200.0, 200.0, 100.0), (0, 0, 1), 2, 102.0),      # top face, tip centre r above
    ((150.0, 210.0, 60.0), (-1, 0, 0), 0, 148.0),      # -X face
    ((230.0, 250.0, 70.0), (0, 1, 0), 1, 252.0),       # +Y face
])
def test_ptmeas_reports_tip_centre_at_contact(box_cmm: MakeCMM, nominal: tuple[float, ...],
                                              ijk: tuple[int, ...], axis: int,
                                              expected: float) -> None:
    cmm = box_cmm()

    async def body(c: Client, cmm: VirtualCMM) -> None:
        await c.home()
        n = np.array(ijk, dtype=float)
        park = np.array(nominal) + 20 * n
        await c.goto(park[0], park[1], 300)
        await c.goto(*park)
        await c.call("OnPtMeasReport", *[prop(p) for p in ("X", "Y", "Z", "IJK", "ER")])
        res = await c.ptmeas(*nominal, ijk=ijk)  # type: ignore[arg-type]
        got = np.array([res["X"], res["Y"], res["Z"]], dtype=float)
        want = np.array(nominal)
        want[axis] = expected
        assert got == pytest.approx(want, abs=1e-4)
        assert np.array(res["IJK"], dtype=float) == pytest.approx(n, abs=1e-3)
        assert res["ER"] == pytest.approx(2.0)
        # retracted by PtMeasPar.Retract (default 3 mm) along IJK
        pos = np.array(await c.get_position())
        assert pos == pytest.approx(want + 3.0 * n, abs=1e-3)
    run(body, cmm)


def test_ptmeas_searches_past_the_nominal_point(box_cmm: MakeCMM) -> None:
    """The surface 2 mm below the nominal point is found within Search (5 mm)."""
    cmm = box_cmm()

    async def body(c: Client, cmm: VirtualCMM) -> None:
        await c.home()
        await c.goto(200, 200, 150)
        res = await c.ptmeas(200, 200, 102, ijk=(0, 0, 1))
        assert float(res["Z"]) == pytest.approx(102.0, abs=1e-4)  # type: ignore[arg-type]
    run(body, cmm)


def test_ptmeas_without_surface_is_1006_at_end_of_search(box_cmm: MakeCMM) -> None:
    cmm = box_cmm()

    async def body(c: Client, cmm: VirtualCMM) -> None:
        await c.home()
        await c.goto(200, 200, 200)
        with pytest.raises(IppError) as exc:
            await c.ptmeas(200, 200, 150, ijk=(0, 0, 1))  # 50 mm above the top face
        assert exc.value.error.code == 1006
        await c.clear_all_errors()
        # searched down to S = P - Search * n
        assert await c.get_position() == pytest.approx((200, 200, 145.0))
    run(body, cmm)


def test_ptmeas_nominal_mode_touches_at_the_nominal_point() -> None:
    cmm = VirtualCMM(probing="nominal", speed_factor=200.0)

    async def body(c: Client, cmm: VirtualCMM) -> None:
        await c.home()
        await c.goto(10, 10, -50)
        res = await c.ptmeas(10, 10, -100, ijk=(0, 0, 2))
        assert (res["X"], res["Y"], res["Z"]) == pytest.approx((10, 10, -98.0))
    run(body, cmm)


def test_ptmeas_with_notool_is_1503(box_cmm: MakeCMM) -> None:
    cmm = box_cmm()

    async def body(c: Client, cmm: VirtualCMM) -> None:
        await c.home()
        await c.change_tool("NoTool")
        with pytest.raises(IppError) as exc:
            await c.ptmeas(200, 200, 100, ijk=(0, 0, 1))
        assert exc.value.error.code == 1503
        await c.clear_all_errors()
    run(body, cmm)


# -------------------------------------------------------- coordinate systems
def test_csy_transformation_matches_nist_recording() -> None:
    """The values NIST's server answered in SetCsyTransformation_Server.log."""
    cmm = VirtualCMM(speed_factor=200.0, tool="NoTool")

    async def body(c: Client, cmm: VirtualCMM) -> None:
        await c.home()
        await c.goto(2, 3, 4)
        cases = [((0, 0, 0, 0, 180, 0), "PartCsy", (-2, -3, 4)),
                 ((0, 0, 0, 0, 29, 151), "PartCsy", (-2, -3, 4)),
                 ((0, 0, 0, 180, 0, 0), "PartCsy", (2, -3, -4)),
                 ((5, 6, 7, 0, 0, 0), "PartCsy", (7, 9, 11)),
                 ((1, 0, 0, 90, 0, 0), "MultipleArmCsy", (3, 4, -3))]
        for params, csy, expected in cases:
            await c.call("SetCsyTransformation", enum(csy), *[number(v) for v in params])
            await c.set_coord_system(csy)
            assert await c.get_position() == pytest.approx(expected, abs=1e-9)
    run(body, cmm)


def test_part_csy_transforms_get_and_goto(box_cmm: MakeCMM) -> None:
    cmm = box_cmm()

    async def body(c: Client, cmm: VirtualCMM) -> None:
        await c.home()
        await c.goto(100, 50, 300)
        # part csy turned 90 deg about Z (psi), NIST's convention:
        # p_part = Rz(90).T @ p_machine + (X0, Y0, Z0)
        await c.call("SetCsyTransformation", enum("PartCsy"),
                     *[number(v) for v in (100, 0, 0, 0, 90, 0)])
        await c.set_coord_system("PartCsy")
        # machine (100, 50, 300) -> (50, -100, 300) + (100, 0, 0)
        assert await c.get_position() == pytest.approx((150, -100, 300), abs=1e-9)
        await c.goto(0, 20, 300)                        # machine = Rz(90) @ (-100, 20, 300)
        assert cmm.tip_machine_mm() == pytest.approx([-20, -100, 300], abs=1e-9)
        tr = await c.call("GetCsyTransformation", enum("PartCsy"))
        assert [float(v) for v in tr.values()["GetCsyTransformation"]] == pytest.approx(
            [100, 0, 0, 0, 90, 0])  # type: ignore[union-attr]
        await c.set_coord_system("MachineCsy")
        assert await c.get_position() == pytest.approx((-20, -100, 300), abs=1e-9)
        with pytest.raises(IppError) as exc:
            await c.call("SetCsyTransformation", enum("PartCsy"),
                         *[number(v) for v in (0, 0, 0, 190, 0, 0)])
        assert exc.value.error.code == 1007             # theta out of range
        await c.clear_all_errors()
    run(body, cmm)


# ------------------------------------------------------------- tools, heads
def test_head_angles_swing_the_tip_about_the_pivot(box_cmm: MakeCMM) -> None:
    cmm = box_cmm()

    async def body(c: Client, cmm: VirtualCMM) -> None:
        await c.home()
        await c.goto(400, 400, 300)
        pivot = np.array([400, 400, 300 + L_MM])
        await c.goto(a=90.0, b=90.0)
        values = await c.get("X", "Y", "Z", "Tool.A", "Tool.B")
        tip = np.array([values["X"], values["Y"], values["Z"]], dtype=float)
        assert tip == pytest.approx(pivot - L_MM * np.array([1.0, 0, 0]), abs=1e-9)
        assert (values["Tool.A"], values["Tool.B"]) == pytest.approx((90, 90))
        tr = await c.call("AlignTool", *[number(v) for v in (0, 0, 1, 10)])
        assert tr.items[0].numbers() == pytest.approx((0, 0, 1))  # type: ignore[union-attr]
        assert (await c.get("Tool.A"))["Tool.A"] == pytest.approx(0)
        with pytest.raises(IppError) as exc:
            await c.goto(a=170.0)
        assert exc.value.error.code == 2505
        await c.clear_all_errors()
    run(body, cmm)


def test_align_tool_answers_the_reached_vector(box_cmm: MakeCMM) -> None:
    cmm = box_cmm()

    async def body(c: Client, cmm: VirtualCMM) -> None:
        await c.home()
        await c.goto(400, 400, 300)
        tr = await c.call("AlignTool", *[number(v) for v in (1, 0, 0, 45)])
        assert tr.items[0].numbers() == pytest.approx((1, 0, 0), abs=1e-9)  # type: ignore[union-attr]
        values = await c.get("Tool.A", "Tool.B")
        assert (values["Tool.A"], values["Tool.B"]) == pytest.approx((90, 90))
        alignment = await c.get_prop("Tool.Alignment")
        assert [float(v) for v in alignment] == pytest.approx([1, 0, 0], abs=1e-9)
    run(body, cmm)


def test_tools_and_parameters(box_cmm: MakeCMM) -> None:
    cmm = box_cmm()

    async def body(c: Client, cmm: VirtualCMM) -> None:
        assert await c.enum_tools() == ["NoTool", "RefTool", "Probe1"]
        assert await c.get_prop("Tool.Name") == "Probe1"
        with pytest.raises(IppError) as exc:
            await c.change_tool("NoSuchProbe")
        assert exc.value.error.code == 1502
        await c.clear_all_errors()
        warnings = await c.set_prop("Tool.GoToPar.Speed", 1e6)
        assert [w.code for w in warnings] == [504]       # clamped, a warning
        assert await c.get_err_status() is False         # warnings do not set error state
        speed_max = await c.get_prop("Tool.GoToPar.Speed.Max")
        assert await c.get_prop("Tool.GoToPar.Speed") == speed_max
        await c.set_prop("Tool.PtMeasPar.Approach", 7.0)
        assert await c.get_prop("Tool.PtMeasPar.Approach.Act") == 7.0
        await c.change_tool("Probe1")                    # a change resets .Act to .Def
        assert await c.get_prop("Tool.PtMeasPar.Approach") == \
            await c.get_prop("Tool.PtMeasPar.Approach.Def")
        await c.find_tool("RefTool")
        assert await c.get_prop("FoundTool.Name") == "RefTool"
        tr = await c.call("EnumProp", prop("Tool.PtMeasPar"))
        names = [a.value for a in tr.items if isinstance(a, String)]
        assert "Approach" in names and "Retract" in names
        tr = await c.call("GetChangeToolAction", String("RefTool"))
        assert tr.items[0].args[0] == enum("Switch")  # type: ignore[union-attr]
    run(body, cmm)


def test_change_tool_keeps_the_pivot(box_cmm: MakeCMM) -> None:
    cmm = box_cmm()

    async def body(c: Client, cmm: VirtualCMM) -> None:
        await c.home()
        await c.goto(400, 400, 300)
        await c.change_tool("NoTool")                    # the tool point is now the pivot
        assert await c.get_position() == pytest.approx((400, 400, 300 + L_MM))
    run(body, cmm)


def test_machine_queries(box_cmm: MakeCMM) -> None:
    cmm = box_cmm()

    async def body(c: Client, cmm: VirtualCMM) -> None:
        tr = await c.call("GetMachineClass")
        assert tr.items == (prop("GetMachineClass", enum("CartCMM")),)
        tr = await c.call("GetDMEVersion")
        assert tr.items == (prop("DMEVersion", "1.4"),)
        assert (await c.call("IsUserEnabled")).values()["IsUserEnabled"] == 0
        await c.call("EnableUser")
        assert (await c.call("IsUserEnabled")).values()["IsUserEnabled"] == 1
        await c.home()                                   # implies DisableUser
        assert (await c.call("IsUserEnabled")).values()["IsUserEnabled"] == 0
        tr = await c.call("GetXtdErrStatus")
        assert [a.path for a in tr.items] == ["IsUserEnabled", "IsHomed"]  # type: ignore[union-attr]
    run(body, cmm)


# --------------------------------------------------- the demo cell (bridge)
def test_demo_cell_program_with_a_colliding_move_reports_2504() -> None:
    """An unguarded program on the demo cell crashes the virtual machine into the pin."""
    from cmmvision.collision.scene import load_scene
    from cmmvision.ippdme.program import parse_program

    scene = load_scene(REPO / "collision" / "demo" / "scene.toml")
    program = parse_program(
        "StartSession()\nHome()\nGoTo(X(150), Y(300), Z(300))\n"
        "// straight down onto the locating pin (top at z = 80)\n"
        "GoTo(X(150), Y(300), Z(60))\nGet(X(), Y(), Z())\n")
    cmm = VirtualCMM(scene, speed_factor=200.0)

    async def body(c: Client, cmm: VirtualCMM) -> list[int]:
        codes = []
        for step in program[1:]:
            tr = await c.send_command(step.command)
            try:
                await tr.wait(20)
                codes.append(0)
            except IppError as exc:
                codes.append(exc.error.code)
        return codes

    assert run(body, cmm) == [0, 0, 2504, 514]
    assert cmm.last_collision is not None and cmm.last_collision[0] == "pin"
    z = cmm.tip_machine_mm()[2]
    assert 80.0 + 2.0 < z < 80.0 + 2.0 + 0.01            # stopped on top of the pin


def test_jog_while_user_enabled_moves_unseen_but_reported(box_cmm: MakeCMM) -> None:
    cmm = box_cmm()

    async def body(c: Client, cmm: VirtualCMM) -> None:
        await c.home()
        await c.goto(400, 400, 300)
        with pytest.raises(RuntimeError):
            await cmm.jog([400, 300, 300])               # not user-enabled
        reports: list[dict[str, Any]] = []
        async with c.on_move_report("X", "Y", "Z", dis_mm=5.0, callback=reports.append):
            await c.call("EnableUser")
            assert await cmm.jog([400, 300, 300]) is None
            assert await cmm.jog([200, 200, 60]) == ("cube", "tip")   # crashes on the top
            await asyncio.sleep(0.05)
        assert reports and float(reports[0]["Y"]) < 400   # type: ignore[arg-type]
        x, y, z = await c.get_position()
        assert 102.0 < z < 102.01 + 100.0 and (x, y) != (400, 300)
    run(body, cmm)


def test_change_tool_into_the_part_is_a_crash_and_can_back_out(box_cmm: MakeCMM) -> None:
    long_probe = ProbeSpec(tip_diameter_mm=4.0, stylus_length_mm=55.0,
                           stylus_diameter_mm=2.5, body_length_mm=60.0, body_diameter_mm=25.0)
    cmm = box_cmm(speed_factor=200.0,
                     tools={"Short": PROBE, "Long": long_probe})

    async def body(c: Client, cmm: VirtualCMM) -> None:
        await c.home()
        await c.goto(200, 200, 104)                      # tip 2 mm above the cube's top
        with pytest.raises(IppError) as exc:
            await c.change_tool("Long")                  # 5 mm longer: into the cube
        assert exc.value.error.code == 2504
        await c.clear_all_errors()
        assert await c.get_prop("Tool.Name") == "Long"   # it is mounted
        for deeper in ((200, 200, 90), (230, 200, 99)):   # down or sideways: a crash
            with pytest.raises(IppError):
                await c.goto(*deeper)
            await c.clear_all_errors()
        await c.goto(200, 200, 200)                      # backing out upward is allowed
        assert cmm.in_contact() is None
    run(body, cmm)


def test_ptmeas_on_a_sphere_reports_the_radial_normal(tmp_path: Path) -> None:
    """Probing along a direction that is not the surface normal: contact where the tip
    sphere first touches, IJK the true normal there (not the probing direction)."""
    centre = np.array([300.0, 300.0, 100.0])
    scene = scene_from_dict({"units": "mm", "probe": PROBE.to_dict(), "object": [
        {"name": "ball", "sphere_mm": 25.0, "translation_mm": centre.tolist()}]},
        file=tmp_path / "scene.toml")
    cmm = VirtualCMM(scene, speed_factor=500.0)

    async def body(c: Client, cmm: VirtualCMM) -> None:
        await c.home()
        await c.goto(310, 300, 250)
        await c.call("OnPtMeasReport", *[prop(p) for p in ("X", "Y", "Z", "IJK")])
        # straight down, 10 mm off the ball's axis: the contact is off the pole
        res = await c.ptmeas(310, 300, 123, ijk=(0, 0, 1))
        p = np.array([res["X"], res["Y"], res["Z"]], dtype=float)
        assert p[:2] == pytest.approx([310, 300], abs=1e-9)
        assert np.linalg.norm(p - centre) == pytest.approx(27.0, abs=1e-5)
        normal = (p - centre) / 27.0
        assert np.array(res["IJK"], dtype=float) == pytest.approx(normal, abs=1e-5)
        assert normal[0] > 0.3                            # clearly not the probing direction
    run(body, cmm)


@pytest.mark.parametrize(("command", "code"), [
    ("PtMeas(X(1), IJK(0, 0, 0))", 1010),
    ("GoTo(Tool.A(200))", 2505),
    ("AlignTool(0, 0, 0, 10)", 1010),
    ("AlignTool(0, 0, 2, 10)", 502),                 # NIST: unit vectors only
    ('FindTool("Nope")', 1502),
    ('ChangeTool("UnDefTool")', 1502),
    ("SetCsyTransformation(MachineCsy, 0, 0, 0, 0, 0, 0)", 509),
    ("SetCsyTransformation(PartCsy, 0, 0, -1e309, 0, 0, 0)", 509),   # the model's checks
    ("SetCsyTransformation(PartCsy, 1E+300, 0, 0, 0, 0, 0)", 509),
    ("SetCsyTransformation(PartCsy, 0, 0, 0, 190, 0, 0)", 1007),
    ("GetProp(Tool.PtMeasPar.Speed())", None),       # fine with a probe ...
    ("GetErrorInfo(9999)", 504),                     # a warning, no text
])
def test_bad_arguments_get_their_error(command: str, code: int | None) -> None:
    cmm = VirtualCMM(speed_factor=200.0)

    async def body(c: Client, cmm: VirtualCMM) -> None:
        await c.home()
        tr = await c.send_raw(f"00100 {command}")
        try:
            await tr.wait(10)
            codes = [w.code for w in tr.warnings]
        except IppError as exc:
            codes = [exc.error.code]
        assert codes == ([] if code is None else [code])
        await c.clear_all_errors()
        await c.goto(100, 100, 300)                  # nothing left the machine unusable
    run(body, cmm)


def test_notool_has_no_ptmeaspar() -> None:
    cmm = VirtualCMM(speed_factor=200.0, tool="NoTool")

    async def body(c: Client, cmm: VirtualCMM) -> None:
        with pytest.raises(IppError) as exc:
            await c.get_prop("Tool.PtMeasPar.Speed")
        assert exc.value.error.code == 510
        await c.clear_all_errors()
        assert await c.get_prop("Tool.GoToPar.Speed") == 100.0
    run(body, cmm)


def test_scan_on_line_follows_the_surface(box_cmm: MakeCMM) -> None:
    cmm = box_cmm(speed_factor=500.0)

    async def body(c: Client, cmm: VirtualCMM) -> None:
        await c.home()
        await c.goto(170, 200, 130)
        tr = await c.call("ScanOnLine", *[number(v) for v in
                                           (170, 200, 100, 230, 200, 100, 0, 0, 1, 5)])
        nums = [a.value for line in [tr.items] for a in line]  # type: ignore[union-attr]
        pts = np.array(nums).reshape(-1, 4)                    # X, Y, Z, Q (default format)
        assert len(pts) == 13                                  # 0, 5, ..., 60 mm
        assert pts[:, 0] == pytest.approx(np.arange(170, 231, 5.0))
        assert pts[:, 1] == pytest.approx(200.0)
        assert pts[:, 2] == pytest.approx(102.0, abs=1e-5)     # tip centre r above the top
        assert np.all(pts[:, 3] == 0)
        assert await c.get_position() == pytest.approx((230, 200, 105.0), abs=1e-3)  # retract
        with pytest.raises(IppError) as exc:                   # runs off the edge (x = 250)
            await c.call("ScanOnLine", *[number(v) for v in
                                         (230, 200, 100, 280, 200, 100, 0, 0, 1, 5)])
        assert exc.value.error.code == 1006
        await c.clear_all_errors()
    run(body, cmm)


def test_scan_without_surface_searches_to_the_end_like_ptmeas(tmp_path: Path) -> None:
    """The scan's implicit PtMeas finding nothing runs on to S = P - Search n, then 1006
    (the model's search step), with every part but the tip checked on the way: a
    horizontal stylus lying over a bar the tip misses is a crash, not 1006 (F11)."""
    data = {"units": "mm", "probe": PROBE.to_dict(),
            "object": [{"name": "bar", "box_mm": [10.0, 100.0, 100.0],
                        "translation_mm": [155.0, 200.0, 50.0]}]}
    cmm = VirtualCMM(scene_from_dict(data, file=tmp_path / "scene.toml"), speed_factor=500.0)
    line = (400, 200, 100, 400, 230, 100, 0, 0, 1, 5)

    async def body(c: Client, cmm: VirtualCMM) -> None:
        await c.home()
        await c.goto(400, 200, 130)
        with pytest.raises(IppError) as exc:             # nothing below: searched to S
            await c.call("ScanOnLine", *[number(v) for v in line])
        assert exc.value.error.code == 1006
        await c.clear_all_errors()
        assert await c.get_position() == pytest.approx((400, 200, 95.0), abs=1e-3)
        await c.goto(140, 200, 300)
        await c.goto(a=90.0, b=90.0)                     # the stylus points along +X
        await c.goto(140, 200, 130)                      # over the bar, the body beyond it
        with pytest.raises(IppError) as exc:
            await c.call("ScanOnLine", *[number(v) for v in
                                         (140, 200, 100, 140, 230, 100, 0, 0, 1, 5)])
        assert exc.value.error.code == 2504
        assert cmm.last_collision == ("bar", "stylus")
    run(body, cmm)


def test_scan_on_circle_outer_cylinder_and_plane(tmp_path: Path) -> None:
    data = {"units": "mm", "probe": PROBE.to_dict(), "object": [
        {"name": "cube", "box_mm": [100.0, 100.0, 100.0], "translation_mm": [200, 200, 50]},
        {"name": "pin", "cylinder_mm": [20.0, 80.0], "translation_mm": [400, 400, 40]}]}
    cmm = VirtualCMM(scene_from_dict(data, file=tmp_path / "scene.toml"), speed_factor=500.0)

    def points(tr: Any) -> np.ndarray:
        return np.array([a.value for a in tr.items]).reshape(-1, 4)

    async def body(c: Client, cmm: VirtualCMM) -> None:
        await c.home()
        await c.goto(430, 400, 200)
        await c.goto(430, 400, 50)
        # outer cylinder (sfa 0): a quarter turn at z = 50, 5 mm steps
        tr = await c.call("ScanOnCircle", *[number(v) for v in
                                             (400, 400, 50, 420, 400, 50, 0, 0, 1, 90, 0, 5)])
        pts = points(tr)
        assert len(pts) == 8                                   # 0, 5, ..., 30, and the end
        radial = np.linalg.norm(pts[:, :2] - [400, 400], axis=1)
        assert radial == pytest.approx(22.0, abs=1e-5)         # cylinder radius + tip radius
        assert pts[:, 2] == pytest.approx(50.0)
        assert pts[-1, :2] == pytest.approx([400, 422], abs=1e-5)   # turned +90 deg about +Z
        # plane (sfa 90): a half circle on the cube's top, radius 20
        await c.goto(z=200)
        await c.goto(220, 200, 200)
        tr = await c.call("ScanOnCircle", *[number(v) for v in
                                             (200, 200, 100, 220, 200, 100, 0, 0, 1, 180, 90,
                                              10)])
        pts = points(tr)
        assert pts[:, 2] == pytest.approx(102.0, abs=1e-5)
        assert np.linalg.norm(pts[:, :2] - [200, 200], axis=1) == pytest.approx(20.0)
    run(body, cmm)
