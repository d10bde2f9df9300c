"""Tracking metrics, the paper's indices made precise.

With e the tracking error in mm sampled at times t:

* ``mu``    mean |e|
* ``sigma`` standard deviation of |e|
* ``E``     time-weighted mean |e|: sum(t |e|) / sum(t) (the paper's "integral of time multiplied by absolute
  error", whose eq. 32 is missing; normalised so that it is comparable in size with mu)
* ``max``   max |e|; ``max_ss`` max |e| for t >= 1 s (the start from rest sets ``max``)
* ``u_rms`` rms command [V]; ``chatter`` std(diff(u)) / sqrt(2) [V]: white noise of std s on u gives s
* ``hf``    rms of the error content above ``hf_cutoff`` (5 Hz, or twice the trajectory's top frequency if that is
  higher) for t >= 1 s [mm]: a limit cycle that mu alone hides

Every function takes arrays whose last axis is time, so one call handles one run or a batch of plants. A force
law's run has the same metrics on its force error in newtons (:class:`ForceMetrics`: ``mu_N``, ``max_N``, ...).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

STEADY_FROM = 1.0  # s
HF_CUTOFF = 5.0  # Hz


@dataclass(frozen=True)
class Metrics:
    mu_mm: float
    sigma_mm: float
    E_mm: float
    max_mm: float
    max_ss_mm: float
    u_rms: float
    chatter: float
    hf_mm: float
    saturation: float  # fraction of samples with |u| at the limit

    def as_dict(self) -> dict[str, float]:
        return {k: float(v) for k, v in asdict(self).items()}


@dataclass(frozen=True)
class ForceMetrics:
    """The metrics of a force law's run, on its force error [N] (the command's in V, as for position)."""

    mu_N: float
    sigma_N: float
    E_N: float
    max_N: float
    max_ss_N: float
    u_rms: float
    chatter: float
    hf_N: float
    saturation: float

    def as_dict(self) -> dict[str, float]:
        return {k: float(v) for k, v in asdict(self).items()}


def force_compute(
    t: np.ndarray, e_n: np.ndarray, u: np.ndarray, u_max: float = 10.0, cutoff: float = HF_CUTOFF
) -> ForceMetrics:
    """Metrics of one force run, ``e_n`` the force error in newtons (the position metrics with N for mm)."""
    mets = metric_arrays(t, np.asarray(e_n, dtype=float) * 1e-3, u, u_max, cutoff)  # "mm" of e_n / 1000 are N
    return ForceMetrics(**{k.replace("_mm", "_N"): float(v) for k, v in mets.items()})


def hf_cutoff(top_frequency: float) -> float:
    """The cutoff [Hz] above which error content counts as the loop's own oscillation."""
    return max(HF_CUTOFF, 2.0 * top_frequency)


def metric_arrays(
    t: np.ndarray, e_m: np.ndarray, u: np.ndarray, u_max: float, cutoff: float = HF_CUTOFF
) -> dict[str, np.ndarray]:
    """All metrics over the last axis; ``e_m`` in metres, results in mm (and V for u)."""
    t = np.asarray(t, dtype=float)
    ae = np.abs(np.asarray(e_m, dtype=float)) * 1e3
    u = np.asarray(u, dtype=float)
    ss = t >= STEADY_FROM
    tw = t.sum()
    out = {
        "mu_mm": ae.mean(axis=-1),
        "sigma_mm": ae.std(axis=-1),
        "E_mm": (ae * t).sum(axis=-1) / tw if tw > 0 else ae.mean(axis=-1),
        "max_mm": ae.max(axis=-1),
        "max_ss_mm": ae[..., ss].max(axis=-1) if ss.any() else ae.max(axis=-1),
        "u_rms": np.sqrt((u * u).mean(axis=-1)),
        "chatter": np.diff(u, axis=-1).std(axis=-1) / math.sqrt(2.0),
        "hf_mm": high_frequency_rms(t, np.asarray(e_m, dtype=float) * 1e3, cutoff),
        "saturation": (np.abs(u) >= u_max * (1 - 1e-9)).mean(axis=-1),
    }
    return out


def compute(t: np.ndarray, e_m: np.ndarray, u: np.ndarray, u_max: float = 10.0, cutoff: float = HF_CUTOFF) -> Metrics:
    """Metrics of one run."""
    return Metrics(**{k: float(v) for k, v in metric_arrays(t, e_m, u, u_max, cutoff).items()})


def high_frequency_rms(t: np.ndarray, x: np.ndarray, cutoff: float, start: float = STEADY_FROM) -> np.ndarray:
    """RMS of the content of ``x`` above ``cutoff`` Hz over t >= ``start`` (Parseval on the real FFT)."""
    sel = t >= start
    if sel.sum() < 4:
        return np.zeros(x.shape[:-1])
    xs = x[..., sel]
    n = xs.shape[-1]
    dt = float(t[1] - t[0])
    spec = np.fft.rfft(xs - xs.mean(axis=-1, keepdims=True), axis=-1)
    freqs = np.fft.rfftfreq(n, dt)
    power = np.abs(spec) ** 2
    power[..., 1:] *= 2.0  # one-sided
    if n % 2 == 0:
        power[..., -1] /= 2.0
    return np.sqrt(power[..., freqs > cutoff].sum(axis=-1)) / n


#: The paper's Table 1 (simulation, sine), mu / sigma / E in mm.
PAPER_TABLE1 = {
    "pid": (0.6879, 0.3295, 0.6847),
    "backstepping": (0.4888, 0.2373, 0.3952),
    "eso-bsmc": (0.2156, 0.1056, 0.1767),
}
