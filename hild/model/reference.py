"""The evaluator: a compiled program as the per-cycle reference the loop follows.

A :class:`ProgramReference` is a :class:`~hild.model.trajectories.Trajectory` made of timed pieces (rest, ramp,
brake, a cyclic or drive segment shaped by its fade, a plain trajectory followed); on the loop's hot path::

    yd, yd1, yd2, yd3 = ref.eval(t)  # O(1) amortised for increasing t
    ref = ref.hold_at(t)      # bumpless hold: program time slows to a stop (7th-order), the reference stays put
    ref = ref.resume(t)       # the mirror image: program time speeds up again to where it was frozen
    ref = ref.stop_to_home(t) # brake from the reference's state, then ramp home at stop_velocity; then done
    ref = ref.jump(t, k)      # brake along the path, ramp to where top-level segment k begins, play on from there
    i, piece, tau = ref.locate(s)  # the compiled piece played at program time s (a watched sine's CyclicSpec)
    p = ref.progress(t)       # Progress: segment i of N, its name, cycles done of N, seconds left
    ref.count_at(t)           # the test's counters (hild.model.counts): total, per segment, per block play
    rest = ref.resumed(piece, count, y)  # the rest of the test from its count, entered from y
    ref.done(t)               # the program (or the stop) has ended and the reference rests: READY again
    ref.next_mode_mark(s)     # program time of the next change of mode (position <-> force) after s, or inf
    new, root = ref.enter_mode(t, m)  # at a change of mode: the new mode's reference from its measured value m

Every piece starts where the previous one ended, at rest, with position and its first three derivatives
continuous; ``hold``/``resume`` warp program time with the 7th-order window, so the reference never leaves the
checked path (docs/control.md, "Test programs").

``eval`` keeps a cursor into the segment list (and into the list of holds): not for use from two threads.
Per call it allocates the returned tuple and, in cyclic and drive segments, the inner trajectory's tuple.
"""

from __future__ import annotations

import bisect
import dataclasses
import math
from array import array
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from hild.model.counts import Counts
from hild.model.segments import MAX_TOTAL_S, Compensation, Event
from hild.model.trajectories import (
    PREFILTER_PEAK_RATE,
    TWO_PI,
    Chirp,
    FilteredSteps,
    MultiSine,
    Offset,
    Ref,
    Sine,
    Square,
    Trajectory,
    _smoothstep7,
    square_velocity_peak,
)

if TYPE_CHECKING:
    from hild.model.peakvalley import CompensatedSine
    from hild.model.program import DriveSeries

#: Shortest brake of a hold or a stop [s].
MIN_BRAKE = 0.05
_S7_PEAK_RATE = 2.1875  # max of the 7th-order smoothstep's slope (at x = 1/2): 140 / 64
_S7_SECOND_PEAK = 7.5132  # max |w''| of the 7th-order smoothstep (sampled at 1e-5)
#: The periods over which a compensated sine blends in each new amplitude and mean.
COMPENSATION_BLEND = 0.5
_H0_PEAK_RATE = 1.875  # max |H0'| of the quintic Hermite basis (at x = 1/2): 30 / 16
_H2_PEAK_SLOPE = 0.067  # max |H2'| of the quintic Hermite basis (near x = 0.14)

# -- drive tables -----------------------------------------------------------------------------------------------


class DriveTable:
    """A drive series resampled to the loop rate: uniform linear resample, a zero-phase 4th-order Butterworth
    low-pass at ``cutoff`` (forward and back: 8th-order magnitude, no phase lag), then a quintic interpolating
    spline whose pieces (one per loop period) are stored as Taylor coefficients, so ``eval`` is one Horner
    evaluation with exact derivatives (continuous up to the fourth).

    The table starts and ends where the file does (at its first sample and the last one the loop rate reaches):
    the filter runs over eight periods of its corner of odd extension at each end, and what error is left there
    (nanometres) is taken out by the straight line through the two end errors."""

    def __init__(self, series: DriveSeries, rate: float, cutoff: float) -> None:
        from scipy.interpolate import make_interp_spline
        from scipy.signal import butter, sosfiltfilt

        n = math.floor(series.duration * rate + 1e-9)
        tu = np.arange(n + 1) / rate
        yu = np.interp(tu + series.t[0], series.t, series.position)
        sos = butter(4, cutoff, fs=rate, output="sos")
        # scipy's default pad is 15 samples, a small part of the filter's response (a 10 Hz corner at 1 kHz
        # rings for some 100 samples): the edges then came out 0.2-0.4 mm off. Eight periods of the corner
        # (odd extension, as the default) bring them within nanometres; the line below makes them exact.
        pad = min(n, math.ceil(8.0 * rate / cutoff))
        yf = sosfiltfilt(sos, yu, padlen=pad)
        yf += (yu[0] - yf[0]) + ((yu[-1] - yf[-1]) - (yu[0] - yf[0])) * (tu / tu[-1])
        spline = make_interp_spline(tu, yf, k=5)
        coeffs = np.empty((n, 6))
        for nu in range(6):
            coeffs[:, nu] = spline(tu[:-1], nu) / math.factorial(nu)
        self.rate = rate
        self.cutoff = cutoff
        self.n = n
        self.duration = n / rate
        self.coeffs = array("d")
        self.coeffs.frombytes(coeffs.tobytes())  # native float64 both: no list of Python floats
        self.source = series.source
        self.start = float(yf[0])
        self.end = self.eval(self.duration)[0]
        self.velocity_peak = float(np.max(np.abs(coeffs[:, 1])))
        self.low = float(np.min(coeffs[:, 0]))
        self.high = float(np.max(coeffs[:, 0]))

    def eval(self, tau: float) -> Ref:
        k = int(tau * self.rate)
        if k >= self.n:
            k = self.n - 1
        elif k < 0:
            k = 0
        x = tau - k / self.rate
        c = self.coeffs
        j = 6 * k
        c0, c1, c2, c3, c4, c5 = c[j], c[j + 1], c[j + 2], c[j + 3], c[j + 4], c[j + 5]
        return (
            ((((c5 * x + c4) * x + c3) * x + c2) * x + c1) * x + c0,
            (((5.0 * c5 * x + 4.0 * c4) * x + 3.0 * c3) * x + 2.0 * c2) * x + c1,
            ((20.0 * c5 * x + 12.0 * c4) * x + 6.0 * c3) * x + 2.0 * c2,
            (60.0 * c5 * x + 24.0 * c4) * x + 6.0 * c3,
        )


# -- compiled pieces -------------------------------------------------------------------------------------------

def _velocity_peak(ref: Trajectory) -> float:
    """A bound on |y_d'| of a plain trajectory (what a hold's brake on it is timed by); 0 for a kind not known
    here (its velocity at t = 0 then stands for it)."""
    if isinstance(ref, Offset):
        return _velocity_peak(ref.inner)
    if isinstance(ref, Sine):
        return abs(ref.amplitude) * TWO_PI * ref.frequency
    if isinstance(ref, MultiSine):
        return sum(abs(a) * TWO_PI * f for a, f in ref.components)
    if isinstance(ref, Chirp):
        return abs(ref.amplitude) * TWO_PI * max(ref.f0, ref.f1)
    if isinstance(ref, Square):
        return square_velocity_peak(ref.amplitude, ref.prefilter)
    if isinstance(ref, FilteredSteps):  # the largest steps, as many at once as are in the transient
        jumps = sorted((abs(b - a) for a, b in zip((0.0, *ref.levels), ref.levels, strict=False)), reverse=True)
        return PREFILTER_PEAK_RATE * ref.prefilter * sum(jumps[: ref.transient_steps()])
    return 0.0


#: The rest a run of segments entered by a change of mode is given when its entry ramp is all of it (a ramp to
#: where the run was compiled from), so that the run has a piece of its mode to change to [s].
ENTRY_S = 0.001


@dataclass(frozen=True)
class Entry:
    """How a run of segments entered by a change of mode begins (:meth:`ProgramReference.enter_mode`): its
    holds hold the value measured at the change, then a ramp at ``velocity`` and ``acceleration`` (the mode's
    units: m/s or N/s, and per second again) takes the reference from there to ``level``, where the run was
    compiled from (NaN: the run is holds only)."""

    level: float
    velocity: float
    acceleration: float
    mode: str


def _s7_integral(x: float) -> float:
    """Integral of the 7th-order smoothstep from 0 to x in [0, 1] (= 1/2 at 1)."""
    return x**5 * (7.0 - 14.0 * x + 10.0 * x * x - 2.5 * x**3)


@dataclass(frozen=True, eq=False)
class CyclicSpec:
    """A sine segment watched per measured cycle (compensated, or with events): what the daemon's rare path needs.

    ``band`` [m] and ``fit`` [samples] are the peak/valley detector's; ``lower``/``upper`` [m] the envelope the
    compensator keeps the command in (the one checked at load); ``sine`` the compensated reference the piece
    plays (None: not compensated); ``compensation`` and ``events`` the segment's tables."""

    amplitude: float
    frequency: float
    offset: float
    blend: float
    band: float
    fit: int
    lower: float
    upper: float
    compensation: Compensation | None = None
    events: tuple[Event, ...] = ()
    sine: CompensatedSine | None = None


class _Piece:
    """One timed part of a compiled program: ``eval(tau)`` for tau in [0, duration], local time."""

    cyclic: CyclicSpec | None = None  # a sine watched per cycle
    mode: str = "position"  # what it controls: "position" (its values in m) or "force" (in N)
    hold: bool = False  # a hold segment's rest (entered by a change of mode, it holds the measured value)
    checked: tuple[_Piece, ...] = ()  # checked at load in the piece's stead (its worst case), if any

    duration: float = 0.0
    segment: int = 0  # top-level segment index
    label: str = ""
    cycles: int = 0  # N of a cyclic segment given in cycles (0: not counted)
    played: int = 0  # of a resumed test's first piece: its segment's cycles played before the interruption
    period: float = 0.0
    velocity_bound: float = 0.0
    low: float = 0.0
    high: float = 0.0
    top_frequency: float = 0.0
    end: Ref = (0.0, 0.0, 0.0, 0.0)

    def eval(self, tau: float) -> Ref:
        raise NotImplementedError


class _Rest(_Piece):
    def __init__(self, position: float, duration: float) -> None:
        self.duration = duration
        self.state: Ref = (position, 0.0, 0.0, 0.0)
        self.end = self.state
        self.low = self.high = position

    def eval(self, tau: float) -> Ref:
        return self.state


class _Ramp(_Piece):
    """Rest to rest from y0 to y1: the velocity rises to V along the 7th-order smoothstep over ta, cruises for
    tc, falls over ta; peak acceleration 2.1875 V / ta = the bound given."""

    def __init__(self, y0: float, y1: float, velocity: float, acceleration: float) -> None:
        d = abs(y1 - y0)
        v = velocity
        ta = _S7_PEAK_RATE * v / acceleration
        if d < v * ta:  # too short to reach V: the largest V that the acceleration bound allows
            v = math.sqrt(d * acceleration / _S7_PEAK_RATE)
            ta = _S7_PEAK_RATE * v / acceleration
        self.y0, self.y1, self.v, self.ta = y0, y1, v, ta
        self.tc = d / v - ta if v > 0.0 else 0.0
        self.sign = 1.0 if y1 >= y0 else -1.0
        self.dist = d
        self.duration = 2.0 * ta + self.tc
        self.velocity_bound = v
        self.low, self.high = min(y0, y1), max(y0, y1)
        self.end = (y1, 0.0, 0.0, 0.0)

    def eval(self, tau: float) -> Ref:
        v, ta, sg = self.v, self.ta, self.sign
        if tau <= 0.0:
            return self.y0, 0.0, 0.0, 0.0
        if tau >= self.duration:
            return self.end
        if tau < ta:
            x = tau / ta
            s, s1, s2, _ = _smoothstep7(x)
            return self.y0 + sg * v * ta * _s7_integral(x), sg * v * s, sg * v * s1 / ta, sg * v * s2 / (ta * ta)
        if tau <= ta + self.tc:
            return self.y0 + sg * (0.5 * v * ta + v * (tau - ta)), sg * v, 0.0, 0.0
        x = (self.duration - tau) / ta
        s, s1, s2, _ = _smoothstep7(x)
        return self.y1 - sg * v * ta * _s7_integral(x), sg * v * s, -sg * v * s1 / ta, sg * v * s2 / (ta * ta)


class _Brake(_Piece):
    """From a moving state (y0, v0, a0, j0) to rest: the velocity a quintic Hermite that matches v, v', v'' at
    both ends, so position and its first three derivatives are continuous."""

    def __init__(self, state: Ref, acceleration: float) -> None:
        y0, v0, a0, j0 = state
        # |y''| <= |a0| + 1.875 |v0| / T + 0.067 |j0| T (the Hermite basis' peaks): give the velocity term half
        # the room the acceleration bound leaves; a jerk term that would then take more than the other half
        # gets the T that minimises the sum instead
        room = max(acceleration - abs(a0), 0.25 * acceleration)
        t = max(MIN_BRAKE, _H0_PEAK_RATE * abs(v0) / (0.5 * room))
        if _H2_PEAK_SLOPE * abs(j0) * t > 0.5 * room and v0 != 0.0:
            t = max(MIN_BRAKE, math.sqrt(_H0_PEAK_RATE * abs(v0) / (_H2_PEAK_SLOPE * abs(j0))))
        self.y0, self.v0, self.a0t, self.j0t2, self.t = y0, v0, a0 * t, j0 * t * t, t
        self.duration = t
        yf = y0 + t * (0.5 * v0 + 0.1 * a0 * t + j0 * t * t / 120.0)
        self.end = (yf, 0.0, 0.0, 0.0)
        self.velocity_bound = abs(v0) + abs(a0) * t + abs(j0) * t * t
        self.low, self.high = min(y0, yf), max(y0, yf)

    def eval(self, tau: float) -> Ref:
        if tau >= self.t:
            return self.end
        t = self.t
        x = tau / t
        x2 = x * x
        x3 = x2 * x
        x4 = x3 * x
        x5 = x4 * x
        x6 = x5 * x
        v0, a, j = self.v0, self.a0t, self.j0t2
        g = v0 * (x - 2.5 * x4 + 3.0 * x5 - x6) + a * (0.5 * x2 - 1.5 * x4 + 1.6 * x5 - 0.5 * x6)
        g += j * (x3 / 3.0 - 0.75 * x4 + 0.6 * x5 - x6 / 6.0) * 0.5
        h = v0 * (1.0 - 10.0 * x3 + 15.0 * x4 - 6.0 * x5) + a * (x - 6.0 * x3 + 8.0 * x4 - 3.0 * x5)
        h += j * (x2 - 3.0 * x3 + 3.0 * x4 - x5) * 0.5
        h1 = v0 * (-30.0 * x2 + 60.0 * x3 - 30.0 * x4) + a * (1.0 - 18.0 * x2 + 32.0 * x3 - 15.0 * x4)
        h1 += j * (2.0 * x - 9.0 * x2 + 12.0 * x3 - 5.0 * x4) * 0.5
        h2 = v0 * (-60.0 * x + 180.0 * x2 - 120.0 * x3) + a * (-36.0 * x + 96.0 * x2 - 60.0 * x3)
        h2 += j * (2.0 - 18.0 * x + 36.0 * x2 - 20.0 * x3) * 0.5
        return self.y0 + t * g, h, h1 / t, h2 / (t * t)


class _Follow(_Piece):
    """Another reference from ``t0`` for ``duration`` seconds (a program braking along its own path)."""

    def __init__(self, ref: Trajectory, t0: float, duration: float) -> None:
        self.ref, self.t0, self.duration = ref, t0, duration
        end = ref.eval(t0 + duration)
        self.end = (end[0], 0.0, 0.0, 0.0)
        start = ref.eval(t0)
        self.velocity_bound = abs(start[1])
        self.low, self.high = min(start[0], end[0]), max(start[0], end[0])

    def eval(self, tau: float) -> Ref:
        if tau >= self.duration:
            return self.end
        return self.ref.eval(self.t0 + tau)


class _Tail(_Follow):
    """The rest of a program from program time ``t0`` on (the pieces after a jump): its progress, brake and
    segment marks are the program's own."""


class _Shaped(_Piece):
    """A cyclic or drive segment: ``y = b + w (r - b)`` with r the inner reference (plus ``add``), b the start
    position while the 7th-order window w fades in over ``blend`` and the end position while it fades out, so
    the segment starts and ends at rest with continuous derivatives up to the third."""

    def __init__(
        self, inner: Callable[[float], Ref], add: float, b_in: float, b_out: float, blend: float, duration: float
    ) -> None:
        self.inner, self.add, self.b_in, self.b_out, self.blend = inner, add, b_in, b_out, blend
        self.duration = duration
        self.end = (b_out, 0.0, 0.0, 0.0)

    def eval(self, tau: float) -> Ref:
        r, r1, r2, r3 = self.inner(tau)
        r += self.add
        bl = self.blend
        if bl <= tau <= self.duration - bl:
            return r, r1, r2, r3
        if tau <= 0.0:
            return self.b_in, 0.0, 0.0, 0.0
        if tau >= self.duration:
            return self.end
        inv = 1.0 / bl
        if tau < bl:
            b = self.b_in
            w, w1, w2, w3 = _smoothstep7(tau * inv)
        else:
            b = self.b_out
            w, w1, w2, w3 = _smoothstep7((self.duration - tau) * inv)
            w1, w3 = -w1, -w3
        w1 *= inv
        w2 *= inv * inv
        w3 *= inv * inv * inv
        d = r - b
        return (
            b + w * d,
            w1 * d + w * r1,
            w2 * d + 2.0 * w1 * r1 + w * r2,
            w3 * d + 3.0 * w2 * r1 + 3.0 * w1 * r2 + w * r3,
        )


# -- progress ----------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Progress:
    """Where a program is: segment ``index + 1`` of ``count`` (``index == count`` while stopping)."""

    index: int
    count: int
    name: str
    cycles_done: int
    cycles: int  # N of a segment given in cycles, else 0
    seconds_left: float  # of the program (or of the stop), at full speed
    held: bool = False
    done: bool = False
    mode: str = "position"  # what the segment played controls

    def as_dict(self) -> dict[str, object]:
        rest = {k: v for k, v in dataclasses.asdict(self).items() if k not in ("index", "count")}
        return {"segment": self.index + 1, "segments": self.count, **rest}


@dataclass(frozen=True)
class _Warp:
    """Program time from ``t0``: a brake (its rate 1 -> 0 over ``length``) or a resume (0 -> 1)."""

    t0: float
    s0: float
    resume: bool
    length: float

    def map(self, t: float) -> tuple[float, float, float, float]:
        """Program time s and its first three derivatives with respect to t, for t >= t0."""
        dt = t - self.t0
        ln = self.length
        if dt >= ln:
            if self.resume:
                return self.s0 + 0.5 * ln + (dt - ln), 1.0, 0.0, 0.0
            return self.s0 + 0.5 * ln, 0.0, 0.0, 0.0
        x = dt / ln
        w, w1, w2, _ = _smoothstep7(x)
        if self.resume:
            return self.s0 + ln * _s7_integral(x), w, w1 / ln, w2 / (ln * ln)
        return self.s0 + ln * (x - _s7_integral(x)), 1.0 - w, -w1 / ln, -w2 / (ln * ln)

    @property
    def end(self) -> float:
        return self.t0 + self.length


class ProgramReference(Trajectory):
    """A compiled program as a :class:`~hild.model.trajectories.Trajectory`; see the module docstring."""

    name = "program"

    def __init__(
        self,
        pieces: Sequence[_Piece],
        starts: Sequence[float],
        *,
        program: str,
        count: int,
        home: float,
        stop_velocity: float,
        acceleration: float,
        warps: tuple[_Warp, ...] = (),
        stopping: bool = False,
        counts: Counts | None = None,
        entries: dict[int, Entry] | None = None,
        force_rate: float = 1000.0,
        force_acceleration: float = 5000.0,
    ) -> None:
        if not pieces or len(pieces) != len(starts):
            raise ValueError("a program reference needs one start time per piece, and at least one piece")
        self.pieces = tuple(pieces)
        self.starts = tuple(starts)
        self.program = program
        self.count = count
        self.home = home
        self.stop_velocity = stop_velocity
        self.acceleration = acceleration
        self.warps = warps
        self.stopping = stopping
        #: per piece index that a change of mode enters, how (program.py's compiler makes them)
        self.entries: dict[int, Entry] = dict(entries or {})
        self.force_rate = force_rate
        self.force_acceleration = force_acceleration
        self._mode_marks: tuple[float, ...] | None = None
        #: the position [m] a program file was compiled (and checked) from: where a program that begins in force
        #: control starts too (its first piece is a force); NaN when not known (a jump's, a stop's reference)
        self.start_position = math.nan
        self.end_s = self.starts[-1] + self.pieces[-1].duration
        self.final: Ref = self.pieces[-1].end
        self.peak = max(max(abs(p.low), abs(p.high)) for p in self.pieces)
        self.top_frequency = max(p.top_frequency for p in self.pieces)
        self._i = 0
        self._w = -1
        #: the cycle counters per piece; the loop reads ``n_*`` with the cursor ``_i`` and the last program time
        #: ``_s`` that :meth:`eval` left (hild.daemon.motion)
        self.counts = counts if counts is not None else Counts.of(self.pieces)
        c = self.counts
        self.n_cycles, self.n_rate, self.n_before, self.n_seg = c.cycles, c.rate, c.before, c.seg
        self._s = 0.0
        self._marks: tuple[float, ...] | None = None
        # a plain trajectory followed from t = 0 (a scenario's, the config's reference) is evaluated directly,
        # one call (0.0 + t: what the piece's own time is, -0.0 included)
        only = self.pieces[0]
        one = len(self.pieces) == 1 and isinstance(only, _Follow) and only.t0 == 0.0 and self.starts[0] == 0.0
        self._plain = only.ref if one and not warps else None

    # -- the loop's call ---------------------------------------------------------------------------------------
    def eval(self, t: float) -> Ref:
        if not self.warps:
            if self._plain is not None and 0.0 <= t < self.end_s:
                return self._plain.eval(0.0 + t)
            return self._at(t)
        s, s1, s2, s3 = self._time(t)
        r, r1, r2, r3 = self._at(s)
        return r, r1 * s1, r2 * s1 * s1 + r1 * s2, r3 * s1 * s1 * s1 + 3.0 * r2 * s1 * s2 + r1 * s3

    def _at(self, s: float) -> Ref:
        self._s = s
        if s >= self.end_s:
            return self.final
        starts = self.starts
        i = self._i
        if s < starts[i]:
            if s <= starts[0]:
                return self.pieces[0].eval(0.0)
            i = bisect.bisect_right(starts, s) - 1
        else:
            last = len(starts) - 1
            while i < last and s >= starts[i + 1]:
                i += 1
        self._i = i
        return self.pieces[i].eval(s - starts[i])

    def _time(self, t: float) -> tuple[float, float, float, float]:
        warps = self.warps
        w = self._w
        if w < 0 or t < warps[w].t0:
            w = bisect.bisect_right([x.t0 for x in warps], t) - 1
        else:
            while w + 1 < len(warps) and t >= warps[w + 1].t0:
                w += 1
        self._w = w
        if w < 0:
            return t, 1.0, 0.0, 0.0
        return warps[w].map(t)

    def program_time(self, t: float) -> float:
        """Where in the program (at full speed) time ``t`` is."""
        return self._time(t)[0] if self.warps else t

    # -- commands (pure: each returns a new reference) ---------------------------------------------------------
    def _brake_length(self, s: float) -> float:
        i = self._piece_at(s)
        piece = self.pieces[i]
        if isinstance(piece, _Tail):
            return piece.ref._brake_length(piece.t0 + s - self.starts[i])  # type: ignore[attr-defined]
        acc = self.force_acceleration if piece.mode == "force" else self.acceleration
        return max(MIN_BRAKE, _S7_PEAK_RATE * piece.velocity_bound / acc)

    def locate(self, s: float) -> tuple[int, _Piece, float]:
        """At program time ``s``: the piece played, as ``(index, piece, local time)``, the index that of the
        program as compiled (after a jump, of the program jumped in; the brake and the ramp of the jump itself
        are -1 and -2)."""
        i = self._piece_at(s)
        piece = self.pieces[i]
        tau = s - self.starts[i]
        if isinstance(piece, _Tail):
            return piece.ref.locate(piece.t0 + min(tau, piece.duration))  # type: ignore[attr-defined]
        return (i if not self.stopping and not self._jumped else -1 - i), piece, tau

    @property
    def _jumped(self) -> bool:
        return isinstance(self.pieces[-1], _Tail)

    def marks(self) -> tuple[float, ...]:
        """Program times at which the loop looks again: where a top-level segment begins, and where a piece
        watched per cycle begins or ends (computed once per compiled program)."""
        if self._marks is None:
            out: set[float] = set(self.mode_marks())
            prev = -1
            watched = False
            for p, t0 in zip(self.pieces, self.starts, strict=True):
                if p.segment != prev or p.cyclic is not None or watched:
                    out.add(t0)
                prev, watched = p.segment, p.cyclic is not None
            out.add(self.end_s)
            self._marks = tuple(sorted(m for m in out if m > 0.0))
        return self._marks

    def next_mark(self, s: float) -> float:
        """The first mark after program time ``s`` (:meth:`marks`), or the end."""
        last = self.pieces[-1]
        if isinstance(last, _Tail):
            t_tail = self.starts[-1]
            if s + 1e-9 < t_tail:
                return t_tail
            base = last.ref  # type: ignore[attr-defined]
            return t_tail + base.next_mark(last.t0 + s - t_tail) - last.t0
        marks = self.marks()
        k = bisect.bisect_right(marks, s + 1e-9)
        return marks[k] if k < len(marks) else self.end_s

    def mode_marks(self) -> tuple[float, ...]:
        """Program times at which a piece of another mode than the one before begins (the first piece counts when
        it is a force piece: a program is entered in position control); computed once."""
        if self._mode_marks is None:
            out, prev = [], "position"
            for p, t0 in zip(self.pieces, self.starts, strict=True):
                mode = p.ref.mode_at(p.t0) if isinstance(p, _Tail) else p.mode  # type: ignore[attr-defined]
                if mode != prev:
                    out.append(t0)
                prev = mode
            self._mode_marks = tuple(out)
        return self._mode_marks

    def next_mode_mark(self, s: float) -> float:
        """The first change of mode at or after program time ``s`` (the piece that begins there is of another
        mode than the one before it), or inf."""
        last = self.pieces[-1]
        if isinstance(last, _Tail):
            t_tail = self.starts[-1]
            own = self.mode_marks()
            k = bisect.bisect_left(own, s - 1e-12)
            if k < len(own) and own[k] <= t_tail:
                return own[k]
            base = last.ref  # type: ignore[attr-defined]
            at = base.next_mode_mark(last.t0 + max(0.0, s - t_tail))
            return t_tail + at - last.t0 if math.isfinite(at) else math.inf
        marks = self.mode_marks()
        k = bisect.bisect_left(marks, s - 1e-12)
        return marks[k] if k < len(marks) else math.inf

    def mode_at(self, s: float) -> str:
        """What the piece played at program time ``s`` controls."""
        return self.locate(s)[1].mode

    def _root(self) -> ProgramReference:
        """The program as compiled that this reference plays (after a jump or a change of mode, the one its last
        piece follows), without holds: program time is its own time."""
        root = self.pieces[-1].ref if isinstance(self.pieces[-1], _Tail) else self  # type: ignore[attr-defined]
        return root._with(warps=()) if root.warps else root

    def enter_mode(self, t: float, value: float) -> tuple[ProgramReference, ProgramReference]:
        """At a change of mode, from ``t``: the new mode's reference from ``value``, the measured force [N] or
        position [m] there (bumpless: the new loop starts from it). The run's holds hold ``value``; then a ramp
        takes it, at the run's entry rates, to where the run was compiled from (:class:`Entry`); then the
        program as compiled from there on. Returns ``(reference, the compiled program it follows)``; the
        compiled program's counters count on (its cursor is the tail's)."""
        if not math.isfinite(value):
            raise ValueError(f"a change of mode from a measured value that is not finite: {value!r}")
        s = self.program_time(t)
        i, piece, tau = self.locate(s)
        root = self._root()
        if i < 0:  # in a jump's own brake or ramp: on from where that piece's segment begins
            i = root._piece_at(root.segment_start(piece.segment))
            tau = 0.0
        mode, n = root.pieces[i].mode, len(root.pieces)
        entry = root.entries.get(i)
        pieces: list[_Piece] = []
        j = i
        if entry is None:  # not compiled as an entry (a jump across modes): the way in at the mode's own rates
            v, a = (root.force_rate, root.force_acceleration) if mode == "force" else (
                root.stop_velocity, root.acceleration)
            entry = Entry(root.pieces[i].eval(0.0)[0], v, a, mode)
        else:
            while j < n and root.pieces[j].hold and root.pieces[j].mode == mode:
                q = root.pieces[j]
                rest = _Rest(value, max(0.0, q.duration - (tau if j == i else 0.0)))
                rest.segment, rest.label, rest.mode, rest.hold = q.segment, q.label, mode, True
                pieces.append(rest)
                j += 1
        level = entry.level
        tol = 1e-9 if mode == "force" else 1e-12
        if math.isfinite(level) and abs(level - value) > tol:
            ramp = _Ramp(value, level, entry.velocity, entry.acceleration)
            q = root.pieces[min(j, n - 1)]
            ramp.segment, ramp.label, ramp.mode = q.segment, f"{q.label} (entry from the measured {mode})", mode
            pieces.append(ramp)
        if j < n:
            tail = _Tail(root, root.starts[j], root.end_s - root.starts[j])
            tail.segment, tail.label, tail.mode = root.pieces[j].segment, root.pieces[j].label, root.pieces[j].mode
            pieces.append(tail)
        elif not pieces:
            end = _Rest(value, 0.0)
            end.segment, end.label, end.mode = root.pieces[-1].segment, root.pieces[-1].label, mode
            pieces.append(end)
        starts, at = [], t
        for p in pieces:
            starts.append(at)
            at += p.duration
        keys = ("program", "count", "home", "stop_velocity", "acceleration", "force_rate", "force_acceleration")
        return ProgramReference(pieces, starts, **{k: getattr(root, k) for k in keys}), root

    def segment_start(self, segment: int) -> float:
        """Program time at which top-level segment ``segment`` (0: the first) begins, as compiled."""
        for p, t0 in zip(self.pieces, self.starts, strict=True):
            if p.segment >= segment:
                return t0
        return self.end_s

    def jump(self, t: float, segment: int) -> ProgramReference:
        """Go on with top-level segment ``segment`` (0: the first) from ``t``: brake along the path as a hold
        does, ramp at ``stop_velocity`` to where that segment begins, then the program from there as compiled.
        A jump from a program that jumped before plays the compiled program's rest (one level, however many
        jumps)."""
        root = self.pieces[-1].ref if self._jumped else self  # type: ignore[attr-defined]
        held = self.hold_at(t)
        t_rest = max(t, held.warps[-1].end)
        brake = _Follow(held, t, t_rest - t)
        brake.segment, brake.label = self.progress(t).index, "jump: brake"
        pieces: list[_Piece] = [brake]
        s_k = root.segment_start(segment)
        y = brake.end[0]
        y_k = root._at(s_k)[0]
        mode, mode_k = self.mode_at(self.program_time(t)), root.mode_at(s_k)
        brake.mode = mode
        if abs(y_k - y) > 1e-12 and mode == mode_k:  # into another mode: that change of mode's own way in
            v, a = (self.force_rate, self.force_acceleration) if mode == "force" else (
                self.stop_velocity, self.acceleration)
            ramp = _Ramp(y, y_k, v, a)
            ramp.segment, ramp.label, ramp.mode = segment, "jump: to the segment's start", mode
            pieces.append(ramp)
        tail = _Tail(root, s_k, root.end_s - s_k)
        tail.segment, tail.label = segment, "jump"
        pieces.append(tail)
        starts = []
        at = t
        for p in pieces:
            starts.append(at)
            at += p.duration
        return ProgramReference(
            pieces, starts, program=self.program, count=self.count, home=self.home,
            stop_velocity=self.stop_velocity, acceleration=self.acceleration, force_rate=self.force_rate,
            force_acceleration=self.force_acceleration,
        )

    def _piece_at(self, s: float) -> int:
        return max(0, min(len(self.starts) - 1, bisect.bisect_right(self.starts, s) - 1))

    def held(self, t: float) -> bool:
        """A hold is in force at ``t`` (braking or frozen)."""
        return bool(self.warps) and not self.warps[-1].resume and t >= self.warps[-1].t0

    def hold_at(self, t: float) -> ProgramReference:
        """Freeze the reference where it is, bumplessly: program time slows from full speed to a stop along the
        7th-order window (velocity to zero, continuous acceleration and jerk), the reference staying on the
        checked path. While a resume blend is still under way the brake begins when it ends; held: unchanged."""
        if self.warps and not self.warps[-1].resume:
            return self
        t0 = max(t, self.warps[-1].end) if self.warps else t
        s0 = self._time(t0)[0] if self.warps else t0
        warp = _Warp(t0, s0, False, self._brake_length(s0))
        return self._with(warps=(*self.warps, warp))

    def resume(self, t: float) -> ProgramReference:
        """Undo a hold bumplessly (the mirror of its brake), from ``t`` or when the brake has ended; unchanged if
        not held."""
        if not self.warps or self.warps[-1].resume:
            return self
        brake = self.warps[-1]
        warp = _Warp(max(t, brake.end), brake.s0 + 0.5 * brake.length, True, brake.length)
        return self._with(warps=(*self.warps, warp))

    def stop_to_home(self, t_now: float, state: Ref | None = None) -> ProgramReference:
        """The rest of a stop from ``t_now``: brake to rest, then ramp to ``home`` at ``stop_velocity``, then rest.

        Without ``state`` the brake is this program's own hold (on the checked path: program time slows to a
        stop); with ``state`` (the position and its first three derivatives of a reference from elsewhere) it is a
        quintic Hermite of the velocity from there (:func:`stop_reference`)."""
        kw = {k: getattr(self, k) for k in ("home", "stop_velocity", "acceleration", "program", "count")}
        if state is None:
            held = self.hold_at(t_now)
            t_rest = max(t_now, held.warps[-1].end)
            return _stop_pieces(t_now, _Follow(held, t_now, t_rest - t_now), **kw)
        return stop_reference(t_now, state, **kw)

    def _with(self, **changes: Any) -> ProgramReference:
        keys = ("program", "count", "home", "stop_velocity", "acceleration", "warps", "stopping", "counts", "entries",
                "force_rate", "force_acceleration")  # fmt: skip
        out = ProgramReference(self.pieces, self.starts, **{k: getattr(self, k) for k in keys} | changes)
        out._marks = self._marks  # the same pieces: the same marks (computed once, not at each hold)
        out._mode_marks = self._mode_marks
        return out

    # -- what it is, and where it is ---------------------------------------------------------------------------
    @property
    def duration(self) -> float:
        """Program time at which it ends (at full speed) [s]."""
        return self.end_s

    def done(self, t: float) -> bool:
        """The program (or stop) has ended and the reference rests."""
        return bool(not self.held(t) and self.program_time(t) >= self.end_s)

    def progress(self, t: float) -> Progress:
        """Segment i of N, its name, cycles done of N, seconds left (at full speed)."""
        s = self.program_time(t)
        i = self._piece_at(s)
        piece = self.pieces[i]
        tau = min(max(s - self.starts[i], 0.0), piece.duration)
        if isinstance(piece, _Tail) and not self.stopping:  # after a jump: where the program is, as compiled
            p = piece.ref.progress(piece.t0 + tau)  # type: ignore[attr-defined]
            return dataclasses.replace(p, held=self.held(t), done=self.done(t))
        done_cycles = min(piece.cycles, math.floor(tau / piece.period + 1e-9)) if piece.cycles else 0
        if s >= self.end_s:
            done_cycles = piece.cycles
        return Progress(
            self.count if self.stopping else piece.segment,
            self.count,
            piece.label,
            done_cycles,
            piece.cycles,
            float(max(0.0, self.end_s - s)),
            self.held(t),
            self.done(t),
            "position" if self.stopping else piece.mode,
        )

    def count_at(self, t: float) -> dict[str, object]:
        """The test's counters at ``t`` (rare path): total, programmed, per segment and per block play."""
        s = self.program_time(t)
        i = self._piece_at(s)
        return self.counts.summary(i, self.counts.at(i, s, self.starts[i]))

    def resumed(self, piece: int, count: int, y: float) -> ProgramReference:
        """The rest of this (whole, compiled) program for a test interrupted at its ``count`` in ``piece``,
        entered from rest at ``y`` [m]: a ramp at ``stop_velocity`` to where that piece begins, then the piece
        (a counted cyclic one with the cycles left, faded in again as at its start) and every piece after it.
        A force piece has no position ramp: the rest begins with a change to force control at ``y`` (its values
        are newtons), entered from the measured force at the program's force rate, as any change of mode is.
        The counters keep the whole program's numbering. ``ValueError`` if the point is not in this program."""
        c = self.counts
        if not (0 <= piece < len(self.pieces)) or c.origin != tuple(range(len(self.pieces))):
            raise ValueError(f"piece {piece}: not a piece of this program (it has {len(self.pieces)})")
        done = count - c.before[piece]
        if not 0 <= done <= c.cycles[piece]:
            raise ValueError(f"count {count}: not within piece {piece} (cycles {c.before[piece]} to "
                             f"{c.before[piece] + c.cycles[piece]})")
        if not math.isfinite(y):
            raise ValueError(f"resume from y = {y!r} m: not finite")
        first = self.pieces[piece]
        if c.cycles[piece] and done == c.cycles[piece]:  # that piece's cycles are all done: on from the next one
            if piece + 1 < len(self.pieces):
                piece, done = piece + 1, 0
                first = self.pieces[piece]
            else:  # it was the last: only the way to where it ends is left
                end = _Rest(first.end[0], 0.0)
                end.segment, end.label, end.mode = first.segment, first.label, first.mode
                first = end
        if done and isinstance(first, _Shaped):
            first = _fewer_cycles(first, c.cycles[piece] - done, done)
        rest = [first, *self.pieces[piece + 1 :]]
        y0 = first.eval(0.0)[0]
        prefix: list[_Piece] = []
        if first.mode == "position" and abs(y0 - y) > 1e-12:
            ramp = _Ramp(y, y0, self.stop_velocity, self.acceleration)
            ramp.segment, ramp.label = first.segment, f"{first.label} (resume approach)"
            prefix.append(ramp)
        pieces = prefix + rest
        starts, t = [], 0.0
        for p in pieces:
            starts.append(t)
            t += p.duration
        keys = ("program", "count", "home", "stop_velocity", "acceleration", "force_rate", "force_acceleration")
        shift = len(prefix) - piece
        entries = {k + shift: e for k, e in self.entries.items() if k > piece}
        out = ProgramReference(
            pieces, starts, **{k: getattr(self, k) for k in keys}, counts=c.rest(piece, done, len(prefix)),
            entries=entries,
        )
        out.start_position = y  # entered from here (in force control too): where a start checks the actuator is
        return out

    def segment_spans(self) -> list[tuple[int, str, float, float]]:
        """Top-level segments as (index, label, start s, end s) of program time; a repeat block is one span."""
        spans: list[tuple[int, str, float, float]] = []
        for p, t0 in zip(self.pieces, self.starts, strict=True):
            if spans and spans[-1][0] == p.segment:
                spans[-1] = (p.segment, spans[-1][1], spans[-1][2], t0 + p.duration)
            else:
                head = p.label.split(" #")[0].split(".segments[")[0].removesuffix(" approach")
                spans.append((p.segment, head, t0, t0 + p.duration))
        return spans

    def boundaries(self) -> list[float]:
        """Program times where one piece ends and the next begins."""
        return list(self.starts[1:])

    def boundary_steps(self) -> list[tuple[float, str, str, Ref]]:
        """At each boundary: (time, label before, label after, |step| of y, y', y'' and y'''), the step being the
        next piece's start less the previous piece's end (zero by construction; measured)."""
        out = []
        for a, b, t in zip(self.pieces, self.pieces[1:], self.starts[1:], strict=False):
            left, right = a.eval(a.duration), b.eval(0.0)
            step = (abs(right[0] - left[0]), abs(right[1] - left[1]), abs(right[2] - left[2]), abs(right[3] - left[3]))
            out.append((t, a.label, b.label, step))
        return out


def _fewer_cycles(p: _Shaped, cycles: int, played: int) -> _Shaped:
    """A cyclic piece with ``cycles`` of its periods left after ``played``: the same inner reference from its
    phase 0 (a cycle's start), faded in and out as the piece was (over at most a quarter of what is left), in its
    mode, watched per cycle as it was."""
    duration = cycles * p.period
    blend = min(p.blend, 0.25 * duration)
    q = _Shaped(p.inner, p.add, p.b_in, p.b_out, blend, duration)
    for k in ("segment", "label", "period", "low", "high", "top_frequency", "mode", "hold"):
        setattr(q, k, getattr(p, k))
    q.cycles, q.played = cycles, played
    if p.cyclic is not None:  # still watched per cycle (compensated, its events), over its own fade-in
        q.cyclic = dataclasses.replace(p.cyclic, blend=blend)
    amp = 0.5 * (p.high - p.low)  # a shorter fade is steeper: its share of the velocity bound grows as 1 / blend
    q.velocity_bound = p.velocity_bound + _S7_PEAK_RATE * amp * (1.0 / blend - 1.0 / p.blend)
    return q


def stop_reference(
    t_now: float,
    state: Ref,
    *,
    home: float,
    stop_velocity: float,
    acceleration: float,
    program: str = "stop",
    count: int = 0,
) -> ProgramReference:
    """From any reference state at ``t_now``: brake to rest (quintic Hermite of the velocity, continuous up to the
    jerk), then ramp to ``home`` at ``stop_velocity`` with ``acceleration``, then rest at home."""
    if not all(math.isfinite(x) for x in state):
        raise ValueError(f"stop from a reference state that is not finite: {state!r}")
    return _stop_pieces(t_now, _Brake(state, acceleration), home, stop_velocity, acceleration, program, count)


def follow(
    ref: Trajectory,
    *,
    name: str,
    home: float,
    stop_velocity: float,
    acceleration: float,
    duration: float = MAX_TOTAL_S,
) -> ProgramReference:
    """A plain reference (a config's ``[reference]`` trajectory) run as a one-segment program, so that ``hold``,
    ``resume`` and ``stop`` act on it as on any program: along its own path, bumplessly."""
    if isinstance(ref, ProgramReference) and not ref.warps and len(ref.pieces) == 1:
        only = ref.pieces[0]
        if isinstance(only, _Follow) and only.t0 == 0.0 and ref.starts == (0.0,):
            ref = only.ref  # a scenario's trajectory (a program of it): followed itself, not through a second layer
    piece = _Follow(ref, 0.0, duration)
    piece.label = getattr(ref, "name", name)
    piece.top_frequency = ref.top_frequency
    piece.velocity_bound = max(piece.velocity_bound, _velocity_peak(ref))  # a hold brakes from its fastest
    piece.low, piece.high = min(piece.low, -ref.peak), max(piece.high, ref.peak)
    return ProgramReference(
        [piece], [0.0], program=name, count=1, home=home, stop_velocity=stop_velocity, acceleration=acceleration
    )


def _stop_pieces(
    t_now: float, brake: _Piece, home: float, stop_velocity: float, acceleration: float, program: str, count: int
) -> ProgramReference:
    pieces: list[_Piece] = [brake]
    y = brake.end[0]
    if abs(home - y) > 1e-12:
        pieces.append(_Ramp(y, home, stop_velocity, acceleration))
    pieces.append(_Rest(home, 0.0))
    starts = []
    t = t_now
    for p in pieces:
        p.segment, p.label = count, "stop to home"
        starts.append(t)
        t += p.duration
    return ProgramReference(
        pieces,
        starts,
        program=program,
        count=count,
        home=home,
        stop_velocity=stop_velocity,
        acceleration=acceleration,
        stopping=True,
    )

