"""Exact zero-order-hold discretisation of linear observers, and their gain design.

An extended state observer is a linear system ``z' = A z + B w + L (y - C z)`` on the nominal model, with the
lumped disturbance as an extra, constant state. Forward-Euler discretisation of it costs an order of magnitude in
tracking error (terms of hundreds of m/s^3 must cancel to a few), so the observers here are *current estimators*
on the exact ZOH discretisation of the model::

    predict   z- = Phi z[k-1] + Gamma w[k-1]        (Phi = e^(A Ts), w held over the period)
    correct   z[k] = z- + L (y[k] - C z-)

with ``L`` placed (Ackermann) so that every pole of the estimation error ``(I - L C) Phi`` lies at
``exp(-omega Ts)``: the discrete image of a continuous observer of bandwidth ``omega``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import expm


@dataclass(frozen=True)
class DiscreteObserver:
    """Matrices of a current estimator, as nested tuples of floats (for the scalar hot path)."""

    phi: tuple[tuple[float, ...], ...]
    gamma: tuple[float, ...]
    gain: tuple[float, ...]
    pole: float

    @property
    def error_matrix(self) -> np.ndarray:
        """(I - L C) Phi: the estimation-error transition matrix with C = [1, 0, ...]."""
        n = len(self.gamma)
        c = np.zeros((1, n))
        c[0, 0] = 1.0
        return (np.eye(n) - np.array(self.gain).reshape(n, 1) @ c) @ np.array(self.phi)


def zoh(a: np.ndarray, b: np.ndarray, ts: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact ZOH discretisation (Phi, Gamma) of ``x' = a x + b w``."""
    n = a.shape[0]
    m = np.zeros((n + 1, n + 1))
    m[:n, :n] = a
    m[:n, n] = b
    e = expm(m * ts)
    return e[:n, :n], e[:n, n]


def design(a: np.ndarray, b: np.ndarray, ts: float, omega: float) -> DiscreteObserver:
    """A current estimator for ``x' = a x + b w``, ``y = x[0]``, with all error poles at ``exp(-omega ts)``."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    if omega <= 0 or ts <= 0:
        raise ValueError(f"observer bandwidth {omega} rad/s and period {ts} s must be positive")
    n = a.shape[0]
    phi, gamma = zoh(a, b, ts)
    c = np.zeros(n)
    c[0] = 1.0
    # Observability of (Phi, C Phi): rows C Phi^1 .. C Phi^n.
    rows, cp = [], c @ phi
    for _ in range(n):
        rows.append(cp)
        cp = cp @ phi
    obs = np.array(rows)
    z0 = float(np.exp(-omega * ts))
    alpha = np.linalg.matrix_power(phi - z0 * np.eye(n), n)
    e_n = np.zeros(n)
    e_n[-1] = 1.0
    gain = alpha @ np.linalg.solve(obs, e_n)
    return DiscreteObserver(
        phi=tuple(tuple(float(v) for v in row) for row in phi),
        gamma=tuple(float(v) for v in gamma),
        gain=tuple(float(v) for v in gain),
        pole=z0,
    )
