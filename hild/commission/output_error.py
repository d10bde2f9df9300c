"""Output-error identification: least squares on the simulated response.

The parameters minimise the normalised misfit between the measured position and load pressure and the model's
response to the recorded command, over segments started from the measured state (:mod:`hild.commission.segments`).
Positive parameters are fitted in log scale (scale-free steps, positivity for free); the constant load and the
valve null offset linearly. The Jacobian comes from one vectorised simulation of every forward-difference
variant at once. Covariance: cluster-robust (jackknife, CR3) with one cluster per segment (the residuals of one
segment are one correlated drift, segments are nearly independent), mapped to intervals in log scale.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from hild.commission.estimate import Estimate, t95
from hild.commission.filters import sandwich
from hild.commission.segments import SIM_PARAMS, TAU_MIN, SegmentSimulator

log = logging.getLogger(__name__)

LOG_PARAMS = ("m", "B", "K", "flow_gain", "beta_over_vt", "C_t", "valve_tau")
LINEAR_PARAMS = ("load_offset", "valve_offset")
_STEP = 1e-4  # forward-difference step: relative for log parameters
_LIN_STEP = {"load_offset": 0.1, "valve_offset": 1e-4}  # N, V


@dataclass(frozen=True)
class OutputErrorResult:
    estimates: dict[str, Estimate]
    values: dict[str, float]
    cost: float
    nfev: int
    success: bool
    message: str


class _Problem:
    def __init__(self, sim: SegmentSimulator, start: dict[str, float], free: tuple[str, ...]) -> None:
        self.sim, self.start, self.free = sim, start, free
        self.s_y = float(np.std(sim.y_meas)) or 1.0
        self.s_p = float(np.std(sim.pl_meas)) or 1.0
        self.groups = self._groups()

    def _groups(self) -> list[np.ndarray]:
        n, length = self.sim.count, self.sim.length
        half = n * length
        return [
            np.concatenate([np.arange(j * length, (j + 1) * length), half + np.arange(j * length, (j + 1) * length)])
            for j in range(n)
        ]

    def x0(self) -> np.ndarray:
        return np.array([self._to_x(k, self.start[k]) for k in self.free])

    @staticmethod
    def _to_x(name: str, value: float) -> float:
        return math.log(max(value, TAU_MIN if name == "valve_tau" else 1e-300)) if name in LOG_PARAMS else value

    def values(self, x: np.ndarray) -> dict[str, float]:
        out = dict(self.start)
        for k, xi in zip(self.free, x, strict=True):
            out[k] = math.exp(xi) if k in LOG_PARAMS else float(xi)
        return out

    def _matrix(self, xs: list[np.ndarray]) -> np.ndarray:
        return np.array([[self.values(x)[k] for k in SIM_PARAMS] for x in xs])

    def residuals(self, xs: list[np.ndarray]) -> np.ndarray:
        y, pl = self.sim.run(self._matrix(xs))
        ry = ((y - self.sim.y_meas) / self.s_y).reshape(len(xs), -1)
        rp = ((pl - self.sim.pl_meas) / self.s_p).reshape(len(xs), -1)
        r = np.concatenate([ry, rp], axis=1)
        return np.where(np.isfinite(r), r, 1e3)

    def fun(self, x: np.ndarray) -> np.ndarray:
        return self.residuals([x])[0]

    def jac(self, x: np.ndarray) -> np.ndarray:
        steps = [(_STEP if k in LOG_PARAMS else _LIN_STEP[k]) for k in self.free]
        xs = [x]
        for i, h in enumerate(steps):
            xp = x.copy()
            xp[i] += h
            xs.append(xp)
        r = self.residuals(xs)
        return ((r[1:] - r[0]) / np.array(steps)[:, None]).T


def output_error(
    sim: SegmentSimulator,
    start: dict[str, float],
    free: tuple[str, ...],
    max_nfev: int = 40,
    progress: Callable[[int], None] | None = None,
) -> OutputErrorResult:
    """Fit ``free`` (names of :data:`SIM_PARAMS`) from ``start`` (values of all of them)."""
    prob = _Problem(sim, start, free)
    lo = [math.log(TAU_MIN) if k == "valve_tau" else -np.inf for k in free]
    hi = [math.log(0.05) if k == "valve_tau" else np.inf for k in free]
    x0 = np.clip(prob.x0(), lo, hi)
    calls = [0]

    def jac(x: np.ndarray) -> np.ndarray:
        calls[0] += 1
        if progress is not None:
            progress(calls[0])
        return prob.jac(x)

    res = least_squares(
        prob.fun,
        x0,
        jac=jac,
        bounds=(lo, hi),
        method="trf",
        x_scale="jac",
        max_nfev=max_nfev,
        xtol=1e-8,
        ftol=1e-10,
    )
    jmat = prob.jac(res.x)
    cov = sandwich(jmat, res.fun, prob.groups)
    std = np.sqrt(np.maximum(np.diag(cov), 0.0))
    values = prob.values(res.x)
    estimates: dict[str, Estimate] = {}
    z = t95(len(prob.groups))
    for i, k in enumerate(free):
        if k in LOG_PARAMS:
            estimates[k] = Estimate.lognormal(values[k], float(std[i]), z=z)
        else:
            estimates[k] = Estimate.normal(values[k], float(std[i]), z=z)
    if "valve_tau" in free and values["valve_tau"] <= TAU_MIN * 1.0001:
        estimates["valve_tau"] = Estimate(
            values["valve_tau"],
            0.0,
            estimates["valve_tau"].high,
            f"at the lower bound {TAU_MIN * 1e3:g} ms: no lag seen",
        )
    log.info("output error: cost %.4g after %d evaluations (%s)", res.cost, res.nfev, res.message)
    return OutputErrorResult(estimates, values, float(res.cost), int(res.nfev), bool(res.success), str(res.message))
