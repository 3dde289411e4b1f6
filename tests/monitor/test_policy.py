"""The verdict policy: thresholds, reasons, worst status."""

from __future__ import annotations

import math

import pytest

from cmmvision.collision.scene import Safety
from cmmvision.monitor.policy import classify, decide, worst

SAFETY = Safety(clearance_mm=5.0, stop_mm=0.5)


@pytest.mark.parametrize(("clearance", "contact", "status"), [
    (10.0, False, "clear"), (5.0, False, "clear"), (4.99, False, "warn"),
    (0.5, False, "warn"), (0.49, False, "collision"), (0.0, True, "collision"),
    (math.inf, False, "clear"), (20.0, True, "collision"),
])
def test_classify_thresholds(clearance, contact, status):
    assert classify(clearance, contact, SAFETY) == status


def test_decide_gives_reasons():
    v = decide(0.3, False, SAFETY, what="stylus / bracket")
    assert v.status == "collision" and not v.allowed
    assert v.reason == "clearance 0.300 mm below stop_mm 0.5 (stylus / bracket)"
    assert decide(2.0, False, SAFETY).reason.startswith("clearance 2.000 mm below clearance_mm")
    assert decide(0.0, True, SAFETY, what="tip / pin").reason == "contact (tip / pin)"
    assert decide(50.0, False, SAFETY, outside_travel=True).status == "collision"
    assert decide(50.0, False, SAFETY).allowed


def test_worst_status():
    assert worst([]) == "clear"
    assert worst(["clear", "warn", "clear"]) == "warn"
    assert worst(["warn", "collision", "clear"]) == "collision"
