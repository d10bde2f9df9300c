"""Filtered derivatives (a state-variable filter) and the statistics identification shares.

Equation-error identification needs y', y'' and P_L' of noisy signals. Rather than differentiate, every signal
goes through the same low-pass ``F(s) = (w / (s + w))^4`` and its derivatives through ``s F`` and ``s^2 F``
(bilinear discretisation, so d/dt and the filter commute exactly in the discrete domain): a linear equation in
the signals holds for the filtered signals too, with the noise cut above ``w``.

The covariance of a least-squares estimate uses the *cluster-robust sandwich*: with residuals that are
correlated within a block of samples (filtered or simulated residuals are) but independent between blocks,
``cov = (J'J)^-1 (sum_g J_g' r_g r_g' J_g) (J'J)^-1``. The plain ``s^2 (J'J)^-1`` would understate it many
times.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import signal as sps

ORDER = 4


@dataclass(frozen=True)
class StateVariableFilter:
    """``F(s) = (w/(s+w))^ORDER`` and ``s^k F(s)``, discretised at ``rate`` by the bilinear transform."""

    cutoff: float  # Hz
    rate: float  # Hz

    def _coeffs(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        w = 2.0 * math.pi * self.cutoff
        den = np.poly(np.full(ORDER, -w))
        num = np.zeros(k + 1)
        num[0] = w**ORDER  # w^n s^k
        b, a = sps.bilinear(num, den, fs=self.rate)
        return b, a

    def apply(self, x: np.ndarray, k: int = 0) -> np.ndarray:
        """``s^k F(s)`` applied to ``x`` (samples at ``rate``; zero initial state)."""
        b, a = self._coeffs(k)
        return sps.lfilter(b, a, x)

    def energy(self, k: int = 0, extra: tuple[np.ndarray, np.ndarray] | None = None, n: int = 20000) -> float:
        """Sum of squares of the impulse response of ``s^k F`` (times ``extra`` = (b, a) if given): white
        noise of variance s^2 comes out with variance s^2 * energy."""
        imp = np.zeros(n)
        imp[0] = 1.0
        h = self.apply(imp, k)
        if extra is not None:
            h = sps.lfilter(extra[0], extra[1], h)
        return float(np.sum(h * h))


def valve_lag(u: np.ndarray, tau: float, rate: float) -> np.ndarray:
    """The valve's input at the sample instants for the command ``u`` held over each period, through the lag.

    Exact for a first-order lag with a zero-order-hold input: ``uv[k+1] = a uv[k] + (1-a) u[k]``, a =
    e^(-Ts/tau), starting at rest at ``u[0]``. Without a lag (``tau`` < 1% of the period) the held command
    jumps at the sample instants; the mean of its two one-sided values, ``(u[k-1] + u[k]) / 2``, is then the
    consistent point value.
    """
    ts = 1.0 / rate
    if tau < 0.01 * ts:
        out = np.empty_like(u)
        out[0] = u[0]
        out[1:] = 0.5 * (u[:-1] + u[1:])
        return out
    a = math.exp(-ts / tau)
    uv, _ = sps.lfilter([0.0, 1.0 - a], [1.0, -a], u, zi=[u[0]])
    return uv


def lag_coeffs(tau: float, rate: float) -> tuple[np.ndarray, np.ndarray]:
    """(b, a) of :func:`valve_lag` as a discrete filter (for noise energies)."""
    ts = 1.0 / rate
    if tau < 0.01 * ts:
        return np.array([0.5, 0.5]), np.array([1.0])
    a = math.exp(-ts / tau)
    return np.array([0.0, 1.0 - a]), np.array([1.0, -a])


def blocks(n: int, length: int) -> list[slice]:
    """Consecutive blocks of ``length`` samples covering ``range(n)`` (the last one takes the remainder)."""
    length = max(1, min(length, n))
    edges = list(range(0, n - length + 1, length))
    out = [slice(a, a + length) for a in edges]
    if out and out[-1].stop < n:
        out[-1] = slice(out[-1].start, n)
    return out


def sandwich(jac: np.ndarray, resid: np.ndarray, groups: list[np.ndarray] | list[slice]) -> np.ndarray:
    """Cluster-robust covariance of a least-squares estimate with Jacobian ``jac`` (rows = residuals)."""
    bread = np.linalg.pinv(jac.T @ jac)
    meat = np.zeros((jac.shape[1], jac.shape[1]))
    for g in groups:
        s = jac[g].T @ resid[g]
        meat += np.outer(s, s)
    n_g, p = len(groups), jac.shape[1]
    correction = n_g / max(n_g - 1, 1) * (jac.shape[0] - 1) / max(jac.shape[0] - p, 1)
    return correction * bread @ meat @ bread


def nrmse(measured: np.ndarray, model: np.ndarray) -> float:
    """rms(model - measured) / rms(measured - mean(measured))."""
    spread = float(np.std(measured))
    return float(np.sqrt(np.mean((model - measured) ** 2)) / spread) if spread > 0 else math.inf
