"""Excitation profiles for identification: a Schroeder-phased multisine and a chirp, with soft start and stop.

A profile is a :class:`~hild.model.trajectories.Trajectory` (the reference the daemon's loop tracks, with exact
first three derivatives), built from a *shape* of unit peak::

    y_d(t) = offset + amplitude * E(t) * s(t)

where ``E`` is the raised-cosine envelope of :func:`hild.commission.jets.raised_cosine` (0 at both ends, with zero
velocity) and ``s`` one of

* :class:`Multisine`: harmonics of ``1/period`` between ``f_lo`` and ``f_hi`` [Hz], log-spaced so every decade
  gets the same number of lines, amplitudes ``~ f^-slope`` (``slope = 0``: flat position spectrum, ``1``: flat
  velocity, which is flat flow and so flat valve command), Schroeder phases refined by clipping iterations
  for a low crest factor (a random-phase multisine has 3-4, these about 1.5-2);
* :class:`Sweep`: a linear or logarithmic chirp from ``f_lo`` to ``f_hi`` over the profile's duration,
  amplitude
  ``(f_lo / f(t))^slope``.

:class:`OpenLoopCommand` plays the same shape as a valve command in volts, for runs without a position loop.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import minimize_scalar

from hild.commission import jets
from hild.commission.jets import Jet
from hild.model.trajectories import TWO_PI, Ref, Trajectory


@dataclass(frozen=True)
class Multisine:
    """Sum of harmonics of ``1/period``, unit peak over one period, low-crest phases."""

    f_lo: float = 0.2
    f_hi: float = 20.0
    period: float = 10.0
    components: int = 40
    slope: float = 1.0
    frequencies: tuple[float, ...] = field(init=False, repr=False)
    amplitudes: tuple[float, ...] = field(init=False, repr=False)
    phases: tuple[float, ...] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        k_lo = max(1, math.ceil(self.f_lo * self.period - 1e-9))
        k_hi = math.floor(self.f_hi * self.period + 1e-9)
        if k_hi < k_lo:
            raise ValueError(f"no harmonic of 1/{self.period} s between {self.f_lo} and {self.f_hi} Hz")
        ks = np.unique(np.round(np.geomspace(k_lo, k_hi, self.components)).astype(int))
        a = (ks / self.period) ** (-self.slope)
        phi = _low_crest_phases(ks, a)
        # Normalise to unit peak: a fine grid over one period, then the maximum refined between grid points.
        n = 1 << math.ceil(math.log2(64 * int(ks[-1])))
        grid = np.arange(n) * self.period / n
        x = np.sin(np.outer(grid, TWO_PI * ks / self.period) + phi) @ a
        i = int(np.argmax(np.abs(x)))
        res = minimize_scalar(
            lambda t: -abs(float(np.sin(TWO_PI * ks / self.period * t + phi) @ a)),
            bracket=(grid[i - 1] if i else -grid[1], grid[i], grid[i] + grid[1]),
        )
        peak = max(float(np.max(np.abs(x))), -float(res.fun))
        object.__setattr__(self, "frequencies", tuple(float(k / self.period) for k in ks))
        object.__setattr__(self, "amplitudes", tuple(float(v) for v in a / peak))
        object.__setattr__(self, "phases", tuple(float(v) for v in phi))

    @property
    def crest_factor(self) -> float:
        """Peak over rms of the (unit-peak) shape."""
        return 1.0 / math.sqrt(0.5 * sum(a * a for a in self.amplitudes))

    def jet(self, t: float) -> Jet:
        y = y1 = y2 = y3 = 0.0
        for f, a, p in zip(self.frequencies, self.amplitudes, self.phases, strict=True):
            w = TWO_PI * f
            s, c = math.sin(w * t + p), math.cos(w * t + p)
            aw = a * w
            y += a * s
            y1 += aw * c
            y2 -= aw * w * s
            y3 -= aw * w * w * c
        return y, y1, y2, y3


@dataclass(frozen=True)
class Sweep:
    """A chirp from ``f_lo`` to ``f_hi`` [Hz] over ``length`` s (linear or logarithmic in frequency)."""

    f_lo: float = 0.2
    f_hi: float = 20.0
    length: float = 20.0
    law: str = "log"
    slope: float = 1.0

    def __post_init__(self) -> None:
        if not (0.0 < self.f_lo < self.f_hi):
            raise ValueError(f"sweep needs 0 < f_lo < f_hi, got {self.f_lo} and {self.f_hi} Hz")
        if self.law not in ("linear", "log"):
            raise ValueError(f"sweep law {self.law!r}: expected 'linear' or 'log'")

    def frequency(self, t: float) -> float:
        """Instantaneous frequency [Hz] at ``t`` (held at the ends outside the sweep)."""
        x = min(max(t, 0.0), self.length) / self.length
        if self.law == "log":
            return self.f_lo * (self.f_hi / self.f_lo) ** x
        return self.f_lo + (self.f_hi - self.f_lo) * x

    def jet(self, t: float) -> Jet:
        t = min(max(t, 0.0), self.length)
        f0, f1, big_t, s = self.f_lo, self.f_hi, self.length, self.slope
        if self.law == "log":
            lam = math.log(f1 / f0) / big_t
            f = f0 * math.exp(lam * t)
            phase: Jet = (
                TWO_PI * f0 * math.expm1(lam * t) / lam,
                TWO_PI * f,
                TWO_PI * f * lam,
                TWO_PI * f * lam * lam,
            )
            amp = jets.exp_of((-s * lam * t, -s * lam, 0.0, 0.0))
        else:
            k = (f1 - f0) / big_t
            phase = (TWO_PI * (f0 * t + 0.5 * k * t * t), TWO_PI * (f0 + k * t), TWO_PI * k, 0.0)
            c = k / f0
            b = 1.0 + c * t
            amp = (
                b**-s,
                -s * c * b ** (-s - 1.0),
                s * (s + 1.0) * c * c * b ** (-s - 2.0),
                -s * (s + 1.0) * (s + 2.0) * c**3 * b ** (-s - 3.0),
            )
        return jets.mul(amp, jets.sin_of(phase))


def _low_crest_phases(ks: np.ndarray, a: np.ndarray, iterations: int = 200) -> np.ndarray:
    """Phases for a low peak: Schroeder's (1970) for the given powers on harmonic numbers ``ks``,
    ``phi_k = -2 pi sum_{l<k} (h_k - h_l) p_l``, then clipping iterations (clip the signal at 90% of its peak,
    keep the phases of the clipped signal's spectrum at the lines), keeping the best."""
    p = a * a / np.sum(a * a)
    phi = np.array([-TWO_PI * np.sum((ks[i] - ks[:i]) * p[:i]) for i in range(len(ks))])
    n = 1 << math.ceil(math.log2(16 * int(ks[-1])))
    spec = np.zeros(n // 2 + 1, dtype=complex)

    def signal(ph: np.ndarray) -> np.ndarray:
        spec[:] = 0.0
        spec[ks] = 0.5 * n * a * np.exp(1j * (ph - 0.5 * math.pi))  # a sin(w t + ph) = a cos(w t + ph - pi/2)
        return np.fft.irfft(spec, n)

    best, best_peak = phi, float(np.max(np.abs(signal(phi))))
    for _ in range(iterations):
        x = signal(phi)
        c = 0.9 * float(np.max(np.abs(x)))
        phi = np.angle(np.fft.rfft(np.clip(x, -c, c))[ks]) + 0.5 * math.pi
        peak = float(np.max(np.abs(signal(phi))))
        if peak < best_peak:
            best, best_peak = phi, peak
    return best


Shape = Multisine | Sweep


@dataclass(frozen=True)
class ExcitationProfile(Trajectory):
    """``offset + amplitude * E(t) * shape(t)`` [m]: the position reference of a closed-loop run."""

    shape: Shape = field(default_factory=Multisine)
    amplitude: float = 0.005  # m, peak excursion about the offset
    duration: float = 20.0  # s
    ramp: float = 1.0  # s, raised-cosine soft start and stop
    offset: float = 0.0  # m
    name = "excitation"

    @property
    def peak(self) -> float:  # type: ignore[override]
        return abs(self.offset) + abs(self.amplitude)

    @property
    def top_frequency(self) -> float:  # type: ignore[override]
        return self.shape.f_hi

    def unit(self, t: float) -> Jet:
        """``E(t) * shape(t)``: the normalised profile (peak <= 1)."""
        env = jets.raised_cosine(t, self.duration, self.ramp)
        if env[0] == 0.0 and env[1] == 0.0:
            return jets.ZERO
        return jets.mul(env, self.shape.jet(t))

    def eval(self, t: float) -> Ref:
        y, y1, y2, y3 = jets.scale(self.unit(t), self.amplitude)
        return self.offset + y, y1, y2, y3

    def sample(self, rate: float) -> tuple[np.ndarray, np.ndarray]:
        """The profile on the grid ``k / rate`` over its duration: times [s] and an (n, 4) array of jets."""
        n = round(self.duration * rate) + 1
        t = np.arange(n) / rate
        return t, np.array([self.eval(float(x)) for x in t])


@dataclass(frozen=True)
class OpenLoopCommand:
    """The same soft-started shape as a valve command: ``u(t) = amplitude_v * E(t) * shape(t)`` [V]."""

    shape: Shape = field(default_factory=Multisine)
    amplitude_v: float = 0.2  # V, peak
    duration: float = 20.0
    ramp: float = 1.0

    def command(self, t: float) -> float:
        env = jets.raised_cosine(t, self.duration, self.ramp)[0]
        return self.amplitude_v * env * self.shape.jet(t)[0] if env else 0.0

    def sample(self, rate: float) -> tuple[np.ndarray, np.ndarray]:
        n = round(self.duration * rate) + 1
        t = np.arange(n) / rate
        return t, np.array([self.command(float(x)) for x in t])
