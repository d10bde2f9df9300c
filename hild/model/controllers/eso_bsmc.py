"""The paper's controller: backstepping sliding-mode control on extended state observers (ESO-BSMC).

Two observers, both exact ZOH current estimators (:mod:`hild.model.controllers.observer`):

* a 3rd-order *position* ESO on the measured y, states (y, v, d2), model
  ``v' = x3 - (B/m) v - (K/m) y + d2``, ``d2' = 0``, input the measured x3 = A P_L / m, bandwidth ``omega_o1``;
* a 2nd-order *pressure* ESO on the measured x3, states (x3, d3), model
  ``x3' = -(4 beta_e C_t / V_t) x3 + q + d3``, ``d3' = 0``, input
  ``q = g3(P_L, u) u - (4 beta_e A^2 / (m V_t)) v_hat`` with the command actually applied over the period,
  bandwidth ``omega_o2``.

(The paper's eq. 8 drives the pressure observer with the position error and drops the d2 estimate from the
velocity line; this is the consistent form.) The estimates enter :class:`BacksteppingLaw`: d2_hat in alpha2,
d3_hat in u, and the derivative of d2_hat, low-passed with ``d2dot_tau``, in alpha2_dot.
"""

from __future__ import annotations

import math
from typing import ClassVar

import numpy as np

from hild.model.controllers.backstepping import K, BacksteppingLaw, RobustGains, _gain
from hild.model.controllers.base import D2_HAT, D3_HAT, S1, S2, S3, V_HAT, Y_HAT, Controller, Search, Signal
from hild.model.controllers.observer import design
from hild.model.ops import FLOAT, Ops, Scalar
from hild.model.params import PlantParams


class EsoBsmcGains(RobustGains):
    positional: ClassVar[tuple[str, ...]] = ("k1", "k2", "k3", "omega_o1", "omega_o2", "d2dot_tau")

    k1: float = _gain(unit_="1/s")
    k2: float = _gain(unit_="1/s")
    k3: float = _gain(unit_="1/s")
    omega_o1: float = _gain(unit_="rad/s", doc="position ESO bandwidth")
    omega_o2: float = _gain(unit_="rad/s", doc="pressure ESO bandwidth")
    d2dot_tau: float = _gain(0.01, unit_="s")


class EsoBsmc(Controller):
    """ESO-based backstepping sliding-mode controller."""

    name = "eso-bsmc"
    Gains = EsoBsmcGains
    SEARCH = (K, Search("omega_o1", 10.0, 1000.0), Search("omega_o2", 30.0, 5000.0))
    SCALE = K.sets
    SIGNALS: ClassVar[tuple[Signal, ...]] = (Y_HAT, V_HAT, D2_HAT, D3_HAT, S1, S2, S3)

    def __init__(self, gains: EsoBsmcGains, nominal: PlantParams, ts: float, ops: Ops = FLOAT) -> None:
        super().__init__(nominal, ts, gains.u_max, ops)
        self.gains = gains
        law = self.law = BacksteppingLaw(nominal, gains, ops)
        pos = design(
            np.array([[0.0, 1.0, 0.0], [-law.c, -law.b, 1.0], [0.0, 0.0, 0.0]]),
            np.array([0.0, 1.0, 0.0]),
            ts,
            gains.omega_o1,
        )
        self.position_observer = pos
        (self._f11, self._f12, self._f13), (self._f21, self._f22, self._f23), (self._f31, self._f32, self._f33) = (
            pos.phi
        )
        self._g1, self._g2, self._g3 = pos.gamma
        self._l1, self._l2, self._l3 = pos.gain
        prs = design(np.array([[-law.a, 1.0], [0.0, 0.0]]), np.array([1.0, 0.0]), ts, gains.omega_o2)
        self.pressure_observer = prs
        (self._h11, self._h12), (self._h21, self._h22) = prs.phi
        self._j1, self._j2 = prs.gamma
        self._m1, self._m2 = prs.gain
        self._ad = math.exp(-ts / gains.d2dot_tau)
        self._inv_ts = 1.0 / ts
        self.reset()

    def reset(self, y0: Scalar = 0.0, p_l0: Scalar = 0.0) -> None:
        z = 0.0 * (y0 + p_l0)
        x3 = self.law.am * p_l0 + z
        self._z1, self._z2, self._z3 = y0 + z, z, z
        self._w1, self._w2 = x3, z
        self._x3_prev = x3
        self._pl_prev = p_l0 + z
        self._q_prev = z
        self._d2dot = z
        self.v_hat = self.d2_hat = self.d3_hat = z
        self.y_hat = y0 + z
        self.s1 = self.s2 = self.s3 = z

    def step(self, y: Scalar, p_l: Scalar, yd: Scalar, yd1: Scalar, yd2: Scalar, yd3: Scalar) -> Scalar:
        law = self.law
        # Position ESO: predict over the last period with the x3 that was measured at its start, correct with y.
        w = self._x3_prev
        z1, z2, z3 = self._z1, self._z2, self._z3
        d2_old = z3
        p1 = self._f11 * z1 + self._f12 * z2 + self._f13 * z3 + self._g1 * w
        p2 = self._f21 * z1 + self._f22 * z2 + self._f23 * z3 + self._g2 * w
        p3 = self._f31 * z1 + self._f32 * z2 + self._f33 * z3 + self._g3 * w
        r = y - p1
        z1 = p1 + self._l1 * r
        z2 = p2 + self._l2 * r
        z3 = p3 + self._l3 * r
        # Pressure ESO: predict with the input applied over the last period, correct with the measured x3.
        x3m = law.am * p_l
        q = self._q_prev
        c1 = self._h11 * self._w1 + self._h12 * self._w2 + self._j1 * q
        c2 = self._h21 * self._w1 + self._h22 * self._w2 + self._j2 * q
        r2 = x3m - c1
        w1 = c1 + self._m1 * r2
        w2 = c2 + self._m2 * r2
        ad = self._ad
        d2dot = ad * self._d2dot + (1.0 - ad) * (z3 - d2_old) * self._inv_ts
        u = law.command(z1, z2, w1, p_l, z3, w2, d2dot, yd, yd1, yd2, yd3)
        self._z1, self._z2, self._z3 = z1, z2, z3
        self._w1, self._w2 = w1, w2
        self._d2dot = d2dot
        self._x3_prev = x3m
        self._pl_prev = p_l
        self._q_prev = law.g3 * u - law.e * z2
        self.y_hat, self.v_hat, self.d2_hat, self.d3_hat = z1, z2, z3, w2
        self.s1, self.s2, self.s3 = law.s1, law.s2, law.s3
        return u

    def take_over(self, y0: Scalar, p_l0: Scalar, u0: Scalar) -> None:
        """Reset at the measured state, the disturbance estimates balanced so that the model is at rest there
        with ``u0`` applied (:meth:`balance`): the first step holding ``y0`` returns about ``u0``."""
        self.reset(y0, p_l0)
        self.balance(self.ops.clip(u0 + 0.0 * y0, -self.u_max, self.u_max), p_l0)

    def balance(self, u0: Scalar, p_l0: Scalar) -> None:
        """Set d2_hat and d3_hat so that the model is at rest at the present estimates with ``u0`` applied."""
        law = self.law
        x3 = self._w1
        self._z3 = law.c * self._z1 - x3  # y'' = 0 at v = 0
        g3u = law.g3_for(u0, p_l0) * u0
        self._w2 = law.a * x3 - g3u  # x3' = 0
        self._q_prev = g3u
        self.d2_hat, self.d3_hat = self._z3, self._w2

    def skip(self, n: int) -> None:
        # Predictions only, with the inputs held: x3 as last measured, g3(P_L, u) u as last applied.
        e = self.law.e
        w = self._x3_prev
        g3u = self._q_prev + e * self._z2
        z1, z2, z3, w1, w2 = self._z1, self._z2, self._z3, self._w1, self._w2
        for _ in range(n):
            q = g3u - e * z2
            z1, z2, z3 = (
                self._f11 * z1 + self._f12 * z2 + self._f13 * z3 + self._g1 * w,
                self._f21 * z1 + self._f22 * z2 + self._f23 * z3 + self._g2 * w,
                self._f31 * z1 + self._f32 * z2 + self._f33 * z3 + self._g3 * w,
            )
            w1, w2 = self._h11 * w1 + self._h12 * w2 + self._j1 * q, self._h21 * w1 + self._h22 * w2 + self._j2 * q
        self._z1, self._z2, self._z3, self._w1, self._w2 = z1, z2, z3, w1, w2
        self._q_prev = g3u - e * z2

    def applied(self, u: Scalar) -> None:
        self._q_prev = self.law.g3_for(u, self._pl_prev) * u - self.law.e * self._z2
