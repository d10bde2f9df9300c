"""Peak/valley detection and compensation for cyclic segments (the PVC / amplitude control of test controllers).

Two pure objects on plain floats, fed once per loop sample, with time injected (no clock, no IO, no numpy, no
container built per sample):

* :class:`PeakValleyDetector` finds the turning points of the feedback (and of the reference, if given) with a
  hysteresis band: a peak is confirmed when the signal has fallen ``hysteresis`` below its running maximum, a
  valley when it has risen ``hysteresis`` above its running minimum, so noise smaller than the band makes no
  turning point. With ``fit = h > 0`` the band acts on the centred moving average of 2h + 1 samples and each
  extreme is the vertex of a least-squares parabola through the raw samples around the average's extreme: the raw
  maximum of noisy samples is biased by one to two noise sigmas, the parabola's vertex is not, and averages the
  noise over the window. A cycle is a peak followed by a valley; :meth:`PeakValleyDetector.update` returns True on
  the sample that completes one, and the cycle's peak, valley, their instants and the reference's are then
  attributes. A non-finite sample is not used (``rejected`` counts them): one NaN would poison the moving sum.
* :class:`PeakValleyCompensator` adapts a cyclic command's mean and amplitude once per cycle so that the measured
  peak and valley converge to their targets: a normalised integral update (the amplitude's error divided by the
  gain the loop showed over the cycle, times ``gain``), each step bounded by ``max_step`` times the target
  amplitude, the amplitude kept within [1/``max_factor``, ``max_factor``] times the target, the mean within
  ``mean_bound`` target amplitudes of the target mean, and the command's peak and valley never past the envelope
  [``lower``, ``upper``] given at construction (the position limits the program was checked against).

:class:`CompensatedSine` is a reference that applies the compensator's output: ``mean + amplitude sin(2 pi f t)``
with every change of mean or amplitude blended over one period by the 7th-order smoothstep, so the reference
keeps continuous derivatives up to the third.

Configuration errors raise :class:`~hild.errors.CompensationError` naming the key, the value and the limit.
"""

from __future__ import annotations

import math

from hild.errors import CompensationError
from hild.model.trajectories import TWO_PI, Ref, Trajectory, _smoothstep7

#: The largest parabola half-window [samples] of the detector.
MAX_FIT = 1000
#: The largest amplitude factor of the compensator (the command at most this many times the target).
MAX_FACTOR = 10.0
#: Largest magnitude of a target, bound or band (generic units: m now, N once force control lands).
MAX_VALUE = 1e12


def _number(owner: str, key: str, value: object, lo: float, hi: float, *, lo_open: bool, hi_open: bool) -> float:
    """``value`` as a float, finite and within its bounds, or a :class:`CompensationError` naming key and limit."""
    lb = "(" if lo_open else "["
    rb = ")" if hi_open else "]"
    rng = f"a finite number in {lb}{lo:g}, {hi:g}{rb}"
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise CompensationError(f"{owner}: {key} = {value!r} ({type(value).__name__}): expected {rng}")
    v = float(value)
    if not math.isfinite(v):
        raise CompensationError(f"{owner}: {key} = {value!r}: expected {rng}")
    if v < lo or v > hi or (lo_open and v == lo) or (hi_open and v == hi):
        raise CompensationError(f"{owner}: {key} = {value!r}: expected {rng}")
    return v


def _count(owner: str, key: str, value: object, lo: int, hi: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise CompensationError(
            f"{owner}: {key} = {value!r} ({type(value).__name__}): expected an integer in [{lo}, {hi}]"
        )
    if not lo <= value <= hi:
        raise CompensationError(f"{owner}: {key} = {value!r}: expected an integer in [{lo}, {hi}]")
    return value


class _Channel:
    """Turning points of one signal with a hysteresis band.

    With ``fit = h > 0`` the band is applied to the centred moving average of 2h + 1 samples (noise sigma / sqrt(2h
    + 1), so a band of a few averaged sigmas suffices), and a confirmed extreme is the vertex of the least-squares
    parabola through the raw samples of the window centred on the average's extreme. The ring buffer keeps
    ``8 h + 8`` samples; an extreme confirmed later than that after it uses the part of the window still held.
    The moving sum is updated by one add and one subtract per sample (its rounding drift over 1e7 samples of
    0.01 is ~1e-15)."""

    __slots__ = (
        "band", "h", "n_avg", "size", "buf_y", "buf_t", "acc", "k", "dir", "hi", "hi_i", "hi_t", "lo", "lo_i",
        "lo_t", "value", "instant", "lazy", "_pending",
    )  # fmt: skip

    def __init__(self, band: float, fit: int, lazy: bool = False) -> None:
        self.lazy = lazy
        self._pending = (0, 0, math.nan, math.nan)
        self.band = band
        self.h = fit
        self.n_avg = 2 * fit + 1
        self.size = 8 * fit + 8
        self.buf_y = [0.0] * self.size
        self.buf_t = [0.0] * self.size
        self.reset()

    def reset(self) -> None:
        self.k = -1
        self.acc = 0.0
        self.dir = 0
        self.hi = self.lo = self.hi_t = self.lo_t = math.nan
        self.hi_i = self.lo_i = 0
        self.value = self.instant = math.nan

    def push(self, t: float, y: float) -> int:
        """One sample; +1 when a peak is reported on it, -1 for a valley, else 0 (then ``value``, ``instant``)."""
        k = self.k + 1
        self.k = k
        if k == 0:
            # The start is the reference of the first excursion (not a turning point, and not an average yet).
            self.hi = self.lo = y
            self.hi_i = self.lo_i = 0
            self.hi_t = self.lo_t = t
        if self.h:
            size = self.size
            self.buf_y[k % size] = y
            self.buf_t[k % size] = t
            self.acc += y
            n = self.n_avg
            if k >= n:
                self.acc -= self.buf_y[(k - n) % size]
            elif k < n - 1:
                return 0
            y = self.acc / n
            k -= self.h  # the average is centred h samples back
            t = self.buf_t[k % size]
        d = self.dir
        band = self.band
        if d > 0:
            if y > self.hi:
                self.hi, self.hi_i, self.hi_t = y, k, t
            elif y <= self.hi - band:
                self._report(1, self.hi_i, self.hi, self.hi_t)
                self.dir = -1
                self.lo, self.lo_i, self.lo_t = y, k, t
                return 1
        elif d < 0:
            if y < self.lo:
                self.lo, self.lo_i, self.lo_t = y, k, t
            elif y >= self.lo + band:
                self._report(-1, self.lo_i, self.lo, self.lo_t)
                self.dir = 1
                self.hi, self.hi_i, self.hi_t = y, k, t
                return -1
        elif k > 0:
            # No direction yet: the start is not a turning point; the first excursion of a band from it sets one.
            if y > self.hi:
                self.hi, self.hi_i, self.hi_t = y, k, t
            if y < self.lo:
                self.lo, self.lo_i, self.lo_t = y, k, t
            if y >= self.lo + band:
                self.dir = 1
            elif y <= self.hi - band:
                self.dir = -1
        return 0

    def refine(self) -> None:
        """Lazy: the parabola fit of the turning point just reported (``value``, ``instant`` were the raw
        extreme's); to be called before :data:`size` - 2 h more samples are pushed, i.e. in the same cycle."""
        kind, i0, extreme, t0 = self._pending
        if kind:
            self._pending = (0, 0, math.nan, math.nan)
            self._fit(kind, i0, extreme, t0)

    def _report(self, kind: int, i0: int, extreme: float, t0: float) -> None:
        if self.lazy:
            self.value, self.instant = extreme, t0
            self._pending = (kind, i0, extreme, t0)
        else:
            self._fit(kind, i0, extreme, t0)

    def _fit(self, kind: int, i0: int, extreme: float, t0: float) -> None:
        """The extreme ``extreme`` at sample ``i0``, time ``t0``: as it is without a fit, else the vertex of the
        least-squares parabola through the raw samples of the window around it (the fit's value at i0 when it
        opens the wrong way or puts its vertex outside the window; the average itself when the buffer no longer
        holds sample i0)."""
        self.value, self.instant = extreme, t0
        h = self.h
        size, by, bt = self.size, self.buf_y, self.buf_t
        if not h or i0 < self.k - size + 1:
            return
        y0 = by[i0 % size]
        self.value = y0
        first = max(i0 - h, self.k - size + 1, 0)
        last = min(i0 + h, self.k)
        s1 = s2 = s3 = s4 = t0 = t1 = t2 = 0.0
        n = 0
        for i in range(first, last + 1):
            x = float(i - i0)
            z = by[i % size] - y0
            x2 = x * x
            n += 1
            s1 += x
            s2 += x2
            s3 += x2 * x
            s4 += x2 * x2
            t0 += z
            t1 += x * z
            t2 += x2 * z
        s0 = float(n)
        det = s0 * (s2 * s4 - s3 * s3) - s1 * (s1 * s4 - s3 * s2) + s2 * (s1 * s3 - s2 * s2)
        if n < 5 or abs(det) < 1e-9:
            return
        c0 = (t0 * (s2 * s4 - s3 * s3) - s1 * (t1 * s4 - s3 * t2) + s2 * (t1 * s3 - s2 * t2)) / det
        c1 = (s0 * (t1 * s4 - t2 * s3) - t0 * (s1 * s4 - s3 * s2) + s2 * (s1 * t2 - t1 * s2)) / det
        c2 = (s0 * (s2 * t2 - s3 * t1) - s1 * (s1 * t2 - s3 * t0) + t0 * (s1 * s3 - s2 * s2)) / det
        self.value = y0 + c0
        if kind * c2 < 0.0:
            xv = -c1 / (2.0 * c2)
            if first - i0 <= xv <= last - i0:
                self.value = y0 + c0 - c1 * c1 / (4.0 * c2)
                dt = (bt[last % size] - bt[first % size]) / (last - first)
                self.instant += xv * dt


class PeakValleyDetector:
    """Per-cycle peak and valley of the feedback (and of the reference), with a hysteresis band against noise.

    ``update(t, y, r)`` once per sample (``r`` optional: NaN or omitted skips the reference; a non-finite ``y`` is
    counted in ``rejected`` and not used); it returns True on the sample that completes a cycle (a peak, then a
    valley), and then ``cycles``, ``peak``, ``valley``,
    ``t_peak``, ``t_valley``, ``ref_peak`` and ``ref_valley`` describe that cycle. ``turn`` is +1 on a sample that
    reports a peak, -1 on one that reports a valley, 0 otherwise. ``hysteresis`` must exceed the noise's
    peak-to-peak and stay below the signal's; ``fit`` (samples) refines each extreme by a parabola through
    2 fit + 1 samples (0: the raw extreme); the reference is clean and uses no fit.
    """

    __slots__ = (
        "_fb", "_ref", "_p", "_tp", "_have_peak", "_rp", "_rv", "rejected",
        "cycles", "peak", "valley", "t_peak", "t_valley", "ref_peak", "ref_valley", "turn",
    )  # fmt: skip

    def __init__(
        self, hysteresis: float, *, fit: int = 0, ref_hysteresis: float | None = None, lazy: bool = False
    ) -> None:
        owner = "peak/valley detector"
        band = _number(owner, "hysteresis", hysteresis, 0.0, MAX_VALUE, lo_open=True, hi_open=False)
        h = _count(owner, "fit", fit, 0, MAX_FIT)
        rband = band if ref_hysteresis is None else _number(
            owner, "ref_hysteresis", ref_hysteresis, 0.0, MAX_VALUE, lo_open=True, hi_open=False
        )
        self._fb = _Channel(band, h, lazy)
        self._ref = _Channel(rband, 0)
        self.reset()

    def reset(self) -> None:
        """Forget every sample and the count (a new segment)."""
        self._fb.reset()
        self._ref.reset()
        self._p = self._tp = math.nan
        self._have_peak = False
        self._rp = self._rv = math.nan
        self.cycles = 0
        self.rejected = 0
        self.peak = self.valley = self.t_peak = self.t_valley = math.nan
        self.ref_peak = self.ref_valley = math.nan
        self.turn = 0

    def feed(self, t: float, y: float) -> bool:
        """One feedback sample (no reference), for a loop's hot path: True when it reports a turning point (a peak
        or a valley; ``turn`` says which). Built ``lazy``, the extreme's parabola fit is left to :meth:`refine`,
        which the caller runs in the same cycle, off the timed part; the cycle it completes, if any, is
        complete once refined (``cycles`` counts it from then)."""
        if not -MAX_VALUE <= y <= MAX_VALUE:
            self.rejected += 1
            self.turn = 0
            return False
        turn = self._fb.push(t, y)
        self.turn = turn
        return turn != 0

    def refine(self) -> bool:
        """After :meth:`feed` reported a turning point: its extreme refined (lazy) and taken; True when it is the
        valley that completes a cycle (then ``peak``, ``valley``, ``t_peak``, ``t_valley``, ``cycles`` as after
        :meth:`update`)."""
        fb = self._fb
        fb.refine()
        turn = self.turn
        self.turn = 0
        if turn > 0:
            self._p, self._tp = fb.value, fb.instant
            self._have_peak = True
        elif turn < 0 and self._have_peak:
            self._have_peak = False
            self.peak, self.t_peak = self._p, self._tp
            self.valley, self.t_valley = fb.value, fb.instant
            self.cycles += 1
            return True
        return False

    def update(self, t: float, y: float, r: float = math.nan) -> bool:
        """One sample of the feedback ``y`` (and of the reference ``r``) at time ``t``; True when a cycle ends."""
        if not -MAX_VALUE <= y <= MAX_VALUE:  # NaN, +-inf: not a sample
            self.rejected += 1
            self.turn = 0
            return False
        if -MAX_VALUE <= r <= MAX_VALUE:
            rt = self._ref.push(t, r)
            if rt > 0:
                self._rp = self._ref.value
            elif rt < 0:
                self._rv = self._ref.value
        turn = self._fb.push(t, y)
        self.turn = turn
        if turn > 0:
            self._p, self._tp = self._fb.value, self._fb.instant
            self._have_peak = True
        elif turn < 0 and self._have_peak:
            self._have_peak = False
            self.peak, self.t_peak = self._p, self._tp
            self.valley, self.t_valley = self._fb.value, self._fb.instant
            self.ref_peak, self.ref_valley = self._rp, self._rv
            self.cycles += 1
            return True
        return False


class PeakValleyCompensator:
    """Adapts a cyclic command's mean and amplitude once per cycle until the feedback's peak and valley reach
    ``peak`` and ``valley``.

    Per cycle, with the measured amplitude a = (P - V)/2 and mean m = (P + V)/2 against the targets a*, m*::

        amplitude += clip(gain (a* - a) amplitude / a, +-max_step a*)   (normalised by the loop's gain a/amplitude)
        mean      += clip(mean_gain (m* - m), +-max_step a*)                (mean_gain: gain by default)
        amplitude in [a*/max_factor, max_factor a*], mean in [m* -+ mean_bound a*]
        then mean in [lower, upper] and amplitude <= min(upper - mean, mean - lower)   (the envelope wins)

    ``limited`` tells that a bound (other than the per-step one) held the last update. Disabled, the command is
    the target's (``mean``, ``amplitude`` = m*, a*) and nothing adapts; the learnt state is kept until
    :meth:`reset`. The first ``skip`` cycles after a reset are not adapted on (the first cycle from rest is a
    transient, not the loop's gain). A cycle with a non-finite measurement is ignored (``skipped`` counts them).
    """

    __slots__ = (
        "target_peak", "target_valley", "target_mean", "target_amplitude", "lower", "upper", "gain", "mean_gain",
        "max_step", "max_factor", "mean_bound", "skip", "cycles", "enabled", "_amp", "_mean", "updates", "skipped",
        "limited", "error_peak", "error_valley",
    )  # fmt: skip

    def __init__(
        self,
        peak: float,
        valley: float,
        *,
        lower: float,
        upper: float,
        gain: float = 0.5,
        mean_gain: float | None = None,
        max_step: float = 0.25,
        max_factor: float = 2.0,
        mean_bound: float = 0.5,
        skip: int = 1,
        enabled: bool = True,
    ) -> None:
        owner = "peak/valley compensator"
        big = MAX_VALUE
        p = _number(owner, "peak", peak, -big, big, lo_open=False, hi_open=False)
        v = _number(owner, "valley", valley, -big, big, lo_open=False, hi_open=False)
        lo = _number(owner, "lower", lower, -big, big, lo_open=False, hi_open=False)
        hi = _number(owner, "upper", upper, -big, big, lo_open=False, hi_open=False)
        if not p > v:
            raise CompensationError(
                f"{owner}: amplitude = (peak - valley)/2 = {(p - v) / 2:g} (peak = {p:g}, valley = {v:g}): "
                "expected > 0 (peak above valley)"
            )
        if not hi > lo:
            raise CompensationError(f"{owner}: lower = {lo:g}, upper = {hi:g}: expected lower < upper")
        if p > hi:
            raise CompensationError(f"{owner}: peak = {p:g}: expected <= upper = {hi:g} (the envelope)")
        if v < lo:
            raise CompensationError(f"{owner}: valley = {v:g}: expected >= lower = {lo:g} (the envelope)")
        self.gain = _number(owner, "gain", gain, 0.0, 1.0, lo_open=True, hi_open=False)
        self.mean_gain = self.gain if mean_gain is None else _number(
            owner, "mean_gain", mean_gain, 0.0, 1.0, lo_open=True, hi_open=False
        )
        self.max_step = _number(owner, "max_step", max_step, 0.0, 1.0, lo_open=True, hi_open=False)
        self.max_factor = _number(owner, "max_factor", max_factor, 1.0, MAX_FACTOR, lo_open=False, hi_open=False)
        self.mean_bound = _number(owner, "mean_bound", mean_bound, 0.0, MAX_FACTOR, lo_open=False, hi_open=False)
        self.skip = _count(owner, "skip", skip, 0, 1000)
        if not isinstance(enabled, bool):
            raise CompensationError(
                f"{owner}: enabled = {enabled!r} ({type(enabled).__name__}): expected true or false"
            )
        self.target_peak, self.target_valley = p, v
        self.target_mean = 0.5 * (p + v)
        self.target_amplitude = 0.5 * (p - v)
        self.lower, self.upper = lo, hi
        self.enabled = enabled
        self.reset()

    def reset(self) -> None:
        """Back to the targets' command (a new segment, or compensation restarted)."""
        self._amp = self.target_amplitude
        self._mean = self.target_mean
        self.updates = 0
        self.cycles = 0
        self.skipped = 0
        self.limited = False
        self.error_peak = self.error_valley = math.nan

    def set_enabled(self, on: bool) -> None:
        if not isinstance(on, bool):
            raise CompensationError(
                f"peak/valley compensator: enabled = {on!r} ({type(on).__name__}): expected true or false"
            )
        self.enabled = on

    @property
    def amplitude(self) -> float:
        """The command's amplitude to play now."""
        return self._amp if self.enabled else self.target_amplitude

    @property
    def mean(self) -> float:
        """The command's mean to play now."""
        return self._mean if self.enabled else self.target_mean

    def update(self, peak: float, valley: float) -> None:
        """One completed cycle's measured peak and valley."""
        if not (math.isfinite(peak) and math.isfinite(valley)):
            self.skipped += 1
            return
        self.error_peak = peak - self.target_peak
        self.error_valley = valley - self.target_valley
        self.cycles += 1
        if not self.enabled or self.cycles <= self.skip:
            return
        a_t = self.target_amplitude
        bound = self.max_step * a_t
        a = 0.5 * (peak - valley)
        amp = self._amp
        if a > 1e-3 * a_t:
            step = self.gain * (a_t - a) * amp / a
        else:
            step = bound  # no response to speak of: grow by the bound
        step = bound if step > bound else -bound if step < -bound else step
        amp += step
        top, bottom = self.max_factor * a_t, a_t / self.max_factor
        limited = False
        if amp > top:
            amp, limited = top, True
        elif amp < bottom:
            amp, limited = bottom, True
        dm = self.mean_gain * (self.target_mean - 0.5 * (peak + valley))
        dm = bound if dm > bound else -bound if dm < -bound else dm
        mean = self._mean + dm
        mb = self.mean_bound * a_t
        if mean > self.target_mean + mb:
            mean, limited = self.target_mean + mb, True
        elif mean < self.target_mean - mb:
            mean, limited = self.target_mean - mb, True
        lo, hi = self.lower, self.upper
        if mean > hi:
            mean, limited = hi, True
        elif mean < lo:
            mean, limited = lo, True
        room = min(hi - mean, mean - lo)
        if amp > room:
            amp, limited = room, True
        self._amp, self._mean = amp, mean
        self.limited = limited
        self.updates += 1


class CompensatedSine(Trajectory):
    """``mean + amplitude sin(2 pi f t)``, with a new mean and amplitude (:meth:`retarget`) blended in over
    ``blend`` periods by the 7th-order smoothstep from the values the reference has at that instant (a shorter
    blend is less delay in the compensation loop, a longer one a gentler change of the reference's derivatives)."""

    name = "compensated-sine"

    def __init__(self, amplitude: float, frequency: float, mean: float = 0.0, blend: float = 0.5) -> None:
        owner = "compensated sine"
        a = _number(owner, "amplitude", amplitude, 0.0, MAX_VALUE, lo_open=True, hi_open=False)
        self.frequency = _number(owner, "frequency", frequency, 0.0, 1e4, lo_open=True, hi_open=False)
        m = _number(owner, "mean", mean, -MAX_VALUE, MAX_VALUE, lo_open=False, hi_open=False)
        self._w = TWO_PI * self.frequency
        self._period = _number(owner, "blend", blend, 0.0, 10.0, lo_open=True, hi_open=False) / self.frequency
        self._a0 = self._a1 = a
        self._m0 = self._m1 = m
        self._t0 = -math.inf
        self.peak = abs(m) + a
        self.top_frequency = self.frequency

    def _blend(self, t: float) -> tuple[float, float, float, float]:
        x = (t - self._t0) / self._period
        return _smoothstep7(x)

    def restart(self, mean: float, amplitude: float) -> None:
        """Play ``mean`` and ``amplitude`` as they are, no blend (a segment beginning, still at rest in its fade)."""
        self._a0 = self._a1 = amplitude
        self._m0 = self._m1 = mean
        self._t0 = -math.inf
        self.peak = max(self.peak, abs(mean) + amplitude)

    def retarget(self, t: float, mean: float, amplitude: float) -> None:
        """From ``t`` on, blend to ``mean`` and ``amplitude`` (from where the blend is at t)."""
        w = self._blend(t)[0]
        self._a0 = self._a0 + w * (self._a1 - self._a0)
        self._m0 = self._m0 + w * (self._m1 - self._m0)
        self._a1, self._m1, self._t0 = amplitude, mean, t
        self.peak = max(self.peak, abs(mean) + amplitude)

    def eval(self, t: float) -> Ref:
        w = self._w
        s, c = math.sin(w * t), math.cos(w * t)
        b, b1, b2, b3 = self._blend(t)
        inv = 1.0 / self._period
        da, dm = self._a1 - self._a0, self._m1 - self._m0
        a = self._a0 + b * da
        a1, a2, a3 = b1 * inv * da, b2 * inv * inv * da, b3 * inv * inv * inv * da
        m1, m2, m3 = b1 * inv * dm, b2 * inv * inv * dm, b3 * inv * inv * inv * dm
        m = self._m0 + b * dm
        ws, wc = w * s, w * c
        w2s, w3c = w * ws, w * w * wc
        return (
            m + a * s,
            m1 + a1 * s + a * wc,
            m2 + a2 * s + 2.0 * a1 * wc - a * w2s,
            m3 + a3 * s + 3.0 * a2 * wc - 3.0 * a1 * w2s - a * w3c,
        )
