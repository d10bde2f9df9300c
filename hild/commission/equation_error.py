"""Equation-error identification: the motion and the pressure equations, each by linear least squares on
filtered derivatives (:class:`~hild.commission.filters.StateVariableFilter`).

Motion (eq. 4 with a constant load F_0), y and P_L measured, A known::

    F[y''] = (1/m) A F[P_L] - (B/m) F[y'] - (K/m) F[y] + b F[1]          -> m, B, K (and F_0 from b)

(with a load cell's force F in the recording, a specimen's, ``A P_L - F`` takes the place of ``A P_L``)

(with ``mass`` given, ``A/m`` is fixed and only B/m, K/m, b are fitted). Pressure (eq. 2-3 with the valve lag
and
a constant null-offset flow q_0)::

    F[P_L'] = c k_q F[u_v sqrt(P_s - sign(u_v) P_L)] - c A F[y'] - c C_t F[P_L] + a_0 F[1],  c = 4 beta_e/V_t

linear in (c k_q, c, c C_t, a_0) for a given valve lag tau (u_v = the lagged command), which is found by a
bounded
scalar search on the residual (separable least squares). Covariances: cluster-robust (jackknife, CR3) over blocks.
The motion equation's derivatives are corrected to second order in the sample period (the bilinear transform
alone reads y'' 0.26% high at 20 Hz; on the realistic recording that put the mass 0.02% low).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import minimize_scalar

from hild.commission.estimate import Z95, Estimate, delta, t95
from hild.commission.filters import StateVariableFilter, blocks, lag_coeffs, sandwich, valve_lag
from hild.commission.recording import Recording

log = logging.getLogger(__name__)

TAU_MAX = 0.02  # s


@dataclass(frozen=True)
class EquationErrorResult:
    estimates: dict[str, Estimate]
    residual_pressure: np.ndarray  # the pressure equation's residual [Pa/s], filtered
    residual_motion: np.ndarray  # [m/s^2]
    pressure_filter: StateVariableFilter


def _lstsq(x: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least squares on columns scaled to unit rms (the constant column would otherwise swamp the rest)."""
    scale = np.sqrt(np.mean(x * x, axis=0))
    scale[scale == 0] = 1.0
    coef, *_ = np.linalg.lstsq(x / scale, target, rcond=None)
    coef = coef / scale
    return coef, target - x @ coef


def motion(
    rec: Recording, area: float, mass: float | None, cutoff: float, skip: int, block: int
) -> tuple[dict[str, Estimate], np.ndarray]:
    """The motion equation: estimates of m (unless given), B, K and the load offset F_0."""
    f = StateVariableFilter(cutoff, rec.rate)
    y0, pl0 = float(rec.y[0]), float(rec.p_l[0])
    y, pl = rec.y - y0, rec.p_l - pl0
    y2, y1, yf, plf = f.derivative(y, 2), f.derivative(y, 1), f.apply(y), f.apply(pl)
    # a specimen's force (the load cell's) is a measured load: A P_L - F drives the mass (F_0 keeps its zero)
    f0 = float(rec.f[0]) if rec.f is not None else 0.0
    if rec.f is not None:
        plf = plf - f.apply(rec.f - f0) / area
    one = f.apply(np.ones(rec.n))
    sel = slice(skip, None)
    if mass is None:
        x = np.column_stack([area * plf, -y1, -yf, one])[sel]
        coef, r = _lstsq(x, y2[sel])

        def phys(c: np.ndarray) -> np.ndarray:
            m = 1.0 / c[0]
            k = c[2] * m
            return np.array([m, c[1] * m, k, area * pl0 - f0 - k * y0 - c[3] * m])
    else:
        x = np.column_stack([-y1, -yf, one])[sel]
        coef, r = _lstsq(x, y2[sel] - area / mass * plf[sel])

        def phys(c: np.ndarray) -> np.ndarray:
            k = c[1] * mass
            return np.array([mass, c[0] * mass, k, area * pl0 - f0 - k * y0 - c[2] * mass])

    groups = blocks(len(r), block)
    cov = sandwich(x, r, groups)
    vals, std = delta(phys, coef, cov)
    z = t95(len(groups))
    out = {
        "B": Estimate.normal(vals[1], std[1], z=z),
        "K": Estimate.normal(vals[2], std[2], z=z),
        "load_offset": Estimate.normal(vals[3], std[3], z=z),
    }
    out["m"] = Estimate.fixed(mass, "given") if mass is not None else Estimate.normal(vals[0], std[0], z=z)
    return out, r


class _Pressure:
    """The pressure regression for a given lag; shared by the tau search and the final fit."""

    def __init__(self, rec: Recording, area: float, p_s: float, cutoff: float, skip: int) -> None:
        self.rec, self.area, self.p_s, self.skip = rec, area, p_s, skip
        self.f = StateVariableFilter(cutoff, rec.rate)
        pl = rec.p_l
        self.pl = pl
        self.target = self.f.apply(pl - pl[0], 1)[skip:]
        self.base = np.column_stack(
            [
                -area * self.f.apply(rec.y - rec.y[0], 1),
                -self.f.apply(pl - pl[0]),
                self.f.apply(np.ones(rec.n)),
            ]
        )[skip:]

    def design(self, tau: float) -> np.ndarray:
        uv = valve_lag(self.rec.u, tau, self.rec.rate)
        phi = uv * np.sqrt(np.maximum(np.where(uv >= 0.0, self.p_s - self.pl, self.p_s + self.pl), 0.0))
        return np.column_stack([self.f.apply(phi)[self.skip :], self.base])

    def fit(self, tau: float) -> tuple[np.ndarray, np.ndarray]:
        return _lstsq(self.design(tau), self.target)

    def sse(self, tau: float) -> float:
        return float(np.sum(self.fit(tau)[1] ** 2))


def pressure(
    rec: Recording, area: float, p_s: float, cutoff: float, skip: int, block: int
) -> tuple[dict[str, Estimate], np.ndarray, StateVariableFilter]:
    """The pressure equation: flow gain, beta_e/V_t, C_t, valve lag and the valve null offset."""
    reg = _Pressure(rec, area, p_s, cutoff, skip)
    grid = np.linspace(0.0, TAU_MAX, 21)
    sse = [reg.sse(t) for t in grid]
    i = int(np.argmin(sse))
    lo, hi = grid[max(i - 1, 0)], grid[min(i + 1, len(grid) - 1)]
    tau = float(minimize_scalar(reg.sse, bounds=(lo, hi), method="bounded", options={"xatol": 1e-6}).x)
    x = reg.design(tau)
    coef, r = _lstsq(x, reg.target)
    h = max(1e-5, 0.02 * tau)
    dphi = (reg.design(tau + h)[:, 0] - reg.design(max(tau - h, 0.0))[:, 0]) / (tau + h - max(tau - h, 0.0))
    jac = np.column_stack([x, coef[0] * dphi])
    groups = blocks(len(r), block)
    cov = sandwich(jac, r, groups)
    theta = np.append(coef, tau)
    pl0 = float(rec.p_l[0])

    def phys(c: np.ndarray) -> np.ndarray:
        cc = c[1]
        kq, ct = c[0] / cc, c[2] / cc
        q0 = c[3] / cc + ct * pl0
        return np.array([kq, cc / 4.0, ct, c[4], q0 / (kq * math.sqrt(p_s))])

    vals, std = delta(phys, theta, cov)
    names = ("flow_gain", "beta_over_vt", "C_t", "valve_tau", "valve_offset")
    z = t95(len(groups))
    out = {n: Estimate.normal(v, s, z=z) for n, v, s in zip(names, vals, std, strict=True)}
    lo_tau = max(out["valve_tau"].low, 0.0)
    out["valve_tau"] = Estimate(out["valve_tau"].value, lo_tau, out["valve_tau"].high, "sandwich")
    return out, r, reg.f


def equation_error(
    rec: Recording,
    area: float,
    p_s: float,
    mass: float | None = None,
    cutoff_motion: float = 15.0,
    cutoff_pressure: float = 40.0,
    block_s: float = 0.5,
) -> EquationErrorResult:
    """Both equations; cutoffs [Hz] of the state-variable filters, ``block_s`` the covariance block length."""
    skip = round(max(0.2, 10.0 / (2.0 * math.pi * min(cutoff_motion, cutoff_pressure))) * rec.rate)
    block = max(round(block_s * rec.rate), 1)
    est_m, r_m = motion(rec, area, mass, cutoff_motion, skip, block)
    est_p, r_p, fp = pressure(rec, area, p_s, cutoff_pressure, skip, block)
    return EquationErrorResult({**est_m, **est_p}, r_p, r_m, fp)


def pressure_residual(
    rec: Recording, values: dict[str, float], area: float, p_s: float, cutoff: float = 40.0
) -> tuple[np.ndarray, StateVariableFilter]:
    """The filtered pressure equation's residual [Pa/s] at given lumped ``values`` (no fit)."""
    skip = round(max(0.2, 10.0 / (2.0 * math.pi * cutoff)) * rec.rate)
    reg = _Pressure(rec, area, p_s, cutoff, skip)
    c = 4.0 * values["beta_over_vt"]
    kq = values["flow_gain"]
    q0 = kq * values.get("valve_offset", 0.0) * math.sqrt(p_s)
    coef = np.array([c * kq, c, c * values["C_t"], c * (q0 - values["C_t"] * float(rec.p_l[0]))])
    return reg.target - reg.design(values["valve_tau"]) @ coef, reg.f


def input_noise(
    rec: Recording,
    values: dict[str, float],
    area: float,
    p_s: float,
    position_noise: float,
    pressure_noise: float,
    cutoff: float = 40.0,
    block_s: float = 0.5,
) -> Estimate:
    """Input noise [V rms] from the pressure equation's residual at ``values``: what the sensor noises do not
    explain of it, divided by what white input noise gives through the valve lag, the flow gain and the
    filter.

    Model errors add to the residual, so this is an upper bound that is tight when ``values`` are right. The
    interval comes from the spread of the residual's mean square over blocks of ``block_s``.
    """
    r, f = pressure_residual(rec, values, area, p_s, cutoff)
    c = 4.0 * values["beta_over_vt"]
    gain_u = c * values["flow_gain"] * math.sqrt(p_s)
    e_u = gain_u**2 * f.energy(0, lag_coeffs(values["valve_tau"], rec.rate))
    e_p = 2.0 * pressure_noise**2 * (f.energy(1) + (c * values["C_t"]) ** 2 * f.energy(0))
    e_y = (c * area * position_noise) ** 2 * f.energy(1)
    ms = np.array([float(np.mean(r[b] ** 2)) for b in blocks(len(r), max(int(block_s * rec.rate), 1))])
    var, se = float(np.mean(ms)), float(np.std(ms, ddof=1) / math.sqrt(ms.size)) if ms.size > 1 else 0.0

    def level(v: float) -> float:
        return math.sqrt(max(v - e_p - e_y, 0.0) / e_u)

    return Estimate(level(var), level(var - Z95 * se), level(var + Z95 * se), "spread over blocks")
