"""The entity paths and timelines of every cmmvision recording: one scheme, one module.

Every command that records (``calibrate``, ``check-path``, ``guard``,
``monitor``, ``track``, ``demo``) logs under these paths, so one recording
can hold what several parts of cmmvision logged (the demo's guard, monitor
and calibration share one file) and a person finds the same thing in the
same place whichever command made it.  ``docs/recordings.md`` lists them for
users; no other module spells a path.  This module imports nothing heavy
(no rerun), so any module may use it.

Scheme (3D data in CMM machine coordinates, mm, Z up)::

    world/table                     the table top (static mesh)
    world/objects/<name>            scene objects: mesh in the object's frame (static)
                                    and its pose (a transform on the timeline: the
                                    nominal pose, then wherever tracking finds it)
    world/unknown/<name>            unknown obstacles found by the camera (hull meshes)
    world/truth/<name>              the demo's true cell where it differs from the CAD
    world/machine/<part>            machine parts (meshes, posed at each position)
    world/probe                     the probe: a transform (tip centre, head angles);
    world/probe/<part>                its solids in the tip frame (static meshes)
    world/moves/<nnnnn>             checked moves as line strips coloured by status
                                    (guard, check-path), labelled with the command
    world/contacts                  predicted contact points (check-path)
    world/envelope                  the live monitor's braking envelope
    world/camera                    the camera pose (camera-to-CMM transform);
    world/camera/image                its pinhole and frames,
    world/camera/image/markers        marker outlines, ...
    world/camera/image/unknown        changed regions (px)
    world/spheres, world/residuals  calibration: sphere centres, reprojection residuals
    calibration/image[/...]         calibration images with edges, ellipse, centres
    metrics/clearance_mm/<kind>     clearance, mm: per checked move (``move``,
                                    ``probing``, ``refused``) or per position
                                    (``now``, ``envelope``)
    metrics/speed_mm_s, metrics/braking_mm, metrics/status_level, metrics/frame_ms
    metrics/calibration/f_rt_um, metrics/calibration/rms_px
    events                          the event log (text, level)
    events/refused                  one entry per refused move (guard)
    summary                         the demo's summary (Markdown and JSON)

Timelines: ``cmm_time`` (seconds, a duration), ``frame`` (camera frame
number), ``image`` (calibration image index), ``move`` (check-path move index).
"""

from __future__ import annotations

# ------------------------------------------------------------- timelines
CMM_TIME = "cmm_time"
FRAME = "frame"
IMAGE = "image"
MOVE = "move"
TIMELINES = (CMM_TIME, FRAME, IMAGE, MOVE)

# -------------------------------------------------------------- 3D world
WORLD = "world"
TABLE = "world/table"
OBJECTS = "world/objects"
UNKNOWN = "world/unknown"
TRUTH = "world/truth"
MACHINE = "world/machine"
PROBE = "world/probe"
MOVES = "world/moves"
CONTACTS = "world/contacts"
ENVELOPE = "world/envelope"
CAMERA = "world/camera"
CAMERA_IMAGE = "world/camera/image"
CAMERA_MARKERS = "world/camera/image/markers"
CAMERA_UNKNOWN = "world/camera/image/unknown"
SPHERES = "world/spheres"
RESIDUALS = "world/residuals"

# ------------------------------------------------------------ calibration
CALIBRATION_IMAGE = "calibration/image"
CALIBRATION_PARTS = ("edges", "ellipse", "ellipse_center", "center", "projected_cmm")

# ---------------------------------------------------------------- metrics
METRICS = "metrics"
CALIBRATION_METRICS = "metrics/calibration"
CLEARANCE = "metrics/clearance_mm"
#: Clearance kinds per checked move and per monitored position.
MOVE_KINDS = ("move", "probing", "refused")
POSITION_KINDS = ("now", "envelope")
SPEED = "metrics/speed_mm_s"
BRAKING = "metrics/braking_mm"
STATUS_LEVEL = "metrics/status_level"
FRAME_MS = "metrics/frame_ms"
F_RT = "metrics/calibration/f_rt_um"
RMS = "metrics/calibration/rms_px"
#: Clearances are logged clipped to this (nothing within 10 m), mm.
CLEARANCE_CAP_MM = 1e4

# ------------------------------------------------------------ text, summary
EVENTS = "events"
REFUSED = "events/refused"
SUMMARY = "summary"
#: The AnyValues field of ``summary`` that holds the demo's summary as JSON.
SUMMARY_JSON_FIELD = "summary_json"


def _name(name: str) -> str:
    text = str(name).strip().strip("/")
    if not text or "/" in text:
        raise ValueError(f"an entity name must be a non-empty name without '/', got {name!r}")
    return text


def object_path(name: str) -> str:
    """``world/objects/<name>``: a scene object (mesh in its frame, pose on the timeline)."""
    return f"{OBJECTS}/{_name(name)}"


def unknown_path(name: str) -> str:
    """``world/unknown/<name>``: an unknown obstacle's hull."""
    return f"{UNKNOWN}/{_name(name)}"


def truth_path(name: str) -> str:
    """``world/truth/<name>``: the demo's true cell (what the CAD scene lacks)."""
    return f"{TRUTH}/{_name(name)}"


def machine_path(part: str) -> str:
    """``world/machine/<part>``: a machine part."""
    return f"{MACHINE}/{_name(part)}"


def probe_path(part: str) -> str:
    """``world/probe/<part>``: one of the probe's solids, in the tip frame."""
    return f"{PROBE}/{_name(part)}"


def move_path(index: int) -> str:
    """``world/moves/<nnnnn>``: the ``index``-th checked move (0-based), five digits."""
    i = int(index)
    if i < 0:
        raise ValueError(f"a move index must be >= 0, got {index}")
    return f"{MOVES}/{i:05d}"


def calibration_path(part: str | None = None) -> str:
    """``calibration/image`` or one of its overlays (:data:`CALIBRATION_PARTS`)."""
    if part is None:
        return CALIBRATION_IMAGE
    if part not in CALIBRATION_PARTS:
        raise ValueError(f"unknown calibration overlay {part!r} (one of {CALIBRATION_PARTS})")
    return f"{CALIBRATION_IMAGE}/{part}"


def clearance_path(kind: str) -> str:
    """``metrics/clearance_mm/<kind>`` (:data:`MOVE_KINDS` or :data:`POSITION_KINDS`)."""
    if kind not in MOVE_KINDS + POSITION_KINDS:
        raise ValueError(f"unknown clearance kind {kind!r} (one of "
                         f"{MOVE_KINDS + POSITION_KINDS})")
    return f"{CLEARANCE}/{kind}"


def move_kind(*, allowed: bool, probing: bool) -> str:
    """The clearance kind of a checked move: ``refused`` (a predicted collision: the
    guard refuses it, check-path reports it), else ``probing`` (the tip touches by
    design) or ``move``."""
    if not allowed:
        return "refused"
    return "probing" if probing else "move"


#: Path patterns a recording may hold (``<name>`` one path component, ``**`` any
#: number), for tests and for ``docs/recordings.md``.
DOCUMENTED = (
    "/__properties", "/__properties/**",
    f"/{TABLE}", f"/{OBJECTS}/<name>", f"/{UNKNOWN}/<name>", f"/{TRUTH}/<name>",
    f"/{MACHINE}/<name>", f"/{PROBE}", f"/{PROBE}/<name>", f"/{MOVES}/<name>",
    f"/{CONTACTS}", f"/{ENVELOPE}", f"/{CAMERA}", f"/{CAMERA_IMAGE}", f"/{CAMERA_MARKERS}",
    f"/{CAMERA_UNKNOWN}", f"/{SPHERES}", f"/{RESIDUALS}", f"/{CALIBRATION_IMAGE}",
    *(f"/{CALIBRATION_IMAGE}/{p}" for p in CALIBRATION_PARTS),
    *(f"/{CLEARANCE}/{k}" for k in MOVE_KINDS + POSITION_KINDS),
    f"/{SPEED}", f"/{BRAKING}", f"/{STATUS_LEVEL}", f"/{FRAME_MS}", f"/{F_RT}", f"/{RMS}",
    f"/{EVENTS}", f"/{REFUSED}", f"/{SUMMARY}",
)


def is_documented(entity: str) -> bool:
    """Whether an entity path (as read back, with its leading '/') follows the scheme."""
    parts = entity.rstrip("/").split("/")
    for pattern in DOCUMENTED:
        pp = pattern.split("/")
        if pp[-1] == "**" and parts[:len(pp) - 1] == pp[:-1]:
            return True
        if len(pp) == len(parts) and all(a == b or (a == "<name>" and b) for a, b in
                                         zip(pp, parts)):
            return True
    return False
