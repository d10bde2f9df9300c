"""Filtered derivatives (a state-variable filter) and the statistics identification shares.

Equation-error identification needs y', y'' and P_L' of noisy signals. Rather than differentiate, every signal
goes through the same low-pass ``F(s) = (w / (s + w))^4`` and its derivatives through ``s F`` and ``s^2 F``
(bilinear discretisation, so d/dt and the filter commute exactly in the discrete domain): a linear equation in
the signals holds for the filtered signals too, with the noise cut above ``w``.

The covariance of a least-squares estimate uses the *cluster-robust sandwich*: with residuals that are
correlated within a block of samples (filtered or simulated residuals are) but independent between blocks,
``cov = (J'J)^-1 (sum_g J_g' r_g r_g' J_g) (J'J)^-1``, computed as the cluster jackknife (:func:`sandwich`).
The plain ``s^2 (J'J)^-1`` would understate it many times.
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

    def derivative(self, x: np.ndarray, k: int) -> np.ndarray:
        """``s^k F`` of ``x`` (k = 1, 2) to second order in the sample period: the bilinear transform's
        derivative D = (2/T) tanh(sT/2) = s - s^3 T^2/12 + ... overstates |s| by (wT)^2/12 at w, so D F and D^2 F
        read y' and y'' high by 0.13% and 0.26% at 20 Hz, 1 kHz (the band that sets the mass); adding
        T^2/12 D^3 F, resp. T^2/6 D^4 F, takes that out (s = D + T^2/12 D^3 + O(T^4))."""
        if k not in (1, 2):
            raise ValueError(f"derivative order {k}: 1 or 2")
        ts2 = 1.0 / (self.rate * self.rate)
        return self.apply(x, k) + (k * ts2 / 12.0) * self.apply(x, k + 2)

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
    """Cluster-robust covariance of a least-squares estimate with Jacobian ``jac`` (rows = residuals): the
    cluster jackknife (CR3), ``(G-1)/G sum_g (d_g - mean d)(d_g - mean d)'`` with ``d_g = (J'J - J_g'J_g)^-1
    J_g' r_g`` the estimate's change when cluster g is left out (one Gauss-Newton step).

    The plain sandwich ``(J'J)^-1 (sum_g J_g' r_g r_g' J_g) (J'J)^-1`` (CR1) is biased low where a few
    clusters carry much of a parameter's information: each cluster's residual is shrunk by its own pull on the
    fit. The jackknife undoes that shrinkage (MacKinnon, Nielsen & Webb 2023, "Cluster-robust inference: a
    guide to empirical practice"); with clusters of equal weight (a recording's blocks under a stationary
    excitation) both agree within a few per cent."""
    scale = np.sqrt(np.mean(jac * jac, axis=0))
    scale[scale == 0] = 1.0
    jac = jac / scale  # columns of unit rms: the leave-one-out systems are solved well conditioned
    jtj = jac.T @ jac
    p = jac.shape[1]
    shifts = np.empty((len(groups), p))
    for i, g in enumerate(groups):
        jg = jac[g]
        shifts[i] = np.linalg.lstsq(jtj - jg.T @ jg, jg.T @ resid[g], rcond=None)[0]
    n_g = len(groups)
    if n_g < 2:
        cov = np.linalg.pinv(jtj) * float(resid @ resid) / max(jac.shape[0] - p, 1)
    else:
        dev = shifts - shifts.mean(axis=0)
        cov = (n_g - 1) / n_g * dev.T @ dev
    return cov / np.outer(scale, scale)


def nrmse(measured: np.ndarray, model: np.ndarray) -> float:
    """rms(model - measured) / rms(measured - mean(measured))."""
    spread = float(np.std(measured))
    return float(np.sqrt(np.mean((model - measured) ** 2)) / spread) if spread > 0 else math.inf
