"""Sine segments watched per cycle: peak/valley compensation and a program's events, on the loop's rare path.

A sine segment with ``compensate`` or ``events`` (:class:`hild.model.segments.SineSegment`) is compiled with a
:class:`~hild.model.reference.CyclicSpec`. While such a segment plays, the loop's hot path feeds the measured
position to a :class:`~hild.model.peakvalley.PeakValleyDetector` (:meth:`PeakValleyDetector.feed`: a few float
operations on preallocated buffers, no container built) from :meth:`hild.daemon.motion.Motion.follow`, which wakes
the rare path (``Motion.due``) on the sample that reports a turning point. There, in the same cycle, after the
command is on the bus, :meth:`CyclicWatch.service`:

* refines the turning point (the parabola fit through the samples around it, left off the timed part);
* on a completed cycle (a peak, then a valley) after the segment's fade-in: updates the compensator (amplitude
  and mean, bounded by the segment's table and by the envelope the program was checked against at load) and
  blends the compensated sine to its new amplitude and mean over half a period;
* takes the load cell's extremes over the cycle when a ``stiffness_drop`` event watches it (kept on the hot path
  by two float compares a sample, :attr:`Motion.f_hi` and :attr:`Motion.f_lo`, from one completed cycle to the
  next) and makes the cycle's stiffness of them: (force max - force min) / (peak - valley), N/m;
* a force sine (``mode = "force"``) is watched the same way on the measured force: its peaks, valleys,
  compensation and drifts are in newtons, and a stiffness event's extremes are the position's (the stiffness
  is then (peak - valley) / (position max - position min));
* checks the segment's events in order, each at most once per play of the segment (an ``input`` event reads the
  rig I/O node's newest sample here, once per measured cycle: a pulse between two cycles' checks is not seen),
  and takes the first action that holds (``hold``, ``stop``, ``end``, ``jump``; ``mark`` only tells, and the
  next event is checked too).

A compensator is kept per segment for the run, so a repeat block's next play starts from what the last one
learnt; a new program starts from the targets.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from hild.model.peakvalley import PeakValleyCompensator, PeakValleyDetector
from hild.model.reference import CyclicSpec, _Piece
from hild.model.segments import INPUT_STATES, STIFFNESS_BASELINE, Event

if TYPE_CHECKING:
    from hild.daemon.motion import Motion


_DRIFTS = ("peak_drift", "valley_drift")


def _no_detectors() -> list[str]:
    return []


def _no_inputs(name: str) -> int:
    return -1


class CyclicWatch:
    """The rare path's side of the watched sine segments of ``motion``'s program."""

    def __init__(self, motion: Motion) -> None:
        self.motion = motion
        #: the names of the tripped [[detectors]] (a ``detector`` event's condition); set by the daemon
        self.tripped: Callable[[], list[str]] = _no_detectors
        #: the state of a rig I/O node's input by name (an ``input`` event's condition): 1 closed, 0 open, -1 not
        #: known (:func:`hild.daemon.interlocks.station_input`); set by the daemon
        self.inputs: Callable[[str], int] = _no_inputs
        self.last_in: list[int] = []  # per event: its input's state when last looked at (an edge's)
        self.learnt: dict[int, PeakValleyCompensator] = {}
        self.index = -1  # the compiled piece watched, -1: none
        self.piece: _Piece | None = None
        self.spec: CyclicSpec | None = None
        self.det: PeakValleyDetector | None = None
        self.comp: PeakValleyCompensator | None = None
        self.fired: list[bool] = []
        self.counted = 0  # cycles completed after the fade-in
        self.base: list[tuple[float, float]] = []  # per event: the peak and valley a drift is measured from
        self.stiffness = math.nan  # the last completed cycle's force range over position range [N/m]
        self.ref_sum: list[float] = []  # per event: the sum of the stiffness over its reference cycles
        self.ref_n: list[int] = []  # ... and how many of them were finite
        self.unit, self.scale = "mm", 1e3  # the watched sine's quantity, as its messages give it

    def begin(self) -> None:
        """A program starts: nothing learnt, nothing watched."""
        self.learnt.clear()
        self.leave()

    def leave(self) -> None:
        self.motion.watch = None
        self.motion.track_force = False
        self.motion.watch_force = False
        self.index = -1
        self.piece = self.spec = self.det = self.comp = None

    # -- rare path ---------------------------------------------------------------------------------------------
    def service(self, t: float) -> None:
        """The rare path at the next cycle's reference time ``t``: the piece played now, and the turning point the
        detector has just reported, if any."""
        m = self.motion
        ref = m.ref
        if ref is None or not m.running_program():
            if self.index >= 0:
                self.leave()
            return
        i, piece, tau = ref.locate(ref.program_time(t))
        spec = piece.cyclic
        if spec is None or i < 0:
            if self.index >= 0:
                self.leave()
            return
        if i != self.index:
            self._enter(i, piece, spec, tau)
        det = self.det
        assert det is not None
        if det.turn and det.refine():
            self._cycle(t, piece, spec, tau)

    def _enter(self, i: int, piece: _Piece, spec: CyclicSpec, tau: float) -> None:
        self.index, self.piece, self.spec = i, piece, spec
        self.det = PeakValleyDetector(spec.band, fit=spec.fit, lazy=True)
        self.comp = None
        c = spec.compensation
        if c is not None:
            comp = self.learnt.get(id(spec))
            if comp is None:
                a, off = spec.amplitude, spec.offset
                comp = PeakValleyCompensator(
                    off + a, off - a, lower=spec.lower, upper=spec.upper, gain=c.gain, mean_gain=c.mean_gain,
                    max_step=c.max_step, max_factor=c.max_factor, mean_bound=c.mean_bound, skip=c.skip,
                )
                self.learnt[id(spec)] = comp
            comp.cycles = 0  # the first cycles of each play are skipped again
            self.comp = comp
            spec.sine.restart(comp.mean, comp.amplitude)  # still at rest in the fade-in: no step
        self.fired = [False] * len(spec.events)
        self.counted = 0
        self.base = [(math.nan, math.nan)] * len(spec.events)
        self.stiffness = math.nan
        self.ref_sum = [0.0] * len(spec.events)
        self.ref_n = [0] * len(spec.events)
        self.last_in = [self.inputs(ev.input) if ev.input is not None else -1 for ev in spec.events]
        m = self.motion
        m.f_hi, m.f_lo = -math.inf, math.inf
        m.track_force = m.load_cell is not None and any(ev.condition == "stiffness_drop" for ev in spec.events)
        m.watch_force = piece.mode == "force"
        self.unit, self.scale = ("N", 1.0) if m.watch_force else ("mm", 1e3)
        m.watch = self.det  # the hot path feeds it from the next cycle

    def _cycle(self, t: float, piece: _Piece, spec: CyclicSpec, tau: float) -> None:
        det = self.det
        assert det is not None
        m = self.motion
        if m.track_force:  # this cycle's stiffness, and the force's extremes start again for the next
            span = det.peak - det.valley
            if m.watch_force:  # a force sine: the force's range over the position's
                span, other = m.f_hi - m.f_lo, span
            else:
                other = m.f_hi - m.f_lo
            k = other / span if span > 0.0 else math.nan
            self.stiffness = k if math.isfinite(k) else math.nan
            m.f_hi, m.f_lo = -math.inf, math.inf
        tau_peak = tau - (t - det.t_peak)  # in the piece's time (exact while no hold warps it)
        if tau_peak < spec.blend or tau > piece.duration - spec.blend:
            return  # in a fade: not the segment's steady cycle
        self.counted += 1
        comp = self.comp
        if comp is not None and self.motion.running():
            comp.update(det.peak, det.valley)
            spec.sine.retarget(tau, comp.mean, comp.amplitude)
        for k, ev in enumerate(spec.events):
            if ev.condition in _DRIFTS and self.counted == ev.after:
                self.base[k] = (det.peak, det.valley)  # the drift's reference: the peak and valley of cycle `after`
            elif ev.condition == "stiffness_drop" and ev.after <= self.counted < ev.after + STIFFNESS_BASELINE:
                if not math.isnan(self.stiffness):  # the reference: the mean over cycles after .. after + 9
                    self.ref_sum[k] += self.stiffness
                    self.ref_n[k] += 1
            if self.fired[k] or ev.action != "mark" and not self.motion.running():
                continue  # taken already; or held: an action waits for the program to play again
            why = self._holds(k, ev, spec, piece, tau)
            if why is None:
                continue
            self.fired[k] = True
            if self._act(ev, why, t):
                return

    def _holds(self, k: int, ev: Event, spec: CyclicSpec, piece: _Piece, tau: float) -> str | None:
        """Why ``ev``'s condition holds now (the event's reason), or None."""
        det = self.det
        assert det is not None
        c = ev.condition
        a = spec.amplitude
        if c in _DRIFTS:
            if self.counted <= ev.after:
                return None
            base_peak, base_valley = self.base[k]
            now, base = (det.peak, base_peak) if c == "peak_drift" else (det.valley, base_valley)
            drift = (now - base) / a * 100.0
            limit = ev.peak_drift if c == "peak_drift" else ev.valley_drift
            if not abs(drift) > limit:
                return None
            which = c.split("_")[0]
            u, k = self.unit, self.scale
            return (
                f"{which} {now * k:+.4f} {u} drifted {drift:+.2f} % of the amplitude from cycle {ev.after}'s "
                f"{base * k:+.4f} {u} (limit {limit:g} %) at cycle {self.counted}"
            )
        if c == "stiffness_drop":
            n = self.ref_n[k]
            now = self.stiffness
            if self.counted < ev.after + STIFFNESS_BASELINE or not n or math.isnan(now):
                return None
            ref = self.ref_sum[k] / n
            drop = (ref - now) / ref * 100.0 if ref > 0.0 else math.nan
            if not drop > ev.stiffness_drop:
                return None
            return (
                f"stiffness {now * 1e-3:.2f} N/mm fell {drop:.2f} % below the mean {ref * 1e-3:.2f} N/mm of cycles "
                f"{ev.after}-{ev.after + STIFFNESS_BASELINE - 1} (limit {ev.stiffness_drop:g} %) at cycle "
                f"{self.counted}"
            )
        if c == "cycles":  # on the segment's count: a resumed test's cycles played before it count
            before = piece.played
            done = before + (math.floor(tau / piece.period + 1e-9) if piece.period > 0 else 0)
            return f"{done} cycles played (event at {ev.cycles})" if done >= ev.cycles > before else None
        if c == "seconds":
            before_s = piece.played * piece.period
            tau_s = before_s + tau
            return f"{tau_s:.3f} s played (event at {ev.seconds:g} s)" if tau_s >= ev.seconds > before_s else None
        if c == "detector":
            return f"detector {ev.detector!r} tripped" if ev.detector in self.tripped() else None
        if c == "input":
            now = self.inputs(ev.input)
            want = 1 if ev.state == "closed" else 0
            before, self.last_in[k] = self.last_in[k], now
            if now != want or (ev.edge and before != 1 - want):  # not known, not in the state, or no change into it
                return None
            was = f" (from {INPUT_STATES[before]})" if ev.edge else ""
            return f"input {ev.input} {ev.state}{was} at cycle {self.counted}"
        return None

    def _act(self, ev: Event, why: str, t: float) -> bool:
        """Take ``ev``'s action; True when it changed what the program plays (then nothing more this cycle)."""
        m = self.motion
        name = f"event {ev.name!r}" if ev.name else f"event {ev.condition}"
        seg = self.piece.segment + 1 if self.piece is not None else 0  # top-level, 1 the first (as status)
        fields: dict[str, Any] = {
            "event_name": ev.name, "condition": ev.condition, "action": ev.action, "segment_cycle": self.counted,
            "segment": seg,
        }
        if ev.action == "mark":
            m.event("mark", f"{name}: {why}", **fields)
            return False
        if ev.action == "hold":
            m.hold(None, t)
            m.event("program", f"{name} (hold): {why}: program held", state="HELD", **fields)
        elif ev.action == "stop":
            m.stop(None, t, f"{name}: {why}")
            m.event("program", f"{name} (stop): {why}: stopping, going home", state="STOPPING", **fields)
        elif ev.action == "end":
            m.end_program(t)
            m.event("program", f"{name} (end): {why}: program done, going home", state="STOPPING", **fields)
        else:
            m.jump(ev.to, t)
            m.event("program", f"{name} (jump): {why}: on with segment {ev.to}", to=ev.to, **fields)
        if ev.action != "hold":
            self.leave()
        return True

    def status(self) -> dict[str, object] | None:
        """The watched segment's last cycle, for status (None: none watched)."""
        det, spec = self.det, self.spec
        if det is None or spec is None:
            return None
        a, off = spec.amplitude, spec.offset
        u, k = ("N", 1.0) if self.motion.watch_force else ("mm", 1e3)
        out: dict[str, Any] = {"cycles": self.counted, "mode": "force" if u == "N" else "position"}
        if det.cycles:
            out.update({
                f"peak_{u}": round(det.peak * k, 5), f"valley_{u}": round(det.valley * k, 5),
                "peak_error_pct": round((det.peak - off - a) / a * 100.0, 3),
                "valley_error_pct": round((det.valley - off + a) / a * 100.0, 3),
            })  # fmt: skip
        if not math.isnan(self.stiffness):
            out["stiffness_n_per_mm"] = round(self.stiffness * 1e-3, 3)
        if self.comp is not None:
            out.update({
                f"amplitude_{u}": round(self.comp.amplitude * k, 5), f"mean_{u}": round(self.comp.mean * k, 5),
                "limited": self.comp.limited,
            })  # fmt: skip
        return out
