"""What an operator asked of an ACTIVE daemon: which program runs, whether it is held or going home.

Pure: the loop passes the time in and gets the reference to follow back. The supervisor still owns safety (every
limit holds whatever runs); this only chooses the reference. Every program, and the config's own ``[reference]``
trajectory run as a one-segment program, is a :class:`~hild.model.program.ProgramReference` on the loop's time
axis (t = 0 where the program was entered), so each command is bumpless and keeps the reference on its checked
path:

* ``start``: the program's reference, entered with the soft start from the measured position;
* ``hold``: program time slows to a stop (velocity to zero along the path), the loop keeps controlling;
* ``resume``: the mirror image, back to full speed where it was frozen;
* ``stop``, and the end of a program: brake along the path, ramp to the program's home at its stop velocity,
  then READY (valve null, enable off).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import Enum
from typing import Any

from hild.daemon.commands import OpState
from hild.daemon.supervisor import State
from hild.model.reference import ProgramReference, follow
from hild.model.trajectories import Trajectory

#: Velocity of the move home, and the acceleration bound of a hold and a stop, for the config's own reference
#: (a program file names its own) [m/s, m/s^2].
STOP_VELOCITY = 0.01
ACCELERATION = 0.5
#: How often the loop looks again whether a held or resumed program has ended [s].
RECHECK_S = 0.01
#: How far the actuator may be from where a checked program starts when it is started [m]; farther, ``start``
#: is refused and the program must be loaded (compiled and checked from the measured position) again.
START_TOLERANCE = 0.5e-3


@dataclass(frozen=True)
class ProgramRun:
    """A test program as the loop runs it: its compiled reference, and where it came from."""

    name: str
    reference: ProgramReference
    source: str = ""
    #: the program file's bytes as they were checked (copied beside the run's recording), b"" for the config's
    file: bytes = field(default=b"", repr=False)
    #: the drive files it plays, as (real path, sha256 of the bytes checked): the run record copies and hashes them
    drives: tuple[tuple[str, str], ...] = ()

    @property
    def duration(self) -> float:
        return self.reference.duration

    @property
    def checked_from(self) -> float:
        """Where the program was compiled and checked from [m]: its reference's start for a program file; NaN for
        the config's reference or a plain trajectory, which are entered from anywhere with the soft start."""
        if self.source in ("", "config"):
            return math.nan
        return self.reference.eval(0.0)[0]


def config_program(ref: Trajectory, home: float = 0.0) -> ProgramRun:
    """The config's ``[reference]`` trajectory as a program that runs until stopped, with home at ``home``."""
    name = getattr(ref, "name", "reference")
    prog = follow(ref, name=name, home=home, stop_velocity=STOP_VELOCITY, acceleration=ACCELERATION)
    return ProgramRun(name, prog, source="config")


class Phase(Enum):
    IDLE = "idle"
    RUN = "run"
    HOLD = "hold"
    HOME = "home"


class Operation:
    """The program side of ACTIVE. The moves return ``(reference, end)``: the reference to follow on the same time
    axis, and the time [s] at which the loop should ask :meth:`finished` (inf: never by itself)."""

    def __init__(self) -> None:
        self.phase = Phase.IDLE
        self.armed: ProgramRun | None = None
        self.program: ProgramRun | None = None
        self.ref: ProgramReference | None = None
        self.completed = 0
        self._marks: list[float] = []  # program times at which a top-level segment begins
        self._segment = -1

    def op_state(self, state: State) -> OpState:
        if state is not State.ACTIVE:
            return OpState(state.name)
        return {Phase.HOLD: OpState.HELD, Phase.HOME: OpState.STOPPING}.get(self.phase, OpState.RUNNING)

    def start(self, program: ProgramRun) -> ProgramReference:
        """The reference ``start`` hands the loop (its soft start from the measured position is the loop's)."""
        self.program = program
        self.ref = program.reference
        self.phase = Phase.RUN
        self._marks = sorted({a for _, _, a, _ in self.ref.segment_spans() if a > 0.0})
        self._segment = -1
        return self.ref

    def entered(self) -> float:
        """The loop began following the program: ask at once (the first segment's event), then at each boundary."""
        return 0.0 if self.ref is not None else math.inf

    def hold(self, t: float) -> tuple[ProgramReference, float]:
        assert self.ref is not None
        self.ref = self.ref.hold_at(t)
        self.phase = Phase.HOLD
        return self.ref, math.inf

    def resume(self, t: float) -> tuple[ProgramReference, float]:
        assert self.ref is not None
        self.ref = self.ref.resume(t)
        self.phase = Phase.RUN
        return self.ref, self._next_check(t)

    def go_home(self, t: float) -> tuple[ProgramReference, float]:
        """Stop: brake along the path, then ramp home at the program's stop velocity."""
        assert self.ref is not None
        self.ref = self.ref.stop_to_home(t)
        self.phase = Phase.HOME
        return self.ref, self.ref.duration

    def finished(self, t: float) -> float | None:
        """None if the reference has ended at ``t``, else when to ask again."""
        if self.ref is None or self.ref.done(t):
            return None
        return self._next_check(t)

    def _next_check(self, t: float) -> float:
        """When to ask again: at the next segment boundary or the end, in program time from ``t``."""
        assert self.ref is not None
        s = self.ref.program_time(t)
        nxt = (
            next((m for m in self._marks if m > s + 1e-9), self.ref.duration)
            if self.phase is Phase.RUN
            else (self.ref.duration)
        )
        return t + max(RECHECK_S, nxt - s)

    def new_segment(self, t: float) -> dict[str, Any] | None:
        """The program's progress if a top-level segment began since the last call (for an event), else None."""
        if self.ref is None or self.phase is not Phase.RUN:
            return None
        p = self.ref.progress(t).as_dict()
        if p["segment"] == self._segment:
            return None
        self._segment = p["segment"]
        p["segment_name"] = p.pop("name")
        return p

    def at_home(self) -> None:
        """The move home ended: the loop goes back to READY."""
        self.completed += 1
        self.phase = Phase.IDLE
        self.program = self.ref = None

    def dropped(self) -> None:
        """Out of ACTIVE (a fault, a stop): the program is over."""
        self.phase = Phase.IDLE
        self.program = self.ref = None

    def progress(self, t: float) -> dict[str, Any]:
        """Program progress for status and events."""
        out: dict[str, Any] = {"phase": self.phase.value, "armed": self.armed.name if self.armed else ""}
        if self.program is not None and self.ref is not None:
            p = self.ref.progress(t).as_dict()
            p["segment_name"] = p.pop("name")
            out.update(name=self.program.name, elapsed_s=round(self.ref.program_time(t), 3), **p)
        return out
