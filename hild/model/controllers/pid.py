"""PID position control in SI units.

Derivative on measurement through a first-order filter (no derivative kick on reference steps), conditional
integration as anti-windup (the integrator holds while the output is limited, by its own range or by what the
supervisor sent instead (:meth:`PID.applied`), and the error would drive it further), output limits, and
bumpless reset from the measured position.
"""

from __future__ import annotations

import math
from typing import ClassVar

from pydantic import Field

from hild.configcore import unit
from hild.model.controllers.base import D_TERM, I_TERM, P_TERM, V_HAT, Controller, Search, Signal
from hild.model.ops import FLOAT, Ops, Scalar
from hild.model.params import PlantParams
from hild.tables import Section


class PIDGains(Section):
    positional: ClassVar[tuple[str, ...]] = ("kp", "ki", "kd", "derivative_tau", "u_max")

    kp: float = Field(ge=0.0, json_schema_extra=unit("V/m"))
    ki: float = Field(ge=0.0, json_schema_extra=unit("V/(m s)"))
    kd: float = Field(ge=0.0, json_schema_extra=unit("V s/m"))
    derivative_tau: float = Field(
        1e-3, gt=0.0, description="derivative filter time constant", json_schema_extra=unit("s")
    )
    u_max: float = Field(10.0, gt=0.0, json_schema_extra=unit("V"))


class PID(Controller):
    """u = kp e + ki integral(e) - kd d(y)/dt, e = yd - y, clipped to +-u_max."""

    name = "pid"
    Gains = PIDGains
    SEARCH = (Search("kp", 20.0, 2e4), Search("ki", 10.0, 1e6), Search("kd", 1e-3, 100.0))
    SCALE = ("kp", "ki", "kd")
    SIGNALS: ClassVar[tuple[Signal, ...]] = (
        Signal("v_hat", V_HAT.unit, "filtered velocity of the derivative term"),
        P_TERM,
        I_TERM,
        D_TERM,
    )

    def __init__(self, gains: PIDGains, nominal: PlantParams, ts: float, ops: Ops = FLOAT) -> None:
        super().__init__(nominal, ts, gains.u_max, ops)
        self.gains = gains.plain()  # read every step: a slotted copy (hild.configcore.Section.plain)
        self._a = math.exp(-ts / gains.derivative_tau)
        self.reset()

    def reset(self, y0: Scalar = 0.0, p_l0: Scalar = 0.0) -> None:
        z = 0.0 * y0
        self._y_prev = y0 + z
        self._periods = 1  # sample periods since the last step (more after skipped ones)
        self._vf = z
        self._integral = z
        self._u = z  # the command the valve got (the output, or what applied() said was sent instead)
        self._demand = z  # the unlimited output p + i + d that command answered
        self.v_hat = z
        self.p_term = z
        self.i_term = z
        self.d_term = z

    def step(self, y: Scalar, p_l: Scalar, yd: Scalar, yd1: Scalar, yd2: Scalar, yd3: Scalar) -> Scalar:
        o = self.ops
        g = self.gains
        e = yd - y
        a = self._a
        self._vf = a * self._vf + (1.0 - a) * (y - self._y_prev) / (self.ts * self._periods)
        self._y_prev = y
        self._periods = 1
        p_term = g.kp * e
        d_term = -g.kd * self._vf
        # Conditional integration: integrate unless the last command was limited (clipped here, or shaped by the
        # supervisor) below or above its demand in the direction of e.
        umax = self.u_max
        sent, demand = self._u, self._demand
        pushing = o.where(sent < demand, e > 0.0, o.where(sent > demand, e < 0.0, False))
        integral = o.where(pushing, self._integral, self._integral + g.ki * e * self.ts)
        self._integral = o.clip(integral, -umax, umax)
        demand = p_term + self._integral + d_term
        u = o.clip(demand, -umax, umax)
        self._u = u
        self._demand = demand
        self.v_hat = self._vf
        self.p_term = p_term
        self.i_term = self._integral
        self.d_term = d_term
        return u

    def take_over(self, y0: Scalar, p_l0: Scalar, u0: Scalar) -> None:
        """Reset at ``y0`` with the integrator holding ``u0``: zero error gives the last command again."""
        self.reset(y0, p_l0)
        self._integral = self._u = self._demand = self.i_term = self.ops.clip(u0 + 0.0 * y0, -self.u_max, self.u_max)

    def skip(self, n: int) -> None:
        # The next derivative spans n + 1 periods of motion.
        self._periods += n

    def applied(self, u: Scalar) -> None:
        self._u = u
