"""``cmmvision replay`` and the recording summary, on small recordings made here."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from cmmvision.cli import run
from cmmvision.viz import replay as replay_mod
from cmmvision.viz.replay import summarize_recording, viewer_available, viewer_command
from cmmvision.viz.rerun_log import Recorder


def _recording(path: Path, *, demo: bool = False) -> Path:
    with Recorder("cmmvision-test", path) as rec:
        rec.text("events", "calibration (cone): F_RT 0.1234 um, RMS 0.0150 px")
        for k, (kind, value) in enumerate([("move", 12.5), ("probing", 0.2), ("move", 3.25),
                                           ("refused", 0.0)]):
            rec.set_time("cmm_time", seconds=float(k))
            rec.scalar(f"metrics/clearance_mm/{kind}", value)
        rec.set_time("frame", sequence=0)
        rec.image("world/camera/image", np.zeros((8, 8), np.uint8))
        rec.text("events", "00021 GoTo refused: Predicted collision: tip would hit unknown-1",
                 level="WARN")
        rec.text("events", "world stale: camera blind", level="WARN")
        rec.text("other", "00099 GoTo refused: not an event of the session")
        if demo:
            doc = {"ok": True, "moves_checked": 3, "calibration": {"f_rt_um": 0.5,
                                                                   "rms_px": 0.02}}
            rec.document("summary", "# demo\n\n```json\n" + json.dumps(doc) + "\n```\n")
    return path


def test_summarize_recording_events_refusals_clearance(tmp_path: Path) -> None:
    s = summarize_recording(_recording(tmp_path / "a.rrd"))
    texts = sorted(t for _, t in s.events)
    assert texts[0].startswith("00021 GoTo refused") and texts[1].startswith("calibration (cone)")
    assert len(s.events) == 3 and s.levels == {"INFO": 1, "WARN": 2}
    assert s.refused == ["00021 GoTo refused: Predicted collision: tip would hit unknown-1"]
    # refused moves and probing are not clearances kept
    assert s.min_clearance_mm == pytest.approx(3.25)
    assert s.calibration == {"f_rt_um": pytest.approx(0.1234), "rms_px": pytest.approx(0.015)}
    assert s.camera_frames is True
    assert s.demo is None
    assert {"cmm_time", "frame"} <= set(s.timelines)


def test_summarize_recording_prefers_the_demo_document(tmp_path: Path) -> None:
    s = summarize_recording(_recording(tmp_path / "d.rrd", demo=True))
    assert s.demo is not None and s.demo["moves_checked"] == 3
    assert s.calibration == {"f_rt_um": 0.5, "rms_px": 0.02}


def test_replay_summary_text(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = _recording(tmp_path / "a.rrd")
    assert run(["replay", str(path), "--summary", "--max-events", "1"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0].startswith(f"recording {path}: ")
    assert "events: 3 (1 INFO, 2 WARN)" in out
    assert "calibration: F_RT 0.1234 um, RMS 0.015 px" in out
    assert "refused moves: 1" in out
    assert "minimum clearance: 3.250 mm" in out
    assert out[-2] == "events (last 1):"
    assert out[-1].startswith("  [")
    assert sum(line.startswith("  [") for line in out) == 1


def test_replay_json(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = _recording(tmp_path / "a.rrd")
    assert run(["replay", str(path), "--json"]) == 0
    got = json.loads(capsys.readouterr().out)
    assert got["min_clearance_mm"] == pytest.approx(3.25)
    assert got["event_levels"] == {"INFO": 1, "WARN": 2}
    assert got["recording"] == str(path)


def test_replay_opens_the_viewer_with_a_display(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    path = _recording(tmp_path / "a.rrd")
    opened: list[Path] = []
    monkeypatch.setenv("DISPLAY", ":99")
    monkeypatch.setattr(replay_mod, "open_viewer", lambda p: opened.append(p) or 4242)
    assert run(["replay", str(path)]) == 0
    assert opened == [path]
    captured = capsys.readouterr()
    assert captured.out == ""
    assert "viewer started (pid 4242)" in captured.err
    # --summary never opens it
    assert run(["replay", str(path), "--summary"]) == 0
    assert opened == [path]


def test_replay_without_a_display_prints_the_summary(tmp_path: Path,
                                                     monkeypatch: pytest.MonkeyPatch,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    path = _recording(tmp_path / "a.rrd")
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setattr(replay_mod.sys, "platform", "linux")
    monkeypatch.setattr(replay_mod, "open_viewer",
                        lambda p: pytest.fail("the viewer must not open without a display"))
    assert run(["replay", str(path)]) == 0
    assert "refused moves: 1" in capsys.readouterr().out


def test_replay_bad_input(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert run(["replay", str(tmp_path / "missing.rrd")]) == 2
    assert "missing.rrd" in capsys.readouterr().err
    junk = tmp_path / "junk.rrd"
    junk.write_bytes(b"not a recording at all")
    assert run(["replay", str(junk), "--summary"]) == 2
    assert "not a readable rerun recording" in capsys.readouterr().err


def test_viewer_available() -> None:
    assert viewer_available({"DISPLAY": ":0"}, "linux")
    assert viewer_available({"WAYLAND_DISPLAY": "wayland-0"}, "linux")
    assert not viewer_available({}, "linux")
    assert not viewer_available({"DISPLAY": ""}, "linux")
    assert viewer_available({}, "darwin") and viewer_available({}, "win32")


def test_viewer_command_is_the_venv_rerun(tmp_path: Path) -> None:
    cmd = viewer_command(tmp_path / "x.rrd")
    assert Path(cmd[0]).name == "rerun" and cmd[1] == str(tmp_path / "x.rrd")
