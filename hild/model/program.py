"""Test programs: a sequence of segments played as one reference, checked before it is armed.

A program is a TOML file (the shipped ones in ``configs/programs/``; a daemon reads only its ``[rig]
programs_dir`` and ``drive_dir``, :func:`load_program` with a folder; the file read bounded, :func:`drivers.config_model.read_bounded`)::

    [program]
    name = "demo"
    home = 0.0              # m: where `stop` and a `home` segment go
    stop_velocity = 0.01    # m/s: the velocity bound of `stop` and of `home`
    acceleration = 0.5      # m/s^2: the acceleration bound of ramps, `home` and `stop` (and of a hold's brake)

    [[segments]]            # hold for S seconds where the reference is
    type = "hold"
    seconds = 1.0
    [[segments]]            # to a position at a velocity bound, smooth start and end
    type = "ramp"
    to = 0.01               # m
    velocity = 0.02         # m/s (acceleration = ... overrides the program's)
    [[segments]]            # sine | square | multisine | chirp: the parameters of hild.model.trajectories
    type = "sine"
    amplitude = 0.005
    frequency = 1.0
    cycles = 5              # or seconds = S (a chirp: seconds only, default its sweep)
    # offset = 0.0          # m; default: where the segment starts (a ramp there is put first otherwise)
    # blend = 0.5           # s the amplitude fades in and out (default: one period, at most a quarter)
    [[segments]]            # a position time series, CSV `t,position` or Parquet with those columns
    type = "drive"
    file = "road.csv"       # relative to the program file
    cutoff = 8.0            # Hz: the zero-phase low-pass corner of the resampling
    [[segments]]            # a block played `count` times (nested at most MAX_NESTING deep)
    type = "repeat"
    count = 3
      [[segments.segments]]
      type = "ramp"
      ...
    [[segments]]            # ramp to the program's home at stop_velocity
    type = "home"

Using one (the API the daemon calls; everything here is pure except :func:`load_program`, which reads the
program file and its drive files)::

    program = load_program("demo")                      # ProgramError naming segment, key, value and bound
    ref = program.compile(start=y_now, rate=1000.0)     # ProgramReference, a Trajectory; t = 0 is the start
    check_program(ref, limits, nominal, rate)           # ProgramLimitError naming the segment and the limit
    ...  yd, yd1, yd2, yd3 = ref.eval(t)                # in the loop: O(1) amortised for increasing t
    ref = ref.hold_at(t)      # bumpless hold: program time slows to a stop (7th-order), the reference stays put
    ref = ref.resume(t)       # the mirror image: program time speeds up again to where it was frozen
    ref = ref.stop_to_home(t) # brake from the reference's state, then ramp home at stop_velocity; then done
    p = ref.progress(t)       # Progress: segment i of N, its name, cycles done of N, seconds left
    ref.done(t)               # the program (or the stop) has ended and the reference rests: READY again

``limits`` is a :class:`hild.model.envelope.Limits` (the daemon's ``[safety]`` through
:func:`hild.model.envelope.supervisor_limits`); the check is the one ``hild excite`` runs (exact tracking on the
nominal model: position with allowance, velocity, load pressure, command, slew, each with the margin), plus the
plant's capability in plain numbers (velocity from the flow at supply pressure, acceleration from the force),
on every distinct segment.

Continuity: every segment starts where the previous one ended, at rest, so position, velocity, acceleration and
jerk are continuous at every boundary: a ramp's velocity rises and falls along a 7th-order smoothstep (bounded
acceleration); a cyclic or drive segment's excursion from its start fades in and out over ``blend`` seconds
with the same 7th-order window; a brake (``stop``) is a quintic Hermite of the velocity from the reference's
(v, a, j) to rest. ``hold``/``resume`` warp program time with the window, so the reference never leaves the
checked path. Start after a stop is bumpless: compile again from the rest position.

``eval`` keeps a cursor into the segment list (and into the list of holds): not for use from two threads.
Per call it allocates the returned tuple and, in cyclic and drive segments, the inner trajectory's tuple.
"""

from __future__ import annotations

import bisect
import csv
import dataclasses
import hashlib
import io
import itertools
import math
import os
import re
from array import array
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from drivers.config_model import read_bounded, read_toml
from drivers.errors import InputFileError
from hild import paths
from hild.errors import ConfigError, ProgramError, ProgramLimitError
from hild.model.envelope import (
    Limits,
    Prediction,
    SafetyLimits,
    acceleration_capability,
    limit_problems,
    predict_tracking,
    supervisor_limits,
    velocity_capability,
)
from hild.model.params import PlantParams
from hild.model.trajectories import Chirp, MultiSine, Ref, Sine, Square, Trajectory, _smoothstep7

#: Segments in one list (the program's, or a repeat block's).
MAX_SEGMENTS = 64
#: Times a repeat block may be played.
MAX_REPEAT = 10_000
#: Repeat blocks inside repeat blocks (1: a repeat holds no repeat).
MAX_NESTING = 3
#: Segments once repeats are unrolled.
MAX_PIECES = 100_000
#: Longest program [s] and longest single segment [s].
MAX_TOTAL_S = 24 * 3600.0
MAX_SEGMENT_S = 3600.0
#: A drive file: rows, bytes, seconds (its table at 1 kHz is 48 bytes per sample: 29 MB at the bound).
MAX_DRIVE_ROWS = 1_000_000
MAX_DRIVE_BYTES = 64 * 1024 * 1024
MAX_DRIVE_S = 600.0
MIN_DRIVE_ROWS = 8
#: A line of a CSV drive file [bytes]: two numbers and a comma.
MAX_CSV_LINE = 256
#: A program file [bytes].
MAX_PROGRAM_BYTES = 1024 * 1024
#: Samples the check evaluates, over the distinct segments (a repeat block that ends where it starts is checked
#: once): 8 million, about 2.2 hours of distinct segments at 1 kHz; at about 1 us a sample in the checking
#: process, some 10 s of its CPU. The check samples a segment in blocks of CHECK_BLOCK, so its memory does not
#: grow with the program's length.
MAX_CHECK_SAMPLES = 8_000_000
CHECK_BLOCK = 65_536
#: Loop-rate samples of all the drive tables of one program: each is 6 coefficients of 8 bytes (48 MB at the
#: bound), the one part of a compiled program whose size grows with its length (the rest is a few numbers a
#: segment), so the compiled program handed to the daemon stays under 64 MB.
MAX_TABLE_SAMPLES = 1_000_000
#: A repeat block must end within this of where it starts [m], or each repeat would walk the reference.
REPEAT_WALK = 1e-6
#: Shortest fade of a cyclic or drive segment [s], and shortest brake of a hold or a stop [s].
MIN_BLEND = 0.01
MIN_BRAKE = 0.05
#: |position| any program names [m] (the envelope check narrows it to the rig's limits).
POSITION_BOUND = 0.5
SEGMENT_TYPES = ("hold", "ramp", "home", "sine", "square", "multisine", "chirp", "drive", "repeat")

_LONG_LINE = re.compile(rb"[^\n]{%d}" % (MAX_CSV_LINE + 1))
_NUMBER = re.compile(r"[-+]?\d[\d.]*(?:e[-+]?\d+)?")
_S7_PEAK_RATE = 2.1875  # max of the 7th-order smoothstep's slope (at x = 1/2): 140 / 64
_H0_PEAK_RATE = 1.875  # max |H0'| of the quintic Hermite basis (at x = 1/2): 30 / 16
_H2_PEAK_SLOPE = 0.067  # max |H2'| of the quintic Hermite basis (near x = 0.14)

# -- the file, declared once ----------------------------------------------------------------------------------

_MODEL = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False, strict=True)


def _key(default: Any = ..., unit: str = "", doc: str = "", **bounds: Any) -> Any:
    return Field(default, description=doc, json_schema_extra={"unit": unit} if unit else None, **bounds)


_POS = {"ge": -POSITION_BOUND, "le": POSITION_BOUND}


class _Segment(BaseModel):
    model_config = _MODEL


class HoldSegment(_Segment):
    type: Literal["hold"]
    seconds: float = _key(unit="s", doc="how long the reference rests", gt=0.0, le=MAX_SEGMENT_S)


class RampSegment(_Segment):
    type: Literal["ramp"]
    to: float = _key(unit="m", doc="the position ramped to", **_POS)
    velocity: float = _key(unit="m/s", doc="velocity bound", gt=0.0, le=2.0)
    acceleration: float | None = _key(
        None, unit="m/s^2", doc="acceleration bound (default: the program's)", gt=0.0, le=100.0
    )


class HomeSegment(_Segment):
    type: Literal["home"]
    velocity: float | None = _key(
        None, unit="m/s", doc="velocity bound (default: program.stop_velocity)", gt=0.0, le=2.0
    )


class _Cyclic(_Segment):
    cycles: int | None = _key(None, unit="cycles", doc="how many periods", ge=1, le=1_000_000)
    seconds: float | None = _key(None, unit="s", doc="how long", gt=0.0, le=MAX_SEGMENT_S)
    offset: float | None = _key(None, unit="m", doc="centre (default: where the segment starts)", **_POS)
    blend: float | None = _key(None, unit="s", doc="fade in and out", ge=MIN_BLEND, le=60.0)

    @model_validator(mode="after")
    def _one_length(self) -> _Cyclic:
        if (self.cycles is None) == (self.seconds is None):
            raise ValueError("give cycles or seconds (exactly one)")
        return self


class SineSegment(_Cyclic):
    type: Literal["sine"]
    amplitude: float = _key(unit="m", doc="amplitude", **_POS)
    frequency: float = _key(unit="Hz", doc="frequency", gt=0.0, le=100.0)


class SquareSegment(_Cyclic):
    type: Literal["square"]
    amplitude: float = _key(unit="m", doc="amplitude", **_POS)
    frequency: float = _key(unit="Hz", doc="frequency", gt=0.0, le=100.0)
    prefilter: float = _key(20.0, unit="rad/s", doc="pole of the 4th-order prefilter", gt=0.0, le=2000.0)


_Pair = Annotated[list[float], Field(min_length=2, max_length=2)]


class MultiSineSegment(_Cyclic):
    type: Literal["multisine"]
    components: list[_Pair] = _key(
        unit="[m, Hz] pairs", doc="amplitude and frequency of each sine", min_length=1, max_length=32
    )

    @model_validator(mode="after")
    def _pairs(self) -> MultiSineSegment:
        bad = [
            f"components[{i}] = {[a, f]!r}"
            for i, (a, f) in enumerate(self.components)
            if not (abs(a) <= POSITION_BOUND and 0.0 < f <= 100.0)
        ]
        if bad:
            raise ValueError(
                ", ".join(bad) + f": expected [amplitude m in [-{POSITION_BOUND:g}, {POSITION_BOUND:g}], "
                "frequency Hz in (0, 100]]"
            )
        return self


class ChirpSegment(_Segment):
    type: Literal["chirp"]
    amplitude: float = _key(unit="m", doc="amplitude", **_POS)
    f0: float = _key(unit="Hz", doc="start frequency", gt=0.0, le=100.0)
    f1: float = _key(unit="Hz", doc="end frequency", gt=0.0, le=100.0)
    sweep: float = _key(unit="s", doc="sweep time", gt=0.0, le=MAX_SEGMENT_S)
    seconds: float | None = _key(None, unit="s", doc="how long (default: the sweep)", gt=0.0, le=MAX_SEGMENT_S)
    offset: float | None = _key(None, unit="m", doc="centre (default: where the segment starts)", **_POS)
    blend: float | None = _key(None, unit="s", doc="fade in and out", ge=MIN_BLEND, le=60.0)

    @model_validator(mode="after")
    def _within_the_sweep(self) -> ChirpSegment:
        # Past its sweep a chirp holds f1: the rate of its frequency drops to 0 there, a jump in acceleration.
        if self.seconds is not None and self.seconds > self.sweep:
            raise ValueError(
                f"seconds = {self.seconds!r} is longer than the sweep = {self.sweep!r} s (at most the sweep)"
            )
        return self


class DriveSegment(_Segment):
    type: Literal["drive"]
    file: str = _key(unit="path", doc="CSV (t,position) or Parquet, relative to the program file", min_length=1)
    cutoff: float = _key(10.0, unit="Hz", doc="zero-phase low-pass corner of the resampling", gt=0.0, le=200.0)
    offset: float | None = _key(
        None, unit="m", doc="added to the file's positions (default: the drive starts where the segment does)", **_POS
    )
    blend: float = _key(0.25, unit="s", doc="fade in and out", ge=MIN_BLEND, le=60.0)


class RepeatSegment(_Segment):
    type: Literal["repeat"]
    count: int = _key(unit="times", doc="how many times the block is played", ge=1, le=MAX_REPEAT)
    segments: list[Segment] = _key(doc="the block", min_length=1, max_length=MAX_SEGMENTS)


Segment = Annotated[
    HoldSegment
    | RampSegment
    | HomeSegment
    | SineSegment
    | SquareSegment
    | MultiSineSegment
    | ChirpSegment
    | DriveSegment
    | RepeatSegment,
    Field(discriminator="type"),
]
RepeatSegment.model_rebuild()


class ProgramHeader(_Segment):
    name: str = _key(doc="the program's name", min_length=1, max_length=200)
    description: str = _key("", doc="what it is for", max_length=2000)
    home: float = _key(0.0, unit="m", doc="where stop and home go", **_POS)
    stop_velocity: float = _key(0.01, unit="m/s", doc="velocity bound of stop and home", gt=0.0, le=2.0)
    acceleration: float = _key(0.5, unit="m/s^2", doc="acceleration bound of ramps, home, stop", gt=0.0, le=100.0)


class ProgramFile(_Segment):
    program: ProgramHeader
    segments: list[Segment] = _key(doc="what is played", min_length=1, max_length=MAX_SEGMENTS)


_MODELS: dict[str, type[BaseModel]] = {
    "hold": HoldSegment,
    "ramp": RampSegment,
    "home": HomeSegment,
    "sine": SineSegment,
    "square": SquareSegment,
    "multisine": MultiSineSegment,
    "chirp": ChirpSegment,
    "drive": DriveSegment,
    "repeat": RepeatSegment,
}


def _unit(model: type[BaseModel] | None, key: str) -> str:
    if model is None or key not in model.model_fields:
        return ""
    extra = model.model_fields[key].json_schema_extra
    unit = extra.get("unit") if isinstance(extra, dict) else None
    return f" [{unit}]" if isinstance(unit, str) else ""


def _shown_value(v: Any) -> str:
    """A value from the file as a message shows it: a number as it is, a string cut to 40 characters, anything
    else by its type (a table or a long array is not echoed)."""
    if isinstance(v, bool | int | float | list | dict):
        text = repr(v)
        if isinstance(v, list | dict) and len(text) > 40:
            return f"a {type(v).__name__} of {len(v)}"
        return text if len(text) <= 40 else f"{text[:20]}... ({len(text)} digits)"
    if isinstance(v, str):
        return repr(v) if len(v) <= 40 else f"{v[:40]!r}... ({len(v)} characters)"
    return f"a {type(v).__name__}"


def _problem(e: Any) -> str:
    """One pydantic error as ``segments[3] (sine): frequency = -1.0: must be > 0 [Hz]``."""
    where: list[str] = []
    model: type[BaseModel] | None = ProgramFile
    key = ""
    loc = list(e["loc"])
    i = 0
    while i < len(loc):
        part = loc[i]
        if isinstance(part, int):
            where[-1] += f"[{part}]"
            if i + 1 < len(loc) and loc[i + 1] in _MODELS and where[-1].endswith(f"[{part}]"):
                model = _MODELS[str(loc[i + 1])]
                where[-1] += f" ({loc[i + 1]})"
                i += 1
            key = ""
        elif part == "program" and model is ProgramFile:
            where.append("program")
            model = ProgramHeader
        elif model is not None and str(part) in model.model_fields and i + 1 < len(loc):
            where.append(str(part))
        else:
            key = str(part)
            if i + 1 < len(loc) and isinstance(loc[i + 1], int):
                key += f"[{loc[i + 1]}]"
                i += 1
            if i + 1 < len(loc):
                key += "." + ".".join(str(p) for p in loc[i + 1 :])
            break
        i += 1
    head = ".".join(where)
    kind = e["type"]
    if kind == "extra_forbidden":
        known = ", ".join(sorted(model.model_fields)) if model is not None else ""
        return f"{head or 'file'}: unknown key {key!r} (known keys here: {known})"
    if kind == "missing":
        return f"{head or 'file'}: missing key {key!r}{_unit(model, key.split('[')[0])}"
    if kind == "union_tag_not_found":
        return f"{head}: missing key 'type' (one of {', '.join(SEGMENT_TYPES)})"
    if kind == "union_tag_invalid":
        tag = (e.get("ctx") or {}).get("tag", e["input"])
        return f"{head}: type = {tag!r}: expected one of {', '.join(SEGMENT_TYPES)}"
    msg = str(e["msg"]).removeprefix("Value error, ").replace("Input should be", "must be")
    value = "" if kind in ("value_error",) else f" = {_shown_value(e['input'])}"
    if not key:
        return f"{head}: {msg}"
    text = f"{key}{value}: {msg}{_unit(model, key.split('[')[0])}"
    return f"{head}: {text}" if head else text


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
    p = Path(path)
    name = shown or str(p)
    try:
        data = read_bounded(p, max_bytes=MAX_DRIVE_BYTES, what="drive file", shown=name, nofollow=True)
    except InputFileError as err:
        raise ProgramError(str(err)) from err
    if p.suffix.lower() in (".parquet", ".pq"):
        t, y = _read_parquet(data, name)
    else:
        t, y = _read_csv(data, name)
    return dataclasses.replace(check_drive(t, y, name), sha256=hashlib.sha256(data).hexdigest())


def _read_csv(data: bytes, name: str) -> tuple[np.ndarray, np.ndarray]:
    long = _LONG_LINE.search(data)  # before the csv module makes a field of each of 60 million commas
    if long is not None:
        line = data.count(b"\n", 0, long.start()) + 1
        raise ProgramError(f"{name}: line {line} is longer than {MAX_CSV_LINE} bytes (a row is 't,position')")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as err:
        raise ProgramError(f"{name}: not UTF-8 text (at byte {err.start})") from err
    t: list[float] = []
    y: list[float] = []
    try:
        rows = csv.reader(io.StringIO(text))
        header = [h.strip() for h in next(rows, [])]
        if header != ["t", "position"]:
            raise ProgramError(
                f"{name}: line 1 is not the header 't,position' (s, m): {len(header)} field(s), not those names"
            )
        for n, row in enumerate(rows, start=2):
            if not row or all(not c.strip() for c in row):
                continue
            if len(t) >= MAX_DRIVE_ROWS:
                raise ProgramError(f"{name}: more than {MAX_DRIVE_ROWS} rows (the bound)")
            if len(row) != 2:
                raise ProgramError(f"{name}: line {n}: {len(row)} fields, expected 2 (t, position)")
            for k, (col, out) in enumerate((("t", t), ("position", y))):
                try:
                    out.append(float(row[k]))
                except ValueError as err:
                    raise ProgramError(f"{name}: line {n}: {col} (field {k + 1}) is not a number") from err
    except csv.Error as err:  # a NUL, an unterminated quote, a field over the csv module's limit
        raise ProgramError(f"{name}: not CSV at line {rows.line_num}: {err}") from err
    return np.asarray(t, dtype=float), np.asarray(y, dtype=float)


def _read_parquet(data: bytes, name: str) -> tuple[np.ndarray, np.ndarray]:
    import pyarrow as pa
    import pyarrow.parquet as pq

    try:
        source = pa.BufferReader(data)
        meta = pq.read_metadata(source)
        if meta.num_rows > MAX_DRIVE_ROWS:
            raise ProgramError(f"{name}: {meta.num_rows} rows, above the bound {MAX_DRIVE_ROWS}")
        table = pq.read_table(pa.BufferReader(data), columns=["t", "position"])
    except ProgramError:
        raise
    except (OSError, KeyError, pa.ArrowException) as err:
        raise ProgramError(f"{name}: not a Parquet file with columns t and position ({type(err).__name__})") from err
    try:
        return (
            np.asarray(table.column("t").to_numpy(), dtype=float),
            np.asarray(table.column("position").to_numpy(), dtype=float),
        )
    except (TypeError, ValueError, pa.ArrowException) as err:
        raise ProgramError(f"{name}: columns t and position must be numbers ({type(err).__name__})") from err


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
        raise ProgramError(f"{source}: " + ("\n  " if len(problems) > 1 else "") + "\n  ".join(problems))
    return DriveSeries(t.copy(), y.copy(), source)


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


def _s7_integral(x: float) -> float:
    """Integral of the 7th-order smoothstep from 0 to x in [0, 1] (= 1/2 at 1)."""
    return x**5 * (7.0 - 14.0 * x + 10.0 * x * x - 2.5 * x**3)


class _Piece:
    """One timed part of a compiled program: ``eval(tau)`` for tau in [0, duration], local time."""

    duration: float = 0.0
    segment: int = 0  # top-level segment index
    label: str = ""
    cycles: int = 0  # N of a cyclic segment given in cycles (0: not counted)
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

    def as_dict(self) -> dict[str, Any]:
        return {
            "segment": self.index + 1,
            "segments": self.count,
            "name": self.name,
            "cycles_done": self.cycles_done,
            "cycles": self.cycles,
            "seconds_left": self.seconds_left,
            "held": self.held,
            "done": self.done,
        }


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
        self.end_s = self.starts[-1] + self.pieces[-1].duration
        self.final: Ref = self.pieces[-1].end
        self.peak = max(max(abs(p.low), abs(p.high)) for p in self.pieces)
        self.top_frequency = max(p.top_frequency for p in self.pieces)
        self._i = 0
        self._w = -1

    # -- the loop's call ---------------------------------------------------------------------------------------
    def eval(self, t: float) -> Ref:
        if not self.warps:
            return self._at(t)
        s, s1, s2, s3 = self._time(t)
        r, r1, r2, r3 = self._at(s)
        return r, r1 * s1, r2 * s1 * s1 + r1 * s2, r3 * s1 * s1 * s1 + 3.0 * r2 * s1 * s2 + r1 * s3

    def _at(self, s: float) -> Ref:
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
        piece = self.pieces[self._piece_at(s)]
        return max(MIN_BRAKE, _S7_PEAK_RATE * piece.velocity_bound / self.acceleration)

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
        if state is None:
            held = self.hold_at(t_now)
            t_rest = max(t_now, held.warps[-1].end)
            brake = _Follow(held, t_now, t_rest - t_now)
            return _stop_pieces(
                t_now, brake, self.home, self.stop_velocity, self.acceleration, self.program, self.count
            )
        return stop_reference(
            t_now,
            state,
            home=self.home,
            stop_velocity=self.stop_velocity,
            acceleration=self.acceleration,
            program=self.program,
            count=self.count,
        )

    def _with(self, **changes: Any) -> ProgramReference:
        kw: dict[str, Any] = {
            "program": self.program,
            "count": self.count,
            "home": self.home,
            "stop_velocity": self.stop_velocity,
            "acceleration": self.acceleration,
            "warps": self.warps,
            "stopping": self.stopping,
        }
        kw.update(changes)
        return ProgramReference(self.pieces, self.starts, **kw)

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
        )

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
    piece = _Follow(ref, 0.0, duration)
    piece.label = getattr(ref, "name", name)
    piece.top_frequency = ref.top_frequency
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


# -- the program and its compilation -----------------------------------------------------------------------------


@dataclass(frozen=True)
class Program:
    """A validated program file, with its drive files read (by resolved path)."""

    header: ProgramHeader
    segments: tuple[Any, ...]
    drives: tuple[tuple[str, DriveSeries], ...] = ()
    source: str = "<program>"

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
        c.emit(self.segments, y0, "", 0, top=True)
        if c.problems:
            raise ProgramError(f"{self.source}: " + ("\n  " if len(c.problems) > 1 else "") + "\n  ".join(c.problems))
        if not c.pieces:
            c.add(_Rest(y0, 0.0), 0, "segments[0]")
        h = self.header
        return ProgramReference(
            c.pieces,
            c.starts,
            program=h.name,
            count=len(self.segments),
            home=h.home,
            stop_velocity=h.stop_velocity,
            acceleration=h.acceleration,
        )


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
                    y_in = y
                    y = self.emit(s.segments, y, f"{label}.", depth + 1, seg=index)
                    if self.too_many or self.problems:
                        break
                    # from its second play on, a block starts where it ended: one that does not end there
                    # again walks the reference by as much each time
                    if k == 1 and abs(y - y_in) > REPEAT_WALK:
                        walk = (y - y_in) * 1e3
                        self.problems.append(
                            f"{label}: each play of the block ends {walk:+.3f} mm from where it started, so its "
                            f"{s.count} repeats would walk the reference {walk * (s.count - 1):+.3f} mm; a block "
                            f"must end within {REPEAT_WALK * 1e3:g} mm of where it starts (a drive file that returns "
                            "to its first position, an offset, or an absolute ramp at the block's end)"
                        )
                        break
                continue
            key = (id(s), y)
            cached = self.cache.get(key)
            if cached is None:
                cached = self.build(s, y, label)
                self.cache[key] = cached
            for p in cached:
                self.add(p, index, label)
            if cached:
                y = cached[-1].end[0]
        return y

    def build(self, s: Any, y: float, label: str) -> list[_Piece]:
        h = self.program.header
        try:
            return self._build(s, y, h)
        except _Refused as err:
            self.problems.append(f"{label}: {err}")
            return []

    def _build(self, s: Any, y: float, h: ProgramHeader) -> list[_Piece]:
        if s.type == "hold":
            return [_Rest(y, s.seconds)]
        if s.type == "ramp":
            return [_Ramp(y, s.to, s.velocity, s.acceleration or h.acceleration)] if s.to != y else []
        if s.type == "home":
            return [_Ramp(y, h.home, s.velocity or h.stop_velocity, h.acceleration)] if h.home != y else []
        if s.type == "drive":
            return [self._drive(s, y)]
        pieces: list[_Piece] = []
        off = y if s.offset is None else s.offset
        if abs(off - y) > 1e-12:
            approach = _Ramp(y, off, h.stop_velocity, h.acceleration)
            approach.label = ""
            pieces.append(approach)
        pieces.append(self._cyclic(s, off))
        return pieces

    def _cyclic(self, s: Any, off: float) -> _Piece:
        inner: Trajectory
        add = off
        if s.type == "sine":
            inner, f, amp = Sine(s.amplitude, s.frequency, off), s.frequency, abs(s.amplitude)
            add = 0.0
            vb, top = amp * 2.0 * math.pi * f, f
        elif s.type == "square":
            inner, f, amp = Square(s.amplitude, s.frequency, s.prefilter), s.frequency, abs(s.amplitude)
            vb, top = 0.45 * amp * s.prefilter, s.prefilter / (2.0 * math.pi)
        elif s.type == "multisine":
            inner = MultiSine(tuple((float(a), float(fr)) for a, fr in s.components))
            f = min(fr for _, fr in s.components)
            amp = sum(abs(a) for a, _ in s.components)
            vb = sum(abs(a) * 2.0 * math.pi * fr for a, fr in s.components)
            top = max(fr for _, fr in s.components)
        else:  # chirp
            inner, f, amp = Chirp(s.amplitude, s.f0, s.f1, s.sweep), s.f0, abs(s.amplitude)
            vb, top = amp * 2.0 * math.pi * max(s.f0, s.f1), max(s.f0, s.f1)
        cycles = getattr(s, "cycles", None)
        duration = cycles / f if cycles is not None else (s.seconds if s.seconds is not None else s.sweep)
        if duration > MAX_SEGMENT_S:
            raise _Refused(f"lasts {duration:g} s, above the bound {MAX_SEGMENT_S:g} s")
        blend = s.blend if s.blend is not None else max(MIN_BLEND, min(1.0 / f, 0.25 * duration, 2.0))
        if 2.0 * blend > duration:
            raise _Refused(f"blend = {blend!r}: fading in and out takes more than the segment's {duration:g} s")
        p = _Shaped(inner.eval, add, off, off, blend, duration)
        p.cycles = cycles or 0
        p.period = 1.0 / f
        p.velocity_bound = vb + _S7_PEAK_RATE * amp / blend
        p.low, p.high = off - amp, off + amp
        p.top_frequency = top
        return p

    def _drive(self, s: Any, y: float) -> _Piece:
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
    raw: Any,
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
        lines = [_problem(e) for e in err.errors(include_url=False)]
        raise ProgramError(f"{shown}: " + ("\n  " if len(lines) > 1 else "") + "\n  ".join(lines)) from err
    problems = _nesting(model.segments, "", 0)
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
        raise ProgramError(f"{shown}: " + ("\n  " if len(problems) > 1 else "") + "\n  ".join(problems))
    return Program(model.program, tuple(model.segments), tuple(sorted(have.items())), source)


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
    is read as given (library use). Either way files are read bounded (:func:`drivers.config_model.read_bounded`): regular files
    only, their size from the open descriptor. Messages name the program as given, never the file's text."""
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


# -- the check before it is armed ------------------------------------------------------------------------------


def program_limits(
    safety: SafetyLimits, nominal: PlantParams, source: str = "", margin: float = 1.5, position_allowance: float = 0.002
) -> Limits:
    """The envelope a program is checked against: the supervisor's ``[safety]`` limits alone (each labelled
    ``safety.<key> of <source>``), with ``margin`` on the predicted peaks and ``position_allowance`` [m] on each
    side of the position limits; velocity is bounded by what the plant can do (:func:`check_program`)."""
    # The base is the widest each [safety] key may be, labelled with that key, so every limit carries the
    # key it came from whether or not the rig's value is tighter than the bound.
    where = f" of {source}" if source else ""
    base = Limits(
        position_min=-POSITION_BOUND,
        position_max=POSITION_BOUND,
        pressure_max=40e6,
        command_max=10.0,
        velocity_max=10.0,
        margin=margin,
        position_allowance=position_allowance,
        labels=tuple(
            (name, f"safety.{key}{where}")
            for name, key in (
                ("command_max", "command_limit"),
                ("command_rate_max", "command_rate_limit"),
                ("position_max", "position_max"),
                ("position_min", "position_min"),
                ("pressure_max", "pressure_max"),
            )
        ),
    )
    return supervisor_limits(safety, nominal, base, source)


@dataclass(frozen=True)
class SegmentCheck:
    """What a segment takes on the nominal model: its label, program time span and predicted peaks."""

    label: str
    start: float
    end: float
    velocity: float  # peak |y'| m/s
    acceleration: float  # peak |y''| m/s^2
    pressure: float  # peak |P_L| Pa
    command: float  # peak |u| V


def piece_samples(piece: _Piece, rate: float) -> int:
    """Samples :func:`sample_piece` takes of ``piece`` at ``rate`` (its end included)."""
    return max(1, math.ceil(piece.duration * rate - 1e-9)) + 1


def sample_piece(
    piece: _Piece, rate: float, first: int = 0, count: int | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """``(tau, ref)`` of a piece at ``rate`` [Hz], its end included (ref rows ``(y, y', y'', y''')``); with
    ``first``/``count``, those samples only (the check takes a long piece in blocks)."""
    n = piece_samples(piece, rate)
    stop = n if count is None else min(n, first + count)
    tau = np.minimum(np.arange(first, stop) / rate, piece.duration)
    flat = np.fromiter(itertools.chain.from_iterable(map(piece.eval, tau.tolist())), float, 4 * tau.size)
    return tau, flat.reshape(-1, 4)


def _predict_blocks(piece: _Piece, nominal: PlantParams, rate: float) -> tuple[Prediction, float]:
    """The prediction of a piece and its peak |acceleration|, block by block (a sample of overlap, so the slew
    across a block's edge is seen): memory bounded by :data:`CHECK_BLOCK`, not by the piece's length."""
    n = piece_samples(piece, rate)
    pred: Prediction | None = None
    acc = 0.0
    first = 0
    while True:
        tau, rows = sample_piece(piece, rate, first, CHECK_BLOCK)
        part = predict_tracking(tau, rows, nominal, rate)
        acc = max(acc, float(np.max(np.abs(rows[:, 2]))))
        pred = part if pred is None else _worse(pred, part)
        if first + tau.size >= n:
            return pred, acc
        first += tau.size - 1


def _worse(a: Prediction, b: Prediction) -> Prediction:
    """The envelope of two predictions: each peak the larger, with its time."""
    pressure, t_pressure = max((a.pressure, a.t_pressure), (b.pressure, b.t_pressure), key=lambda x: x[0])
    command, t_command = max((a.command, a.t_command), (b.command, b.t_command), key=lambda x: x[0])
    slew, t_slew = max((a.slew, a.t_slew), (b.slew, b.t_slew), key=lambda x: x[0])
    return Prediction(
        (min(a.position[0], b.position[0]), max(a.position[1], b.position[1])),
        max(a.velocity, b.velocity),
        pressure,
        command,
        t_pressure,
        t_command,
        slew,
        t_slew,
    )


def check_program(ref: ProgramReference, limits: Limits, nominal: PlantParams, rate: float) -> list[SegmentCheck]:
    """Refuse a program that leaves ``limits`` or the plant's capability on the nominal model.

    Each distinct segment is sampled at ``rate`` and checked like an ``hild excite`` profile (exact tracking:
    position with allowance, velocity, load pressure, command and slew, with the margin), and against what the
    plant can do at all (velocity from the flow at supply pressure, acceleration from the force); so are the
    program's stop (``stop_velocity``, ``acceleration``) and its home. Raises :class:`ProgramLimitError` listing
    every problem with the segment named; returns the per-segment peaks when it fits."""
    m = limits.margin
    v_cap = velocity_capability(nominal, limits)
    a_cap = acceleration_capability(nominal, limits)
    u_cap = min(limits.command_max, float(nominal.u_max))
    p_cap = min(limits.pressure_max, float(nominal.P_s))
    v_why = f"the no-load flow at P_s = {float(nominal.P_s) / 1e6:g} MPa with {u_cap:g} V, over A"
    a_why = f"A x {p_cap / 1e6:.3g} MPa over m = {float(nominal.m):g} kg"
    problems: list[str] = []
    out: list[SegmentCheck] = []
    seen: dict[int, tuple[float, float, float, float, list[str]]] = {}
    distinct = {id(p): p for p in ref.pieces}
    samples = sum(piece_samples(p, rate) for p in distinct.values())
    if samples > MAX_CHECK_SAMPLES:
        raise ProgramError(
            f"program {ref.program!r}: its {len(distinct)} distinct segment(s) take {samples} samples to check at "
            f"{rate:g} Hz ({samples / rate:.0f} s), above the bound of {MAX_CHECK_SAMPLES} "
            f"({MAX_CHECK_SAMPLES / rate:.0f} s at this rate; a repeat block that ends where it starts counts once)"
        )
    repeats: dict[tuple[str, str], int] = {}
    for piece, t0 in zip(ref.pieces, ref.starts, strict=True):
        found = seen.get(id(piece))
        if found is None:
            pred, acc = _predict_blocks(piece, nominal, rate)
            lines = limit_problems(pred, limits, nominal)
            if pred.velocity * m > v_cap:
                lines.append(
                    f"velocity {pred.velocity:.4g} m/s x margin {m:g} exceeds what the plant can do, "
                    f"{v_cap:.4g} m/s ({v_why})"
                )
            if acc * m > a_cap:
                lines.append(
                    f"acceleration {acc:.4g} m/s^2 x margin {m:g} exceeds what the plant can do, "
                    f"{a_cap:.4g} m/s^2 ({a_why})"
                )
            found = (pred.velocity, acc, pred.pressure, pred.command, lines)
            seen[id(piece)] = found
            for line in lines:  # one line per distinct problem of a segment, however often it is repeated
                key = (piece.label, _NUMBER.sub("#", line))
                if key in repeats:
                    repeats[key] += 1
                    continue
                repeats[key] = 1
                problems.append(f"{piece.label} (starts at t = {t0:.3f} s; times are from its start): {line}")
        out.append(SegmentCheck(piece.label, t0, t0 + piece.duration, *found[:4]))
    h_v, h_a = ref.stop_velocity, ref.acceleration
    if h_v * m > min(v_cap, limits.velocity_max):
        why = v_why if v_cap <= limits.velocity_max else limits.label("velocity_max")
        problems.append(
            f"program.stop_velocity = {h_v:g} m/s x margin {m:g} exceeds {min(v_cap, limits.velocity_max):.4g} m/s "
            f"({why})"
        )
    if h_a * m > a_cap:
        problems.append(f"program.acceleration = {h_a:g} m/s^2 x margin {m:g} exceeds {a_cap:.4g} m/s^2 ({a_why})")
    lo, hi = limits.position_min + limits.position_allowance, limits.position_max - limits.position_allowance
    if not lo <= ref.home <= hi:
        problems.append(
            f"program.home = {ref.home * 1e3:+.2f} mm is outside {limits.label('position_min')} .. "
            f"{limits.label('position_max')} less the allowance: {lo * 1e3:+.2f} .. {hi * 1e3:+.2f} mm"
        )
    if problems:
        more = sum(n - 1 for n in repeats.values())
        tail = f"\n  (and {more} more of the same kind in the repeats of these segments)" if more else ""
        raise ProgramLimitError(
            f"program {ref.program!r} leaves the limits on the nominal model:\n  " + "\n  ".join(problems) + tail
        )
    return out
