"""Estimates with confidence intervals, and what a set of them means as plant parameters.

Identification estimates *lumped* parameters: only these are identifiable from position, load pressure and
command (see :mod:`hild.commission.identify`). :data:`LUMPED` names them with their unit; :func:`to_params` writes
them into a :class:`~hild.model.params.PlantParams` over a base that supplies what the recording cannot tell apart
(V_t, rho, w, k_sv: the flow gain goes into C_d, beta_e/V_t into beta_e).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from hild.model.params import PlantParams

Z95 = 1.959963984540054

#: Identified quantities: name -> (unit, description).
LUMPED: dict[str, tuple[str, str]] = {
    "m": ("kg", "moving mass"),
    "B": ("N s/m", "viscous damping"),
    "K": ("N/m", "spring stiffness"),
    "flow_gain": ("m^3/(s V sqrt(Pa))", "C_d w k_sv / sqrt(rho)"),
    "beta_over_vt": ("Pa/m^3", "beta_e / V_t"),
    "C_t": ("m^3/(s Pa)", "leakage coefficient"),
    "valve_tau": ("s", "valve lag"),
    "P_s": ("Pa", "supply pressure (from p1 + p2)"),
    "load_offset": ("N", "constant external load during the run"),
    "valve_offset": ("V", "valve null offset (command for zero flow)"),
}


@dataclass(frozen=True)
class Estimate:
    """One estimate with its 95% confidence interval [low, high] and how the interval was obtained."""

    value: float
    low: float
    high: float
    interval: str = ""  # e.g. "sandwich", "fixed", "log-normal sandwich"

    @property
    def rel_halfwidth(self) -> float:
        """Half the interval's width over |value| (inf when the value is 0)."""
        return 0.5 * (self.high - self.low) / abs(self.value) if self.value else math.inf

    def contains(self, x: float) -> bool:
        return self.low <= x <= self.high

    @classmethod
    def normal(cls, value: float, std: float, interval: str = "sandwich", z: float = Z95) -> Estimate:
        return cls(value, value - z * std, value + z * std, interval)

    @classmethod
    def lognormal(cls, value: float, log_std: float, interval: str = "sandwich, log scale", z: float = Z95) -> Estimate:
        return cls(value, value * math.exp(-z * log_std), value * math.exp(z * log_std), interval)

    @classmethod
    def fixed(cls, value: float, interval: str = "fixed") -> Estimate:
        return cls(value, value, value, interval)


def t95(clusters: int) -> float:
    """The 97.5% quantile of Student's t with ``clusters - 1`` degrees of freedom: the cluster-robust
    covariance is estimated from ``clusters`` independent blocks, so its intervals use t, not the normal's
    1.96."""
    from scipy.stats import t

    return float(t.ppf(0.975, max(clusters - 1, 1)))


def delta(g: Callable[[np.ndarray], np.ndarray], theta: np.ndarray, cov: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Values and standard deviations of ``g(theta)`` by the delta method (central differences)."""
    theta = np.asarray(theta, dtype=float)
    g0 = np.asarray(g(theta), dtype=float)
    jac = np.empty((g0.size, theta.size))
    for i in range(theta.size):
        h = 1e-6 * max(abs(theta[i]), 1e-30)
        tp, tm = theta.copy(), theta.copy()
        tp[i] += h
        tm[i] -= h
        jac[:, i] = (np.asarray(g(tp)) - np.asarray(g(tm))) / (2.0 * h)
    var = np.einsum("ij,jk,ik->i", jac, cov, jac)
    return g0, np.sqrt(np.maximum(var, 0.0))


def to_params(values: dict[str, float], base: PlantParams) -> PlantParams:
    """A :class:`PlantParams` whose lumped values are ``values`` over ``base``.

    The flow gain sets C_d (w, k_sv, rho stay at ``base``), beta_e/V_t sets beta_e (V_t stays).
    """
    changes: dict[str, float] = {}
    for name in ("m", "B", "K", "C_t", "valve_tau", "P_s"):
        if name in values:
            changes[name] = float(values[name])
    if "flow_gain" in values:
        changes["C_d"] = float(values["flow_gain"] * math.sqrt(base.rho) / (base.w * base.k_sv))
    if "beta_over_vt" in values:
        changes["beta_e"] = float(values["beta_over_vt"] * base.V_t)
    return base.replace(**changes)


def lumped_of(p: PlantParams) -> dict[str, float]:
    """The lumped values of a parameter set (for comparisons with an identification)."""
    return {
        "m": float(p.m),
        "B": float(p.B),
        "K": float(p.K),
        "flow_gain": float(p.flow_gain),
        "beta_over_vt": float(p.beta_over_vt),
        "C_t": float(p.C_t),
        "valve_tau": float(p.valve_tau),
        "P_s": float(p.P_s),
    }
