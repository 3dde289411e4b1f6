"""The collision guard: an I++ DME proxy that refuses moves the world says would collide.

The guard sits between the measuring software (its client) and the CMM (its
server).  It is a server to the one and a client to the other
(docs/guard.md)::

    measuring software  --I++-->  Guard  --I++-->  CMM controller
                         <------         <------
                                   |
                     World + Engine (collision/), MachineState, policy

* **Forwarding.**  Every line it does not refuse goes on unchanged (the bytes
  received, CR LF re-appended); every CMM line comes back unchanged.
  :class:`~cmmvision.monitor.machine_state.MachineState` follows the state
  the geometry depends on from both directions.
* **Checks.**  Commands that can move the machine (GoTo, PtMeas, Home,
  ChangeTool, AlignTool, ReQualify, the scans except the hints, AlignPart,
  CenterPart, TiltPart, TiltCenterPart, the 2.x motion commands, and
  EnableUser by policy) are held until every earlier transaction still open
  at the CMM has completed (so the start position is the real one), then
  planned by the one motion model, :func:`cmmvision.motion.plan` (the path
  check's and the virtual CMM's too: head rotations to the indexed angles
  the head reaches, PtMeas approach, search to the end of the search
  distance and retract, Home, tool changes with the new tool's geometry,
  scans with their retract, all in the active coordinate system), and the
  plan checked by :func:`cmmvision.monitor.plancheck.check_plan` (in a worker
  thread unless it is a few straight moves), so ``AbortE`` is never delayed
  by a long check: it is forwarded the moment it is read.  ``SetTool`` is
  checked too (the new tool is at the pivot).
* **Numbers and tools.**  What the model refuses is answered by the guard
  itself and never forwarded: a non-finite or absurd number (0509), a
  direction whose norm overflows (0509) or is below ``1e-9`` (1010), a target
  outside the machine's travel (1008), head angles outside the head's range
  (2505), an unreachable AlignTool (1502).  With named tools (the scene's
  ``[[tool]]``, ``tools``) motion with a tool not among them is refused; without,
  the scene's ``[probe]`` is the tool mounted at the session's start, and a
  change to any other tool is refused.  An exception in a check is a refusal
  (logged), so no command can wedge a session.
* **Refusals.**  A refused command is not forwarded; it is answered with its
  own tag: ``&``, ``! Error(3, 80xx, "Name", "...")`` (the text names the
  probe part, the object and the clearance), ``%``, in transaction order.
  The guard then behaves as a server in error state until ``ClearAllErrors``
  (or a new session): it answers 0514 to everything except
  ``GetErrStatusE``, ``GetXtdErrStatus``, ``ClearAllErrors``,
  ``StartSession``/``EndSession`` and ``AbortE``.
* **Fail closed.**  Motion is refused (with the reason) while there is no
  world, while the world is stale (:meth:`Guard.set_blind`, or a
  ``world_ok`` hook returning a reason), while the position is unknown and
  cannot be read, while the probing distances of a PtMeas are unknown, and
  for commands whose path cannot be predicted.  Unknown commands
  (vendor extensions included) are refused unless allowed by name.
* **State it cannot see.**  A CMM keeps its coordinate system, its tool and
  its head angles across sessions and guard restarts.  Before the first move
  of a session (and after anything that lost them: a new connection, a
  vendor command passed by policy, a tool change for the head angles) the
  guard asks for them on its own tag (GetCoordSystem,
  GetCsyTransformation of the active system, GetProp(Tool.Name()),
  Get(X(), Y(), Z(), Tool.A(), Tool.B()) or GetProp(Tool.Alignment())) and
  refuses motion (8008) until it has them; the tracker follows every
  command that changes them from then on.
* **Floods.**  The client reader never waits: a command beyond
  ``max_pending`` waiting ones has its ``&`` delayed, beyond twice that it is
  answered "Buffer full" (class 2: error state) in its turn without being
  parsed, so an ``AbortE`` behind any number of commands is forwarded as
  soon as it is read (before the held commands are answered 0006).
* **Recovery.**  A GoTo or Home refused because it starts within ``stop_mm``
  (after a crash or a jog) is allowed, and logged as ``recovery``, when the
  clearance along it never falls below its start value
  (:func:`~cmmvision.monitor.policy.recovery_verdict`): the probe may back
  out; everything else stays refused.
* **Fresh data.**  When a move reaches the head of the queue and the
  position (or the probing distances, or a tool change's action) is not
  known, the guard asks the CMM itself with a tag of its own
  (:attr:`GuardPolicy.query_tag`): nothing else is open at that moment, so
  the tag cannot clash, and the answers are swallowed.
* **Mirroring.**  Where a server would refuse a motion command without
  moving (outside a session: 0507; in error state: 0514; a malformed line:
  its parse error), the guard answers exactly that itself, so the client
  sees the same answers with and without the guard.

Decisions go to a JSON-lines log (one object per checked command, flushed at
once, kept across client and CMM disconnects), to :attr:`Guard.stats`, and to
Rerun through :class:`~cmmvision.viz.rerun_log.Recorder`.

The code is in three parts, each with its own module, that use one another
only through public methods: the proxy plumbing (sessions, relaying,
framing, queues, the guard's own queries on the wire:
:mod:`cmmvision.monitor.guard_session`), the deciding part (the motion
model, the plan check, the policy: :mod:`cmmvision.monitor.guard_decide`) and
the journal (statistics, decision log, recording:
:mod:`cmmvision.monitor.guard_journal`).  :class:`Guard` holds them together.
"""

from __future__ import annotations

import asyncio
from collections.abc import Awaitable, Callable, Mapping
from pathlib import Path
from typing import Any

from cmmvision.collision.engine import Engine
from cmmvision.collision.probe import ProbeSpec
from cmmvision.collision.world import World
from cmmvision.ippdme.transport import DEFAULT_PORT, LineStream, open_connection, parse_address
from cmmvision.monitor.guard_decide import (
    CODE_COLLISION,
    CODE_HOME_UNKNOWN,
    CODE_PROBING_UNKNOWN,
    CODE_STALE_WORLD,
    CODE_STATE_UNKNOWN,
    CODE_UNCHECKABLE,
    CODE_UNKNOWN_COMMAND,
    CODE_UNKNOWN_POSITION,
    GUARD_CODES,
    UNPREDICTABLE,
    Decider,
    Decision,
    GuardPolicy,
)
from cmmvision.monitor.guard_journal import GuardStats, Journal
from cmmvision.monitor.guard_session import ERROR_STATE_ALLOWED, LineParser, Session
from cmmvision.monitor.machine_state import MachineState
from cmmvision.monitor.policy import CommandedLegs
from cmmvision.motion import Segment
from cmmvision.viz.rerun_log import Recorder

__all__ = ["GuardPolicy", "Guard", "GuardStats", "Decision", "Segment",
           "CODE_COLLISION", "CODE_UNKNOWN_POSITION", "CODE_STALE_WORLD", "CODE_UNCHECKABLE",
           "CODE_PROBING_UNKNOWN", "CODE_HOME_UNKNOWN", "CODE_UNKNOWN_COMMAND",
           "CODE_STATE_UNKNOWN", "GUARD_CODES", "UNPREDICTABLE", "ERROR_STATE_ALLOWED",
           "parse_address"]

CmmFactory = Callable[[], Awaitable[LineStream]]


class Guard:
    """The I++ DME collision guard (see the module docstring).

    Parameters
    ----------
    world : World or None
        The live collision world (``None``: no scene; motion is refused).
    engine : Engine, optional
        Default ``Engine(world)``.  Used from one worker thread only.
    cmm : (host, port), "host:port", or async callable returning a LineStream
        The CMM to connect to for each client connection.
    policy : GuardPolicy, optional
    recorder : Recorder, optional
        Rerun logging (probe position on ``cmm_time``, checked moves coloured
        by status, refusals as events).
    log_path : str or Path, optional
        JSON-lines decision log (appended, flushed after every line).
    world_ok : callable returning None or a reason, optional
        Asked before every check; a reason (e.g. ``"camera blind"``) refuses motion.
    tools : mapping of str to ProbeSpec or None, optional
        The geometry of each tool the CMM may mount (``None``: no probe).  The
        active tool follows ChangeTool / SetTool (and is asked for with
        ``GetProp(Tool.Name())`` when unknown); motion with a tool not in the
        mapping is refused.  ``RefTool`` defaults to the first tool, ``NoTool``
        to a stub at the head.  Without a mapping the scene's probe stands for
        every tool.
    max_pending : int
        Commands queued behind the one being decided and acknowledged on receipt;
        up to as many again are queued with their ``&`` delayed, and a further one
        is answered ``Error(2, 0000, ..., "Buffer full")`` in its turn (reading never
        pauses, so an ``AbortE`` is never held up by a flood).
    max_backlog : int
        Unanswered lines (queued or "Buffer full") beyond which a flooding client is
        disconnected.
    max_unsent : int
        Bytes of answers a client leaves unread before it is disconnected.

    Notes
    -----
    Checks run in one worker thread (so the event loop keeps reading and
    ``AbortE`` is never delayed by a long check), except a plan of a few
    straight moves (a GoTo, Home), which is checked on the event loop itself
    when the thread is idle (about 0.3 ms; the hop to the thread and back cost
    several ms on a loaded machine).  The engine is never used by both at
    once.  The world may be updated from the event loop meanwhile (the live
    monitor): the engine reads the objects once per query, under the GIL, and
    sees either the old or the new pose of an object.

    Examples
    --------
    >>> guard = Guard(world, cmm=("127.0.0.1", 1295))              # doctest: +SKIP
    >>> await guard.serve(("127.0.0.1", 1294))                     # doctest: +SKIP
    """

    def __init__(self, world: World | None, engine: Engine | None = None,
                 cmm: tuple[str, int] | str | CmmFactory = ("127.0.0.1", DEFAULT_PORT), *,
                 policy: GuardPolicy | None = None, recorder: Recorder | None = None,
                 log_path: str | Path | None = None,
                 world_ok: Callable[[], str | None] | None = None,
                 tools: Mapping[str, ProbeSpec | None] | None = None,
                 max_pending: int = 64, max_backlog: int = 100_000,
                 max_unsent: int = 64 << 20) -> None:
        self.policy = policy or GuardPolicy()
        self.world = world
        self.engine = engine if engine is not None or world is None else Engine(world)
        self.recorder = recorder or Recorder.disabled()
        self.max_pending = int(max_pending)
        self.max_backlog = int(max_backlog)
        self.max_unsent = int(max_unsent)
        self.stats = GuardStats()
        self.log_path = None if log_path is None else Path(log_path)
        #: Statistics, the decision log and the recording.
        self.journal = Journal(self.stats, self.recorder, self.log_path)
        #: Plans, checks and judges the held commands.
        self.decider = Decider(world, self.engine, self.policy, tools=tools,
                               world_ok=world_ok, journal=self.journal)
        #: Named tool geometries (scene ``[[tool]]`` and ``tools``), None without any.
        self.tools = self.decider.tools
        #: The parser of relayed lines (recent bodies kept: the pass-through latency).
        self.parsed = LineParser()
        self._cmm = cmm
        self._lock = asyncio.Lock()
        self._session: Session | None = None
        if world is not None:
            self.journal.log_scene(world, self.engine.probe if self.engine is not None
                                   else None)

    # --------------------------------------------------------------- hooks
    def set_blind(self, reason: str) -> None:
        """Mark the world stale (the monitor is blind): motion is refused with ``reason``."""
        self.decider.blind = str(reason) or "monitor blind"
        self.journal.event(f"world stale: {self.decider.blind}", level="WARN")

    async def update_world(self, fn: Callable[..., Any], *args: Any) -> Any:
        """Run ``fn(*args)`` (a change to the collision world) in the guard's check
        thread, so that it never interleaves with a move check."""
        return await self.decider.run_in_check_thread(fn, *args)

    def clear_blind(self) -> None:
        """The world is live again."""
        if self.decider.blind is not None:
            self.journal.event("world live again")
        self.decider.blind = None

    @property
    def blind(self) -> str | None:
        """Why the world is stale, or None."""
        return self.decider.blind

    def stale(self) -> str | None:
        """Why motion would be refused now for the world's sake (no world, the monitor
        blind, the ``world_ok`` hook's reason), or None."""
        return self.decider.stale()

    @property
    def started_s(self) -> float:
        """When the guard started (``time.monotonic()``): ``time_s`` 0 of its log."""
        return self.journal.t0

    def commanded_legs(self) -> CommandedLegs | None:
        """The straight legs of the moves passed on and still open at the CMM, in
        command order: where each starts and stands still (machine coordinates,
        mm) and whether the tip may touch on it; with none open, where the CMM
        reported the last one done (None: nothing known).  The live monitor
        cuts its braking envelope at the end of the leg the machine is on
        (:func:`cmmvision.monitor.policy.commanded_stop`)."""
        s = self._session
        return None if s is None else s.commanded_legs()

    @property
    def state(self) -> MachineState | None:
        """The machine state of the current connection (None without a client)."""
        return self._session.state if self._session is not None else None

    # ------------------------------------------------------------ serving
    async def start(self, listen: tuple[str, int] = ("127.0.0.1", DEFAULT_PORT)
                    ) -> asyncio.Server:
        """Listen on TCP (127.0.0.1 unless told otherwise); returns the asyncio server."""
        from cmmvision.ippdme.transport import start_server

        host, port = listen
        return await start_server(self.handle, host, port)

    async def serve(self, listen: tuple[str, int] = ("127.0.0.1", DEFAULT_PORT)) -> None:
        """Listen and serve until cancelled."""
        server = await self.start(listen)
        async with server:
            await server.serve_forever()

    async def connect_cmm(self) -> LineStream:
        """A new connection to the CMM (for each client, and after the CMM was lost)."""
        cmm = self._cmm
        if callable(cmm):
            return await cmm()
        if isinstance(cmm, str):
            return await open_connection(*parse_address(cmm))
        return await open_connection(cmm[0], int(cmm[1]))

    async def handle(self, client: LineStream) -> None:
        """Serve one client connection (a transport Handler); one client at a time."""
        async with self._lock:
            self.stats.connections += 1
            session = Session(self, client)
            self._session = session
            try:
                await session.run()
            finally:
                self._session = None

    def close(self) -> None:
        """Release the worker thread and the log file (the guard can no longer check)."""
        self.decider.close()
        self.journal.close()




