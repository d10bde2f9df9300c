"""Force control laws: a PID on the load cell (the baseline) and the paper's ESO-based law on the force.

The load cell reads the specimen, which sits behind the piston's mass: with x3 = A P_L / m,

    m y'' = A P_L - B y' - K y - F           (the paper's eq. 4, F the specimen's force)
    F     = A P_L - (m y'' + B y' + K y)     (the actuator's force less the inertia and friction terms)

and the pressure's dynamics (eq. 5) drive A P_L. The inertia term is not small: against the shipped 1e6 N/m
specimen the 300 kg piston resonates at sqrt(k_s / m) = 9.2 Hz, and a 10 Hz force sine needs an actuator force
of the opposite sign to the specimen's. The force is therefore not of relative degree one in the command: a law
that treats ``A P_L - F`` as a disturbance cancels its own input gain. :class:`EsoForce` keeps the paper's
three steps in the force's own coordinate: with ``k_s`` the specimen stiffness the law assumes, q = F / k_s (the
specimen's deflection as the load cell sees it, in m) obeys

    q''  = x3 - ((B + c_s) / m) q' - ((K + k_s) / m) q + d2
    x3'  = g3(P_L, u) u - (4 beta_e A^2 / (m V_t)) q' - (4 beta_e C_t / V_t) x3 + d3

which is the position model of :mod:`hild.model.controllers.eso_bsmc` with K + k_s for K and B + c_s for B: the
velocity step carries the specimen's force (its ``F/m``), the load-pressure dynamics are the inner step, and the
ESOs take the lumped disturbances, among them every error of the specimen's model (its stiffness, softening,
damping, damage). The tracking feedback is on the measured force, not on the position: the load cell's 5 N of
noise are 5 um of q, eight times less than the position sensor's 40 um. A wrong ``k_s`` scales the loop's gain
and the feed-forward (q is F / k_s, the plant's true deflection F / k), which the ESOs correct; the force it
tracks is the measured one, so a stiffness error leaves no steady force error.

:class:`PIDForce` is the position PID on the force: derivative on the measured force through a first-order
filter, conditional integration, output limits.

Both are pure (no clock, IO or logging), per-sample float maths, and share the step and reset of
:class:`~hild.model.controllers.base.ForceController`: ``step(y, p_l, f, fd, fd1, fd2, fd3)``,
``reset(y0, p_l0, f0, u0)``, bumpless: after a reset from the measured values and the last command, a step
that holds the measured force returns that command. Both declare default gains (the shipped tuned ones), so a
gains file needs their sections only to change them.
"""

from __future__ import annotations

from typing import ClassVar

from pydantic import Field

from hild.configcore import unit
from hild.model.controllers.backstepping import EPS_MIN, K, RobustGains, _gain
from hild.model.controllers.base import (
    D2_HAT,
    D3_HAT,
    D_TERM,
    F_HAT,
    FDOT_HAT,
    I_TERM,
    P_TERM,
    ForceController,
    Search,
    Signal,
)
from hild.model.controllers.eso_bsmc import EsoBsmc, EsoBsmcGains
from hild.model.controllers.pid import PID, PIDGains
from hild.model.ops import FLOAT, Ops, Scalar
from hild.model.params import PlantParams
from hild.tables import Section

#: The largest specimen stiffness [N/m] and damping [N s/m] a force law's gains may name (as a scenario's).
MAX_STIFFNESS = 1e10
MAX_DAMPING = 1e7


# -- PID ------------------------------------------------------------------------------------------------------


class PIDForceGains(Section):
    """``[pid_force]``. The defaults are the shipped tuned gains (configs/gains/tuned.toml, docs/control.md)."""

    positional: ClassVar[tuple[str, ...]] = ("kp", "ki", "kd", "derivative_tau", "u_max")

    kp: float = Field(4e-3, ge=0.0, le=1.0, json_schema_extra=unit("V/N"))
    ki: float = Field(0.18, ge=0.0, le=1e4, json_schema_extra=unit("V/(N s)"))
    kd: float = Field(4e-5, ge=0.0, le=1.0, json_schema_extra=unit("V s/N"))
    derivative_tau: float = Field(
        1e-3, gt=0.0, le=1.0, description="derivative filter time constant", json_schema_extra=unit("s")
    )
    u_max: float = Field(10.0, gt=0.0, le=10.0, json_schema_extra=unit("V"))


class PIDForce(ForceController):
    """u = kp e + ki integral(e) - kd d(f)/dt, e = fd - f [N], clipped to +-u_max: the position law's PID
    (:class:`~hild.model.controllers.pid.PID`: filtered derivative on the measurement, conditional integration)
    run on the measured force."""

    name = "pid-force"
    Gains = PIDForceGains
    #: The tuner's space (hild tune --controller pid-force), in V/N: the defaults sit 2-3 decades inside each.
    SEARCH = (Search("kp", 1e-5, 0.1), Search("ki", 1e-3, 100.0), Search("kd", 1e-8, 1e-2))
    SIGNALS: ClassVar[tuple[Signal, ...]] = (FDOT_HAT, P_TERM, I_TERM, D_TERM)

    def __init__(self, gains: PIDForceGains, nominal: PlantParams, ts: float, ops: Ops = FLOAT) -> None:
        super().__init__(nominal, ts, gains.u_max, ops)
        self.gains = gains.plain()
        self.inner = PID(PIDGains.model_validate(gains.model_dump()), nominal, ts, ops)
        self._scalar = ops is FLOAT
        self.reset()

    def reset(self, y0: Scalar = 0.0, p_l0: Scalar = 0.0, f0: Scalar = 0.0, u0: Scalar = 0.0) -> None:
        self.refused = 0
        z = 0.0 * (y0 + p_l0 + f0)
        # bumpless: the integrator holds the last command, so that zero error gives it again
        self.inner.take_over(f0 + z, p_l0 + z, u0 + z)
        self._publish()

    def step(  # type: ignore[override]
        self, y: Scalar, p_l: Scalar, f: Scalar, fd: Scalar, fd1: Scalar, fd2: Scalar, fd3: Scalar
    ) -> Scalar:
        if self._scalar and not self.sane(y, p_l, f, fd, fd1, fd2, fd3):
            return self._refuse()
        u = self.inner.step(f, p_l, fd, fd1, fd2, fd3)
        if not self._scalar:
            o = self.ops
            u = o.where(o.isfinite(u), u, 0.0)
            self.inner.applied(u)
        self._publish()
        return u

    def _publish(self) -> None:
        i = self.inner
        self.fdot_hat, self.p_term, self.i_term, self.d_term = i.v_hat, i.p_term, i.i_term, i.d_term

    def _refuse(self) -> float:
        self.refused += 1
        self.skip(1)
        self.applied(0.0)
        return 0.0

    def skip(self, n: int) -> None:
        self.inner.skip(n)

    def applied(self, u: Scalar) -> None:
        self.inner.applied(u)


# -- ESO-based law --------------------------------------------------------------------------------------------


class EsoForceGains(RobustGains):
    """``[eso_force]``: the ESO-BSMC gains in the force's coordinate q = F / k_s (so ``eps2`` is in m/s of q,
    ``delta2`` in m/s^2 of q, ...), and the specimen the law assumes. The defaults are the shipped tuned gains."""

    positional: ClassVar[tuple[str, ...]] = ("k1", "k2", "k3", "omega_o1", "omega_o2", "d2dot_tau")

    k1: float = _gain(120.0, le=1e4, unit_="1/s")
    k2: float = _gain(120.0, le=1e4, unit_="1/s")
    k3: float = _gain(120.0, le=1e4, unit_="1/s")
    omega_o1: float = _gain(400.0, le=1e5, unit_="rad/s", doc="force ESO bandwidth (on q = F / k_s)")
    omega_o2: float = _gain(600.0, le=1e5, unit_="rad/s", doc="pressure ESO bandwidth")
    d2dot_tau: float = _gain(0.01, le=10.0, unit_="s")
    specimen_stiffness: float = _gain(
        1e6, le=MAX_STIFFNESS, unit_="N/m", doc="the specimen stiffness k_s the law assumes (its model, not a gain)"
    )
    specimen_damping: float = _gain(0.0, gt=None, ge=0.0, le=MAX_DAMPING, unit_="N s/m", doc="c_s the law assumes")
    # the shared robust terms, bounded here (a force law's file is a new surface: nothing absurd gets in)
    mu2: float = _gain(1.5, ge=1.0, le=100.0, unit_="-")
    eps2: float = _gain(0.6, ge=EPS_MIN, le=1e3, unit_="m/s")
    delta2: float = _gain(0.0, ge=0.0, le=1e6, unit_="m/s^2")
    mu3: float = _gain(1.5, ge=1.0, le=100.0, unit_="-")
    eps3: float = _gain(1.0, ge=EPS_MIN, le=1e6, unit_="m/s^2")
    delta3: float = _gain(0.0, ge=0.0, le=1e9, unit_="m/s^3")
    u_max: float = _gain(10.0, le=10.0, unit_="V")


class _Deflection(EsoBsmc):
    """ESO-BSMC on q = F / k_s (its :meth:`~EsoBsmc.balance` sets the disturbance estimates at the reset)."""


class EsoForce(ForceController):
    """The paper's ESO-based backstepping law on the measured force (the module docstring)."""

    name = "eso-force"
    Gains = EsoForceGains
    #: The tuner's space: the position law's (the three loop gains as one, the two observers); the specimen the
    #: law assumes is the model's, not a gain (hild tune sets it from the identified model's [specimen]).
    SEARCH = (K, Search("omega_o1", 10.0, 5000.0), Search("omega_o2", 30.0, 5000.0))
    SIGNALS: ClassVar[tuple[Signal, ...]] = (
        F_HAT,
        FDOT_HAT,
        Signal(D2_HAT.name, D2_HAT.unit, "ESO disturbance estimate d2 (of q = F / k_s)"),
        Signal(D3_HAT.name, D3_HAT.unit, "ESO disturbance estimate d3"),
    )

    def __init__(self, gains: EsoForceGains, nominal: PlantParams, ts: float, ops: Ops = FLOAT) -> None:
        super().__init__(nominal, ts, gains.u_max, ops)
        self.gains = gains
        ks = gains.specimen_stiffness
        self.k_s = ks
        self._inv_k = 1.0 / ks
        inner = {k: getattr(gains, k) for k in EsoBsmcGains.model_fields}
        model = nominal.replace(K=nominal.K + ks, B=nominal.B + gains.specimen_damping)
        self.inner = _Deflection(EsoBsmcGains.model_validate(inner), model, ts, ops)
        self._scalar = ops is FLOAT
        self.reset()

    def reset(self, y0: Scalar = 0.0, p_l0: Scalar = 0.0, f0: Scalar = 0.0, u0: Scalar = 0.0) -> None:
        self.refused = 0
        z = 0.0 * (y0 + p_l0 + f0 + u0)
        self.inner.reset(f0 * self._inv_k + z, p_l0 + z)
        self.inner.balance(self.ops.clip(u0 + z, -self.u_max, self.u_max), p_l0 + z)
        self._publish()

    def step(  # type: ignore[override]
        self, y: Scalar, p_l: Scalar, f: Scalar, fd: Scalar, fd1: Scalar, fd2: Scalar, fd3: Scalar
    ) -> Scalar:
        if self._scalar and not self.sane(y, p_l, f, fd, fd1, fd2, fd3):
            self.refused += 1
            self.inner.skip(1)
            self.inner.applied(0.0)
            return 0.0
        ik = self._inv_k
        u = self.inner.step(f * ik, p_l, fd * ik, fd1 * ik, fd2 * ik, fd3 * ik)
        if not self._scalar:
            o = self.ops
            u = o.where(o.isfinite(u), u, 0.0)
        self._publish()
        return u

    def _publish(self) -> None:
        inner = self.inner
        self.f_hat = inner.y_hat * self.k_s
        self.fdot_hat = inner.v_hat * self.k_s
        self.d2_hat = inner.d2_hat
        self.d3_hat = inner.d3_hat

    def skip(self, n: int) -> None:
        self.inner.skip(n)

    def applied(self, u: Scalar) -> None:
        self.inner.applied(u)
