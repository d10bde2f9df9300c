"""Reference trajectories with their first three derivatives, as pure functions of time.

Every trajectory maps t [s] to ``(y_d, y_d', y_d'', y_d''')`` in m, m/s, m/s^2, m/s^3 and starts at t = 0.
Backstepping needs y_d''' exactly, so steps and squares go through a 4th-order prefilter ``(a/(s+a))^4`` whose
response to a step is known in closed form; the sum over the edges so far is exact, with no filter state, and so
the same reference can be evaluated by the offline simulation, the real-time loop and the tests alike.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Sequence
from dataclasses import dataclass

Ref = tuple[float, float, float, float]
TWO_PI = 2.0 * math.pi


class Trajectory:
    """Base class: ``eval(t)`` gives the reference and its derivatives."""

    name = "trajectory"
    #: Largest |y_d| the trajectory reaches [m] (for limit checks before a run).
    peak: float = 0.0
    #: Highest frequency the trajectory contains [Hz] (error content well above it is the loop's own).
    top_frequency: float = 0.0

    def eval(self, t: float) -> Ref:
        raise NotImplementedError

    def __call__(self, t: float) -> Ref:
        return self.eval(t)


@dataclass(frozen=True)
class Sine(Trajectory):
    amplitude: float = 0.01  # m
    frequency: float = 1.0  # Hz
    offset: float = 0.0  # m
    name = "sine"

    @property
    def peak(self) -> float:  # type: ignore[override]
        return abs(self.offset) + abs(self.amplitude)

    @property
    def top_frequency(self) -> float:  # type: ignore[override]
        return self.frequency

    def eval(self, t: float) -> Ref:
        w = TWO_PI * self.frequency
        a = self.amplitude
        s, c = math.sin(w * t), math.cos(w * t)
        return self.offset + a * s, a * w * c, -a * w * w * s, -a * w * w * w * c


@dataclass(frozen=True)
class MultiSine(Trajectory):
    components: tuple[tuple[float, float], ...] = ((0.005, 0.5), (0.003, 1.0), (0.002, 2.0))  # (m, Hz)
    name = "multisine"

    @property
    def peak(self) -> float:  # type: ignore[override]
        return sum(abs(a) for a, _ in self.components)

    @property
    def top_frequency(self) -> float:  # type: ignore[override]
        return max(f for _, f in self.components)

    def eval(self, t: float) -> Ref:
        y = y1 = y2 = y3 = 0.0
        for a, f in self.components:
            w = TWO_PI * f
            s, c = math.sin(w * t), math.cos(w * t)
            y += a * s
            y1 += a * w * c
            y2 -= a * w * w * s
            y3 -= a * w * w * w * c
        return y, y1, y2, y3


@dataclass(frozen=True)
class Chirp(Trajectory):
    """A linear chirp ``a sin(phi(t))`` from f0 to f1 over ``sweep`` seconds, then at f1 (phase continuous)."""

    amplitude: float = 0.005
    f0: float = 0.1
    f1: float = 5.0
    sweep: float = 10.0
    name = "chirp"

    @property
    def peak(self) -> float:  # type: ignore[override]
        return abs(self.amplitude)

    @property
    def top_frequency(self) -> float:  # type: ignore[override]
        return max(self.f0, self.f1)

    def eval(self, t: float) -> Ref:
        k = (self.f1 - self.f0) / self.sweep
        if t <= self.sweep:
            phi = TWO_PI * (self.f0 * t + 0.5 * k * t * t)
            d1 = TWO_PI * (self.f0 + k * t)
            d2 = TWO_PI * k
        else:
            phi = TWO_PI * (self.f0 * self.sweep + 0.5 * k * self.sweep**2 + self.f1 * (t - self.sweep))
            d1 = TWO_PI * self.f1
            d2 = 0.0
        a = self.amplitude
        s, c = math.sin(phi), math.cos(phi)
        return (
            a * s,
            a * c * d1,
            a * (c * d2 - s * d1 * d1),
            a * (-c * d1**3 - 3.0 * s * d1 * d2),
        )


def _step_response(a: float, tau: float) -> Ref:
    """Response of (a/(s+a))^4 to a unit step, tau >= 0 after the step: value and three derivatives."""
    x = a * tau
    e = math.exp(-x)
    x2 = x * x
    x3 = x2 * x
    y = 1.0 - e * (1.0 + x + 0.5 * x2 + x3 / 6.0)
    y1 = a * e * x3 / 6.0
    y2 = a * a * e * (0.5 * x2 - x3 / 6.0)
    y3 = a**3 * e * (x - x2 + x3 / 6.0)
    return y, y1, y2, y3


#: Beyond this many time constants a step's transient is below 1e-12 of its size and is dropped.
_SETTLED = 40.0
#: The most steps a prefiltered reference (square, waypoints) may have in its transient at once: a call sums one
#: step response for each (benchmarks/bench_program.py: a square of 16 edges costs several times a sine's call).
MAX_TRANSIENT_STEPS = 16


def square_prefilter_floor(frequency: float) -> float:
    """The smallest prefilter [rad/s] that keeps a square of ``frequency`` [Hz] within :data:`MAX_TRANSIENT_STEPS`."""
    return _SETTLED * 2.0 * frequency / (MAX_TRANSIENT_STEPS - 2)


#: The largest velocity of the 4th-order prefilter's response to a unit step, per rad/s of its pole: 27 e^-3 / 6.
PREFILTER_PEAK_RATE = 0.2241


def square_velocity_peak(amplitude: float, prefilter: float) -> float:
    """A bound on |y_d'| of a square through its prefilter: one 2 ``amplitude`` edge's peak (alternating edges do
    not add up), rounded up to 0.45 ``amplitude`` ``prefilter``."""
    return 0.45 * abs(amplitude) * prefilter


def settling_window(prefilter: float) -> float:
    """The span [s] over which a step is in the prefilter's transient (``_SETTLED`` time constants)."""
    return _SETTLED / prefilter


@dataclass(frozen=True)
class FilteredSteps(Trajectory):
    """Steps at given times through the prefilter: ``y_d`` goes to ``levels[i]`` at ``times[i]``."""

    times: tuple[float, ...] = (0.0,)
    levels: tuple[float, ...] = (0.01,)
    prefilter: float = 20.0  # rad/s, the pole a of (a/(s+a))^4
    name = "steps"

    @property
    def peak(self) -> float:  # type: ignore[override]
        return max(abs(v) for v in self.levels)

    @property
    def top_frequency(self) -> float:  # type: ignore[override]
        return self.prefilter / TWO_PI  # the prefilter's corner

    def transient_steps(self) -> int:
        """The most steps in the prefilter's transient at once (what one :meth:`eval` sums)."""
        return _most_within(self.times, settling_window(self.prefilter))

    def eval(self, t: float) -> Ref:
        """The steps settled before ``t`` are the level before the first that is not (a bisection finds both
        ends), so a call costs the steps in the transient, not every step so far."""
        a = self.prefilter
        times, levels = self.times, self.levels
        end = bisect.bisect_right(times, t)
        first = bisect.bisect_left(times, t - _SETTLED / a, 0, end)
        base = levels[first - 1] if first else 0.0
        y = y1 = y2 = y3 = 0.0
        prev = base
        for k in range(first, end):
            level = levels[k]
            jump = level - prev
            prev = level
            r = _step_response(a, t - times[k])
            y += jump * r[0]
            y1 += jump * r[1]
            y2 += jump * r[2]
            y3 += jump * r[3]
        return base + y, y1, y2, y3


@dataclass(frozen=True)
class Square(Trajectory):
    """A square wave between +amplitude and -amplitude through the prefilter; starts at 0 and rises first."""

    amplitude: float = 0.01
    frequency: float = 0.5
    prefilter: float = 20.0
    name = "square"

    @property
    def peak(self) -> float:  # type: ignore[override]
        return abs(self.amplitude)

    @property
    def top_frequency(self) -> float:  # type: ignore[override]
        return self.prefilter / TWO_PI

    def transient_steps(self) -> int:
        """The most edges in the prefilter's transient at once (what one :meth:`eval` sums)."""
        return math.floor(_SETTLED / self.prefilter * 2.0 * self.frequency) + 2

    def eval(self, t: float) -> Ref:
        a = self.prefilter
        half = 0.5 / self.frequency
        n = math.floor(t / half)  # edges at 0, half, 2 half, ... ; n = index of the last edge
        y = y1 = y2 = y3 = 0.0
        horizon = _SETTLED / a
        first = max(0, n - int(horizon / half) - 1)
        level = self.amplitude if first % 2 == 0 else -self.amplitude
        # The settled part: the level before edge `first`.
        settled = 0.0 if first == 0 else -level
        for k in range(first, n + 1):
            lvl = self.amplitude if k % 2 == 0 else -self.amplitude
            jump = lvl - (0.0 if k == 0 else -lvl)
            r = _step_response(a, t - k * half)
            y += jump * r[0]
            y1 += jump * r[1]
            y2 += jump * r[2]
            y3 += jump * r[3]
        return settled + y, y1, y2, y3


def _most_within(times: Sequence[float], window: float) -> int:
    """The most of the (sorted) ``times`` in any span of ``window`` (both ends in)."""
    most = lo = 0
    for hi, t in enumerate(times):
        while t - times[lo] > window:
            lo += 1
        most = max(most, hi - lo + 1)
    return most


def filtered_waypoints(points: Sequence[tuple[float, float]], prefilter: float) -> FilteredSteps:
    """A user trajectory: hold each (time s, position m) waypoint from its time on, smoothed by the prefilter."""
    pts = sorted(points)
    return FilteredSteps(tuple(p[0] for p in pts), tuple(p[1] for p in pts), prefilter)


def _smoothstep7(x: float) -> tuple[float, float, float, float]:
    """w(x) = 35x^4 - 84x^5 + 70x^6 - 20x^7 on [0, 1] and its derivatives: 0 -> 1 with w', w'', w''' = 0 at both
    ends (so a blended reference keeps a continuous third derivative)."""
    if x <= 0.0:
        return 0.0, 0.0, 0.0, 0.0
    if x >= 1.0:
        return 1.0, 0.0, 0.0, 0.0
    x2 = x * x
    x3 = x2 * x
    x4 = x3 * x
    w = x4 * (35.0 - 84.0 * x + 70.0 * x2 - 20.0 * x3)
    w1 = x3 * (140.0 - 420.0 * x + 420.0 * x2 - 140.0 * x3)
    w2 = x2 * (420.0 - 1680.0 * x + 2100.0 * x2 - 840.0 * x3)
    w3 = x * (840.0 - 5040.0 * x + 8400.0 * x2 - 4200.0 * x3)
    return w, w1, w2, w3


class Offset(Trajectory):
    """``inner`` shifted by ``offset`` [m] (``[reference] offset``): the derivatives are the inner's."""

    name = "offset"

    def __init__(self, inner: Trajectory, offset: float) -> None:
        self.inner = inner
        self.offset = offset
        self.name = inner.name
        self.peak = abs(offset) + inner.peak
        self.top_frequency = inner.top_frequency

    def eval(self, t: float) -> Ref:
        r, r1, r2, r3 = self.inner.eval(t)
        return r + self.offset, r1, r2, r3


class SoftStart(Trajectory):
    """Blend from a held position ``y0`` into ``inner`` over ``duration`` seconds (bumpless start).

    ``yd = y0 + w(t/T) (r(t) - y0)`` with the 7th-order smoothstep w, and the exact derivatives of the product.
    """

    name = "soft-start"

    def __init__(self, inner: Trajectory, y0: float, duration: float) -> None:
        self.inner = inner
        self.y0 = y0
        self.duration = duration
        self.peak = max(abs(y0), inner.peak)
        self.top_frequency = inner.top_frequency

    def eval(self, t: float) -> Ref:
        r, r1, r2, r3 = self.inner.eval(t)
        if self.duration <= 0.0 or t >= self.duration:
            return r, r1, r2, r3
        inv = 1.0 / self.duration
        w, w1, w2, w3 = _smoothstep7(t * inv)
        w1 *= inv
        w2 *= inv * inv
        w3 *= inv * inv * inv
        d = r - self.y0
        return (
            self.y0 + w * d,
            w1 * d + w * r1,
            w2 * d + 2.0 * w1 * r1 + w * r2,
            w3 * d + 3.0 * w2 * r1 + 3.0 * w1 * r2 + w * r3,
        )
