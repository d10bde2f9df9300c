"""A test program as the daemon runs it (:class:`ProgramRun`), and the config's own reference as one.

:mod:`hild.daemon.motion` follows it; :mod:`hild.app.programs` compiles and checks a program file into one, off
the loop.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from hild.model.reference import ProgramReference, follow
from hild.model.segments import Acquisition
from hild.model.trajectories import Trajectory

#: Velocity of the move home, and the acceleration bound of a hold and a stop, for the config's own reference
#: (a program file names its own) [m/s, m/s^2].
STOP_VELOCITY = 0.01
ACCELERATION = 0.5
#: How far the actuator may be from where a checked program starts when it is started [m]; farther, ``start``
#: is refused and the program must be loaded (compiled and checked from the measured position) again.
START_TOLERANCE = 0.5e-3


@dataclass(frozen=True)
class TestLink:
    """The test a run belongs to: a test stopped by a fault or an operator is resumed at its count in a run of
    its own (``hild ctl resume-test RUN``); the run records of one test share its ``test_id``."""

    test_id: str
    #: this run's number in the test, from 1
    run: int = 1
    #: the run record this run resumes ("" for the first)
    resumed_from: str = ""
    #: where the whole program was compiled and checked from [m] (a resumed run compiles it from there again)
    start_m: float = math.nan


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
    #: what its reference is: a position [m], or a force [N] (the config's force reference, ``[reference] mode``)
    mode: str = "position"
    #: the test this run continues (a resumed test), or None: the run begins a test of its own
    test: TestLink | None = None
    #: what the run record stores besides every row (the program's ``[acquisition]``; None: nothing more)
    acquisition: Acquisition | None = None

    @property
    def duration(self) -> float:
        return self.reference.duration

    @property
    def checked_from(self) -> float:
        """Where the program was compiled and checked from [m]: its reference's start for a program file; NaN for
        the config's reference or a plain trajectory, which are entered from anywhere with the soft start."""
        if self.source in ("", "config"):
            return math.nan
        ref = self.reference
        y0 = getattr(ref, "start_position", math.nan)
        if math.isfinite(y0):
            return float(y0)
        # a program that begins in force control: its first value is a force (NaN: where it starts is not known)
        return math.nan if getattr(ref.pieces[0], "mode", "position") == "force" else ref.eval(0.0)[0]


#: A force reference's way home (to 0 N) after a stop: its rate [N/s] and acceleration [N/s^2].
FORCE_RATE = 1000.0
FORCE_ACCELERATION = 5000.0


def config_program(ref: Trajectory, home: float = 0.0, mode: str = "position") -> ProgramRun:
    """The config's ``[reference]`` trajectory as a program that runs until stopped, with home at ``home`` (a
    force reference: 0 N, reached at :data:`FORCE_RATE`)."""
    name = getattr(ref, "name", "reference")
    if mode == "force":
        prog = follow(ref, name=name, home=0.0, stop_velocity=FORCE_RATE, acceleration=FORCE_ACCELERATION)
    else:
        prog = follow(ref, name=name, home=home, stop_velocity=STOP_VELOCITY, acceleration=ACCELERATION)
    return ProgramRun(name, prog, source="config", mode=mode)
