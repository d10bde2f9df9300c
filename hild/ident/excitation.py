"""Excitation profiles for identification: a Schroeder-phased multisine and a chirp, with soft start and stop.

A profile is a :class:`~hild.trajectories.Trajectory` (the reference the daemon's loop tracks, with exact first
three derivatives), built from a *shape* of unit peak::

    y_d(t) = offset + amplitude * E(t) * s(t)

where ``E`` is the raised-cosine envelope of :func:`hild.ident.jets.raised_cosine` (0 at both ends, with zero
velocity) and ``s`` one of

* :class:`Multisine`: harmonics of ``1/period`` between ``f_lo`` and ``f_hi`` [Hz], log-spaced so every decade gets
  the same number of lines, amplitudes ``~ f^-slope`` (``slope = 0``: flat position spectrum, ``1``: flat velocity,
  which is flat flow and so flat valve command), Schroeder phases for a low crest factor;
* :class:`Sweep`: a linear or logarithmic chirp from ``f_lo`` to ``f_hi`` over the profile's duration, amplitude
  ``(f_lo / f(t))^slope``.

:class:`OpenLoopCommand` plays the same shape as a valve command in volts, for runs without a position loop.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from hild.ident import jets
from hild.ident.jets import Jet
from hild.trajectories import TWO_PI, Ref, Trajectory


@dataclass(frozen=True)
class Multisine:
    """Sum of harmonics of ``1/period``; unit peak over one period; phases after Schroeder (1970)."""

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
        f = ks / self.period
        a = f ** (-self.slope)
        power = a * a / np.sum(a * a)
        # Schroeder's phases for a given power distribution: phi_k = -2 pi sum_{l<k} (k - l) p_l.
        idx = np.arange(len(f))
        phi = np.array([-TWO_PI * np.sum((k - idx[:k]) * power[:k]) for k in idx])
        grid = np.arange(0.0, self.period, 1.0 / (40.0 * float(f[-1])))
        peak = float(np.max(np.abs(np.sin(np.outer(grid, TWO_PI * f) + phi) @ a)))
        object.__setattr__(self, "frequencies", tuple(float(x) for x in f))
        object.__setattr__(self, "amplitudes", tuple(float(x) for x in a / peak))
        object.__setattr__(self, "phases", tuple(float(x) for x in phi))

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
            phase: Jet = (TWO_PI * f0 * math.expm1(lam * t) / lam, TWO_PI * f, TWO_PI * f * lam,
                          TWO_PI * f * lam * lam)
            amp = jets.exp_of((-s * lam * t, -s * lam, 0.0, 0.0))
        else:
            k = (f1 - f0) / big_t
            phase = (TWO_PI * (f0 * t + 0.5 * k * t * t), TWO_PI * (f0 + k * t), TWO_PI * k, 0.0)
            c = k / f0
            b = 1.0 + c * t
            amp = (b**-s, -s * c * b ** (-s - 1.0), s * (s + 1.0) * c * c * b ** (-s - 2.0),
                   -s * (s + 1.0) * (s + 2.0) * c**3 * b ** (-s - 3.0))
        return jets.mul(amp, jets.sin_of(phase))


Shape = Multisine | Sweep


@dataclass(frozen=True)
class ExcitationProfile(Trajectory):
    """``offset + amplitude * E(t) * shape(t)`` [m]: a position reference for a closed-loop identification run."""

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
        """The profile on the grid ``k / rate`` over its duration: times [s] and a (n, 4) array of the jets."""
        n = int(round(self.duration * rate)) + 1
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
        n = int(round(self.duration * rate)) + 1
        t = np.arange(n) / rate
        return t, np.array([self.command(float(x)) for x in t])
