"""Sessions of several cameras: reading, calibrating each camera, relative poses."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from cmmvision.calibration.multicam import relative_pose
from cmmvision.calibration.pipeline import calibrate_cameras
from cmmvision.calibration.registration import pose_error
from cmmvision.calibration.result import Calibration, load_calibration
from cmmvision.calibration.session import load_session, load_truth
from cmmvision.cli import run
from cmmvision.exceptions import InputError
from cmmvision.frames import RigidTransform
from cmmvision.sim.sessions import load_preset, simulate_session


@pytest.fixture(scope="module")
def two(tmp_path_factory):
    """A two-camera session: 1 group x 7 positions, every position seen by both."""
    root = tmp_path_factory.mktemp("multicam") / "two"
    simulate_session("two-cameras", root, seed=3, groups=1, positions=7)
    return root


def _write(root, toml, csv, cameras=("top", "side"), *, camera):
    root.mkdir(exist_ok=True)
    (root / "session.toml").write_text(toml)
    for name in cameras:
        camera.save(root / f"{name}.yaml")
    (root / "spheres.csv").write_text(csv)
    return root


MULTI_TOML = 'points = "spheres.csv"\n[cameras]\ntop = "top.yaml"\nside = "side.yaml"\n' \
             '[target]\ndiameter_mm = 25.0\n'


def _rows(camera, n, group=0, start=0):
    return "".join(f"images/{camera}{k}.png,{group},{camera},{k}.0,2.0,3.0\n"
                   for k in range(start, start + n))


def test_session_cameras_rows_name_their_camera(tmp_path, paper_camera):
    csv = "image,group,camera,x_mm,y_mm,z_mm\n" + _rows("top", 6) + _rows("side", 7)
    sess = load_session(_write(tmp_path / "s", MULTI_TOML, csv, camera=paper_camera))
    assert sess.camera_names == ["top", "side"]
    assert [r.camera for r in sess.rows] == ["top"] * 6 + ["side"] * 7
    top, side = sess.split()
    assert top.camera_name == "top" and len(top.rows) == 6 and top.problem is None
    assert side.camera_name == "side" and [r.line for r in side.rows] == list(range(8, 15))
    assert side.camera_path == tmp_path / "s" / "side.yaml" and not side.cameras


@pytest.mark.parametrize(("toml", "csv", "match"), [
    (MULTI_TOML, "image,group,camera,x_mm,y_mm,z_mm\n" + _rows("top", 6) +
     "images/f.png,0,front,1,2,3\n",
     r"spheres\.csv: line 8: unknown camera 'front' \(expected one of top, side"),
    (MULTI_TOML, "image,group,camera,x_mm,y_mm,z_mm\n" + _rows("top", 6) +
     "images/f.png,0,,1,2,3\n", r"spheres\.csv: line 8: no camera \(expected one of top"),
    (MULTI_TOML, "image,group,x_mm,y_mm,z_mm\nimages/a.png,0,1,2,3\n",
     r"spheres\.csv: line 1: missing column camera \(expected a camera column"),
    ('camera = "top.yaml"\n[target]\ndiameter_mm = 25.0\n',
     "image,group,camera,x_mm,y_mm,z_mm\n" + _rows("top", 6),
     r"line 1: a camera column in a session of one camera"),
    ('camera = "top.yaml"\n' + MULTI_TOML, "image,x_mm,y_mm,z_mm\n",
     r"session\.toml: camera: both camera and \[cameras\]"),
    ('points = "spheres.csv"\n[cameras]\n"a b" = "top.yaml"\n[target]\ndiameter_mm = 25.0\n',
     "image,x_mm,y_mm,z_mm\n", r"\[cameras\]\.a b: bad camera name 'a b'"),
    ('points = "spheres.csv"\n[cameras]\ntop = 3\n[target]\ndiameter_mm = 25.0\n',
     "image,x_mm,y_mm,z_mm\n", r"\[cameras\]\.top: bad value 3"),
    ('points = "spheres.csv"\ncameras = 1\n[target]\ndiameter_mm = 25.0\n',
     "image,x_mm,y_mm,z_mm\n", r"\[cameras\]: not a table of cameras"),
])
def test_session_cameras_bad_input_names_the_line_or_key(tmp_path, paper_camera, toml, csv,
                                                         match):
    root = _write(tmp_path / "s", toml, csv, camera=paper_camera)
    with pytest.raises(InputError, match=match):
        load_session(root)


def test_session_camera_with_too_few_rows_fails_alone(tmp_path, paper_camera):
    csv = ("image,group,camera,x_mm,y_mm,z_mm\n" + _rows("top", 6) + _rows("side", 6)
           + _rows("side", 4, group=1, start=6))
    sess = load_session(_write(tmp_path / "s", MULTI_TOML, csv, camera=paper_camera))
    top, side = sess.split()
    assert top.problem is None
    assert side.problem is not None and "line 14: camera 'side' has 4 rows in group 1" \
        in side.problem


def test_session_one_camera_table_needs_no_column(tmp_path, paper_camera):
    toml = 'points = "spheres.csv"\n[cameras]\ntop = "top.yaml"\n[target]\ndiameter_mm = 25.0\n'
    csv = "image,x_mm,y_mm,z_mm\n" + "".join(f"images/{k}.png,{k},0,0\n" for k in range(6))
    sess = load_session(_write(tmp_path / "s", toml, csv, ("top",), camera=paper_camera))
    (only,) = sess.split()
    assert only.camera_name == "top" and len(only.rows) == 6


def test_calibrate_cameras_each_camera_near_truth(two):
    sess = load_session(two)
    truth = load_truth(two)
    assert set(truth.cameras) == {"front", "side"}
    results = calibrate_cameras(sess)
    assert [r.name for r in results] == ["front", "side"]
    for r in results:
        assert isinstance(r.calibration, Calibration) and r.calibration.camera_name == r.name
        t = truth.for_camera(r.name)
        assert len(t.observations) == 7 and len(r.session.rows) == 7
        rot, tr = pose_error(r.calibration.cmm2camera, t.cmm2camera)
        std = np.sqrt(np.diag(r.calibration.covariance))
        assert rot < 1e-4 and tr < 0.05
        assert tr < 5 * np.linalg.norm(std[3:])  # the error within its uncertainty
    rel = relative_pose("front", results[0].calibration, "side", results[1].calibration)
    true_rel = truth.cameras["side"][1] @ truth.cameras["front"][1].inverse()
    rot, tr = pose_error(rel.a2b, true_rel)
    assert rot < 1e-4 and tr < 0.05
    assert tr < 5 * np.linalg.norm(rel.std[3:])


def test_relative_pose_covariance_matches_monte_carlo(paper_camera, rng):
    a = RigidTransform.from_euler_xyz([1.57, -0.01, 0.0], [-94.0, -395.0, 446.0])
    b = RigidTransform.from_euler_xyz([-2.07, 0.78, 2.78], [-46.0, -417.0, 655.0])
    ca = np.diag([1e-10, 2e-10, 1e-10, 1e-6, 4e-6, 1e-6])
    cb = np.diag([3e-10, 1e-10, 2e-10, 2e-6, 1e-6, 9e-6])
    rel = relative_pose("a", Calibration(a, paper_camera, "cone", None, 0.0, covariance=ca),
                        "b", Calibration(b, paper_camera, "cone", None, 0.0, covariance=cb))
    samples = []
    for _ in range(4000):
        pa = np.concatenate([a.euler_xyz_rad, a.translation]) + rng.multivariate_normal(
            np.zeros(6), ca)
        pb = np.concatenate([b.euler_xyz_rad, b.translation]) + rng.multivariate_normal(
            np.zeros(6), cb)
        ab = RigidTransform.from_euler_xyz(pb[:3], pb[3:]) @ \
            RigidTransform.from_euler_xyz(pa[:3], pa[3:]).inverse()
        samples.append(np.concatenate([ab.euler_xyz_rad, ab.translation]))
    std_mc = np.std(np.array(samples), axis=0)
    np.testing.assert_allclose(rel.std, std_mc, rtol=0.08)
    np.testing.assert_allclose(rel.a2b.as_matrix(), (b @ a.inverse()).as_matrix(), atol=1e-12)


def test_cli_calibrate_several_cameras_writes_one_file_each(two, tmp_path, capsys):
    code = run(["-q", "calibrate", str(two), "--out", str(tmp_path / "cal")])
    text = capsys.readouterr().out
    assert code == 0
    for name in ("front", "side"):
        path = tmp_path / "cal" / f"calibration_{name}.json"
        assert f"camera {name}: wrote {path}" in text
        data = json.loads(path.read_text())
        assert data["status"] == "ok" and data["camera_name"] == name
        assert data["camera"].endswith(f"two/{name}.yaml")
        assert len(data["observations"]) == 7
        assert all(o["image"].startswith(f"images/{name}/") for o in data["observations"])
        (rp,) = data["relative_poses"]
        assert (rp["from"], rp["to"]) == ("front", "side") and rp["baseline_std_mm"] > 0
        assert load_calibration(path).camera_name == name
    assert "front -> side" in text


def test_cli_calibrate_several_cameras_out_pattern_and_json(two, tmp_path, capsys,
                                                            check_recording):
    code = run(["-q", "--json", "calibrate", str(two), "--out", str(tmp_path / "c_{camera}.json"),
                "--rerun", str(tmp_path / "rec.rrd")])
    data = json.loads(capsys.readouterr().out)
    assert code == 0
    for name in ("front", "side"):  # one recording per camera
        check_recording(tmp_path / f"rec_{name}.rrd", "calibrate")
    assert [c["camera_name"] for c in data["cameras"]] == ["front", "side"]
    assert data["cameras"][1]["file"] == str(tmp_path / "c_side.json")
    assert (tmp_path / "c_front.json").is_file() and len(data["relative_poses"]) == 1


def test_cli_calibrate_several_cameras_one_file_name_is_refused(two, tmp_path, capsys):
    code = run(["-q", "calibrate", str(two), "--out", str(tmp_path / "cal.json")])
    assert code == 2
    err = capsys.readouterr().err
    assert "--out: one file name" in err and "{camera}" in err
    assert not (tmp_path / "cal.json").exists()


def test_cli_calibrate_camera_with_too_few_rows_fails_others_written(two, tmp_path, capsys):
    sess = shutil.copytree(two, tmp_path / "s")
    lines = (sess / "spheres.csv").read_text().splitlines(keepends=True)
    kept = [ln for ln in lines if not (",side," in ln and ("p05" in ln or "p06" in ln))]
    (sess / "spheres.csv").write_text("".join(kept))
    code = run(["-q", "calibrate", str(sess), "--out", str(tmp_path / "cal")])
    captured = capsys.readouterr()
    assert code == 1
    front = json.loads((tmp_path / "cal" / "calibration_front.json").read_text())
    side = json.loads((tmp_path / "cal" / "calibration_side.json").read_text())
    assert front["status"] == "ok" and "relative_poses" not in front
    assert side["status"] == "failed" and "camera 'side' has 5 rows in group 0" in side["error"]
    assert len(side["observations"]) == 5  # nothing lost: every row of the camera
    assert "camera side: calibration failed" in captured.err


def test_presets_several_cameras_load(tmp_path):
    p = load_preset("three-cameras")
    assert [c.name for c in p.cameras] == ["front", "side", "top"]
    assert p.camera is p.cameras[0].camera
    bad = tmp_path / "bad.toml"
    text = (p.source.read_text().replace('name = "side"', 'name = "front"'))
    bad.write_text(text)
    with pytest.raises(InputError, match=r"camera\[1\]\.name: bad or repeated name 'front'"):
        load_preset(bad)


def test_cli_check_works_per_camera(two, tmp_path, capsys):
    assert run(["-q", "calibrate", str(two), "--out", str(tmp_path / "cal")]) == 0
    capsys.readouterr()
    side = tmp_path / "cal" / "calibration_side.json"
    # the calibration names its camera: the session's side rows are checked against it
    assert run(["-q", "--json", "check", str(two), "--calibration", str(side)]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["passed"] is True and len(report["observations"]) == 7
    # the front rows against the side calibration: another camera, refused
    code = run(["-q", "check", str(two), "--calibration", str(side), "--camera", "front"])
    assert code == 2
    assert "front.yaml: the session's camera is not the calibration's camera" in \
        capsys.readouterr().err
    code = run(["-q", "check", str(two), "--calibration", str(side), "--camera", "back"])
    assert code == 2 and "--camera: no camera 'back' in the session" in capsys.readouterr().err


def _synthetic(preset, rng, n, cmm_noise_mm, px_sigma):
    """Two cameras' calibrations from exact centre images plus noise, and the truth."""
    from cmmvision.calibration.registration import register
    from cmmvision.calibration.result import ObservationResult

    lo, hi = preset.volume_min_mm, preset.volume_max_mm
    x_true = lo + rng.uniform(size=(n, 3)) * (hi - lo)
    y = x_true + rng.normal(scale=cmm_noise_mm, size=x_true.shape)
    cals = []
    for pc in preset.cameras:
        uv = pc.camera.project(pc.cmm2camera.apply(x_true)) + rng.normal(scale=px_sigma,
                                                                           size=(n, 2))
        cov = np.broadcast_to(np.eye(2) * px_sigma ** 2, (n, 2, 2)).copy()
        reg = register(y, uv, pc.camera, center_cov_px2=cov)
        obs = [ObservationResult(f"images/{pc.name}/{k}.png", 0, uv[k], None, 100,
                                 cmm_mm=y[k], center_cov_px2=cov[k]) for k in range(n)]
        cals.append((pc.name, Calibration(reg.cmm2camera, pc.camera, "cone", None, reg.rms_px,
                                          observations=obs, covariance=reg.covariance)))
    return cals, x_true, y


def test_joint_refinement_helps_when_the_cmm_is_noisy():
    from cmmvision.calibration.multicam import refine_jointly, relative_poses

    preset = load_preset("two-cameras")
    true_rel = preset.cameras[1].cmm2camera @ preset.cameras[0].cmm2camera.inverse()
    sep, jnt, pos_cmm, pos_joint = [], [], [], []
    for seed in range(5):
        rng = np.random.default_rng(seed)
        cals, x_true, y = _synthetic(preset, rng, 30, 0.02, 0.01)
        joint = refine_jointly(cals, 0.02)
        (rel,) = relative_poses(cals)
        sep.append(pose_error(rel.a2b, true_rel)[0])
        jnt.append(pose_error(joint.relative(0, 1).a2b, true_rel)[0])
        pos_cmm.append(np.linalg.norm(y - x_true, axis=1).mean())
        pos_joint.append(np.linalg.norm(joint.positions_mm - x_true, axis=1).mean())
    # two cameras triangulate the positions better than a 20 um CMM reads them
    assert np.mean(pos_joint) < 0.5 * np.mean(pos_cmm)
    assert np.mean(jnt) < 0.6 * np.mean(sep)


def test_joint_refinement_changes_nothing_with_an_exact_cmm():
    from cmmvision.calibration.multicam import refine_jointly

    preset = load_preset("two-cameras")
    cals, _, _ = _synthetic(preset, np.random.default_rng(7), 20, 0.0, 0.01)
    joint = refine_jointly(cals, 1e-6)
    for k, (_, cal) in enumerate(cals):
        rot, tr = pose_error(joint.poses[k], cal.cmm2camera)
        assert rot < 1e-7 and tr < 1e-5
        np.testing.assert_allclose(np.sqrt(np.diag(joint.camera_covariance(k))),
                                   np.sqrt(np.diag(cal.covariance)), rtol=0.05)


def test_cli_calibrate_joint_refinement_with_the_cmm_sigma(two, tmp_path, capsys):
    sess = shutil.copytree(two, tmp_path / "s")
    truth = load_truth(sess)
    rng = np.random.default_rng(11)
    lines = (sess / "spheres.csv").read_text().splitlines()
    by = {o.image: o.cmm_mm for o in truth.observations}
    noise: dict[tuple[float, ...], np.ndarray] = {}
    out = [lines[0]]
    for ln in lines[1:]:  # a 20 um CMM: one reading per position, in both cameras' rows
        image, group, cam = ln.split(",")[:3]
        x = by[image]
        e = noise.setdefault(tuple(x), rng.normal(scale=0.02, size=3))
        out.append(",".join([image, group, cam, *(f"{v:.6f}" for v in x + e)]))
    (sess / "spheres.csv").write_text("\n".join(out) + "\n")
    code = run(["-q", "calibrate", str(sess), "--out", str(tmp_path / "joint"),
                "--cmm-sigma-um", "20"])
    assert code == 0
    capsys.readouterr()
    assert run(["-q", "calibrate", str(sess), "--out", str(tmp_path / "sep")]) == 0
    for name in ("front", "side"):
        data = json.loads((tmp_path / "joint" / f"calibration_{name}.json").read_text())
        joint = data["registration"]["joint"]
        assert joint["cmm_sigma_um"] == 20 and joint["cameras"] == ["front", "side"]
        assert joint["positions"] == 7
        sep = json.loads((tmp_path / "sep" / f"calibration_{name}.json").read_text())
        assert joint["separate_cmm_to_camera"] == sep["cmm_to_camera"]
        cal = load_calibration(tmp_path / "joint" / f"calibration_{name}.json")
        rot, tr = pose_error(cal.cmm2camera, truth.cameras[name][1])
        assert rot < 5e-4 and tr < 0.2
        assert cal.cmm2camera.to_json() != sep["cmm_to_camera"]
    (rp,) = data["relative_poses"]
    assert rp["baseline_std_mm"] > 0
    one = tmp_path / "one"
    simulate_session("paper", one, seed=2, groups=1, positions=6)
    assert run(["-q", "calibrate", str(one), "--cmm-sigma-um", "5"]) == 2
    assert "--cmm-sigma-um: a session of one camera" in capsys.readouterr().err


def test_cli_simulate_session_of_several_cameras_says_so(tmp_path, capsys):
    out = tmp_path / "three"
    code = run(["-q", "simulate", "session", "--preset", "three-cameras", "--out", str(out),
                "--groups", "1", "--positions", "2"])
    assert code == 0
    assert capsys.readouterr().out.strip() == (
        f"{out}: 6 images from 3 cameras (front, side, top) in 1 groups (0 bad rows), "
        "preset three-cameras, seed 20252")
    truth = load_truth(out)
    for name in ("front", "side", "top"):
        t = truth.for_camera(name)
        assert [o.image for o in t.observations] == [f"images/{name}/g00_p00.png",
                                                     f"images/{name}/g00_p01.png"]
        assert (out / f"images/{name}/g00_p01.png").is_file()
    # one CMM point per position, the same in every camera's row
    rows = (out / "spheres.csv").read_text().splitlines()[1:]
    assert len({ln.split(",", 3)[3] for ln in rows}) == 2
