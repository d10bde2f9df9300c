"""The test program's file, declared once: its segments and header as pydantic models, and their errors in the
program's words (``segments[3] (sine): frequency = -1.0: must be > 0 [Hz]``).

A program is a TOML file (the shipped ones in ``configs/programs/``)::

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

Every segment but ``home``, ``drive`` and ``repeat`` takes ``mode = "position"`` (the default) or ``"force"``: a
force segment's values are newtons (``to``, ``amplitude``, ``offset``: N; a ramp's ``velocity``: N/s and
``acceleration``: N/s^2) and the force law plays it (docs/control.md, "Programs in force and position"). The
program's ``force_rate`` and ``force_acceleration`` are the force's ``stop_velocity`` and ``acceleration``.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal, get_args

from pydantic import BaseModel, ConfigDict, Discriminator, Field, Tag, ValidationInfo, field_validator, model_validator

from hild.model.peakvalley import MAX_FACTOR
from hild.model.trajectories import (
    MAX_TRANSIENT_STEPS,
    Square,
    filtered_waypoints,
    settling_window,
    square_prefilter_floor,
)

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
#: A repeat block must end within this of where it starts [m], or each repeat would walk the reference.
REPEAT_WALK = 1e-6
#: Shortest fade of a cyclic or drive segment [s].
MIN_BLEND = 0.01
#: |position| any program names [m] (the envelope check narrows it to the rig's limits).
POSITION_BOUND = 0.5
#: |force| any program names [N] (the check narrows it to the rig's ``[safety] force_max``, itself at most this),
#: the steepest force rate [N/s] and force acceleration [N/s^2] a segment may ask for.
FORCE_BOUND = 1e7
FORCE_RATE_MAX = 1e7
FORCE_ACCELERATION_MAX = 1e9
#: What a segment controls, and the segment types that may control the force.
MODES = ("position", "force")
FORCE_TYPES = ("hold", "ramp", "sine", "square", "multisine", "chirp")
#: The segments a scenario's ``[trajectories.NAME]`` table may be (validated with ``context=OPEN``), and the most
#: waypoints one holds.
TRAJECTORY_TYPES = ("sine", "square", "multisine", "chirp", "waypoints")
OPEN = {"open": True}
MAX_WAYPOINTS = 100_000

# -- the models ----------------------------------------------------------------------------------

_MODEL = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False, strict=True)


def _key(default: Any = ..., unit: str = "", doc: str = "", **bounds: Any) -> Any:
    return Field(default, description=doc, json_schema_extra={"unit": unit} if unit else None, **bounds)


_POS = {"ge": -POSITION_BOUND, "le": POSITION_BOUND}
_FORCE = {"ge": -FORCE_BOUND, "le": FORCE_BOUND}
_MODE_DOC = "what the segment controls: position (its values in m) or force (in N)"


def _mode_key() -> Any:
    return _key("position", doc=_MODE_DOC)


def _position_only(why: str) -> Any:
    return _key("position", doc=f"position only: {why}")


class _Segment(BaseModel):
    model_config = _MODEL


class HoldSegment(_Segment):
    type: Literal["hold"]
    mode: Literal["position", "force"] = _mode_key()
    seconds: float = _key(unit="s", doc="how long the reference rests", gt=0.0, le=MAX_SEGMENT_S)


class RampSegment(_Segment):
    type: Literal["ramp"]
    mode: Literal["position", "force"] = _mode_key()
    to: float = _key(unit="m", doc="the position ramped to", **_POS)
    velocity: float = _key(unit="m/s", doc="velocity bound", gt=0.0, le=2.0)
    acceleration: float | None = _key(
        None, unit="m/s^2", doc="acceleration bound (default: the program's)", gt=0.0, le=100.0
    )


class HomeSegment(_Segment):
    type: Literal["home"]
    mode: Literal["position"] = _position_only("home is the program's home position, reached in position control")
    velocity: float | None = _key(
        None, unit="m/s", doc="velocity bound (default: program.stop_velocity)", gt=0.0, le=2.0
    )


class _Cyclic(_Segment):
    mode: Literal["position", "force"] = _mode_key()
    cycles: int | None = _key(None, unit="cycles", doc="how many periods", ge=1, le=1_000_000)
    seconds: float | None = _key(None, unit="s", doc="how long", gt=0.0, le=MAX_SEGMENT_S)
    offset: float | None = _key(None, unit="m", doc="centre (default: where the segment starts)", **_POS)
    blend: float | None = _key(None, unit="s", doc="fade in and out", ge=MIN_BLEND, le=60.0)

    @model_validator(mode="after")
    def _one_length(self, info: ValidationInfo) -> _Cyclic:
        if _open(self, info):
            return self
        if (self.cycles is None) == (self.seconds is None):
            raise ValueError("give cycles or seconds (exactly one)")
        return self


def _open(s: BaseModel, info: ValidationInfo) -> bool:
    """Validated as a scenario's trajectory (``context=OPEN``): the segment plays from t = 0 until the run ends,
    unfaded, so it has no length or fade (and only a sine an offset); ValueError naming what was given."""
    if not (info.context or {}).get("open"):
        return False
    keys = ("cycles", "seconds", "blend") + (() if getattr(s, "type", "") == "sine" else ("offset",))
    given = [k for k in keys if getattr(s, k, None) is not None]
    if getattr(s, "mode", "position") != "position":
        raise ValueError("mode: a scenario's trajectory is a position (its force trajectories are [force_trajectories])")
    if given:
        raise ValueError(
            f"{', '.join(given)}: a scenario's trajectory plays from t = 0 until the run ends, unfaded "
            "(no cycles, seconds or blend; an offset only for a sine)"
        )
    return True


#: The peak/valley detector's default band, in amplitudes: well above the measured position's noise after the
#: moving average (0.04 mm rms over 21 samples is 0.009 mm), well below a sine's swing.
DEFAULT_HYSTERESIS = 0.2


class Compensation(_Segment):
    """Peak/valley compensation of a sine segment (``compensate = true`` takes every default): the command's
    amplitude and mean adapted once per measured cycle (:class:`hild.model.peakvalley.PeakValleyCompensator`)."""

    enabled: bool = _key(True, doc="compensate (false: the table kept, the segment played as written)")
    gain: float = _key(0.5, doc="fraction of the amplitude's error corrected per cycle", gt=0.0, le=1.0)
    mean_gain: float | None = _key(
        None, doc="fraction of the mean's error corrected per cycle (default: gain)", gt=0.0, le=1.0
    )
    max_factor: float = _key(
        2.0, unit="x amplitude", doc="the command's amplitude stays within [1/f, f] times the target's", ge=1.0,
        le=MAX_FACTOR,
    )
    mean_bound: float = _key(
        0.5, unit="x amplitude", doc="the command's mean stays within this of the target's", ge=0.0, le=MAX_FACTOR
    )
    max_step: float = _key(
        0.25, unit="x amplitude", doc="largest change of amplitude or mean per cycle", gt=0.0, le=1.0
    )
    skip: int = _key(1, unit="cycles", doc="cycles after the fade-in not adapted on", ge=0, le=1000)
    hysteresis: float = _key(
        DEFAULT_HYSTERESIS, unit="x amplitude", doc="the detector's band: a turning point is a reversal by this much",
        gt=0.0, lt=1.0,
    )


#: The actions an event takes, and the conditions it watches (exactly one a event).
EVENT_ACTIONS = ("mark", "hold", "stop", "end", "jump")
EVENT_CONDITIONS = ("peak_drift", "valley_drift", "stiffness_drop", "cycles", "seconds", "detector", "input")
#: The rig I/O node's inputs (``RIG_IO``) an ``input`` event watches, as the interlocks read them: the e-stop
#: chain (``IO_EStop``), the guard (``IO_Guard``), the power unit's ready contact (``IO_HpuReady``) and the four
#: spare inputs (``IO_Spare`` bits 0-3); each is a contact, ``closed`` (1) or ``open`` (0).
STATION_INPUTS = ("estop", "guard", "hpu_ready", "spare0", "spare1", "spare2", "spare3")
INPUT_STATES = ("open", "closed")
#: The cycles a ``stiffness_drop`` event's reference stiffness is the mean of (cycles ``after`` to ``after`` + 9).
STIFFNESS_BASELINE = 10
#: Events of one segment.
MAX_EVENTS = 16


class Event(_Segment):
    """A condition checked once per measured cycle of the segment, and the action taken the first time it holds
    (once per play of the segment)."""

    name: str = _key("", doc="named in the event and the archive", max_length=64)
    peak_drift: float | None = _key(
        None, unit="% of amplitude", doc="the peak moved this much from its value at cycle `after`", gt=0.0,
        le=1000.0,
    )
    valley_drift: float | None = _key(
        None, unit="% of amplitude", doc="the valley moved this much from its value at cycle `after`", gt=0.0,
        le=1000.0,
    )
    stiffness_drop: float | None = _key(
        None, unit="% of the reference", doc="the cycle's stiffness (force range over position range) fell this much "
        f"below its mean over cycles `after` to `after` + {STIFFNESS_BASELINE - 1}", gt=0.0, lt=100.0,
    )
    cycles: int | None = _key(None, unit="cycles", doc="the segment has played this many cycles", ge=1, le=1_000_000)
    seconds: float | None = _key(None, unit="s", doc="the segment has played this long", gt=0.0, le=MAX_SEGMENT_S)
    detector: str | None = _key(None, doc="this [[detectors]] entry is tripped", min_length=1, max_length=64)
    input: Literal[STATION_INPUTS] | None = _key(  # type: ignore[valid-type]  # the tuple is the one list
        None, doc="this input of the rig I/O node is in `state`: " + ", ".join(STATION_INPUTS)
    )
    state: Literal[INPUT_STATES] | None = _key(  # type: ignore[valid-type]
        None, doc="the state an input event waits for: open (0) or closed (1)"
    )
    edge: bool = _key(False, doc="an input event fires on a change into `state` only, not while already in it")
    after: int = _key(20, unit="cycles", doc="the cycle a drift or a stiffness drop is measured from", ge=1, le=1_000_000)
    action: Literal["mark", "hold", "stop", "end", "jump"] = _key(doc="what happens: " + ", ".join(EVENT_ACTIONS))
    to: int | None = _key(None, unit="segment", doc="the segment a jump goes to (1: the first)", ge=1, le=MAX_SEGMENTS)

    @model_validator(mode="after")
    def _one_condition(self) -> Event:
        given = [k for k in EVENT_CONDITIONS if getattr(self, k) is not None]
        if len(given) != 1:
            raise ValueError(
                f"give exactly one condition of {', '.join(EVENT_CONDITIONS)} (given: {', '.join(given) or 'none'})"
            )
        if (self.input is None) != (self.state is None):
            raise ValueError("an input event takes `input` and `state` (open or closed), and only an input event does")
        if self.edge and self.input is None:
            raise ValueError("edge = true is an input event's (a change of its input into `state`)")
        if (self.action == "jump") != (self.to is not None):
            raise ValueError("action = 'jump' takes `to` (the segment jumped to), and only a jump does")
        return self

    @property
    def condition(self) -> str:
        return next(k for k in EVENT_CONDITIONS if getattr(self, k) is not None)


class SineSegment(_Cyclic):
    type: Literal["sine"]
    amplitude: float = _key(unit="m", doc="amplitude", **_POS)
    frequency: float = _key(unit="Hz", doc="frequency", gt=0.0, le=100.0)
    compensate: bool | Compensation = _key(False, doc="peak/valley compensation: true, false or a table")
    events: list[Event] = _key([], doc="conditions checked once per cycle, and their actions", max_length=MAX_EVENTS)

    @model_validator(mode="after")
    def _compensable(self, info: ValidationInfo) -> SineSegment:
        if (info.context or {}).get("open") and (self.compensate is not False or self.events):
            raise ValueError("compensate, events: a scenario's trajectory is not a program's segment")
        if self.compensation is not None and not self.amplitude > 0.0:
            unit = "N" if self.mode == "force" else "m"
            raise ValueError(f"compensate: amplitude = {self.amplitude!r} must be > 0 to compensate [{unit}]")
        return self

    @property
    def compensation(self) -> Compensation | None:
        """The compensation in force (None: off)."""
        c = self.compensate
        if c is True:
            return Compensation()
        if isinstance(c, Compensation) and c.enabled:
            return c
        return None


class SquareSegment(_Cyclic):
    type: Literal["square"]
    amplitude: float = _key(unit="m", doc="amplitude", **_POS)
    frequency: float = _key(unit="Hz", doc="frequency", gt=0.0, le=100.0)
    prefilter: float = _key(20.0, unit="rad/s", doc="pole of the 4th-order prefilter", gt=0.0, le=2000.0)

    @model_validator(mode="after")
    def _transient(self) -> SquareSegment:
        steps = Square(self.amplitude, self.frequency, self.prefilter).transient_steps()
        if steps > MAX_TRANSIENT_STEPS:
            raise ValueError(
                f"frequency = {self.frequency:g} Hz through prefilter = {self.prefilter:g} rad/s keeps {steps} edges "
                f"in its transient at once, at most {MAX_TRANSIENT_STEPS} (the loop sums each every cycle): a "
                f"prefilter of at least {square_prefilter_floor(self.frequency):.3g} rad/s, or a lower frequency"
            )
        return self


_Pair = Annotated[list[float], Field(min_length=2, max_length=2)]


class MultiSineSegment(_Cyclic):
    type: Literal["multisine"]
    components: list[_Pair] = _key(
        unit="[m, Hz] pairs", doc="amplitude and frequency of each sine", min_length=1, max_length=32
    )

    @model_validator(mode="after")
    def _pairs(self) -> MultiSineSegment:
        bound, unit = (FORCE_BOUND, "N") if self.mode == "force" else (POSITION_BOUND, "m")
        bad = [
            f"components[{i}] = {[a, f]!r}"
            for i, (a, f) in enumerate(self.components)
            if not (abs(a) <= bound and 0.0 < f <= 100.0)
        ]
        if bad:
            raise ValueError(
                ", ".join(bad) + f": expected [amplitude {unit} in [-{bound:g}, {bound:g}], "
                "frequency Hz in (0, 100]]"
            )
        return self


class ChirpSegment(_Segment):
    type: Literal["chirp"]
    mode: Literal["position", "force"] = _mode_key()
    amplitude: float = _key(unit="m", doc="amplitude", **_POS)
    f0: float = _key(unit="Hz", doc="start frequency", gt=0.0, le=100.0)
    f1: float = _key(unit="Hz", doc="end frequency", gt=0.0, le=100.0)
    sweep: float = _key(unit="s", doc="sweep time", gt=0.0, le=MAX_SEGMENT_S)
    seconds: float | None = _key(None, unit="s", doc="how long (default: the sweep)", gt=0.0, le=MAX_SEGMENT_S)
    offset: float | None = _key(None, unit="m", doc="centre (default: where the segment starts)", **_POS)
    blend: float | None = _key(None, unit="s", doc="fade in and out", ge=MIN_BLEND, le=60.0)

    @model_validator(mode="after")
    def _within_the_sweep(self, info: ValidationInfo) -> ChirpSegment:
        _open(self, info)
        # Past its sweep a chirp holds f1: the rate of its frequency drops to 0 there, a jump in acceleration.
        if self.seconds is not None and self.seconds > self.sweep:
            raise ValueError(
                f"seconds = {self.seconds!r} is longer than the sweep = {self.sweep!r} s (at most the sweep)"
            )
        return self


class WaypointsSegment(_Segment):
    """Each (time, position) waypoint held from its time on, through the prefilter: a scenario's trajectory only."""

    type: Literal["waypoints"]
    points: list[_Pair] = _key(doc="[time s, position m] waypoints", min_length=1, max_length=MAX_WAYPOINTS)
    prefilter: float = _key(20.0, unit="rad/s", doc="pole of the 4th-order prefilter", gt=0.0, le=2000.0)

    @model_validator(mode="after")
    def _positions(self) -> WaypointsSegment:
        bad = [f"points[{i}] = {[t, y]!r}" for i, (t, y) in enumerate(self.points) if not abs(y) <= POSITION_BOUND]
        if bad:
            more = f" (and {len(bad) - 3} more)" if len(bad) > 3 else ""
            bound = f"[-{POSITION_BOUND:g}, {POSITION_BOUND:g}]"
            raise ValueError(", ".join(bad[:3]) + more + f": expected [time s, position m in {bound}]")
        steps = filtered_waypoints([(t, y) for t, y in self.points], self.prefilter).transient_steps()
        if steps > MAX_TRANSIENT_STEPS:
            raise ValueError(
                f"{steps} waypoints within {settling_window(self.prefilter):.3g} s (the transient of prefilter = "
                f"{self.prefilter:g} rad/s), at most {MAX_TRANSIENT_STEPS} (the loop sums each every cycle): space "
                "them further apart, raise the prefilter, or play the series as a drive segment"
            )
        return self


class DriveSegment(_Segment):
    type: Literal["drive"]
    mode: Literal["position"] = _position_only("a drive file is a position series (t,position)")
    file: str = _key(
        unit="path", doc="CSV (t,position) or Parquet, relative to the program file", min_length=1, max_length=4096
    )
    cutoff: float = _key(10.0, unit="Hz", doc="zero-phase low-pass corner of the resampling", gt=0.0, le=200.0)
    offset: float | None = _key(
        None, unit="m", doc="added to the file's positions (default: the drive starts where the segment does)", **_POS
    )
    blend: float = _key(0.25, unit="s", doc="fade in and out", ge=MIN_BLEND, le=60.0)

    @field_validator("file")
    @classmethod
    def _a_file_name(cls, value: str) -> str:
        if "\x00" in value:  # every call of the OS with it raises ValueError
            raise ValueError("a name with a NUL character (\\x00): no file is named so")
        return value


class RepeatSegment(_Segment):
    type: Literal["repeat"]
    count: int = _key(unit="times", doc="how many times the block is played", ge=1, le=MAX_REPEAT)
    segments: list[Segment] = _key(doc="the block", min_length=1, max_length=MAX_SEGMENTS)


# -- force segments: the same segments with their values in newtons ------------------------------------------


class ForceHoldSegment(HoldSegment):
    mode: Literal["force"] = _key(doc=_MODE_DOC)


class ForceRampSegment(RampSegment):
    mode: Literal["force"] = _key(doc=_MODE_DOC)
    to: float = _key(unit="N", doc="the force ramped to", **_FORCE)
    velocity: float = _key(unit="N/s", doc="force rate bound", gt=0.0, le=FORCE_RATE_MAX)
    acceleration: float | None = _key(
        None, unit="N/s^2", doc="bound of the force rate's rate (default: the program's force_acceleration)", gt=0.0,
        le=FORCE_ACCELERATION_MAX,
    )


_F_OFFSET = _key(None, unit="N", doc="mean force (default: where the segment starts)", **_FORCE)


class ForceSineSegment(SineSegment):
    mode: Literal["force"] = _key(doc=_MODE_DOC)
    amplitude: float = _key(unit="N", doc="amplitude", **_FORCE)
    offset: float | None = _F_OFFSET


class ForceSquareSegment(SquareSegment):
    mode: Literal["force"] = _key(doc=_MODE_DOC)
    amplitude: float = _key(unit="N", doc="amplitude", **_FORCE)
    offset: float | None = _F_OFFSET


class ForceMultiSineSegment(MultiSineSegment):
    mode: Literal["force"] = _key(doc=_MODE_DOC)
    components: list[_Pair] = _key(
        unit="[N, Hz] pairs", doc="amplitude and frequency of each sine", min_length=1, max_length=32
    )
    offset: float | None = _F_OFFSET


class ForceChirpSegment(ChirpSegment):
    mode: Literal["force"] = _key(doc=_MODE_DOC)
    amplitude: float = _key(unit="N", doc="amplitude", **_FORCE)
    offset: float | None = _F_OFFSET


#: The union's tag of a force segment: its type and this (a type never has a colon, so no file names one).
_FORCE_TAG = ":force"


def _segment_tag(v: Any) -> str | None:
    """The model a segment table is validated by: its ``type``, and for a force segment (``mode = "force"`` on a
    type that may control the force) its force twin; None without a type (pydantic: missing key 'type')."""
    if isinstance(v, dict):
        kind, mode = v.get("type"), v.get("mode")
    else:
        kind, mode = getattr(v, "type", None), getattr(v, "mode", None)
    if kind is None:
        return None
    if not isinstance(kind, str):
        return "?"  # no type is a number or a list (str() of a 20,000-bit integer raises, too)
    if ":" in kind:
        return "?"  # no tag: its type is said wrong (union_tag_invalid), as any other unknown type
    return kind + _FORCE_TAG if mode == "force" and kind in FORCE_TYPES else kind


Segment = Annotated[
    Annotated[HoldSegment, Tag("hold")]
    | Annotated[RampSegment, Tag("ramp")]
    | Annotated[HomeSegment, Tag("home")]
    | Annotated[SineSegment, Tag("sine")]
    | Annotated[SquareSegment, Tag("square")]
    | Annotated[MultiSineSegment, Tag("multisine")]
    | Annotated[ChirpSegment, Tag("chirp")]
    | Annotated[DriveSegment, Tag("drive")]
    | Annotated[RepeatSegment, Tag("repeat")]
    | Annotated[ForceHoldSegment, Tag("hold" + _FORCE_TAG)]
    | Annotated[ForceRampSegment, Tag("ramp" + _FORCE_TAG)]
    | Annotated[ForceSineSegment, Tag("sine" + _FORCE_TAG)]
    | Annotated[ForceSquareSegment, Tag("square" + _FORCE_TAG)]
    | Annotated[ForceMultiSineSegment, Tag("multisine" + _FORCE_TAG)]
    | Annotated[ForceChirpSegment, Tag("chirp" + _FORCE_TAG)],
    Discriminator(_segment_tag),
]
RepeatSegment.model_rebuild()
#: A segment that is one plain trajectory (and a scenario's ``[trajectories.NAME]`` table); the force segments
#: are subclasses of these.
TrajectorySegment = SineSegment | SquareSegment | MultiSineSegment | ChirpSegment | WaypointsSegment


class ProgramHeader(_Segment):
    name: str = _key(doc="the program's name", min_length=1, max_length=200)
    description: str = _key("", doc="what it is for", max_length=2000)
    home: float = _key(0.0, unit="m", doc="where stop and home go", **_POS)
    stop_velocity: float = _key(0.01, unit="m/s", doc="velocity bound of stop and home", gt=0.0, le=2.0)
    acceleration: float = _key(0.5, unit="m/s^2", doc="acceleration bound of ramps, home, stop", gt=0.0, le=100.0)
    force_rate: float = _key(
        1000.0, unit="N/s", doc="force rate of the way into a force segment (from the measured force)", gt=0.0,
        le=FORCE_RATE_MAX,
    )
    force_acceleration: float = _key(
        5000.0, unit="N/s^2", doc="bound of the force rate's rate: force ramps, the way in, a hold's brake", gt=0.0,
        le=FORCE_ACCELERATION_MAX,
    )


#: Levels of one ``level_crossings`` list; captured windows of one run; the longest pre- or post-trigger [s].
MAX_LEVELS = 64
MAX_CAPTURES = 1000
MAX_CAPTURE_S = 60.0


class Captures(_Segment):
    """Rows kept in a window around each trigger: the fault, each change of the program's segment, or each of the
    program's events of a name or condition (``event``)."""

    on: Literal["event", "fault"] = _key(
        doc="what triggers a capture: event (each change of segment, or the events `event` names) or fault"
    )
    event: str | None = _key(
        None, doc="with on = 'event': each firing of the program's events of this name or condition",
        min_length=1, max_length=64,
    )
    pre: float = _key(0.5, unit="s", doc="rows kept before the trigger", ge=0.0, le=MAX_CAPTURE_S)
    post: float = _key(0.5, unit="s", doc="rows kept after the trigger", ge=0.0, le=MAX_CAPTURE_S)

    @model_validator(mode="after")
    def _event_on_event(self) -> Captures:
        if self.event is not None and self.on != "event":
            raise ValueError(f"event = {self.event[:64]!r} takes on = 'event' (a fault capture has one trigger)")
        return self


class Acquisition(_Segment):
    """What a run stores besides every row (``[acquisition]``), computed from the run's rows after it ended."""

    peak_valley: bool = _key(False, doc="a table of each cycle's peak and valley of the controlled quantity")
    hysteresis: float = _key(
        DEFAULT_HYSTERESIS, unit="x amplitude", doc="the peak/valley detector's band, in the segment's half-range",
        gt=0.0, lt=1.0,
    )
    level_crossings: list[Annotated[float, Field(**_POS)]] = _key(
        [], unit="m", doc="positions whose crossings are tabled", max_length=MAX_LEVELS
    )
    crossing_hysteresis: float = _key(
        1e-5, unit="m", doc="a crossing counts once the position went this far past the level", gt=0.0, le=0.01
    )
    decimate: int | None = _key(None, unit="rows", doc="keep every N-th row", ge=2, le=1_000_000)
    captures: Captures | None = _key(None, doc="rows in a window around each trigger")


class ProgramFile(_Segment):
    program: ProgramHeader
    segments: list[Segment] = _key(doc="what is played", min_length=1, max_length=MAX_SEGMENTS)
    acquisition: Acquisition = _key(Acquisition(), doc="what the run stores besides every row")


#: Each segment model by its union tag (its ``type``; a force segment's: ``sine:force``), and the types in the
#: union's order.
_MODELS: dict[str, type[_Segment]] = {
    get_args(a)[1].tag: get_args(a)[0] for a in get_args(get_args(Segment)[0])
}
SEGMENT_TYPES = tuple(k for k in _MODELS if _FORCE_TAG not in k)
#: A scenario's trajectory tables by their type.
TRAJECTORY_MODELS = {k: m for k, m in {**_MODELS, "waypoints": WaypointsSegment}.items() if k in TRAJECTORY_TYPES}


def shown_type(tag: str) -> str:
    """A union tag as a message names the segment: ``sine``, or ``sine, force`` for a force segment."""
    return tag.replace(_FORCE_TAG, ", force")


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
        try:
            text = repr(v)
        except ValueError:  # an integer longer than Python's decimal repr (more than 4300 digits), or one holding it
            return f"an integer of {v.bit_length()} bits" if isinstance(v, int) else f"a {type(v).__name__} of {len(v)}"
        if isinstance(v, list | dict) and len(text) > 40:
            return f"a {type(v).__name__} of {len(v)}"
        return text if len(text) <= 40 else f"{text[:20]}... ({len(text)} digits)"
    if isinstance(v, str):
        return repr(v) if len(v) <= 40 else f"{v[:40]!r}... ({len(v)} characters)"
    return f"a {type(v).__name__}"


#: Keys whose value is a table (or a list of tables) of its own model: its keys named with that model's.
_SUBTABLES: dict[str, type[BaseModel]] = {
    "compensate": Compensation,
    "events": Event,
    "acquisition": Acquisition,
    "captures": Captures,
}


def problems(errors: list[Any]) -> list[str]:
    """pydantic's errors in the program's words (:func:`_problem`), the ``compensate`` union's two readings of one
    value folded into one: a table's own errors, or "true, false or a table"."""
    out: list[str] = []
    for e in errors:
        loc = list(e["loc"])
        if "compensate" in loc:
            i = loc.index("compensate")
            member = loc[i + 1] if i + 1 < len(loc) else None
            if member == "bool":
                if isinstance(e["input"], dict):
                    continue  # a table: its own errors say what is wrong
                e = {**e, "loc": tuple(loc[: i + 1]), "type": "custom", "msg": "must be true, false or a table"}
            elif member == "Compensation":
                if len(loc) == i + 2:
                    continue  # not a table: said once above
                e = {**e, "loc": tuple(loc[: i + 1] + loc[i + 2 :])}
        out.append(_problem(e))
    return out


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
            if i + 1 == len(loc) and model is Acquisition:  # a list's item: named as a key, with its value
                key = where.pop()
                break
            if i + 1 < len(loc) and loc[i + 1] in _MODELS and where[-1].endswith(f"[{part}]"):
                model = _MODELS[str(loc[i + 1])]
                where[-1] += f" ({shown_type(str(loc[i + 1]))})"
                i += 1
            key = ""
        elif part == "program" and model is ProgramFile:
            where.append("program")
            model = ProgramHeader
        elif model is not None and str(part) in model.model_fields and i + 1 < len(loc):
            where.append(str(part))
            model = _SUBTABLES.get(str(part), model)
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
    if key == "mode" and model is not None and "mode" in model.model_fields and kind == "literal_error":
        doc = model.model_fields["mode"].description or ""
        if doc.startswith("position only: "):  # home, drive: why it is a position move
            return f"{head}: mode = {_shown_value(e['input'])}: must be 'position' ({doc.removeprefix('position only: ')})"
    if kind == "extra_forbidden":
        known = ", ".join(sorted(model.model_fields)) if model is not None else ""
        shown = repr(key) if len(key) <= 40 else f"{key[:40]!r}... ({len(key)} characters)"
        return f"{head or 'file'}: unknown key {shown} (known keys here: {known})"
    if kind == "missing":
        return f"{head or 'file'}: missing key {key!r}{_unit(model, key.split('[')[0])}"
    if kind == "union_tag_not_found":
        return f"{head}: missing key 'type' (one of {', '.join(SEGMENT_TYPES)})"
    if kind == "union_tag_invalid":
        given = e["input"].get("type") if isinstance(e["input"], dict) else None
        tag = (given if isinstance(given, str) else _shown_value(given)) if given is not None else (
            (e.get("ctx") or {}).get("tag", e["input"]))
        return f"{head}: type = {tag!r}: expected one of {', '.join(SEGMENT_TYPES)}"
    msg = str(e["msg"]).removeprefix("Value error, ").replace("Input should be", "must be")
    value = "" if kind in ("value_error",) else f" = {_shown_value(e['input'])}"
    if not key:
        return f"{head}: {msg}"
    text = f"{key}{value}: {msg}{_unit(model, key.split('[')[0])}"
    return f"{head}: {text}" if head else text

