"""scene.toml loading (docs/formats/scene.md), probe and machine files."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh

from cmmvision.collision.machine import load_machine
from cmmvision.collision.probe import ProbeSpec, head_direction
from cmmvision.collision.scene import load_mesh, load_scene
from cmmvision.exceptions import InputError

ROOT = Path(__file__).resolve().parents[2]
DEMO = ROOT / "collision" / "demo" / "scene.toml"


def _write(tmp_path: Path, text: str, name: str = "scene.toml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def _cube(tmp_path: Path, name: str = "cube.stl") -> Path:
    path = tmp_path / name
    trimesh.creation.box([10, 10, 10]).export(path)
    return path


def test_load_scene_demo_objects_probe_machine_marker():
    scene = load_scene(DEMO)
    names = [o.name for o in scene.objects]
    assert names == ["fixture-plate", "bracket", "clamp", "pin", "riser-block"]
    assert scene.probe.name == "tp20-std" and scene.probe.tip_diameter_mm == 4.0
    assert scene.safety.clearance_mm == 2.0 and scene.safety.stop_mm == 0.5
    assert scene.machine is not None and scene.machine.name == "bridge-700x1000x660"
    plate = scene.object("fixture-plate")
    assert plate.kind == "mesh" and plate.mesh.is_watertight
    assert plate.marker is not None and plate.marker.id == 7 and plate.marker.rests_on_table
    np.testing.assert_allclose(plate.pose.translation, [350, 500, 0])
    pin = scene.object("pin")
    assert pin.kind == "cylinder" and pin.params == (10.0, 80.0)
    corners = plate.marker.corners_object_mm()
    np.testing.assert_allclose(corners[0], [-110.0, 100.0, 15.0])  # (-s/2, s/2) + (-90, 80)


def test_load_scene_pose_euler_convention(tmp_path):
    _cube(tmp_path)
    p = _write(tmp_path, '[[object]]\nname = "c"\nmesh = "cube.stl"\n'
                         'translation_mm = [1.0, 2.0, 3.0]\neuler_xyz_deg = [0.0, 0.0, 90.0]\n')
    obj = load_scene(p).objects[0]
    np.testing.assert_allclose(obj.pose.apply([1.0, 0.0, 0.0]), [1.0, 3.0, 3.0], atol=1e-12)
    assert load_scene(p).tracking.max_height_mm == 300.0


@pytest.mark.parametrize(("text", "match"), [
    ('[[object]]\nname = "c"\nmesh = "cube.stl"\ncolour = 3\n', r"object\[0\]\.colour"),
    ('[safety]\nclearance_mm = 1.0\nstop_mm = 2.0\n', r"\[safety\].*stop_mm"),
    ('[safety]\nclearence_mm = 1.0\n', r"\[safety\]\.clearence_mm"),
    ('[[object]]\nname = "c"\nmesh = "missing.stl"\n', r"object 'c'\.mesh: mesh file not found"),
    ('[[object]]\nname = "c"\nmesh = "cube.stl"\ntranslation_mm = [1.0, 2.0]\n',
     r"object 'c'\.translation_mm"),
    ('[[object]]\nname = "c"\nmesh = "cube.stl"\neuler_xyz_deg = ["a", 0, 0]\n',
     r"object 'c'\.euler_xyz_deg"),
    ('[[object]]\nname = "c"\nbox_mm = [1.0, 2.0, 3.0]\nsphere_mm = 2.0\n', r"2 shapes"),
    ('[[object]]\nname = "table"\nbox_mm = [1.0, 2.0, 3.0]\n', r"reserved"),
    ('[[object]]\nname = "c"\nbox_mm = [1.0, -2.0, 3.0]\n', r"object 'c'\.box_mm"),
    ('[probe]\ntip_diameter_mm = "4"\n', r"\[probe\]\.tip_diameter_mm"),
    ('[probe]\nhead_angles_deg = [1.0]\n', r"\[probe\]\.head_angles_deg"),
    ('[[object]]\nname = "c"\nmesh = "cube.stl"\n[object.marker]\ndictionary = "DICT_NOPE"\n'
     'id = 1\nsize_mm = 20.0\n', r"marker\.dictionary"),
    ('[[object]]\nname = "c"\nmesh = "cube.stl"\n[[object]]\nname = "c"\nsphere_mm = 1.0\n',
     r"duplicate"),
    ('[machine]\nfile = "nope.toml"\n', r"\[machine\]\.file"),
    ('units = "inch"\n', r"units"),
    ('[[object]\n', r"not valid TOML"),
])
def test_load_scene_rejects_bad_input_naming_the_key(tmp_path, text, match):
    _cube(tmp_path)
    p = _write(tmp_path, text)
    with pytest.raises(InputError, match=match) as info:
        load_scene(p)
    assert str(p) in str(info.value)


def test_load_mesh_repairs_or_rejects_open_meshes(tmp_path):
    box = trimesh.creation.box([10, 10, 10])
    # duplicated vertices (unmerged STL soup) are merged into a closed solid
    soup = trimesh.Trimesh(box.vertices[box.faces].reshape(-1, 3),
                           np.arange(36).reshape(-1, 3), process=False)
    soup.export(tmp_path / "soup.stl")
    assert load_mesh(tmp_path / "soup.stl").is_watertight
    # one missing triangle is filled
    trimesh.Trimesh(box.vertices, box.faces[1:], process=False).export(tmp_path / "hole.stl")
    assert load_mesh(tmp_path / "hole.stl").is_watertight
    # a single open sheet cannot be repaired into a solid
    sheet = trimesh.Trimesh([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0], [2, 2, 1]],
                            [[0, 1, 2], [1, 3, 2], [3, 4, 2]], process=False)
    sheet.export(tmp_path / "sheet.stl")
    with pytest.raises(InputError, match="not watertight"):
        load_mesh(tmp_path / "sheet.stl")
    (tmp_path / "bad.xyz").write_text("1 2 3\n")
    with pytest.raises(InputError, match="unsupported mesh format"):
        load_mesh(tmp_path / "bad.xyz")


@pytest.mark.parametrize("suffix", [".obj", ".ply", ".off", ".glb"])
def test_load_mesh_formats(tmp_path, suffix):
    box = trimesh.creation.box([10, 20, 30])
    path = tmp_path / f"b{suffix}"
    box.export(path)
    m = load_mesh(path)
    assert m.is_watertight and m.volume == pytest.approx(6000.0)


def test_probe_file_is_merged_with_scene_keys(tmp_path):
    probe = _write(tmp_path, 'tip_diameter_mm = 3.0\nstylus_length_mm = 40.0\n', "p.toml")
    p = _write(tmp_path, f'[probe]\nfile = "{probe.name}"\nstylus_length_mm = 70.0\n')
    spec = load_scene(p).probe
    assert spec.tip_diameter_mm == 3.0 and spec.stylus_length_mm == 70.0


def test_head_direction_matches_formats_examples():
    np.testing.assert_allclose(head_direction([0, 0]), [0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(head_direction([90, 0]), [0, -1, 0], atol=1e-12)
    np.testing.assert_allclose(head_direction([90, 90]), [1, 0, 0], atol=1e-12)


def test_probe_parts_stack_along_the_axis():
    spec = ProbeSpec(extension_length_mm=30.0, extension_diameter_mm=8.0)
    parts = spec.parts()
    assert [p.name for p in parts] == ["tip", "stylus", "extension", "body"]
    assert parts[2].start_mm == 50.0 and parts[2].end_mm == 80.0
    assert parts[3].end_mm == spec.total_length_mm == 140.0
    np.testing.assert_allclose(spec.pivot_mm([0, 0, 0], [90, 90]), [140, 0, 0], atol=1e-9)


def test_machine_file_parts_and_travel():
    m = load_machine(ROOT / "models" / "cmm" / "bridge.toml")
    names = [p.name for p in m.parts]
    assert names == ["head", "ram", "carriage", "beam", "left-leg", "right-leg"]
    np.testing.assert_allclose(m.travel_mm[:, 1] - m.travel_mm[:, 0], [700, 1000, 660])
    ram = m.parts[1]
    np.testing.assert_allclose(ram.center_at(np.array([100.0, 200.0, 300.0])), [100, 200, 820])
    beam = m.parts[3]
    np.testing.assert_allclose(beam.center_at(np.array([100.0, 200.0, 300.0])),
                               [350, 30, 1100])
    assert m.within_travel(np.array([10.0, 10.0, 200.0]))
    assert not m.within_travel(np.array([10.0, 10.0, 20.0]))


def test_machine_file_errors(tmp_path):
    p = _write(tmp_path, 'travel_mm = [[0, 1], [0, 1]]\nhome_mm = [0, 0, 0]\n', "m.toml")
    with pytest.raises(InputError, match="travel_mm"):
        load_machine(p)
    p = _write(tmp_path, 'travel_mm = [[0, 1], [0, 1], [0, 1]]\nhome_mm = [0, 0, 0]\n'
                         '[[part]]\nname = "r"\nbox_mm = [1, 1, 1]\nfollows = "xw"\n', "m.toml")
    with pytest.raises(InputError, match=r"part 'r'\.follows"):
        load_machine(p)


def test_scene_cameras_parsed_with_paths_relative_to_the_scene(tmp_path):
    sub = tmp_path / "cell"
    sub.mkdir()
    (sub / "frames").mkdir()
    p = _write(sub, '[[camera]]\nname = "top"\ncalibration = "cal/top.json"\nsource = "0"\n'
                    'reference = "empty_top.png"\n'
                    '[[camera]]\nname = "side"\ncalibration = "../side.json"\nsource = "frames"\n'
                    '[[camera]]\nname = "sim-3"\ncalibration = "c3.json"\nsource = "sim"\n'
                    '[[camera]]\nname = "bare"\ncalibration = "c4.json"\n')
    scene = load_scene(p)
    assert [c.name for c in scene.cameras] == ["top", "side", "sim-3", "bare"]
    top, side, sim, bare = scene.cameras
    assert top.calibration == (sub / "cal" / "top.json").resolve()
    assert top.source == "0" and top.reference == (sub / "empty_top.png").resolve()
    assert side.calibration == (tmp_path / "side.json").resolve()
    assert side.source == str((sub / "frames").resolve()) and side.reference is None
    assert sim.source == "sim" and bare.source is None and bare.index == 3
    assert scene.camera("side") is side
    with pytest.raises(KeyError):
        scene.camera("front")
    assert load_scene(DEMO).cameras == ()


@pytest.mark.parametrize(("text", "match"), [
    ('[[camera]]\ncalibration = "a.json"\n', r"camera\[0\]\.name: missing key \(expected"),
    ('[[camera]]\nname = "a b"\ncalibration = "a.json"\n',
     r"camera\[0\]\.name: bad value 'a b' \(expected a name of letters"),
    ('[[camera]]\nname = 3\ncalibration = "a.json"\n', r"camera\[0\]\.name: bad value 3"),
    ('[[camera]]\nname = "top"\n',
     r"camera 'top'\.calibration: missing key \(expected the camera's calibration\.json"),
    ('[[camera]]\nname = "top"\ncalibration = 5\n',
     r"camera 'top'\.calibration: bad value 5 \(expected a path"),
    ('[[camera]]\nname = "top"\ncalibration = "a.json"\nsource = true\n',
     r"camera 'top'\.source: bad value True \(expected a device index"),
    ('[[camera]]\nname = "top"\ncalibration = "a.json"\nsource = -1\n',
     r"camera 'top'\.source: bad value -1"),
    ('[[camera]]\nname = "top"\ncalibration = "a.json"\nreference = ""\n',
     r"camera 'top'\.reference: bad value ''"),
    ('[[camera]]\nname = "top"\ncalibration = "a.json"\nlens = "x"\n',
     r"camera\[0\]\.lens: unknown key 'lens' \(expected one of calibration, name, reference, "
     r"source, watch\)"),
    ('[[camera]]\nname = "top"\ncalibration = "a.json"\n'
     '[[camera]]\nname = "top"\ncalibration = "b.json"\n',
     r"camera\[1\]\.name: duplicate camera name 'top' \(expected unique names\)"),
    ('camera = "top"\n', r"camera: not an array of tables \(expected \[\[camera\]\] tables\)"),
])
def test_scene_cameras_reject_bad_input_naming_the_key(tmp_path, text, match):
    p = _write(tmp_path, text)
    with pytest.raises(InputError, match=match) as info:
        load_scene(p)
    assert str(p) in str(info.value)


def test_scene_camera_source_as_integer_is_a_device_index(tmp_path):
    p = _write(tmp_path, '[[camera]]\nname = "top"\ncalibration = "a.json"\nsource = 1\n')
    assert load_scene(p).cameras[0].source == "1"
