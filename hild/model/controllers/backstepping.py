"""Backstepping control of the valve-controlled cylinder, and the classical (observer-less) controller.

:class:`BacksteppingLaw` is the law of the paper's Section 3.2 made consistent (see ``docs`` in the README):

.. math::

    s_1 = x_1 - y_d,\\quad \\alpha_1 = \\dot y_d - k_1 s_1,\\quad s_2 = x_2 - \\alpha_1

    \\alpha_2 = -k_2 s_2 - s_1 - \\bar f_2 - \\hat d_2 + \\dot\\alpha_1 - \\rho_2\\,\\mathrm{sat}(s_2/\\varepsilon_2)

    s_3 = x_3 - \\alpha_2,\\quad
    \\bar g_3 u = -k_3 s_3 - s_2 - \\bar f_3 - \\hat d_3 + \\dot\\alpha_2 - \\rho_3\\,\\mathrm{sat}(s_3/\\varepsilon_3)

with ``sat(s) = s / sqrt(s^2 + eps^2)`` (continuous: no chattering), ``rho = mu * delta`` (mu > 1 times a bound
delta on the residual estimation error, where the paper wrongly puts the unknown disturbance itself),
``alpha1_dot`` and ``alpha2_dot`` from analytic partials (eq. 22/28 with the reference terms indexed right,
including ``dalpha2/dd2 * d2_dot``), and ``g3`` evaluated with ``sign(u) = sign(numerator)`` (g3 > 0) and the
radicand floored at ``g3_floor * P_s``. The classical controller is the same law with no disturbance estimates
and a model-based velocity observer.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np
from pydantic import Field

from hild.configcore import unit
from hild.model.controllers.base import NAN, S1, S2, S3, V_HAT, Y_HAT, Controller, Search, Signal
from hild.model.ops import Scalar
from hild.model.controllers.observer import design
from hild.model.ops import FLOAT, Ops
from hild.model.params import PlantParams
from hild.tables import Section

if TYPE_CHECKING:
    from hild.model.controllers.eso_bsmc import EsoBsmcGains


def _gain(default: Any = ..., *, gt: float | None = 0.0, ge: float | None = None, le: float | None = None,
          unit_: str = "", doc: str = "") -> Any:  # fmt: skip
    """One gain: positive unless said otherwise, finite, with its unit."""
    bounds = {"ge": ge} if ge is not None else {"gt": gt}
    return Field(default, **bounds, le=le, description=doc, json_schema_extra=unit(unit_))


#: The narrowest width of a robust term's saturation s / sqrt(s^2 + eps^2) (in its s's unit). Narrower, it is a sign
#: function (the chattering the law avoids), and at widths far below (eps^2 or eps^3 underflowing) the law divided
#: 0 by 0 at s = 0.
EPS_MIN = 1e-6


class RobustGains(Section):
    """The robust terms, the g3 floor and the output limit, shared by both backstepping laws (keyword only)."""

    mu2: float = _gain(1.5, ge=1.0, unit_="-")
    eps2: float = _gain(0.6, ge=EPS_MIN, unit_="m/s")
    delta2: float = _gain(0.0, ge=0.0, unit_="m/s^2")
    mu3: float = _gain(1.5, ge=1.0, unit_="-")
    eps3: float = _gain(1.0, ge=EPS_MIN, unit_="m/s^2")
    delta3: float = _gain(0.0, ge=0.0, unit_="m/s^3")
    g3_floor: float = _gain(0.05, le=1.0, unit_="x P_s")
    u_max: float = _gain(10.0, unit_="V")


class BacksteppingGains(RobustGains):
    positional: ClassVar[tuple[str, ...]] = ("k1", "k2", "k3", "observer_bandwidth")

    k1: float = _gain(unit_="1/s")
    k2: float = _gain(unit_="1/s")
    k3: float = _gain(unit_="1/s")
    observer_bandwidth: float = _gain(200.0, unit_="rad/s", doc="velocity observer")


#: The three loop gains as one dimension of the tuner's search (both backstepping laws).
K = Search("k", 5.0, 1000.0, sets=("k1", "k2", "k3"))


class BacksteppingLaw:
    """The backstepping law with precomputed nominal coefficients; shared by both backstepping controllers."""

    def __init__(self, nominal: PlantParams, g: BacksteppingGains | EsoBsmcGains, ops: Ops) -> None:
        p = nominal
        self.ops = ops
        self.k1, self.k2, self.k3 = g.k1, g.k2, g.k3
        self.rho2 = g.mu2 * g.delta2
        self.rho3 = g.mu3 * g.delta3
        self.e2sq = g.eps2 * g.eps2
        self.e3sq = g.eps3 * g.eps3
        self.b = p.B / p.m
        self.c = p.K / p.m
        self.am = p.A / p.m  # x3 = am * P_L
        self.e = 4.0 * p.beta_e * p.A * p.A / (p.m * p.V_t)
        self.a = 4.0 * p.beta_e * p.C_t / p.V_t
        self.g = 4.0 * p.beta_e * p.A * p.flow_gain / (p.m * p.V_t)
        self.ps = p.P_s
        self.floor = g.g3_floor * p.P_s
        self.u_max = g.u_max
        self.s1 = self.s2 = self.s3 = NAN
        self.g3 = NAN

    def alpha2_terms(
        self, x1: Scalar, x2: Scalar, d2: Scalar, yd: Scalar, yd1: Scalar, yd2: Scalar
    ) -> tuple[Scalar, Scalar, Scalar, Scalar, Scalar, Scalar, Scalar, Scalar]:
        """(s1, s2, f2, alpha2, d alpha2/d x1, d/d x2, d/d yd, d/d yd') with the analytic partials.

        alpha2 also depends on yd'' (partial 1) and d2_hat (partial -1).
        """
        k1, k2 = self.k1, self.k2
        s1 = x1 - yd
        s2 = x2 - yd1 + k1 * s1
        sq = s2 * s2 + self.e2sq
        rt = self.ops.sqrt(sq)
        rho_d = self.rho2 * self.e2sq / (sq * rt)  # rho2 * d sat(s2) / d s2
        f2 = -self.b * x2 - self.c * x1
        alpha2 = -k2 * s2 - s1 - f2 - d2 + yd2 - k1 * (x2 - yd1) - self.rho2 * s2 / rt
        return (
            s1,
            s2,
            f2,
            alpha2,
            self.c - k1 * (k2 + rho_d) - 1.0,
            self.b - k1 - k2 - rho_d,
            k1 * (k2 + rho_d) + 1.0,
            k1 + k2 + rho_d,
        )

    def command(
        self,
        x1: Scalar,
        x2: Scalar,
        x3: Scalar,
        p_l: Scalar,
        d2: Scalar,
        d3: Scalar,
        d2dot: Scalar,
        yd: Scalar,
        yd1: Scalar,
        yd2: Scalar,
        yd3: Scalar,
    ) -> Scalar:
        """The command [V] from the state estimates, disturbance estimates and the reference (a named method: calling
        an instance through ``__call__`` costs ~2.5x a method call on CPython 3.11)."""
        o = self.ops
        s1, s2, f2, alpha2, da_x1, da_x2, da_yd, da_yd1 = self.alpha2_terms(x1, x2, d2, yd, yd1, yd2)
        s3 = x3 - alpha2
        alpha2_dot = da_x1 * x2 + da_x2 * (x3 + f2 + d2) + da_yd * yd1 + da_yd1 * yd2 + yd3 - d2dot
        f3 = -self.e * x2 - self.a * x3
        num = -self.k3 * s3 - s2 - f3 - d3 + alpha2_dot - self.rho3 * s3 / o.sqrt(s3 * s3 + self.e3sq)
        ps = self.ps
        g3 = self.g * o.sqrt(o.maximum(o.where(num >= 0.0, ps - p_l, ps + p_l), self.floor))
        self.s1, self.s2, self.s3, self.g3 = s1, s2, s3, g3
        return o.clip(num / g3, -self.u_max, self.u_max)

    def g3_for(self, u: Scalar, p_l: Scalar) -> Scalar:
        """g3 for a given command sign at load pressure ``p_l`` (for observers fed the applied command)."""
        o = self.ops
        ps = self.ps
        return self.g * o.sqrt(o.maximum(o.where(u >= 0.0, ps - p_l, ps + p_l), self.floor))


class Backstepping(Controller):
    """Classical backstepping: the law with no disturbance estimates, on a model-based velocity observer.

    The observer is a current estimator of (y, v) on the nominal ``v' = x3 - (B/m) v - (K/m) y`` with the
    measured x3 = A P_L / m as input; it has no integral action, so a load step leaves an offset.
    """

    name = "backstepping"
    Gains = BacksteppingGains
    SEARCH = (K, Search("observer_bandwidth", 20.0, 3000.0))
    SCALE = K.sets
    SIGNALS: ClassVar[tuple[Signal, ...]] = (Y_HAT, V_HAT, S1, S2, S3)

    def __init__(self, gains: BacksteppingGains, nominal: PlantParams, ts: float, ops: Ops = FLOAT) -> None:
        super().__init__(nominal, ts, gains.u_max, ops)
        self.gains = gains
        self.law = BacksteppingLaw(nominal, gains, ops)
        b, c = self.law.b, self.law.c
        obs = design(np.array([[0.0, 1.0], [-c, -b]]), np.array([0.0, 1.0]), ts, gains.observer_bandwidth)
        (self._f11, self._f12), (self._f21, self._f22) = obs.phi
        self._g1, self._g2 = obs.gamma
        self._l1, self._l2 = obs.gain
        self.reset()

    def reset(self, y0: Scalar = 0.0, p_l0: Scalar = 0.0) -> None:
        z = 0.0 * (y0 + p_l0)
        self._z1 = y0 + z
        self._z2 = z
        self._x3_prev = self.law.am * p_l0 + z
        self.v_hat = z
        self.y_hat = y0 + z
        self.s1 = self.s2 = self.s3 = z

    def step(self, y: Scalar, p_l: Scalar, yd: Scalar, yd1: Scalar, yd2: Scalar, yd3: Scalar) -> Scalar:
        law = self.law
        w = self._x3_prev
        z1, z2 = self._z1, self._z2
        p1 = self._f11 * z1 + self._f12 * z2 + self._g1 * w
        p2 = self._f21 * z1 + self._f22 * z2 + self._g2 * w
        r = y - p1
        z1 = p1 + self._l1 * r
        z2 = p2 + self._l2 * r
        self._z1, self._z2 = z1, z2
        x3 = law.am * p_l
        self._x3_prev = x3
        u = law.command(z1, z2, x3, p_l, 0.0, 0.0, 0.0, yd, yd1, yd2, yd3)
        self.y_hat, self.v_hat = z1, z2
        self.s1, self.s2, self.s3 = law.s1, law.s2, law.s3
        return u

    def skip(self, n: int) -> None:
        w = self._x3_prev
        z1, z2 = self._z1, self._z2
        for _ in range(n):
            z1, z2 = (
                self._f11 * z1 + self._f12 * z2 + self._g1 * w,
                self._f21 * z1 + self._f22 * z2 + self._g2 * w,
            )
        self._z1, self._z2 = z1, z2
