"""Test programs: a sequence of segments played as one reference, checked before it is armed.

A program file (its layout in :mod:`hild.model.segments`) is read bounded and confined, with the drive files it
names, and compiled from a start position into the reference the loop follows (:mod:`hild.model.reference`),
which is checked against the rig's envelope before it is armed (:mod:`hild.model.program_check`). A daemon
reads only its ``[rig] programs_dir`` and ``drive_dir``: :func:`load_program` with a folder. Everything here is
pure except :func:`load_program`, which reads the program file and its drive files::

    program = load_program("demo")                      # ProgramError naming segment, key, value and bound
    ref = program.compile(start=y_now, rate=1000.0)     # ProgramReference, a Trajectory; t = 0 is the start
    check_program(ref, limits, nominal, rate)           # ProgramLimitError naming the segment and the limit
"""

from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import ValidationError

from hild import paths
from hild.configcore import read_toml
from hild.configcore import InputFileError
from hild.errors import ConfigError, ProgramError
from hild.model.columns import read_columns
from hild.model.peakvalley import MAX_FIT, CompensatedSine
from hild.model.reference import (
    _S7_PEAK_RATE,
    COMPENSATION_BLEND,
    ENTRY_S,
    CyclicSpec,
    DriveTable,
    Entry,
    ProgramReference,
    _Piece,
    _Ramp,
    _Rest,
    _S7_SECOND_PEAK,
    _Shaped,
    follow,
)
from hild.model.segments import (
    DEFAULT_HYSTERESIS,
    MAX_NESTING,
    MAX_PIECES,
    MAX_SEGMENT_S,
    MAX_TOTAL_S,
    MIN_BLEND,
    POSITION_BOUND,
    Acquisition,
    Compensation,
    DriveSegment,
    Event,
    MultiSineSegment,
    REPEAT_WALK,
    ProgramFile,
    ProgramHeader,
    Segment,
    SineSegment,
    SquareSegment,
    TrajectorySegment,
)
from hild.model.segments import problems as problems_of
from hild.model.trajectories import (
    Chirp,
    MultiSine,
    Sine,
    Square,
    Trajectory,
    filtered_waypoints,
    square_velocity_peak,
)
from hild.tables import fail

#: A program file [bytes].
MAX_PROGRAM_BYTES = 1024 * 1024
#: A drive file: rows, bytes, seconds (its table at 1 kHz is 48 bytes per sample: 29 MB at the bound).
MAX_DRIVE_ROWS = 1_000_000
MAX_DRIVE_BYTES = 64 * 1024 * 1024
MAX_DRIVE_S = 600.0
MIN_DRIVE_ROWS = 8
#: A line of a CSV drive file [bytes]: two numbers and a comma (the header is 't,position').
MAX_CSV_LINE = 256
#: Loop-rate samples of all the drive tables of one program: each is 6 coefficients of 8 bytes (48 MB at the
#: bound), the one part of a compiled program whose size grows with its length (the rest is a few numbers a
#: segment), so the compiled program handed to the daemon stays under 64 MB.
MAX_TABLE_SAMPLES = 1_000_000


# -- drive files -----------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class DriveSeries:
    """A drive file as read and checked: time [s] strictly increasing, position [m], both finite."""

    t: np.ndarray
    position: np.ndarray
    source: str
    sha256: str = ""  # of the file's bytes as read (empty for arrays given directly)

    @property
    def duration(self) -> float:
        return float(self.t[-1] - self.t[0])


def read_drive(path: str | Path, shown: str = "") -> DriveSeries:
    """Read and check a drive file: CSV with the header ``t,position`` or Parquet with those columns.

    Raises :class:`ProgramError` naming the file (as ``shown``, default the path), the row and what is wrong
    (a regular file of bounded size and length, finite numbers, strictly increasing time, |position| within
    :data:`POSITION_BOUND`); a message never quotes the file's text."""
    name = shown or str(path)
    cols = read_columns(
        path,
        what="drive file",
        error=ProgramError,
        max_bytes=MAX_DRIVE_BYTES,
        max_rows=MAX_DRIVE_ROWS,
        max_line=MAX_CSV_LINE,
        header=("t", "position"),
        shown=name,
        nofollow=True,
    )
    return dataclasses.replace(check_drive(*cols.values, name), sha256=cols.sha256)


def check_drive(t: np.ndarray, y: np.ndarray, source: str = "<drive>") -> DriveSeries:
    """A :class:`DriveSeries` from arrays, checked; :class:`ProgramError` naming the sample otherwise."""
    problems = []
    if t.shape != y.shape or t.ndim != 1:
        raise ProgramError(f"{source}: t and position must be columns of one length")
    if t.size < MIN_DRIVE_ROWS:
        raise ProgramError(f"{source}: {t.size} rows, a drive needs at least {MIN_DRIVE_ROWS}")
    for name, v in (("t", t), ("position", y)):
        bad = ~np.isfinite(v)
        if bad.any():
            i = int(np.argmax(bad))
            problems.append(f"{name}: {int(bad.sum())} value(s) not finite, the first at row {i} ({v[i]!r})")
    if not problems:
        dt = np.diff(t)
        if (dt <= 0.0).any():
            i = int(np.argmax(dt <= 0.0))
            problems.append(f"t: not strictly increasing at row {i + 1} ({t[i]!r} then {t[i + 1]!r} s)")
        elif t[-1] - t[0] > MAX_DRIVE_S:
            problems.append(f"t: spans {t[-1] - t[0]:g} s, above the drive bound {MAX_DRIVE_S:g} s")
        big = np.abs(y) > POSITION_BOUND
        if big.any():
            i = int(np.argmax(big))
            problems.append(f"position: {y[i]!r} m at row {i} is beyond +-{POSITION_BOUND:g} m (is it in mm?)")
    if problems:
        raise fail(source, problems, ProgramError)
    return DriveSeries(t.copy(), y.copy(), source)


# -- the program and its compilation -----------------------------------------------------------------------------


@dataclass(frozen=True)
class Program:
    """A validated program file, with its drive files read (by resolved path)."""

    header: ProgramHeader
    segments: tuple[Any, ...]
    drives: tuple[tuple[str, DriveSeries], ...] = ()
    source: str = "<program>"
    #: what a run of it stores besides every row (``[acquisition]``)
    acquisition: Acquisition = Acquisition()

    @property
    def name(self) -> str:
        return self.header.name

    def compile(self, start: float | None = None, rate: float = 1000.0) -> ProgramReference:
        """The reference from rest at ``start`` (default: home) [m], with drive files resampled to ``rate`` [Hz].

        Raises :class:`ProgramError` naming the segment for what only compiling shows (a fade longer than half
        its segment, a drive cutoff the rate cannot carry, too many segments or too long a program)."""
        if not (math.isfinite(rate) and 50.0 <= rate <= 20000.0):
            raise ProgramError(f"{self.source}: rate = {rate!r} Hz: expected a number in [50, 20000]")
        y0 = self.header.home if start is None else start
        if not (math.isfinite(y0) and abs(y0) <= POSITION_BOUND):
            raise ProgramError(f"{self.source}: start = {y0!r} m: expected a number in [-0.5, 0.5]")
        c = _Compiler(self, rate)
        c.levels["position"] = y0
        c.emit(self.segments, y0, "", 0, top=True)
        if c.problems:
            raise fail(self.source, c.problems, ProgramError)
        if not c.pieces:
            c.add(_Rest(y0, 0.0), 0, "segments[0]")
        h = self.header
        ref = ProgramReference(
            c.pieces,
            c.starts,
            program=h.name,
            count=len(self.segments),
            home=h.home,
            stop_velocity=h.stop_velocity,
            acceleration=h.acceleration,
            entries=c.entries,
            force_rate=h.force_rate,
            force_acceleration=h.force_acceleration,
        )
        ref.start_position = y0
        return ref


class _Compiler:
    def __init__(self, program: Program, rate: float) -> None:
        self.program = program
        self.rate = rate
        self.pieces: list[_Piece] = []
        self.starts: list[float] = []
        self.t = 0.0
        self.problems: list[str] = []
        self.cache: dict[tuple[int, float], list[_Piece]] = {}
        self.tables: dict[tuple[str, float], DriveTable] = {}
        self.drives = dict(program.drives)
        self.too_many = False
        self.table_samples = 0
        #: what the segments emitted last control, the last level of each mode's reference, and at the first
        #: piece of each run of segments entered by a change of mode, that run's entry (ProgramReference.entries)
        self.mode = "position"
        self.levels: dict[str, float] = {"position": 0.0, "force": 0.0}
        self.entries: dict[int, Entry] = {}
        #: the run of segments a change of mode entered has not reached the segment its entry ramps to yet
        self.entering = False

    def add(self, piece: _Piece, segment: int, label: str) -> None:
        if piece.duration <= 0.0 and self.pieces:
            return
        if len(self.pieces) >= MAX_PIECES or self.t + piece.duration > MAX_TOTAL_S:
            if not self.too_many:
                self.problems.append(
                    f"{label}: the program grows beyond {MAX_PIECES} segments or {MAX_TOTAL_S:g} s once its "
                    f"repeat blocks are unrolled"
                )
            self.too_many = True
            return
        piece.segment, piece.label = segment, piece.label or label
        self.pieces.append(piece)
        self.starts.append(self.t)
        self.t += piece.duration

    def emit(
        self, segments: Sequence[Any], y: float, prefix: str, depth: int, top: bool = False, seg: int = 0
    ) -> float:
        for i, s in enumerate(segments):
            label = f"{prefix}segments[{i}] ({s.type})"
            index = i if top else seg
            if self.too_many:
                return y
            if s.type == "repeat":
                if depth + 1 > MAX_NESTING:
                    self.problems.append(f"{label}: repeat blocks nested deeper than {MAX_NESTING}")
                    continue
                for k in range(s.count):
                    y_in, mode_in, pieces_in = y, self.mode, len(self.pieces)
                    y = self.emit(s.segments, y, f"{label}.", depth + 1, seg=index)
                    if self.too_many or self.problems:
                        break
                    if len(self.pieces) == pieces_in and y == y_in and self.mode == mode_in:
                        break  # a play that added nothing left all as it was: so would each play after it
                    # from its second play on, a block starts where it ended: one that does not end there
                    # again walks the reference by as much each time (one that ends in another mode than it
                    # starts in is entered again from the measured value each play: it cannot walk)
                    if k == 1 and self.mode == mode_in and abs(y - y_in) > REPEAT_WALK * _unit_of(self.mode):
                        u = "N" if self.mode == "force" else "mm"
                        walk = (y - y_in) * (1.0 if self.mode == "force" else 1e3)
                        self.problems.append(
                            f"{label}: each play of the block ends {walk:+.3f} {u} from where it started, so its "
                            f"{s.count} repeats would walk the reference {walk * (s.count - 1):+.3f} {u}; a block "
                            f"must end within {REPEAT_WALK * 1e3:g} {u} of where it starts (a drive file that returns "
                            "to its first position, an offset, or an absolute ramp at the block's end)"
                        )
                        break
                continue
            mode = s.mode
            entry: Entry | None = None
            if mode != self.mode:  # a change of mode: the run from here is compiled from where its entry goes
                entry = self._entry(segments, i, prefix, mode)
                self.levels[self.mode] = y
                self.mode = mode
                if entry is None:  # said: the rest of the run is compiled for its other problems only
                    y = self.levels[mode]
                else:
                    y = entry.level if math.isfinite(entry.level) else self.levels[mode]
                    self.entries[len(self.pieces)] = entry
                self.entering = entry is not None
            key = (id(s), y)
            cached = self.cache.get(key)
            if cached is None:
                cached = self.build(s, y, label)
                self.cache[key] = cached
            if self.entering and s.type != "hold":  # the segment the entry ramps to: the holds before it are
                self.entering = False  # the entry's (ProgramReference.enter_mode), those after it are not
                if not cached:  # an entry ramp that is all the way in: a piece of the new mode that ends them
                    mark = _Rest(y, ENTRY_S)
                    mark.mode = mode
                    cached = [mark]
            for p in cached:
                self.add(p, index, label)
            if cached:
                y = cached[-1].end[0]
        return y

    def _entry(self, segments: Sequence[Any], i: int, prefix: str, mode: str) -> Entry | None:
        """The entry of the run of ``mode`` segments that ``segments[i]`` begins: its holds hold the measured value
        at the change, and the first segment after them that names its level (a ramp's ``to``, a cyclic segment's
        ``offset``, home) is reached from it by a ramp; None (a problem said) when that segment names none."""
        h = self.program.header
        v, a = (h.force_rate, h.force_acceleration) if mode == "force" else (h.stop_velocity, h.acceleration)
        first = f"{prefix}segments[{i}] ({segments[i].type})"
        quantity = "force" if mode == "force" else "position"
        for j in range(i, len(segments)):
            s = segments[j]
            label = f"{prefix}segments[{j}] ({s.type})"
            if s.type == "repeat":
                self.problems.append(
                    f"{label}: a repeat block right after the change to {mode} control at {first}: begin the "
                    f"{mode} segments with a ramp (or a segment with an offset) before the block"
                )
                return None
            if s.mode != mode:
                break
            if s.type == "hold":
                continue
            if s.type == "ramp":
                acc = s.acceleration or (h.force_acceleration if mode == "force" else h.acceleration)
                return Entry(s.to, s.velocity, acc, mode)
            if s.type == "home":
                return Entry(h.home, s.velocity or h.stop_velocity, h.acceleration, mode)
            if s.type == "drive" or s.offset is None:
                key = "" if s.type == "drive" else "offset: "
                self.problems.append(
                    f"{label}: {key}a {s.type} right after the change to {mode} control at {first} starts where "
                    f"the {quantity} is measured at the change, which the check cannot know: "
                    + ("put a ramp before it" if s.type == "drive" else
                       f"give its offset (its mean, {'N' if mode == 'force' else 'm'}) or put a ramp before it")
                )
                return None
            return Entry(s.offset, v, a, mode)
        return Entry(math.nan, v, a, mode)  # holds only: they hold the measured value

    def build(self, s: Segment, y: float, label: str) -> list[_Piece]:
        h = self.program.header
        try:
            pieces = self._build(s, y, h)
        except _Refused as err:
            self.problems.append(f"{label}: {err}")
            return []
        for p in pieces:
            p.mode = s.mode
        return pieces

    def _build(self, s: Segment, y: float, h: ProgramHeader) -> list[_Piece]:
        force = s.mode == "force"
        acc = h.force_acceleration if force else h.acceleration
        if s.type == "hold":
            rest = _Rest(y, s.seconds)
            rest.hold = True
            return [rest]
        if s.type == "ramp":
            return [_Ramp(y, s.to, s.velocity, s.acceleration or acc)] if s.to != y else []
        if s.type == "home":
            return [_Ramp(y, h.home, s.velocity or h.stop_velocity, h.acceleration)] if h.home != y else []
        if s.type == "drive":
            return [self._drive(s, y)]
        pieces: list[_Piece] = []
        off = y if s.offset is None else s.offset
        if abs(off - y) > 1e-12 * _unit_of(s.mode):
            approach = _Ramp(y, off, h.force_rate if force else h.stop_velocity, acc)
            approach.label = ""
            pieces.append(approach)
        pieces.append(self._cyclic(s, off))
        return pieces

    def _cyclic(self, s: SineSegment | SquareSegment | MultiSineSegment, off: float) -> _Piece:
        inner = trajectory_of(s, off)
        add = 0.0 if s.type == "sine" else off
        amp, top = abs(s.amplitude) if s.type == "sine" else inner.peak, inner.top_frequency
        if s.type == "multisine":
            f = min(fr for _, fr in s.components)
            vb = sum(abs(a) * 2.0 * math.pi * fr for a, fr in s.components)
        else:  # a sine's velocity peak; a square's through the prefilter; a chirp's at its top frequency
            f = s.f0 if s.type == "chirp" else s.frequency
            vb = square_velocity_peak(amp, s.prefilter) if s.type == "square" else amp * 2.0 * math.pi * top
        cycles = getattr(s, "cycles", None)
        duration = cycles / f if cycles is not None else (s.seconds if s.seconds is not None else s.sweep)
        if duration > MAX_SEGMENT_S:
            raise _Refused(f"lasts {duration:g} s, above the bound {MAX_SEGMENT_S:g} s")
        blend = s.blend if s.blend is not None else max(MIN_BLEND, min(1.0 / f, 0.25 * duration, 2.0))
        if 2.0 * blend > duration:
            raise _Refused(f"blend = {blend!r}: fading in and out takes more than the segment's {duration:g} s")
        comp = s.compensation if s.type == "sine" else None
        sine = CompensatedSine(amp, f, off) if comp is not None else None
        p = _Shaped(sine.eval if sine is not None else inner.eval, add, off, off, blend, duration)
        p.cycles = cycles or 0
        p.period = 1.0 / f
        p.velocity_bound = vb + _S7_PEAK_RATE * amp / blend
        p.low, p.high = off - amp, off + amp
        p.top_frequency = top
        if s.type == "sine" and (comp is not None or s.events):
            p.cyclic = self._watched(s, comp, sine, p, off, amp, f, blend, duration)
        return p

    def _watched(
        self, s: SineSegment, comp: Compensation | None, sine: CompensatedSine | None, p: _Piece, off: float,
        amp: float, f: float, blend: float, duration: float,
    ) -> CyclicSpec:
        """The spec of a sine watched per cycle; compensated, the piece's envelope is checked in its stead:
        the command's worst case, its amplitude at ``max_factor`` times the target's plus what the per-cycle
        changes (blended over half a period) add to velocity and acceleration, its mean at either bound."""
        band = (comp.hysteresis if comp is not None else DEFAULT_HYSTERESIS) * amp
        fit = max(2, min(MAX_FIT, round(0.1 * self.rate / f)))
        lower, upper = off - amp, off + amp
        if comp is not None:
            a_max, shift = comp.max_factor * amp, comp.mean_bound * amp
            w, tb, step = 2.0 * math.pi * f, COMPENSATION_BLEND / f, comp.max_step * amp
            k_v = 2.0 * step * _S7_PEAK_RATE / tb / (a_max * w)
            k_a = (2.0 * step * _S7_SECOND_PEAK / tb**2 + 2.0 * step * _S7_PEAK_RATE / tb * w) / (a_max * w * w)
            a_chk = a_max * (1.0 + max(k_v, k_a))
            lower, upper = off - shift - a_max, off + shift + a_max
            length = min(duration, 2.0 * blend + 2.0 / f)
            checked = []
            for centre in (off + shift, off - shift) if shift > 0.0 else (off,):
                q = _Shaped(Sine(a_chk, f, centre).eval, 0.0, off, off, blend, length)
                q.velocity_bound = a_chk * w + _S7_PEAK_RATE * (a_chk + shift) / blend
                q.low, q.high = centre - a_chk, centre + a_chk
                q.top_frequency = f
                checked.append(q)
            p.checked = tuple(checked)
            p.velocity_bound = max(p.velocity_bound, *(q.velocity_bound for q in checked))
            p.low, p.high = lower, upper
        return CyclicSpec(
            amplitude=amp, frequency=f, offset=off, blend=blend, band=band, fit=fit, lower=lower, upper=upper,
            compensation=comp, events=tuple(s.events), sine=sine,
        )

    def _drive(self, s: DriveSegment, y: float) -> _Piece:
        path = str(_beside(s.file, self.program.source))
        series = self.drives.get(path)
        if series is None:
            raise _Refused(f"file = {s.file!r}: not read with the program (load it with load_program)")
        if s.cutoff >= 0.25 * self.rate:
            raise _Refused(f"cutoff = {s.cutoff!r}: must stay below a quarter of the {self.rate:g} Hz rate [Hz]")
        file_rate = (series.t.size - 1) / series.duration
        if s.cutoff >= 0.5 * file_rate:
            raise _Refused(
                f"cutoff = {s.cutoff!r}: must stay below half the file's mean sample rate {file_rate:.4g} Hz [Hz]"
            )
        table = self.tables.get((path, s.cutoff))
        if table is None:
            n = math.floor(series.duration * self.rate + 1e-9)
            if n < MIN_DRIVE_ROWS:  # the quintic spline of the resampling needs six samples, a span one period
                raise _Refused(
                    f"file = {s.file!r}: spans {series.duration:.3g} s, {n} periods of the {self.rate:g} Hz loop; a "
                    f"drive is resampled to at least {MIN_DRIVE_ROWS} of them"
                )
            self.table_samples += n
            if self.table_samples > MAX_TABLE_SAMPLES:
                raise _Refused(
                    f"file = {s.file!r}: the program's drive tables at {self.rate:g} Hz take {self.table_samples} "
                    f"samples, above the bound of {MAX_TABLE_SAMPLES} (MAX_TABLE_SAMPLES)"
                )
            table = DriveTable(series, self.rate, s.cutoff)
            self.tables[(path, s.cutoff)] = table
        if 2.0 * s.blend > table.duration:
            raise _Refused(f"blend = {s.blend!r}: fading in and out takes more than the drive's {table.duration:g} s")
        add = y - table.start if s.offset is None else s.offset
        p = _Shaped(table.eval, add, y, table.end + add, s.blend, table.duration)
        swing = max(abs(table.high + add - y), abs(table.low + add - y), abs(table.high - table.low))
        p.velocity_bound = table.velocity_peak + _S7_PEAK_RATE * swing / s.blend
        slack = 0.01 * (table.high - table.low) + 1e-9  # the spline between loop-rate samples
        p.low, p.high = min(y, table.low + add) - slack, max(y, table.high + add) + slack
        p.top_frequency = s.cutoff
        return p


def trajectory_of(s: TrajectorySegment, offset: float = 0.0) -> Trajectory:
    """The plain trajectory of a sine, square, multisine, chirp or waypoints segment (a sine centred on
    ``offset``; the others about 0), from t = 0: what a program shapes with its fades, and what a scenario's
    trajectory plays as it is."""
    if s.type == "sine":
        return Sine(s.amplitude, s.frequency, offset)
    if s.type == "square":
        return Square(s.amplitude, s.frequency, s.prefilter)
    if s.type == "multisine":
        return MultiSine(tuple((float(a), float(fr)) for a, fr in s.components))
    if s.type == "chirp":
        return Chirp(s.amplitude, s.f0, s.f1, s.sweep)
    return filtered_waypoints([(a, b) for a, b in s.points], s.prefilter)


def scenario_reference(s: TrajectorySegment) -> ProgramReference:
    """A scenario's ``[trajectories.NAME]`` table (a segment validated with ``context=OPEN``) as a one-segment
    program that plays until stopped: its trajectory from t = 0, unfaded (the daemon enters it with its soft
    start), evaluated bit for bit as the plain trajectory; home at 0, the program defaults' stop."""
    inner = trajectory_of(s, 0.0 if s.type != "sine" or s.offset is None else s.offset)
    h = ProgramHeader(name=inner.name)
    ref = follow(inner, name=h.name, home=h.home, stop_velocity=h.stop_velocity, acceleration=h.acceleration)
    ref.name = inner.name
    return ref


def _unit_of(mode: str) -> float:
    """How many of a mode's units make the tolerances stated in metres: 1 (m), 1e3 for a force (a micrometre is
    a millinewton)."""
    return 1e3 if mode == "force" else 1.0


class _Refused(Exception):
    """A segment that cannot be compiled (turned into a ProgramError line naming it)."""


def _beside(name: str, source: str) -> Path:
    p = Path(name)
    if p.is_absolute() or source.startswith("<"):
        return p
    return Path(source).parent / p


def _drive_files(segments: Sequence[Any]) -> list[str]:
    out: list[str] = []
    for s in segments:
        if s.type == "drive":
            out.append(s.file)
        elif s.type == "repeat":
            out.extend(_drive_files(s.segments))
    return out


def program_from_dict(
    raw: object,
    source: str = "<program>",
    drives: dict[str, DriveSeries] | None = None,
    *,
    drive_dir: str | Path | None = None,
    shown: str = "",
) -> Program:
    """Validate a program table (as read from TOML); drive files are read beside ``source`` unless ``drives``
    (resolved path -> series) has them, and must lie in ``drive_dir`` when given. All-or-nothing:
    :class:`ProgramError` lists every problem, the program named as ``shown`` (default ``source``)."""
    shown = shown or source
    if not isinstance(raw, dict):
        raise ProgramError(f"{source}: a program must be a table, got {type(raw).__name__}")
    try:
        model = ProgramFile.model_validate(raw)
    except ValidationError as err:
        raise fail(shown, problems_of(err.errors(include_url=False)), ProgramError) from err
    problems = _nesting(model.segments, "", 0) + _jumps(model.segments) + _capture_event(model)
    have = dict(drives or {})
    for name in sorted(set(_drive_files(model.segments))):
        path = str(_beside(name, source))
        if path in have:
            continue
        try:
            if drive_dir is not None:
                confined(
                    path, drive_dir, what="drive file", shown=name, key="rig.drive_dir", folder_name="drive folder"
                )
            have[path] = read_drive(path, shown=name)
        except ConfigError as err:
            msg = str(err).removeprefix(f"{name}: ")
            problems.append(msg if msg.startswith(f"drive file {name!r}") else f"drive file {name!r}: {msg}")
    if problems:
        raise fail(shown, problems, ProgramError)
    return Program(model.program, tuple(model.segments), tuple(sorted(have.items())), source, model.acquisition)


def program_events(segments: Sequence[Any], prefix: str = "") -> list[tuple[str, Event]]:
    """Every event of the program's segments, with where it is (``segments[1] (sine).events[0]``), in order."""
    out: list[tuple[str, Event]] = []
    for i, s in enumerate(segments):
        label = f"{prefix}segments[{i}] ({s.type})"
        if s.type == "repeat":
            out.extend(program_events(s.segments, label + "."))
        for j, ev in enumerate(getattr(s, "events", ())):
            out.append((f"{label}.events[{j}]", ev))
    return out


def _capture_event(model: ProgramFile) -> list[str]:
    """``[acquisition] captures.event`` must name an event of the program, by its name or its condition."""
    caps = model.acquisition.captures
    if caps is None or caps.event is None:
        return []
    events = [ev for _, ev in program_events(model.segments)]
    if any(caps.event in (ev.name, ev.condition) for ev in events):
        return []
    known = sorted({ev.name for ev in events if ev.name} | {ev.condition for ev in events})
    return [
        f"acquisition.captures: event = {caps.event!r}: no event of the program has this name or condition "
        f"(its events: {', '.join(known) or 'none'})"
    ]


def _jumps(segments: Sequence[Any]) -> list[str]:
    """A jump's target must be a segment of the program after the one it jumps from (top-level numbers, 1 the
    first, as status shows them): forward only, so no loop of jumps can keep a program from its end."""
    out: list[str] = []
    count = len(segments)

    def walk(items: Sequence[Any], prefix: str, top: int | None) -> None:
        for i, s in enumerate(items):
            label = f"{prefix}segments[{i}] ({s.type})"
            number = i + 1 if top is None else top
            if s.type == "repeat":
                walk(s.segments, label + ".", number)
                continue
            for j, ev in enumerate(getattr(s, "events", ())):
                if ev.to is None:
                    continue
                where = f"{label}.events[{j}]: to = {ev.to!r}"
                if ev.to > count:
                    out.append(f"{where}: there is no segment {ev.to} (the program has {count}) [segment]")
                elif ev.to <= number:
                    out.append(
                        f"{where}: a jump goes forward only, to a segment after this one (segment {number}); a "
                        "jump back could loop for ever (a repeat block plays a block a number of times) [segment]"
                    )

    walk(segments, "", None)
    return out


def _nesting(segments: Sequence[Any], prefix: str, depth: int) -> list[str]:
    out = []
    for i, s in enumerate(segments):
        if s.type == "repeat":
            label = f"{prefix}segments[{i}] (repeat)"
            if depth + 1 > MAX_NESTING:
                out.append(f"{label}: repeat blocks nested deeper than {MAX_NESTING}")
            else:
                out.extend(_nesting(s.segments, label + ".", depth + 1))
    return out


def load_program(
    name_or_path: str, programs_dir: str | Path | None = None, drive_dir: str | Path | None = None
) -> Program:
    """Load a program by name (``demo``: ``NAME.toml`` in the folder) or by path, with the drive files it names.

    With ``programs_dir`` the program must lie in that folder (a relative path is relative to it) and its drive
    files in ``drive_dir`` (default: the same folder), their real paths compared, so ``..``, a symbolic link
    out of the folder or ``/etc/shadow`` are refused; without, a name is one of the shipped programs and a path
    is read as given (library use). Either way files are read bounded (:func:`hild.configcore.read_bounded`):
    regular files only, their size from the open descriptor. Messages name the program as given, never the file's
    text."""
    if not isinstance(name_or_path, str) or not 0 < len(name_or_path) <= 4096 or "\x00" in name_or_path:
        raise ProgramError("program: a name or a path of 1 to 4096 characters, without NUL")
    shown = name_or_path
    if programs_dir is None:
        try:
            path = paths.resolve(name_or_path, "programs", what="program")
        except ConfigError as err:
            raise ProgramError(str(err)) from err
    else:
        folder = Path(programs_dir)
        given = Path(name_or_path)
        if given.suffix != ".toml" and os.sep not in name_or_path:
            given = Path(f"{name_or_path}.toml")
        path = confined(folder / given, folder, what="program", shown=shown, key="rig.programs_dir")
        if drive_dir is None:
            drive_dir = folder
    raw = _read_toml(path, shown)
    return program_from_dict(raw, str(path), drive_dir=drive_dir, shown=shown)


def confined(
    path: str | Path, folder: str | Path, *, what: str, shown: str, key: str, folder_name: str = "program folder"
) -> Path:
    """The real path of ``path`` if it lies inside the real path of ``folder`` (the configured ``key``);
    :class:`ProgramError` otherwise, whether or not it exists (no probing of what lies outside)."""
    real_folder = os.path.realpath(folder)
    real = os.path.realpath(path)
    if os.path.commonpath([real_folder, real]) != real_folder or real == real_folder:
        raise ProgramError(f"{what} {shown!r} is outside the {folder_name} ({key} = {str(folder)!r}): refused")
    return Path(real)


def _read_toml(path: Path, shown: str = "") -> dict[str, Any]:
    """A program file's table, read bounded; a missing, unreadable, non-regular, oversized, non-UTF-8, too
    deeply nested or malformed file is a :class:`ProgramError`."""
    try:
        return read_toml(path, max_bytes=MAX_PROGRAM_BYTES, what="program file", shown=shown, nofollow=True)
    except InputFileError as err:
        raise ProgramError(str(err)) from err
