"""``cmmvision replay`` and the recording summary, on small recordings made here."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from cmmvision.cli import run
from cmmvision.viz import paths
from cmmvision.viz import replay as replay_mod
from cmmvision.viz.replay import summarize_recording, viewer_available, viewer_command
from cmmvision.viz.rerun_log import Recorder, log_event, log_move, log_refused


def _recording(path: Path, *, demo: bool = False) -> Path:
    with Recorder.for_command("guard", path) as rec:
        rec.scalar(paths.F_RT, 0.1234)
        rec.scalar(paths.RMS, 0.015)
        log_event(rec, "calibration (cone): F_RT 0.1234 um, RMS 0.0150 px")
        for k, (kind, value) in enumerate([("move", 12.5), ("probing", 0.2), ("move", 3.25),
                                           ("refused", 0.0)]):
            rec.set_time(paths.CMM_TIME, seconds=float(k))
            log_move(rec, k + 1, [[0.0, 0.0, 100.0], [10.0, 0.0, 100.0]],
                     status="collision" if kind == "refused" else "clear",
                     label=f"move {k}", clearance_mm=value, allowed=kind != "refused",
                     probing=kind == "probing")
        rec.set_time(paths.FRAME, sequence=0)
        rec.image(paths.CAMERA_IMAGE, np.zeros((8, 8), np.uint8))
        log_refused(rec, "00021 GoTo refused: Predicted collision: tip would hit unknown-1")
        log_event(rec, "world stale: camera blind", level="WARN")
        # event wording is never parsed: a text that looks like a refusal is an event
        log_event(rec, "00099 GoTo refused: F_RT 9.9 um, RMS 9.9 px")
        if demo:
            doc = {"ok": True, "moves_checked": 3, "calibration": {"f_rt_um": 0.5,
                                                                   "rms_px": 0.02}}
            rec.document(paths.SUMMARY, "# demo\n")
            rec.values(paths.SUMMARY, **{paths.SUMMARY_JSON_FIELD: json.dumps(doc)})
    return path


def test_summarize_recording_events_refusals_clearance(tmp_path: Path) -> None:
    s = summarize_recording(_recording(tmp_path / "a.rrd"))
    texts = sorted(t for _, t in s.events)
    assert texts[0].startswith("00021 GoTo refused") and texts[1].startswith("00099")
    assert len(s.events) == 4 and s.levels == {"INFO": 2, "WARN": 2}
    assert s.refused == ["00021 GoTo refused: Predicted collision: tip would hit unknown-1"]
    # refused moves and probing are not clearances kept
    assert s.min_clearance_mm == pytest.approx(3.25)
    assert s.clearances["move"].count == 2 and s.clearances["probing"].min_mm == 0.2
    assert s.clearances["refused"].count == 1 and "now" not in s.clearances
    assert s.calibration == {"f_rt_um": pytest.approx(0.1234), "rms_px": pytest.approx(0.015)}
    assert s.camera_frames is True
    assert s.demo is None and s.complete is True and s.notes == []
    assert s.application == "cmmvision-guard"
    assert {"cmm_time", "frame"} <= set(s.timelines)


def test_summarize_recording_prefers_the_demo_document(tmp_path: Path) -> None:
    s = summarize_recording(_recording(tmp_path / "d.rrd", demo=True))
    assert s.demo is not None and s.demo["moves_checked"] == 3
    assert s.calibration == {"f_rt_um": 0.5, "rms_px": 0.02}


def test_replay_summary_text(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = _recording(tmp_path / "a.rrd")
    assert run(["replay", str(path), "--summary", "--max-events", "1"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0].startswith(f"recording {path} (cmmvision-guard): ")
    assert "events: 4 (2 INFO, 2 WARN)" in out
    assert "calibration: F_RT 0.1234 um, RMS 0.015 px" in out
    assert ("checked moves: 2 let through (min clearance 3.250 mm); 1 probing (min clearance "
            "0.200 mm); 1 refused (min clearance 0.000 mm)") in out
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
    assert got["event_levels"] == {"INFO": 2, "WARN": 2}
    assert got["clearances"]["move"] == {"count": 2, "min_mm": 3.25}
    assert got["complete"] is True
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


# ------------------------------------------------- recordings without their footer

_WRITER = """
import sys, time
from cmmvision.viz import paths
from cmmvision.viz.rerun_log import Recorder, log_event, log_move, log_refused
rec = Recorder.for_command("guard", sys.argv[1])
for k in range(40):
    rec.set_time(paths.CMM_TIME, seconds=0.1 * k)
    log_move(rec, k + 1, [[0.0, 0.0, 100.0], [5.0, 0.0, 100.0]], status="clear",
             label=f"move {k}", clearance_mm=50.0 - k, allowed=True, probing=False)
    log_event(rec, f"event {k}")
log_refused(rec, "00041 GoTo refused: Predicted collision")
rec.flush()
print("flushed", flush=True)
time.sleep(600)
"""


def test_replay_summary_of_a_recording_killed_with_sigkill(tmp_path: Path,
                                                            capsys: pytest.CaptureFixture[str]
                                                            ) -> None:
    import signal
    import subprocess
    import sys

    path = tmp_path / "killed.rrd"
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    proc = subprocess.Popen([sys.executable, "-c", _WRITER, str(path)], stdout=subprocess.PIPE,
                            text=True, env=env)
    try:
        assert proc.stdout is not None and proc.stdout.readline().strip() == "flushed"
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    s = summarize_recording(path)
    assert s.complete is False and s.notes[0].startswith("incomplete: the file has no footer")
    assert s.clearances["move"].count == 40 and s.min_clearance_mm == pytest.approx(11.0)
    assert s.refused == ["00041 GoTo refused: Predicted collision"]
    assert len(s.events) == 41
    capsys.readouterr()
    assert run(["replay", str(path), "--summary", "--max-events", "0"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[1].startswith("incomplete: the file has no footer")
    assert "minimum clearance: 11.000 mm" in out


def test_replay_summary_of_a_recording_cut_inside_a_message(tmp_path: Path) -> None:
    whole = _recording(tmp_path / "whole.rrd")
    data = whole.read_bytes()
    cut = tmp_path / "cut.rrd"
    # past the data of the first moves, in the middle of a later message
    cut.write_bytes(data[: len(data) // 3])
    s = summarize_recording(cut)
    assert s.complete is False and any("inside a message" in n for n in s.notes)
    full = summarize_recording(whole)
    assert 0 < s.entities <= full.entities
    # what was read is what the whole file holds up to the cut, never more
    for kind, c in s.clearances.items():
        assert c.count <= full.clearances[kind].count


def _cmm_times(path: Path, entity: str) -> list[float]:
    """The cmm_time seconds of the rows logged to ``entity`` (rerun's own reader)."""
    from rerun.chunk import RrdReader

    times: list[float] = []
    for ch in RrdReader(str(path)).store().stream():
        if ch.entity_path.lstrip("/") == entity and "cmm_time" in ch.timeline_names:
            col = ch.to_record_batch().column("cmm_time").to_pylist()
            times += [t.total_seconds() if hasattr(t, "total_seconds") else t / 1e9
                      for t in col]
    return sorted(times)


def test_recorder_shared_view_leaves_the_stream_open_and_scales_cmm_time(
        tmp_path: Path) -> None:
    path = tmp_path / "s.rrd"
    rec = Recorder.for_command("demo", path)
    view = rec.shared(time_scale=10.0)
    view.set_time(paths.CMM_TIME, seconds=50.0)  # a clock 10x faster: 5 s of the recording
    view.scalar(paths.F_RT, 1.0)
    view.close()  # the view's owner closes the stream, not the view
    rec.set_time(paths.CMM_TIME, seconds=7.0)
    rec.scalar(paths.F_RT, 2.0)
    rec.close()
    s = summarize_recording(path)
    assert s.complete is True
    assert s.calibration["f_rt_um"] == pytest.approx(2.0)  # logged after the view closed
    assert _cmm_times(path, paths.F_RT) == pytest.approx([5.0, 7.0])
    with pytest.raises(ValueError, match="time_scale"):
        rec.shared(time_scale=0.0)
