"""The specimen from a recording with the load cell's force: stiffness, damping, and softening if it shows.

The load cell reads the specimen's force (:mod:`hild.model.specimen`)::

    F = k_s x (1 - alpha |x| / x_ref) + c_s y' + F_0,     x = y - y_0

(``F_0`` the load cell's zero error, ``y_0`` where the specimen was mounted unloaded; only ``F_0 - k_s y_0`` is
identifiable, so ``y_0`` is taken as the recording's mean position and ``F_0`` is the intercept). Linear in
(k_s, c_s, k_s alpha / x_ref, F_0): every term goes through the same state-variable filter
(:class:`~hild.commission.filters.StateVariableFilter`, the motion equation's), so the relation holds for the
filtered signals and the noise above the cutoff is cut.

The measured position is noisy, and least squares on a noisy regressor is biased toward zero stiffness by the
noise's share of the filtered position's variance: 40 um rms on a 0.5 mm multisine, filtered at 10 Hz, is
0.02 %, well inside the intervals. (An instrumental-variable fit on the reference ``yd`` removes that bias but,
with the safe controller's tracking error half the motion, triples the intervals: not worth it.)

Intervals: 95% t-intervals (Student's t with ``blocks - 1`` degrees of freedom) from the cluster jackknife over
blocks of :data:`BLOCK_S` (the exact leave-one-block-out refit, like :func:`~hild.commission.filters.sandwich`).
Every term stays in the fit (dropping the softening would make k_s the secant stiffness at the excitation's
amplitude, not the tangent at the mount the model means); :attr:`SpecimenFit.resolved` says which of the
damping and the softening the data supports (their interval excludes zero): only those go into a model file.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from hild.commission.estimate import Estimate, t95
from hild.commission.filters import StateVariableFilter, blocks
from hild.commission.recording import Recording
from hild.errors import RecordingError

#: Filter cutoff [Hz]: the stiffness is in the whole band; above 10 Hz the position noise fed back through the
#: loop reads as damping (25 Hz put c_s at 2.6x the truth).
CUTOFF = 10.0
#: Cluster length of the jackknife [s].
BLOCK_S = 0.5
#: Samples dropped at the start (the filter's transient) [s].
SKIP_S = 0.5
#: A filtered force swing (rms) below this many times the load cell's noise (rms) gives no stiffness.
MIN_FORCE_SNR = 2.0
#: Plausible stiffness [N/m] (a specimen's: SpecimenSection's bound).
MAX_STIFFNESS = 1e10

TERMS = ("specimen_k", "specimen_c", "specimen_softening", "force_offset")
#: name -> (unit, description) of the specimen's estimates (in a model file's [estimates]).
SPECIMEN_LUMPED: dict[str, tuple[str, str]] = {
    "specimen_k": ("N/m", "specimen stiffness k_s (tangent at its mount)"),
    "specimen_c": ("N s/m", "specimen damping c_s"),
    "specimen_softening": ("1/m", "softening alpha / x_ref"),
    "force_offset": ("N", "load cell reading at the mount (zero error less k_s y_0)"),
}


@dataclass(frozen=True)
class SpecimenFit:
    """The identified specimen: estimates, where it was mounted, the fit's quality."""

    estimates: dict[str, Estimate]
    y0: float  # m, the displacement reference (mean position)
    x_ref: float  # m, the largest |x| in the recording (what the softening is referred to)
    nrmse_force: float  # rms residual of the filtered force over its rms
    method: str

    def resolved(self, name: str) -> bool:
        """Whether the data supports a term: its interval excludes zero."""
        e = self.estimates[name]
        return e.low > 0.0 or e.high < 0.0

    @property
    def k(self) -> float:
        return self.estimates["specimen_k"].value

    @property
    def c(self) -> float:
        """c_s for a model: the estimate if resolved and positive, else 0."""
        c = self.estimates["specimen_c"].value
        return c if self.resolved("specimen_c") and c > 0.0 else 0.0

    @property
    def softening(self) -> float:
        """alpha for a model, referred to :attr:`x_ref`: (alpha / x_ref) x_ref if resolved, within the model's
        0..1 (a stiffening specimen, alpha < 0, is not in the model: 0)."""
        a = self.estimates["specimen_softening"].value
        return min(max(a * self.x_ref, 0.0), 1.0) if self.resolved("specimen_softening") else 0.0


def _solve(x: np.ndarray, f: np.ndarray, groups: list[slice]) -> tuple[np.ndarray, np.ndarray]:
    """The least-squares estimate ``(X'X)^-1 X'F`` and its cluster jackknife covariance (each block left out
    exactly: p is 4)."""
    scale = np.sqrt(np.mean(x * x, axis=0))
    scale[scale == 0] = 1.0
    xs = zs = x / scale
    zx, zf = zs.T @ xs, zs.T @ f
    beta = np.linalg.solve(zx, zf)
    loo = np.empty((len(groups), x.shape[1]))
    for i, g in enumerate(groups):
        loo[i] = np.linalg.solve(zx - zs[g].T @ xs[g], zf - zs[g].T @ f[g])
    n_g = len(groups)
    dev = loo - loo.mean(axis=0)
    cov = (n_g - 1) / n_g * dev.T @ dev
    return beta / scale, cov / np.outer(scale, scale)


def fit_specimen(rec: Recording, cutoff: float = CUTOFF, noise_force: float | None = None) -> SpecimenFit:
    """Identify the specimen from ``rec`` (which must have a force column); :class:`RecordingError` if the
    force does not follow the position (no specimen, or not enough of a force swing)."""
    if rec.f is None:
        raise RecordingError(f"{rec.source or 'recording'}: no force column (f_N): no specimen to identify")
    src = rec.source or "recording"
    flt = StateVariableFilter(cutoff, rec.rate)
    skip = round(SKIP_S * rec.rate)
    if rec.n - skip < 4 * round(BLOCK_S * rec.rate):
        raise RecordingError(f"{src}: too short to identify the specimen")
    y0 = float(np.mean(rec.y))
    x = rec.y - y0
    f0 = float(rec.f[0])
    force = flt.apply(rec.f - f0)[skip:]
    spread = float(np.std(force))
    noise = noise_force if noise_force is not None else float(np.std(np.diff(rec.f)) / math.sqrt(2.0))
    if not spread > MIN_FORCE_SNR * max(noise, 1e-12):
        raise RecordingError(
            f"{src}: the force swings {spread:.3g} N rms (filtered), under {MIN_FORCE_SNR:g} x the load cell's "
            f"noise {noise:.3g} N: no specimen to identify (or the load cell is not connected)"
        )
    x_ref = float(np.max(np.abs(x)))

    groups = blocks(rec.n - skip, round(BLOCK_S * rec.rate))
    tq = t95(len(groups))
    xr = _regressors(flt, x, TERMS, rec.n)[skip:]
    raw, cov = _solve(xr, force, groups)
    beta, cov = _physical(raw, cov, TERMS)
    std = np.sqrt(np.maximum(np.diag(cov), 0.0))
    resid = force - xr @ raw
    label = "cluster jackknife, t"
    est = {
        name: Estimate(float(beta[i]), float(beta[i] - tq * std[i]), float(beta[i] + tq * std[i]), label)
        for i, name in enumerate(TERMS)
    }
    est["force_offset"] = Estimate(
        est["force_offset"].value + f0, est["force_offset"].low + f0, est["force_offset"].high + f0, label
    )
    k = est["specimen_k"].value
    if not (math.isfinite(k) and 0.0 < k <= MAX_STIFFNESS):
        raise RecordingError(
            f"{src}: the force gives a specimen stiffness of {k:.4g} N/m, expected 0 < k <= {MAX_STIFFNESS:g}: "
            f"check the sign and unit of f (N) and y (m)"
        )
    nrmse = float(np.sqrt(np.mean(resid * resid)) / spread)
    return SpecimenFit(est, y0, x_ref, nrmse, "least squares")


def _regressors(flt: StateVariableFilter, pos: np.ndarray, terms: tuple[str, ...], n: int) -> np.ndarray:
    cols = []
    for t in terms:
        if t == "specimen_k":
            cols.append(flt.apply(pos))
        elif t == "specimen_c":
            cols.append(flt.derivative(pos, 1))
        elif t == "specimen_softening":
            cols.append(flt.apply(np.abs(pos) * pos))
        else:
            cols.append(flt.apply(np.ones(n)))
    return np.column_stack(cols)


def _physical(beta: np.ndarray, cov: np.ndarray, terms: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray]:
    """The regression's coefficients as (k_s, c_s, alpha/x_ref, F_0): the softening's coefficient is
    -k_s alpha / x_ref (delta method for its ratio)."""
    if "specimen_softening" not in terms:
        return beta, cov
    i, j = terms.index("specimen_k"), terms.index("specimen_softening")
    out = beta.copy()
    out[j] = -beta[j] / beta[i]
    jac = np.eye(len(terms))
    jac[j, :] = 0.0
    jac[j, i] = beta[j] / beta[i] ** 2
    jac[j, j] = -1.0 / beta[i]
    return out, jac @ cov @ jac.T
