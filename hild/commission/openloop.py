"""What the daemon runs for an excitation: an open-loop command as a :class:`Controller`, its reference (a hold
at the position the run starts from) and the lead-in of a closed-loop profile.

The daemon knows controllers and references only (``Daemon(cfg, driver, controller=, reference=)``). An
open-loop run is a controller that ignores its inputs and plays the planned command from its own sample count::

    ctrl = OpenLoopController(plan.excitation, nominal, ts)
    Daemon(cfg, driver, controller=ctrl, reference=ctrl.reference)

On the daemon's cycle that starts control, ``ctrl.reset(y, P_L)`` is called with the measured position: the
sample count restarts at 0 and ``ctrl.reference`` holds that position, so the daemon's soft start (a blend from
the measured position into the reference) is a hold as well. The supervisor's checks all stay armed: position
and pressure limits, the command limit and slew, saturation, and the following error, which measures the
excursion from the start position (see :mod:`hild.commission.safety`).

The planned command is sampled once at construction (one float per cycle: 160 kB for 20 s at 1 kHz) so a step
is an index into a list, with no allocation and no envelope or multisine evaluation in the loop.
"""

from __future__ import annotations

import math

from hild.commission.excitation import OpenLoopCommand
from hild.model.controllers.base import Controller
from hild.model.ops import Scalar
from hild.model.params import PlantParams
from hild.model.trajectories import Ref, Trajectory


class StartHold(Trajectory):
    """Hold the position the run started from [m]: NaN until :class:`OpenLoopController` sets it."""

    name = "start-hold"

    def __init__(self) -> None:
        self.position = math.nan

    def eval(self, t: float) -> Ref:
        return self.position, 0.0, 0.0, 0.0


class OpenLoopController(Controller):
    """Plays ``command`` [V] sample by sample from the last :meth:`reset`; 0 V after its end.

    Parameters
    ----------
    command : the planned open-loop command.
    nominal : the model (kept for the interface; an open-loop command uses none).
    ts : the loop period [s] the command is sampled at.
    u_max : output limit [V]; the command is clipped to it (the plan's check keeps it well inside).
    """

    name = "open-loop"

    def __init__(self, command: OpenLoopCommand, nominal: PlantParams, ts: float, u_max: float = 10.0) -> None:
        super().__init__(nominal, ts, u_max)
        self.command = command
        _, u = command.sample(1.0 / ts)
        self._u: list[float] = [min(max(float(v), -u_max), u_max) for v in u]
        self._n = len(self._u)
        self._k = 0
        self.reference = StartHold()

    @property
    def samples(self) -> int:
        """Samples played since the last reset."""
        return self._k

    def reset(self, y0: Scalar = 0.0, p_l0: Scalar = 0.0) -> None:
        self._k = 0
        self.reference.position = float(y0)

    def step(self, y: Scalar, p_l: Scalar, yd: Scalar, yd1: Scalar, yd2: Scalar, yd3: Scalar) -> Scalar:
        k = self._k
        if k >= self._n:
            return 0.0
        self._k = k + 1
        return self._u[k]


class LeadIn(Trajectory):
    """``inner`` delayed by ``lead`` s, holding ``inner(0)`` before: room for the daemon's soft start (a blend
    from the measured position into the reference over ``[reference] soft_start`` s) before the profile plays,
    so the profile runs exactly as planned and checked."""

    name = "lead-in"

    def __init__(self, inner: Trajectory, lead: float) -> None:
        if not lead >= 0.0:
            raise ValueError(f"lead-in {lead!r} s must be >= 0")
        self.inner = inner
        self.lead = float(lead)
        self.start = inner.eval(0.0)[0]
        self.peak = inner.peak
        self.top_frequency = inner.top_frequency

    def eval(self, t: float) -> Ref:
        if t < self.lead:
            return self.start, 0.0, 0.0, 0.0
        return self.inner.eval(t - self.lead)
