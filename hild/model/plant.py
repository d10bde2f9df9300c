"""The hydraulic plant, paper eq. (1)-(5) with the corrections of the project's reading.

States: position y [m], velocity v [m/s], load pressure P_L = P_1 - P_2 [Pa] and, when the valve has a lag, the
valve's effective input u_v [V] (x_v = k_sv u_v)::

    y'   = v
    v'   = (A P_L - B v - K y - F_L - F_s) / m                 (eq. 4 with the external load F_L and a specimen's F_s)
    P_L' = 4 beta_e / V_t (Q_L - A v - C_t P_L)                (eq. 3)
    Q_L  = C_d w k_sv u_v sqrt(max(P_s - sign(u_v) P_L, 0) / rho)   (eq. 2, radicand clamped)
    u_v' = (u - u_v) / tau_v                                    (first-order valve lag; u_v = u if tau_v = 0)

F_s is a specimen's force (:mod:`hild.model.specimen`: a spring and damper to a reaction frame, softening,
damage, failure; 0 without one, and then the plant is the same code as before to the last bit).
|P_L| <= P_s after every step (the relief valve). The integrator is fixed-step RK4 with the command and the load
held over the step (a zero-order hold, as a digital controller applies them). One implementation serves the
emulator (true parameters), the offline simulation, the Monte Carlo (arrays of plants) and identification.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from collections.abc import Callable

import numpy as np

from hild.model.ops import ARRAY, FLOAT, Ops, Scalar
from hild.model.params import PlantParams
from hild.model.specimen import SpecimenParams, SpecimenState

#: (y, v, P_L, u_v) or their time derivatives.
State = tuple[Scalar, Scalar, Scalar, Scalar]
#: (y', v', P_L', u_v') at a state (y, v, P_L, u_v), for command u [V] and load f_load [N].
Derivatives = Callable[[Scalar, Scalar, Scalar, Scalar, Scalar, Scalar], State]
#: What a supply pressure may be (a tuple, not ``int | float``: that builds a union at every call).
_REAL = (int, float)


@dataclass(frozen=True)
class LoadProfile:
    """External load force F_L(t) [N] opposing the piston: a sine plus steps."""

    sine_amplitude: float = 0.0
    sine_frequency: float = 0.0
    steps: tuple[tuple[float, float], ...] = field(default_factory=tuple)  # (time s, force N), cumulative

    def force(self, t: float) -> float:
        f = 0.0
        if self.sine_amplitude:
            f = self.sine_amplitude * math.sin(2.0 * math.pi * self.sine_frequency * t)
        for t_step, f_step in self.steps:
            if t >= t_step:
                f += f_step
        return f

    @property
    def is_zero(self) -> bool:
        return not self.sine_amplitude and not self.steps


class Plant:
    """Integrates the plant of :mod:`hild.model.plant` in place.

    With ``ops=ARRAY`` every state is an array with one entry per plant of a vectorised :class:`PlantParams`.
    With a ``specimen`` its force enters the motion equation and :attr:`specimen_state` counts its cycles (each
    plant's own with arrays; ``count_cycles=False``: none on arrays of a specimen that can neither damage nor
    fail, for a batch that reads no cycles); :meth:`specimen_force` is what a load cell in series reads.
    """

    def __init__(
        self, p: PlantParams, ops: Ops = FLOAT, specimen: SpecimenParams | None = None, count_cycles: bool = True
    ) -> None:
        self.params = p
        self.ops = ops
        self.specimen = specimen
        self._count = count_cycles
        self.specimen_state: SpecimenState | None = None
        self._kq = p.flow_gain
        self._ch = 4.0 * p.beta_e / p.V_t
        self._A = p.A
        self._m = p.m
        self._B = p.B
        self._K = p.K
        self._Ct = p.C_t
        self._Ps = p.P_s
        tau = np.asarray(p.valve_tau, dtype=float)
        if np.any(tau > 0) and not np.all(tau > 0):
            raise ValueError("valve_tau must be either zero for every plant or positive for every plant")
        self.has_lag = bool(np.all(tau > 0))
        self._inv_tau = 1.0 / p.valve_tau if self.has_lag else 0.0
        self.derivatives = self._make_derivatives()
        self.reset()

    def reset(self, y: Scalar = 0.0, v: Scalar = 0.0, p_l: Scalar | None = None, u_v: Scalar = 0.0) -> None:
        """Rest at ``y``: by default with P_L balancing the spring, so nothing moves."""
        if p_l is None:
            p_l = self._K * y / self._A
            if self.specimen is not None:
                p_l = p_l + self.specimen.force(y, 0.0) / self._A
        if self.ops is ARRAY:
            n = np.broadcast(np.asarray(self._m), np.asarray(y)).shape
            z = np.zeros(n)
            y, v, p_l, u_v = z + y, z + v, z + p_l, z + u_v
        else:
            y, v, p_l, u_v = float(y), float(v), float(p_l), float(u_v)
        self.y, self.v, self.p_l, self.u_v = y, v, p_l, u_v
        if self.specimen is not None:
            self.specimen_state = SpecimenState(self.specimen, y, self.ops is ARRAY, self._count)
            self.derivatives = self._make_derivatives()

    @property
    def supply(self) -> Scalar:
        """The supply pressure P_s the plant integrates with [Pa] (its parameters' unless :meth:`set_supply`)."""
        return self._Ps

    def set_supply(self, p_s: float) -> None:
        """Integrate from now on with supply pressure ``p_s`` [Pa] instead (a power unit's pressure; a scalar
        plant only): the relief bound |P_L| <= P_s and the chamber pressures follow it. Rebuilds the derivative
        closure (about a microsecond), so call it when the supply changes, not every step."""
        if self.ops is not FLOAT:
            raise ValueError("set_supply: only a scalar plant's supply pressure can change")
        if not (isinstance(p_s, _REAL) and math.isfinite(p_s) and p_s >= 0.0):
            raise ValueError(f"set_supply: supply pressure {p_s!r} Pa is not a finite number >= 0")
        self._Ps = float(p_s)
        self.derivatives = self._make_derivatives()

    # -- model ------------------------------------------------------------------------------------------------
    def flow(self, u_v: Scalar, p_l: Scalar) -> Scalar:
        """Q_L [m^3/s] for valve input ``u_v`` [V] at load pressure ``p_l`` [Pa]."""
        o = self.ops
        rad = o.maximum(o.where(u_v >= 0.0, self._Ps - p_l, self._Ps + p_l), 0.0)
        return self._kq * u_v * o.sqrt(rad)

    def _make_derivatives(self) -> Derivatives:
        # A closure over local constants: this is the inner loop of every simulation, and attribute lookups
        # and method calls cost more than the arithmetic here.
        kq, ch, area, m, b, k, ct, ps = self._kq, self._ch, self._A, self._m, self._B, self._K, self._Ct, self._Ps
        inv_tau = self._inv_tau
        where, maximum, sqrt = self.ops.where, self.ops.maximum, self.ops.sqrt
        if self.specimen is not None:
            return self._specimen_derivatives()

        if self.ops is FLOAT:  # where and maximum written out: two calls per RK4 stage, a fifth of its cost

            def derivatives(y: Scalar, v: Scalar, p_l: Scalar, u_v: Scalar, u: Scalar, f_load: Scalar) -> State:
                """(y', v', P_L', u_v') at a state, for command ``u`` [V] and load ``f_load`` [N]."""
                rad = ps - p_l if u_v >= 0.0 else ps + p_l
                q = kq * u_v * sqrt(0.0 if 0.0 > rad else rad)  # max(rad, 0.0), NaN and -0.0 alike
                return v, (area * p_l - b * v - k * y - f_load) / m, ch * (q - area * v - ct * p_l), (u - u_v) * inv_tau

            return derivatives

        def derivatives(y: Scalar, v: Scalar, p_l: Scalar, u_v: Scalar, u: Scalar, f_load: Scalar) -> State:
            """(y', v', P_L', u_v') at a state, for command ``u`` [V] and load ``f_load`` [N]."""
            q = kq * u_v * sqrt(maximum(where(u_v >= 0.0, ps - p_l, ps + p_l), 0.0))
            return v, (area * p_l - b * v - k * y - f_load) / m, ch * (q - area * v - ct * p_l), (u - u_v) * inv_tau

        return derivatives

    def _specimen_derivatives(self) -> Derivatives:
        """The derivatives with the specimen's force at its present health (rebuilt when the health changes)."""
        kq, ch, area, m, b, k, ct, ps = self._kq, self._ch, self._A, self._m, self._B, self._K, self._Ct, self._Ps
        inv_tau = self._inv_tau
        where, maximum, sqrt, clip, abs_ = self.ops.where, self.ops.maximum, self.ops.sqrt, self.ops.clip, self.ops.abs
        sp = self.specimen
        assert sp is not None
        health = self.specimen_state.health if self.specimen_state is not None else 1.0
        hk, hc, y0, a, xc = health * sp.k, health * sp.c, sp.y0, sp.a, sp.x_c

        if a and self.ops is FLOAT:  # the clip, where and maximum written out: three calls per RK4 stage

            def derivatives(y: Scalar, v: Scalar, p_l: Scalar, u_v: Scalar, u: Scalar, f_load: Scalar) -> State:
                rad = ps - p_l if u_v >= 0.0 else ps + p_l
                q = kq * u_v * sqrt(0.0 if 0.0 > rad else rad)  # max(rad, 0.0), NaN and -0.0 alike
                x = y - y0
                x = -xc if x < -xc else (xc if x > xc else x)
                f = f_load + hk * x * (1.0 - a * abs(x)) + hc * v
                return v, (area * p_l - b * v - k * y - f) / m, ch * (q - area * v - ct * p_l), (u - u_v) * inv_tau

        elif a:

            def derivatives(y: Scalar, v: Scalar, p_l: Scalar, u_v: Scalar, u: Scalar, f_load: Scalar) -> State:
                q = kq * u_v * sqrt(maximum(where(u_v >= 0.0, ps - p_l, ps + p_l), 0.0))
                x = clip(y - y0, -xc, xc)
                f = f_load + hk * x * (1.0 - a * abs_(x)) + hc * v
                return v, (area * p_l - b * v - k * y - f) / m, ch * (q - area * v - ct * p_l), (u - u_v) * inv_tau

        else:

            def derivatives(y: Scalar, v: Scalar, p_l: Scalar, u_v: Scalar, u: Scalar, f_load: Scalar) -> State:
                q = kq * u_v * sqrt(maximum(where(u_v >= 0.0, ps - p_l, ps + p_l), 0.0))
                f = f_load + hk * (y - y0) + hc * v
                return v, (area * p_l - b * v - k * y - f) / m, ch * (q - area * v - ct * p_l), (u - u_v) * inv_tau

        return derivatives

    def specimen_force(self) -> Scalar:
        """F_s [N] at the present state: what a load cell in series with the specimen reads (0 without one)."""
        st = self.specimen_state
        if st is None:
            return 0.0
        return st.params.force(self.y, self.v, st.health)

    def step(self, u: Scalar, f_load: Scalar, dt: float, substeps: int = 1) -> None:
        """Advance by ``dt`` [s] with ``u`` and ``f_load`` held; RK4 in ``substeps`` equal steps."""
        h = dt / substeps
        h2 = 0.5 * h
        h6 = h / 6.0
        lag = self.has_lag
        ps = self._Ps
        clip = self.ops.clip
        f = self.derivatives
        y, v, pl, uv = self.y, self.v, self.p_l, self.u_v
        if not lag:
            uv = u
        for _ in range(substeps):
            k1y, k1v, k1p, k1u = f(y, v, pl, uv, u, f_load)
            if lag:
                k2y, k2v, k2p, k2u = f(y + h2 * k1y, v + h2 * k1v, pl + h2 * k1p, uv + h2 * k1u, u, f_load)
                k3y, k3v, k3p, k3u = f(y + h2 * k2y, v + h2 * k2v, pl + h2 * k2p, uv + h2 * k2u, u, f_load)
                k4y, k4v, k4p, k4u = f(y + h * k3y, v + h * k3v, pl + h * k3p, uv + h * k3u, u, f_load)
                uv = uv + h6 * (k1u + 2.0 * (k2u + k3u) + k4u)
            else:
                k2y, k2v, k2p, _ = f(y + h2 * k1y, v + h2 * k1v, pl + h2 * k1p, uv, u, f_load)
                k3y, k3v, k3p, _ = f(y + h2 * k2y, v + h2 * k2v, pl + h2 * k2p, uv, u, f_load)
                k4y, k4v, k4p, _ = f(y + h * k3y, v + h * k3v, pl + h * k3p, uv, u, f_load)
            y = y + h6 * (k1y + 2.0 * (k2y + k3y) + k4y)
            v = v + h6 * (k1v + 2.0 * (k2v + k3v) + k4v)
            pl = clip(pl + h6 * (k1p + 2.0 * (k2p + k3p) + k4p), -ps, ps)
        self.y, self.v, self.p_l, self.u_v = y, v, pl, uv
        st = self.specimen_state
        if st is not None and st.after_step(y, v):
            self.derivatives = self._make_derivatives()

    # -- sensors ----------------------------------------------------------------------------------------------
    def chamber_pressures(self) -> tuple[Scalar, Scalar]:
        """(P_1, P_2) [Pa] of a symmetric, critically lapped valve: P_1 + P_2 = P_s, P_1 - P_2 = P_L."""
        return 0.5 * (self._Ps + self.p_l), 0.5 * (self._Ps - self.p_l)


def vector_plant(p: PlantParams) -> Plant:
    """A :class:`Plant` over arrays of parameters (one entry per plant)."""
    return Plant(p, ARRAY)
