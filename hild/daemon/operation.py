"""What an operator asked of an ACTIVE daemon: which program runs, whether it is held or going home.

Pure: the loop passes the time and the reference's state in and gets the reference to follow back. The
supervisor still owns safety (every limit holds whatever runs); this only chooses the reference:

* ``start``: the program's reference, entered with the soft start from the measured position;
* ``hold``: come to rest from where the reference is (velocity to zero at the hold deceleration), and stay;
* ``resume``: blend from the rest position back into the program where it was held;
* ``stop``, and the end of a program: come to rest, then move to the program's home at its stop velocity, then
  READY (valve null, enable off).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum

from hild.daemon.commands import OpState
from hild.daemon.supervisor import State
from hild.model.trajectories import ComeToRest, GoHome, Ref, Shifted, SoftStart, Trajectory

#: Deceleration of a hold and of the first part of a stop [m/s^2] (within what the cylinder does at 10 MPa).
HOLD_ACCELERATION = 1.0
#: Velocity of the move home when a program names none [m/s].
STOP_VELOCITY = 0.01


@dataclass(frozen=True)
class ProgramRun:
    """A test program as the loop runs it: a reference from t = 0, how long it runs (inf: until stopped), its
    home (None: where it started) and the velocity of the move home."""

    name: str
    reference: Trajectory
    duration: float = math.inf
    home: float | None = None
    stop_velocity: float = STOP_VELOCITY
    source: str = ""


class Phase(Enum):
    IDLE = "idle"
    RUN = "run"
    HOLD = "hold"
    HOME = "home"


class Operation:
    """The program side of ACTIVE. Each move returns ``(reference, end)``: what to follow from the next cycle on
    (its t = 0 is the next cycle) and when it ends [s, inf for never]."""

    def __init__(self, soft_start: float, hold_acceleration: float = HOLD_ACCELERATION) -> None:
        self.soft_start = soft_start
        self.hold_acceleration = hold_acceleration
        self.phase = Phase.IDLE
        self.armed: ProgramRun | None = None
        self.program: ProgramRun | None = None
        self.offset = 0.0  # program time at t = 0 of the current reference (RUN)
        self.started_at = math.nan  # measured position where the program started
        self.completed = 0

    def op_state(self, state: State) -> OpState:
        if state is not State.ACTIVE:
            return OpState(state.name)
        return {Phase.HOLD: OpState.HELD, Phase.HOME: OpState.STOPPING}.get(self.phase, OpState.RUNNING)

    def start(self, program: ProgramRun) -> Trajectory:
        """The reference ``start`` hands the loop (its soft start from the measured position is the loop's)."""
        self.program = program
        self.phase = Phase.RUN
        self.offset = 0.0
        self.started_at = math.nan
        return program.reference

    def entered(self, y: float) -> float:
        """The loop began following the program at measured ``y``; returns when it ends [s]."""
        self.started_at = y
        return self.program.duration if self.program is not None else math.inf

    def program_time(self, t: float) -> float:
        return self.offset + t if self.phase is Phase.RUN else self.offset

    def hold(self, now: Ref, t: float) -> tuple[Trajectory, float]:
        """Freeze the reference where it is: ``now`` is its state at the next cycle, ``t`` its time there."""
        self.offset = self.program_time(t)
        self.phase = Phase.HOLD
        return ComeToRest(now[0], now[1], self.hold_acceleration), math.inf

    def resume(self, now: Ref) -> tuple[Trajectory, float]:
        assert self.program is not None
        self.phase = Phase.RUN
        inner = Shifted(self.program.reference, self.offset)
        return SoftStart(inner, now[0], self.soft_start), self.program.duration - self.offset

    def go_home(self, now: Ref) -> tuple[Trajectory, float]:
        """Stop: come to rest, then move home at the program's stop velocity."""
        prog = self.program
        home = prog.home if prog is not None and prog.home is not None else self.started_at
        if not math.isfinite(home):
            home = now[0]
        v = prog.stop_velocity if prog is not None else STOP_VELOCITY
        self.phase = Phase.HOME
        g = GoHome(now[0], now[1], home, v, self.hold_acceleration)
        return g, g.duration

    def at_home(self) -> None:
        """The move home ended: the loop goes back to READY."""
        self.completed += 1
        self.phase = Phase.IDLE
        self.program = None

    def left(self, t: float, end: float) -> float:
        return max(0.0, end - t) if math.isfinite(end) else math.inf

    def progress(self, t: float, end: float) -> dict[str, object]:
        """Program progress for status and events."""
        prog = self.program
        out: dict[str, object] = {"phase": self.phase.value, "armed": self.armed.name if self.armed else ""}
        if prog is not None:
            elapsed = self.program_time(t)
            out.update(
                name=prog.name,
                elapsed_s=round(elapsed, 3),
                duration_s=prog.duration if math.isfinite(prog.duration) else None,
                left_s=round(max(0.0, prog.duration - elapsed), 3) if math.isfinite(prog.duration) else None,
            )
            describe = getattr(prog.reference, "progress", None)
            if callable(describe) and self.phase is not Phase.HOME:
                out.update(describe(elapsed))
        return out
