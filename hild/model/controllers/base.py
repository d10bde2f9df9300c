"""The interface every control law of hild implements.

A controller is pure: state and measurement in, command out, with no clock, IO or logging. Time enters only
through the sample period ``ts`` given at construction. The same object runs on plain floats in the real-time
loop and, built with ``ops=ARRAY``, on numpy arrays (one entry per plant) in the Monte Carlo.

Signals for telemetry are plain attributes, NaN where a law has no such signal: ``y_hat`` (position estimate,
m), ``v_hat`` (velocity estimate, m/s), ``d2_hat`` (m/s^2), ``d3_hat`` (m/s^3), ``s1`` (m), ``s2`` (m/s),
``s3`` (m/s^2), ``p_term``, ``i_term``, ``d_term`` (V).
"""

from __future__ import annotations

import math
from typing import Any, ClassVar

from hild.model.ops import FLOAT, Ops
from hild.model.params import PlantParams

NAN = math.nan

#: Names of the internal signals every controller exposes, in telemetry order.
SIGNALS = ("y_hat", "v_hat", "d2_hat", "d3_hat", "s1", "s2", "s3", "p_term", "i_term", "d_term")


class Controller:
    """Base class: holds the nominal model, the sample period, the output limit and the signal attributes."""

    name: ClassVar[str] = ""

    y_hat: Any = NAN
    v_hat: Any = NAN
    d2_hat: Any = NAN
    d3_hat: Any = NAN
    s1: Any = NAN
    s2: Any = NAN
    s3: Any = NAN
    p_term: Any = NAN
    i_term: Any = NAN
    d_term: Any = NAN

    def __init__(self, nominal: PlantParams, ts: float, u_max: float, ops: Ops = FLOAT) -> None:
        if not ts > 0:
            raise ValueError(f"sample period ts = {ts!r} s must be positive")
        if not u_max > 0:
            raise ValueError(f"output limit u_max = {u_max!r} V must be positive")
        self.nominal = nominal
        self.ts = float(ts)
        self.u_max = float(u_max)
        self.ops = ops

    def reset(self, y0: Any = 0.0, p_l0: Any = 0.0) -> None:
        """Forget all state; start at rest at position ``y0`` [m] with load pressure ``p_l0`` [Pa]."""
        raise NotImplementedError

    def step(self, y: Any, p_l: Any, yd: Any, yd1: Any, yd2: Any, yd3: Any) -> Any:
        """One sample: measured position ``y`` [m] and load pressure ``p_l`` [Pa], the reference and its first
        three derivatives; returns the command [V], finite and within +-``u_max``."""
        raise NotImplementedError

    def applied(self, u: Any) -> None:
        """Tell the controller the command actually sent differs from the one it returned (supervisor limits).

        Observers and anti-windup then use what the valve really got. The default does nothing.
        """

    def skip(self, n: int) -> None:
        """``n`` sample periods passed without a step (the loop overran and skipped them) while the last
        command was held. Laws with a model advance it over that time, so that the next step's correction sees
        a time-consistent state rather than a jump of ``n`` periods in one. The default does nothing."""

    def signals(self) -> dict[str, Any]:
        """The internal signals by name (not for the hot path)."""
        return {k: getattr(self, k) for k in SIGNALS}
