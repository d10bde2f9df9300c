"""Sensor noise levels from a recording.

White sensor noise of variance s^2 sampled at f_s has a flat one-sided spectral density 2 s^2 / f_s, while the
axis itself hardly moves above a few hundred hertz. So the mean density of a signal over 60-95% of Nyquist
gives its noise: s = sqrt(density * f_s / 2). Position noise comes from y. The chamber pressures of a
symmetric, critically lapped valve add up to the supply pressure whatever the axis does (p1 + p2 = P_s), so
the spectrum of p1 + p2 is the sum of the two transducers' noises alone: s_p = s_(p1+p2) / sqrt(2), per
chamber. Input noise is not visible in any one signal; :func:`hild.commission.equation_error.input_noise` infers it
from the pressure equation's residual.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import signal as sps

from hild.commission.estimate import Z95, Estimate
from hild.commission.recording import Recording


def white_level(x: np.ndarray, rate: float) -> Estimate:
    """rms of the white part of ``x`` [unit of x], from its spectral floor over 60-95% of Nyquist.

    The level is the mean density over the band of non-overlapping 1024-sample periodograms (not the median: a
    periodogram is chi-square distributed and its median sits below its mean); lines above 20x the median
    would be the axis itself and are dropped. The interval comes from the spread of the per-segment levels.
    """
    nper = int(min(x.shape[0], 1024))
    f, _, sxx = sps.spectrogram(x - np.mean(x), fs=rate, nperseg=nper, noverlap=0, detrend="linear")
    sel = (f > 0.6 * rate / 2) & (f < 0.95 * rate / 2)
    if not sel.any() or sxx.shape[1] < 2:
        return Estimate(math.nan, math.nan, math.nan, "not enough samples")
    band = sxx[sel]
    band = np.where(band <= 20.0 * np.median(band), band, np.nan)
    per_segment = np.nanmean(band, axis=0)
    var = float(np.mean(per_segment)) * rate / 2.0
    se = float(np.std(per_segment, ddof=1) / math.sqrt(per_segment.size)) * rate / 2.0
    lo, hi = max(var - Z95 * se, 0.0), var + Z95 * se
    return Estimate(math.sqrt(var), math.sqrt(lo), math.sqrt(hi), "spread over segments")


def sensor_noise(rec: Recording) -> dict[str, Estimate]:
    """``{"position": m rms, "pressure": Pa rms per chamber}``."""
    p = white_level(rec.p1 + rec.p2, rec.rate)
    r2 = math.sqrt(2.0)
    return {
        "position": white_level(rec.y, rec.rate),
        "pressure": Estimate(p.value / r2, p.low / r2, p.high / r2, p.interval),
    }
