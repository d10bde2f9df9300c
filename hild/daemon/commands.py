"""Operator commands as data: the command x state table, and the mailbox between the control plane and the loop.

A command arrives on a thread that is not the loop (the local socket, or Zenoh when remote control is on); it is
parsed and validated there (a program is loaded and checked against the envelope before it is submitted), then
put in the :class:`Mailbox`. The loop takes at most one per cycle on its rare path, after the cycle's command is
on the bus; :func:`decide` says whether the state allows it; the answer goes back through the same request. No
command changes a limit of the running config, and none moves the cylinder without a person having asked:
``reset`` leads to INIT and READY, never further.

The table (``A`` accepted, otherwise the reason it is refused). HOLDING is ACTIVE with no program: the loop holds
closed at a setpoint with the hydraulics on (:mod:`hild.daemon.hydraulics`); a program started there begins
from the setpoint and its end, or a stop, comes back to HOLDING, not READY, until the hydraulics go off::

               INIT      READY     HOLDING   RUNNING   HELD      STOPPING  FAULT     STOPPED
    start      not-rdy   A         A         running   held      stopping  latched   exiting
    hold       idle      idle      idle      A         held      stopping  latched   exiting
    resume     idle      idle      idle      not-held  A         stopping  latched   exiting
    stop       idle      idle      idle      A         A         stopping  latched   exiting
    abort      A         A         A         A         A         A         latched   exiting
    reset      nothing   nothing   nothing   nothing   nothing   nothing   A         exiting
    load       not-rdy   A         A         running   held      stopping  latched   exiting
    status     A         A         A         A         A         A         A         A
    jog        not-rdy   no-hold   A         running   held      stopping  latched   exiting
    hydraulics not-rdy   A         A         running   held      stopping  A         exiting
    mode       not-rdy   no-hold   A         running   held      stopping  latched   exiting
    zero       not-rdy   A         A         running   held      stopping  latched   exiting
    resume-test not-rdy  A         A         running   held      stopping  latched   exiting

``resume-test RUN`` resumes a test a fault or an operator stopped, at its count: RUN names the test's last run
record in the runs directory; the rest of its program is compiled and checked off the loop, then started as
``start`` starts a program (hild.app.resume).

While a limit detector is tripped (``[[detectors]]``, :func:`decide`'s ``standing`` and ``tripped``), ``start``
and ``resume`` are refused where the table takes them if the detector's action is ``hold`` or more severe
(naming it), and ``reset`` is taken in every state but STOPPED: it resets the detectors (and a latched fault).
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import StrEnum


class Command(StrEnum):
    """What an operator can ask of the daemon."""

    START = "start"
    HOLD = "hold"
    RESUME = "resume"
    STOP = "stop"
    ABORT = "abort"
    RESET = "reset"
    LOAD = "load"
    STATUS = "status"
    JOG = "jog"
    HYDRAULICS = "hydraulics"
    MODE = "mode"
    ZERO = "zero"
    RESUME_TEST = "resume-test"

    @property
    def attr(self) -> str:
        """The command as a Python name: its handler is ``Operator._<attr>`` or ``Motion.<attr>``."""
        return self.value.replace("-", "_")


class OpState(StrEnum):
    """The daemon as an operator sees it: the supervisor's state, and within ACTIVE what the program does."""

    INIT = "INIT"
    READY = "READY"
    HOLDING = "HOLDING"
    RUNNING = "RUNNING"
    HELD = "HELD"
    STOPPING = "STOPPING"
    FAULT = "FAULT"
    STOPPED = "STOPPED"


_REFUSALS: dict[str, str] = {
    "not-rdy": "not ready yet (sensors, bus or amplifier not yet good for ready_cycles)",
    "running": "a program is running: stop or hold it first",
    "held": "the program is held: resume or stop it first",
    "stopping": "stopping to home: wait for READY",
    "latched": "a fault is latched: reset it first (reset leads to READY, never into motion)",
    "exiting": "the daemon is stopping",
    "idle": "nothing is moving",
    "not-held": "the program is not held",
    "nothing": "nothing is latched",
    "no-hold": "the loop is not holding: switch the hydraulics on first (hild ctl hydraulics on)",
}

#: A program argument's text at most (a name, or a path the daemon reads) [characters].
MAX_PROGRAM = 4096


def _program(value: object) -> str:
    """A program argument as a request carries it: a name or a path (what it names is checked off the loop)."""
    if not isinstance(value, str):
        raise ValueError(f"program: a name or a path, not {type(value).__name__}")
    if not 0 < len(value) <= MAX_PROGRAM or "\0" in value:
        raise ValueError(f"program: a name or a path of 1 to {MAX_PROGRAM} characters without NUL")
    return value


def _program_of_cli(text: str) -> str:
    """A program named on a command line: a path is the client's, sent absolute (the daemon runs elsewhere)."""
    from pathlib import Path

    from hild import paths

    return str(Path(text).resolve()) if paths.is_path(text) else text


#: Longest single jog [m] (the envelope of [safety] bounds it further when it is carried out).
MAX_JOG_M = 1.0
HYDRAULICS_LEVELS = ("on", "off", "low", "high")


def _jog(value: object) -> float:
    """A jog's step [m] as a request carries it: a finite number, not zero, at most :data:`MAX_JOG_M`."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ValueError(f"step: a number of metres, not {type(value).__name__}")
    try:
        v = float(value)
    except OverflowError:  # an integer of hundreds of digits: no float
        v = math.inf
    if not (math.isfinite(v) and 0.0 < abs(v) <= MAX_JOG_M):
        raise ValueError(f"step = {repr(value)[:40]} m: expected a finite step, not 0, of at most {MAX_JOG_M:g} m")
    return v


def _jog_of_cli(text: str) -> float:
    """A jog on a command line is in millimetres (``hild ctl jog -2.5``)."""
    try:
        mm = float(text)
    except ValueError as err:
        raise ValueError(f"jog {text!r}: expected a step in mm, e.g. 2.5 or -0.5") from err
    return mm * 1e-3


def _level(value: object) -> str:
    if not isinstance(value, str) or value not in HYDRAULICS_LEVELS:
        shown = repr(value)[:40]
        raise ValueError(f"level = {shown}: expected one of {', '.join(HYDRAULICS_LEVELS)}")
    return value


#: What the loop controls: ``position``, or ``force`` holding the measured force, or ``force:N`` ramping to N.
CONTROL_MODES = ("position", "force")
#: Largest |force| a ``mode force:N`` may name [N] (``[safety] force_max`` bounds it further when carried out).
MAX_FORCE_N = 1e7


def _mode(value: object) -> str:
    """A control mode as a request carries it: ``position``, ``force`` or ``force:N`` (N finite, in newtons)."""
    if not isinstance(value, str):
        raise ValueError(f"mode: position, force or force:N (newtons), not {type(value).__name__}")
    name, _, target = value.partition(":")
    if name not in CONTROL_MODES or (target and name != "force") or len(value) > 64:
        raise ValueError(f"mode = {value[:40]!r}: expected position, force or force:N (a force in newtons)")
    if target:
        try:
            n = float(target)
        except ValueError as err:
            raise ValueError(f"mode = {value[:40]!r}: {target[:40]!r} is not a number of newtons") from err
        if not (math.isfinite(n) and abs(n) <= MAX_FORCE_N):
            raise ValueError(f"mode = {value[:40]!r}: the force must be finite, at most {MAX_FORCE_N:g} N")
    return value


def mode_target(value: str) -> tuple[bool, float]:
    """A checked mode: (force control?, the force to ramp to [N], NaN to hold the measured one)."""
    name, _, target = value.partition(":")
    return name == "force", float(target) if target else math.nan


#: The channels ``zero`` takes: the load cell alone. A zero of the position would move the actuator (the loop
#: closes on it, and the limits are in its frame); the pressures' offsets are their calibrations'.
ZERO_CHANNELS = ("force",)


def _channel(value: object) -> str:
    if not isinstance(value, str) or value not in ZERO_CHANNELS:
        shown = repr(value)[:40]
        raise ValueError(
            f"channel = {shown}: expected {' or '.join(ZERO_CHANNELS)} (position and pressures are not zeroed: "
            "their offsets are their calibrations')"
        )
    return value
#: A run record's name at most [characters] (``<rig>-<program>-<UTC start>``: 64 + 64 + 20 and a suffix).
MAX_RUN = 200
_RUN_CHARS = frozenset("ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789_-")


def _run(value: object) -> str:
    """A run record's name as a request carries it: the name of its JSON in the daemon's runs directory, with or
    without ``.json``; never a path (what it names is read off the loop, in that directory only)."""
    if not isinstance(value, str):
        raise ValueError(f"run: the name of a run record, not {type(value).__name__}")
    name = value.removesuffix(".json")
    if not 0 < len(name) <= MAX_RUN or not _RUN_CHARS.issuperset(name):
        shown = repr(value[:40]) + ("..." if len(value) > 40 else "")
        raise ValueError(
            f"run = {shown}: the name of a run record in the runs directory (1 to {MAX_RUN} of A-Z a-z 0-9 _ -, "
            "e.g. rig-program-20260101T120000Z), not a path"
        )
    return name


@dataclass(frozen=True)
class Argument:
    """What a command takes besides its name: the request's ``key``, ``check`` (its type and size, on the
    transport's thread: returns the value or raises ``ValueError`` naming the key), and ``of_cli`` (the value a
    command line's word stands for). ``checked``: the operator loads and checks it off the loop before the
    request reaches the loop (a program, against the envelope), refused in a state the table refuses first."""

    key: str
    check: Callable[[object], object]
    of_cli: Callable[[str], object] = str
    checked: bool = False


PROGRAM = Argument("program", _program, _program_of_cli, checked=True)
STEP = Argument("step", _jog, _jog_of_cli)
LEVEL = Argument("level", _level, _level)
MODE = Argument("mode", _mode, _mode)
CHANNEL = Argument("channel", _channel, _channel)
RUN = Argument("run", _run, _run, checked=True)


@dataclass(frozen=True)
class Spec:
    """One command: its row of the table (a cell per :class:`OpState`, ``A`` accepted), its ``argument`` (and
    whether it is ``required``), whether :class:`~hild.daemon.motion.Motion` carries it out (``moves``: a method
    named as the command, only once the amplifier is armed; otherwise the operator's ``_<name>``), and whether
    the control socket's reserved worker answers it (``reserved``: never queued behind a program check)."""

    row: str
    help: str
    argument: Argument | None = None
    required: bool = False
    moves: bool = False
    reserved: bool = False


#: Every command: the one place a command is declared (the table above, the socket, ``hild ctl`` read it).
SPECS: dict[Command, Spec] = {
    Command.START: Spec("not-rdy A A running held stopping latched exiting", "start a program or the loaded", PROGRAM),
    Command.HOLD: Spec("idle idle idle A held stopping latched exiting", "hold the program where it is", moves=True),
    Command.RESUME: Spec("idle idle idle not-held A stopping latched exiting", "resume a held program", moves=True),
    Command.STOP: Spec(
        "idle idle idle A A stopping latched exiting", "stop the program: go home, then HOLDING or READY", moves=True
    ),
    Command.ABORT: Spec("A A A A A A latched exiting", "valve null at once, a fault latched", reserved=True),
    Command.RESET: Spec(
        "nothing nothing nothing nothing nothing nothing A exiting", "clear a latched fault: INIT, then READY or HOLDING"
    ),
    Command.LOAD: Spec("not-rdy A A running held stopping latched exiting", "load and check a program", PROGRAM, True),
    Command.STATUS: Spec("A A A A A A A A", "the daemon's state", reserved=True),
    Command.JOG: Spec(
        "not-rdy no-hold A running held stopping latched exiting", "move the holding setpoint by STEP mm", STEP, True,
        moves=True,
    ),  # fmt: skip
    Command.HYDRAULICS: Spec(
        "not-rdy A A running held stopping A exiting", "hydraulic power on, off, low or high", LEVEL, True
    ),
    Command.MODE: Spec(
        "not-rdy no-hold A running held stopping latched exiting",
        "control the position, or the force (force: hold it; force:N: ramp to N newtons)", MODE, True,
    ),  # fmt: skip
    Command.ZERO: Spec(
        "not-rdy A A running held stopping latched exiting", "zero a channel (force: the unloaded load cell)",
        CHANNEL, True,
    ),  # fmt: skip
    Command.RESUME_TEST: Spec(
        "not-rdy A A running held stopping latched exiting", "resume a stopped test at its count from its run RUN",
        RUN, True,
    ),  # fmt: skip
}

#: (command, state) -> None (accepted) or the reason it is refused; every cell is spelled out above.
TABLE: dict[tuple[Command, OpState], str | None] = {
    (cmd, state): (None if cell == "A" else _REFUSALS[cell])
    for cmd, spec in SPECS.items()
    for state, cell in zip(tuple(OpState), spec.row.split(), strict=True)
}
#: The keys of the commands' arguments, in order (a request carries at most its command's).
ARGUMENT_KEYS = tuple(dict.fromkeys(s.argument.key for s in SPECS.values() if s.argument is not None))


#: Where a tripped detector changes the table: ``start`` and ``resume``, where the table accepts them, are refused
#: while one of action ``hold`` or more severe stands; ``reset`` is taken in every state but STOPPED while any is
#: tripped (it resets the detectors, and the fault in FAULT; it never moves anything).
DETECTOR_GATED = (Command.START, Command.RESUME, Command.RESUME_TEST)


def decide(command: Command, state: OpState, standing: str = "", tripped: bool = False) -> str | None:
    """None if ``command`` is accepted in ``state``, else why it is refused. ``standing``: the tripped detector
    of ``hold`` or worse that refuses a ``start`` or ``resume`` (``'name' (action)``; "" none); ``tripped``:
    some detector is tripped (a ``reset`` clears it)."""
    why = TABLE[command, state]
    if why is None:
        if standing and command in DETECTOR_GATED:
            return f"detector {standing} is tripped: reset it first (reset never moves anything)"
    elif tripped and command is Command.RESET and state is not OpState.STOPPED:
        return None
    return why


class Refused(str):
    """The reason a command the table accepts is refused all the same (a handler's answer: accepted = false)."""


@dataclass(frozen=True)
class Reply:
    """The daemon's answer to one request."""

    accepted: bool
    reason: str
    state: str
    detail: dict[str, object] = field(default_factory=dict)

    def as_dict(self) -> dict[str, object]:
        return {"accepted": self.accepted, "reason": self.reason, "state": self.state, **self.detail}


@dataclass
class Request:
    """One command on its way to the loop; ``argument`` is already validated (e.g. a checked program).

    ``deadline`` (on the mailbox's clock) is when its sender stops waiting: a request the loop has not taken by
    then is withdrawn and never acted on, whoever notices first (the sender giving up, or the loop polling)."""

    command: Command
    who: str
    argument: object = None
    text: str = ""
    reply: Reply | None = None
    deadline: float = math.inf
    _done: threading.Event = field(default_factory=threading.Event, repr=False)
    _claim: threading.Lock = field(default_factory=threading.Lock, repr=False)
    _taken: bool = False
    _cancelled: bool = False

    def claim(self, now: float = -math.inf) -> bool:
        """The loop's side: take the request unless its sender gave up waiting or its deadline passed at ``now``
        (then it must not act; an expired one is answered as withdrawn, so its sender need not wait longer)."""
        with self._claim:
            if self._cancelled:
                return False
            if now > self.deadline:
                self._cancelled = True
            else:
                self._taken = True
                return True
        self._done.set()  # no reply: the sender says it was withdrawn
        return False

    def cancel(self) -> bool:
        """The sender's side: give up unless the loop already took it (then its answer will come)."""
        with self._claim:
            if self._taken:
                return False
            self._cancelled = True
            return True

    @property
    def withdrawn(self) -> bool:
        return self._cancelled

    def answer(self, reply: Reply) -> None:
        self.reply = reply
        self._done.set()

    def wait(self, timeout_s: float) -> bool:
        return self._done.wait(timeout_s)


class Mailbox:
    """A small bounded queue of requests from control-plane threads to the loop.

    ``submit`` (any thread) waits for the loop's answer up to ``timeout_s``; the loop calls :meth:`poll` once a
    cycle when a request waits (a length check and, rarely, a ``popleft`` and a clock read: no allocation, no
    lock on the loop's side but the request's own claim) and answers with :meth:`Request.answer`. A request the
    loop did not take by its deadline is withdrawn on both sides: the sender is told so and the loop skips it.
    A full mailbox refuses at once. ``clock`` [s] is the deadlines' (``time.monotonic``; tests inject one).
    """

    def __init__(self, capacity: int = 8, clock: Callable[[], float] = time.monotonic) -> None:
        if not 1 <= capacity <= 1024:
            raise ValueError(f"mailbox capacity {capacity} is not in [1, 1024]")
        self.capacity = capacity
        self.clock = clock
        self._q: deque[Request] = deque()
        #: the requests waiting: the loop looks only whether it is empty, and takes them with :meth:`poll`
        self.waiting: deque[Request] = self._q
        self._put = threading.Lock()
        self.submitted = 0
        self.refused_full = 0
        self.timed_out = 0

    def submit(self, request: Request, timeout_s: float, state: str = "") -> Reply:
        request.deadline = min(request.deadline, self.clock() + timeout_s)
        late = Reply(False, f"the control loop did not take the command within {timeout_s:.2g} s: withdrawn", state)
        with self._put:
            if len(self._q) >= self.capacity:
                self.refused_full += 1
                return Reply(False, f"busy: {self.capacity} commands are already waiting for the loop", state)
            self._q.append(request)
            self.submitted += 1
        if request.wait(timeout_s):
            if request.reply is not None:
                return request.reply
            self.timed_out += 1  # withdrawn by the loop at its deadline
            return late
        if request.cancel():
            self.timed_out += 1
            return late
        request.wait(1.0)  # taken just now: its answer is on its way
        return request.reply or Reply(False, "the control loop took the command but did not answer", state)

    def poll(self) -> Request | None:
        """The loop's side: the next request it may act on, or None (expired ones are withdrawn, not returned)."""
        q = self._q
        while q:
            request = q.popleft()
            if request.claim(self.clock()):
                return request
        return None
