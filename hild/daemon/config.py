"""The daemon's configuration: one TOML file, typed and validated at start-up, unknown keys rejected.

Shipped: ``configs/rig.toml`` (a real rig on can0), ``configs/vcan.toml`` (daemon and ``hild-sim`` on vcan0),
``configs/sim.toml`` (the embedded simulation on the in-process virtual bus). ``hild check-config PATH`` checks one.
Loading is all-or-nothing: a :class:`~hild.errors.ConfigError` lists every problem, naming the key, the value and
the expected type or range, and the daemon touches nothing (no bus is opened) before a config has passed.
No environment variable changes a loaded config (``HILD_CONFIG_DIR`` only moves where shipped names resolve).
A relative path in a config (``control.model = "rig1.toml"``, ``can.dbc``, ``safety.fault_file``...,
:data:`PATH_KEYS` and :data:`NAME_OR_PATH_KEYS`) is read from the config file's own folder, whatever the working
directory; a name without ``.toml`` or ``/`` (``realistic``, ``tuned``) is a shipped file.

Each key is declared once, in the section models below (type, bound, default, unit, meaning); the ``[can]``
section is the driver's own :class:`drivers.can_config.CanConfig` and ``[telemetry]`` is
:class:`hild.telemetry.config.TelemetrySection`. Every float is finite. Safety on every path:

* an empty config runs on the in-process ``virtual`` bus (the driver's default interface): nothing reaches a
  real bus unless the config names it, and a config that does (any interface but ``virtual``: socketcan, pcan,
  kvaser, slcan, gs_usb, vector, serial, socketcand, udp_multicast (tests: in a netns)...) must name the rig's
  own limits,
  :data:`RIG_LIMITS` of ``[safety]`` (no default envelope on a real cylinder) and a ``safety.fault_file``
  (:func:`hild.app.startup.check_latch_named`), and may not set ``reference.autostart = true``;
* ``reference.autostart`` is off unless a config sets it (``hild sim`` turns it on for its own virtual bus);
* every count of cycles is at most :data:`MAX_CYCLES` (10 minutes at 10 kHz: a longer trip or window is a
  check switched off), ``stale_cycles`` at most 1000, ``overrun_streak_trip`` and ``send_failures`` at most
  100,000, ``e2e_window`` at most 1,000,000 (it is a ring of that many entries) and ``e2e_errors`` at most
  ``e2e_window`` (more could never trip).
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
import re
from dataclasses import dataclass, field
from datetime import date, datetime
from pathlib import Path
from typing import Annotated, Any, Literal, Self

from pydantic import Field, ValidationError, field_validator, model_validator

from drivers.can_config import CanConfig
from hild import paths
from hild.configcore import field_table, problems, unit
from hild.daemon.hydraulics import HYDRAULICS_MODES
from hild.daemon.interlocks import GUARD_ACTIONS
from hild.errors import ConfigError
from hild.host.runstate import lock_file_of, run_file_of
from hild.model import controllers
from hild.model.gains import GainSet, load_gains
from hild.model.scenario import Scenario, load_scenario
from hild.tables import Section, fail, load_toml_bytes
from hild.telemetry.config import TelemetryConfig, TelemetrySection
from hild.telemetry.remote import RemoteConfig, RemoteSection, with_remote

#: "auto": sleep, then spin the last ``spin_margin`` under SCHED_FIFO; plain sleep when FIFO was refused (a
#: spinning thread under the normal policy uses up its share and is preempted: more overruns, not fewer).
WAIT_STRATEGIES = ("auto", "sleep", "sleep+spin", "spin")
EMULATOR_MODES = ("lockstep", "thread")
#: The one python-can interface that is not a rig: the in-process bus. Every other (socketcan, pcan, kvaser,
#: slcan, gs_usb, vector, serial, socketcand, udp_multicast (the tests': in a netns)...) reaches frames outside
#: the process.
VIRTUAL_INTERFACE = "virtual"
#: Limits a config on a real bus (any ``[can] interface`` but ``virtual``) must name itself: no default
#: envelope for a cylinder with 10 MPa behind it.
RIG_LIMITS = ("position_min", "position_max", "pressure_max", "command_limit", "command_rate_limit", "following_error")

#: Longest name (rig, scenario, gains, trajectory, controller) and free text a config holds [characters].
MAX_NAME_CHARS = 64
MAX_TEXT_CHARS = 1024
#: Longest path a config names [characters] (PATH_MAX).
MAX_PATH_CHARS = 4096

#: ``[safety]`` keys with a bound from the plant and the loop (:func:`physics_problems`) that ``safety.override``
#: may lift: the rig engineer lists a key there to take responsibility for a value past its bound.
OVERRIDABLE = (
    "pressure_max", "following_error", "following_error_cycles", "saturation_cycles", "amp_status_timeout",
    "command_rate_limit",
)  # fmt: skip
#: Longest time a confirmation (following error, saturation) or the amplifier's status may take on a rig [s].
MAX_CONFIRM_S = 1.0
MAX_STATUS_TIMEOUT_S = 1.0

#: Upper bound of every count of cycles: 10 minutes at the highest loop rate (10 kHz), 100 minutes at 1 kHz. A
#: trip or a window longer than that switches the check off in all but name.
MAX_CYCLES = 6_000_000


def is_real_bus(interface: str) -> bool:
    """Whether frames on ``interface`` leave the process: every python-can interface but ``virtual``."""
    return interface != VIRTUAL_INTERFACE


def _no_nul(path: str) -> str:
    """``path``, or ValueError if it holds a NUL: no file name has one (every call of the OS with it raises
    ValueError, a traceback where the daemon starts, not a refusal of its config)."""
    if "\x00" in path:
        raise ValueError("a path with a NUL character (\\x00): no file or folder is named so")
    return path


def _cycles(default: int, description: str, le: int = MAX_CYCLES) -> Any:
    return Field(default, ge=1, le=le, description=description, json_schema_extra=unit("cycles"))


class RigConfig(Section):
    """``[rig]``."""

    name: str = Field(
        "rig", max_length=MAX_NAME_CHARS,
        description="the rig's name: [A-Za-z0-9_-], at most 64 characters, the <rig> of every telemetry key",
    )  # fmt: skip
    description: str = Field("", max_length=MAX_TEXT_CHARS, description="free text (at most 1024 characters)")
    runs_dir: str = Field(
        "", max_length=4096,
        description="where every program run is recorded (Parquet, program file, digests); empty: not recorded",
    )  # fmt: skip
    programs_dir: str = Field(
        "", max_length=4096,
        description="the only folder test programs are loaded from; empty: the shipped configs/programs on the "
        "virtual bus, /etc/hild/programs on a real one",
    )  # fmt: skip
    drive_dir: str = Field(
        "", max_length=4096, description="the only folder drive files are read from; empty: programs_dir"
    )  # fmt: skip

    @field_validator("runs_dir", "programs_dir", "drive_dir")
    @classmethod
    def _a_folder(cls, value: str) -> str:
        return _no_nul(value)


class LoopConfig(Section):
    """``[loop]``."""

    rate: float = Field(1000.0, ge=100.0, le=10000.0, description="control rate", json_schema_extra=unit("Hz"))
    wait: Literal[WAIT_STRATEGIES] = Field(  # type: ignore[valid-type]  # the tuple is the one list
        "auto", description="how a deadline is awaited"
    )
    spin_margin: float = Field(
        200e-6, ge=0.0, le=0.01, description="last part of a wait spun, not slept", json_schema_extra=unit("s")
    )
    overrun_streak_trip: int = _cycles(20, "overruns in a row that trip", le=100_000)
    duration: float = Field(
        0.0, ge=0.0, le=366 * 86400.0, description="run time; 0: until stopped (at most a year: finite)",
        json_schema_extra=unit("s"),
    )  # fmt: skip

    @property
    def period_ns(self) -> int:
        return round(1e9 / self.rate)


class RealtimeConfig(Section):
    """``[realtime]``."""

    sched_fifo: bool = Field(True, description="run the loop under SCHED_FIFO")
    priority: int = Field(80, ge=1, le=99, description="its FIFO priority")
    cpus: list[Annotated[int, Field(ge=0, le=4095)]] = Field(
        default_factory=list,
        max_length=4096,
        description="CPU numbers (0..4095) the loop thread is pinned to ([]: not pinned)",
    )
    mlockall: bool = Field(True, description="lock the process's memory")
    gc: Literal["freeze", "default"] = Field("freeze", description="garbage collector policy")


class ControlConfig(Section):
    """``[control]``."""

    controller: Literal[controllers.NAMES] = Field(  # type: ignore[valid-type]  # the tuple is the one list
        "eso-bsmc", description="the control law"
    )
    gains: str = Field("tuned", max_length=MAX_PATH_CHARS, description="gain set: shipped name or path")
    model: str = Field(
        "realistic", max_length=MAX_PATH_CHARS, description="scenario (name or path) whose [nominal] is the model"
    )
    force_controller: Literal[("", *controllers.FORCE_NAMES)] = Field(  # type: ignore[valid-type]
        "", description="the force law `hild ctl mode force` switches to (its gains from the same gain set; "
        "empty: no force control, the mode command is refused)",
    )  # fmt: skip


class ReferenceConfig(Section):
    """``[reference]``."""

    scenario: str = Field(
        "realistic", max_length=MAX_PATH_CHARS, description="scenario (name or path) defining the trajectories"
    )
    trajectory: str = Field("sine", max_length=MAX_NAME_CHARS, description="trajectory of that scenario")
    soft_start: float = Field(1.0, ge=0.0, le=60.0, description="ramp-in time", json_schema_extra=unit("s"))
    autostart: bool = Field(
        False, description="go ACTIVE when READY, without a start command (refused on a real bus; hild sim's "
        "virtual bus has it on unless its config says otherwise)",
    )  # fmt: skip
    offset: float = Field(0.0, ge=-0.5, le=0.5, description="added to the trajectory", json_schema_extra=unit("m"))
    mode: Literal["position", "force"] = Field(
        "position", description="what the trajectory is: a position (the scenario's [trajectories]), or a force "
        "([force_trajectories], run by [control] force_controller on the load cell)",
    )  # fmt: skip


class SafetyConfig(Section):
    """``[safety]``: the supervisor's limits. A config on a real bus names :data:`RIG_LIMITS` itself."""

    position_min: float = Field(-0.05, ge=-0.5, le=0.5, description="lowest position", json_schema_extra=unit("m"))
    position_max: float = Field(0.05, ge=-0.5, le=0.5, description="highest position", json_schema_extra=unit("m"))
    pressure_max: float = Field(
        9.8e6, gt=0.0, le=40e6, description="each chamber and |P_L|", json_schema_extra=unit("Pa")
    )
    command_limit: float = Field(10.0, gt=0.0, le=10.0, description="|command|", json_schema_extra=unit("V"))
    command_rate_limit: float = Field(
        5000.0, gt=0.0, le=1e6, description="command slew limit (1e6: one full step per 20 us)",
        json_schema_extra=unit("V/s"),
    )  # fmt: skip
    saturation_cycles: int = _cycles(500, "cycles at the command limit that trip")
    following_error: float = Field(
        0.005, gt=0.0, le=0.5, description="|reference - position| that counts", json_schema_extra=unit("m")
    )
    following_error_cycles: int = _cycles(20, "cycles over following_error in a row that trip")
    stale_cycles: int = _cycles(5, "cycles without a fresh valid sample that trip", le=1000)
    e2e_errors: int = _cycles(10, "bad frames within e2e_window that trip")
    e2e_window: int = Field(
        1000, ge=1, le=1_000_000, description="cycles the bad frames are counted over (the window is a ring "
        "of this many entries: 1,000,000 is 1 MB and 17 min at 1 kHz)", json_schema_extra=unit("cycles"),
    )  # fmt: skip
    amp_status_timeout: float = Field(
        0.05, gt=0.0, le=10.0, description="longest wait for an amplifier status", json_schema_extra=unit("s")
    )
    ready_cycles: int = _cycles(20, "fresh valid cycles before READY")
    send_failures: int = _cycles(10, "consecutive failed command sends that trip", le=100_000)
    truncated_cycles: int = _cycles(
        10, "reads in a row stopped at can.max_frames_per_read (a flooded queue) that trip", le=100_000
    )
    implausible_cycles: int = _cycles(5, "cycles in a row with a rejected implausible sample that trip", le=1000)
    plausibility_margin: float = Field(
        2.0, ge=1.0, le=100.0, description="multiplies the nominal plant's fastest velocity and pressure rate "
        "into the bounds a sample's change is checked against", json_schema_extra=unit("x"),
    )  # fmt: skip
    force_max: float = Field(
        1e6, gt=0.0, le=1e7, description="largest |force| the load cell may read, in every state once it reads "
        "(FORCE_LIMIT); the default is beyond any cell: a rig with a load cell sets its own",
        json_schema_extra=unit("N"),
    )  # fmt: skip
    force_following_error: float = Field(
        500.0, gt=0.0, le=1e7, description="largest |force reference - force| in force control for "
        "following_error_cycles (FOLLOWING_ERROR)", json_schema_extra=unit("N"),
    )  # fmt: skip
    velocity_filter: float = Field(
        0.003, ge=0.0, le=1.0, description="time constant of the first-order low-pass on the velocity the "
        "[[detectors]] watch (the position's change per cycle, which carries the sensor's noise times the rate "
        "times sqrt 2); 0: unfiltered", json_schema_extra=unit("s"),
    )  # fmt: skip
    fault_file: str = Field(
        "", max_length=MAX_PATH_CHARS, description="path that keeps a fault latched across restarts (empty: none)"
    )

    override: list[Literal[OVERRIDABLE]] = Field(  # type: ignore[valid-type]  # the tuple is the one list
        default_factory=list,
        max_length=len(OVERRIDABLE),
        description="keys past their physical bound (pressure_max above the supply, following_error above "
        "half the stroke, the cycles above 1 s, amp_status_timeout above 1 s, command_rate_limit above the full "
        "range in one cycle) that the rig engineer takes responsibility for; logged at start as a WARNING",
    )

    @field_validator("override")
    @classmethod
    def _unique(cls, value: list[str]) -> list[str]:
        if len(set(value)) != len(value):
            raise ValueError("names a key twice")
        return value

    @field_validator("fault_file")
    @classmethod
    def _not_the_lock_or_run_file(cls, value: str) -> str:
        """The latch is its own file: named like the instance lock (``*.lock``) or the run file beside it, it
        would be held locked for good (always latched) and a reset would unlink the lock or the run record."""
        if not value:
            return value
        path = Path(_no_nul(value))
        for what, other, suffix in (
            ("instance lock", lock_file_of(value), ".lock"),
            ("run file", run_file_of(value), ".run"),
        ):
            if path.suffix == suffix or path == other:
                raise ValueError(
                    f"is the name of the daemon's {what} beside the latch ({other}): a latch of that name would be "
                    f"that file; name it <rig>.fault"
                )
        return value

    @model_validator(mode="after")
    def _ordered(self) -> Self:
        if self.position_min >= self.position_max:
            raise ValueError(
                f"safety.position_min = {self.position_min!r} must be below safety.position_max = {self.position_max!r}"
            )
        if self.e2e_errors > self.e2e_window:
            raise ValueError(
                f"safety.e2e_errors = {self.e2e_errors!r} can never trip within safety.e2e_window = {self.e2e_window!r}"
            )
        return self


#: ``[[detectors]]``: the signals a detector may watch (``force`` is refused until a force channel exists), the
#: actions in rising severity (:class:`hild.daemon.detectors.Action`), the most detectors a config holds.
DETECTOR_SIGNALS = ("position", "load_pressure", "p1", "p2", "following_error", "velocity", "command", "force")
DETECTOR_ACTIONS = ("indicate", "hold", "stop", "interlock", "hydraulics_off")
MAX_DETECTORS = 64
#: The unit of each signal's bounds and hysteresis (SI, as every other key of a config).
SIGNAL_UNITS = {
    "position": "m", "load_pressure": "Pa", "p1": "Pa", "p2": "Pa", "following_error": "m", "velocity": "m/s",
    "command": "V", "force": "N",
}  # fmt: skip
#: Largest magnitude of a detector's bound or hysteresis in any unit; the signal's own range is checked against
#: ``[safety]`` and the model (:func:`detector_problems`).
MAX_DETECTOR_BOUND = 1e9
_DETECTOR_NAME = re.compile(r"[A-Za-z0-9_-]{1,64}")


class DetectorConfig(Section):
    """One ``[[detectors]]`` table: a limit on one signal with the action it takes (docs/operating.md)."""

    name: str = Field(
        max_length=MAX_NAME_CHARS,
        description="the detector's name: [A-Za-z0-9_-], at most 64 characters, unique in the config",
    )  # fmt: skip
    signal: Literal[DETECTOR_SIGNALS] = Field(  # type: ignore[valid-type]  # the tuple is the one list
        description="what it watches (following_error = reference - position; load_pressure = P1 - P2)"
    )
    lower: float | None = Field(
        None, ge=-MAX_DETECTOR_BOUND, le=MAX_DETECTOR_BOUND,
        description="trips below it (absent: no lower bound); in the signal's unit",
        json_schema_extra=unit("m, Pa, m/s or V"),
    )  # fmt: skip
    upper: float | None = Field(
        None, ge=-MAX_DETECTOR_BOUND, le=MAX_DETECTOR_BOUND,
        description="trips above it (absent: no upper bound); in the signal's unit",
        json_schema_extra=unit("m, Pa, m/s or V"),
    )  # fmt: skip
    action: Literal[DETECTOR_ACTIONS] = Field(  # type: ignore[valid-type]  # the tuple is the one list
        description="indicate (an event), hold (the program holds), stop (the program stops to its home), "
        "interlock (valve null, latched fault), hydraulics_off (interlock and the power unit off)"
    )
    latched: bool = Field(True, description="stays tripped until a reset; false: clears once back inside")
    persistence: int = _cycles(1, "cycles in a row beyond a bound before it trips")
    hysteresis: float = Field(
        0.0, ge=0.0, le=MAX_DETECTOR_BOUND,
        description="an unlatched detector clears only this far back inside its bounds; in the signal's unit",
        json_schema_extra=unit("m, Pa, m/s or V"),
    )  # fmt: skip

    @field_validator("name")
    @classmethod
    def _a_name(cls, value: str) -> str:
        if _DETECTOR_NAME.fullmatch(value) is None:
            raise ValueError("a detector's name is 1..64 of A-Z a-z 0-9 _ - (it names the detector in events)")
        return value

    @model_validator(mode="after")
    def _coherent(self) -> Self:
        where = f"detector {self.name!r}"
        if self.signal == "force":
            raise ValueError(
                f"{where}: signal = 'force' is not measured yet (no force channel on the bus); watch position, "
                "load_pressure, p1, p2, following_error, velocity or command"
            )
        if self.lower is None and self.upper is None:
            raise ValueError(f"{where}: names neither lower nor upper: a detector needs at least one bound")
        if self.lower is not None and self.upper is not None and self.lower >= self.upper:
            raise ValueError(f"{where}: lower = {self.lower!r} must be below upper = {self.upper!r}")
        if self.hysteresis > 0.0 and self.latched:
            raise ValueError(
                f"{where}: hysteresis = {self.hysteresis!r} with latched = true: only an unlatched detector "
                "clears (a latched one waits for a reset); set latched = false or hysteresis = 0"
            )
        if self.lower is not None and self.upper is not None and 2.0 * self.hysteresis >= self.upper - self.lower:
            raise ValueError(
                f"{where}: hysteresis = {self.hysteresis!r} {SIGNAL_UNITS[self.signal]} leaves no band to clear "
                f"in: twice it must be below upper - lower = {self.upper - self.lower!r}"
            )
        return self


def detector_ranges(f: ConfigFile, v_max: float | None = None) -> dict[str, tuple[float, float, str]]:
    """Each signal's range a detector's bounds must lie within: (low, high, why). Beyond it the fixed trips of
    ``[safety]`` act first or the signal can never get there, so a bound past it is a detector that never acts;
    the fixed trips stay as they are whatever the detectors say (a detector only adds an action). ``v_max``
    (velocity, the plausible bound of :meth:`DaemonConfig.rate_bounds`) is known once the model is loaded."""
    s = f.safety
    stroke = s.position_max - s.position_min
    ranges = {
        "position": (s.position_min, s.position_max, "safety.position_min..position_max: the fixed POSITION_LIMIT "
                     "trip (interlock) acts there first"),
        "load_pressure": (-s.pressure_max, s.pressure_max, "+-safety.pressure_max: the fixed PRESSURE_LIMIT trip acts "
                          "there first"),
        "p1": (0.0, s.pressure_max, "0..safety.pressure_max: a chamber pressure is not negative, and the fixed "
               "PRESSURE_LIMIT trip acts above it"),
        "following_error": (-stroke, stroke, "+-(safety.position_max - position_min), the stroke: no error is larger"),
        "command": (-s.command_limit, s.command_limit, "+-safety.command_limit: the command is clamped to it"),
    }  # fmt: skip
    ranges["p2"] = ranges["p1"]
    if v_max is not None:
        ranges["velocity"] = (-v_max, v_max, "+-the fastest plausible velocity (the model's capability times "
                              "safety.plausibility_margin): the driver rejects a faster change")  # fmt: skip
    return ranges


def detector_problems(f: ConfigFile, v_max: float | None = None) -> list[str]:
    """One line per ``[[detectors]]`` problem the tables alone cannot show: a name used twice, a bound or a clear
    level (bound -+ hysteresis) outside its signal's :func:`detector_ranges`. Each names the detector, the key,
    the value and the limit."""
    lines: list[str] = []
    seen: dict[str, int] = {}
    ranges = detector_ranges(f, v_max)
    for i, d in enumerate(f.detectors):
        where = f"detectors[{i}] {d.name!r}"
        if d.name in seen:
            lines.append(f"{where}: name = {d.name!r} is taken by detectors[{seen[d.name]}]: names are unique")
        seen.setdefault(d.name, i)
        if d.signal not in ranges:
            continue
        lo, hi, why = ranges[d.signal]
        u = SIGNAL_UNITS[d.signal]
        for key, value, clear in (("lower", d.lower, 1.0), ("upper", d.upper, -1.0)):
            if value is None:
                continue
            if not lo <= value <= hi:
                lines.append(
                    f"{where}: {key} = {_fmt(value)} {u}: outside {_fmt(lo)}..{_fmt(hi)} {u} of signal {d.signal!r} "
                    f"({why}); a detector acts only inside that range"
                )
            elif d.hysteresis > 0.0 and not lo <= value + clear * d.hysteresis <= hi:
                lines.append(
                    f"{where}: hysteresis = {_fmt(d.hysteresis)} {u}: {key} = {_fmt(value)} {u} would clear only at "
                    f"{_fmt(value + clear * d.hysteresis)} {u}, outside {_fmt(lo)}..{_fmt(hi)} {u} of signal "
                    f"{d.signal!r}: it could never clear"
                )
    return lines


class SimConfig(Section):
    """``[sim]``: the emulated plant of ``hild sim`` and ``hild-sim``."""

    scenario: str = Field(
        "realistic", max_length=MAX_PATH_CHARS, description="scenario (name or path) of the emulated plant"
    )
    emulator: Literal[EMULATOR_MODES] = Field(  # type: ignore[valid-type]  # the tuple is the one list
        "lockstep", description="how the embedded emulator runs"
    )
    amp_watchdog: float = Field(
        0.0, ge=0.0, le=1.0, description="> 0 replaces the scenario's [emulator] watchdog", json_schema_extra=unit("s")
    )


class HydraulicsConfig(Section):
    """``[hydraulics]``: how the supply pressure is switched (:mod:`hild.daemon.hydraulics`)."""

    mode: Literal[HYDRAULICS_MODES] = Field(  # type: ignore[valid-type]  # the tuple is the one list
        "always",
        description="always: on whenever the daemon runs; manual: switched by hand, the operator says "
        "`hydraulics on` once it is up; managed: the daemon sequences the power unit (HPU_REQUEST) off/low/high",
    )
    low_dwell: float = Field(
        2.0, ge=0.0, le=600.0, description="time at low pressure before high (up) and before off (down)",
        json_schema_extra=unit("s"),
    )  # fmt: skip
    transition_timeout: float = Field(
        10.0, ge=0.01, le=600.0,
        description="longest a transition may take (the loop closing, the unit reaching a level or off)",
        json_schema_extra=unit("s"),
    )  # fmt: skip

    status_timeout: float = Field(
        0.05, ge=0.005, le=1.0, description="oldest HPU_STATUS frame still taken as the unit's state (sent every "
        "10 ms; older: the unit is stale, a FAULT)", json_schema_extra=unit("s"),
    )  # fmt: skip

    def cycles(self, rate: float) -> tuple[int, int]:
        """``(low dwell, transition timeout)`` in cycles at ``rate`` [Hz]."""
        return round(self.low_dwell * rate), max(1, round(self.transition_timeout * rate))


class InterlocksConfig(Section):
    """``[interlocks]``: the rig I/O node's inputs the loop acts on (:mod:`hild.daemon.interlocks`)."""

    estop: bool = Field(False, description="RIG_IO's IO_EStop is the e-stop chain: open, stale or bad trips at once")
    guard: Literal[GUARD_ACTIONS] = Field(  # type: ignore[valid-type]  # the tuple is the one list
        "ignore", description="an open guard: ignore, refuse_start (start/resume/jog refused), hold (and programs hold)"
    )
    io_timeout: float = Field(
        0.05, ge=0.005, le=1.0, description="oldest RIG_IO frame still taken as the inputs' state (sent every 10 ms)",
        json_schema_extra=unit("s"),
    )  # fmt: skip

    @property
    def reads_rig_io(self) -> bool:
        """The config reads the rig I/O node (its e-stop chain or its guard): a program's ``input`` events may
        watch its inputs."""
        return self.estop or self.guard != "ignore"


#: ``[calibration.<channel>]``: the measured values a transducer calibration applies to, as (input, field) of
#: the driver's input table (:data:`drivers.signals.INPUTS`), and the largest full scale of each [its unit].
CALIBRATED = {
    "position": ("position", "y"), "p1": ("pressure", "p1"), "p2": ("pressure", "p2"), "force": ("force", "f"),
}  # fmt: skip
FULL_SCALE_MAX = {"position": (1.0, "m"), "p1": (100e6, "Pa"), "p2": (100e6, "Pa"), "force": (10e6, "N")}
PAST_DUE_ACTIONS = ("refuse", "warn")
_SERIAL = re.compile(r"[A-Za-z0-9][A-Za-z0-9 ._/-]{0,63}")


class ChannelCalibration(Section):
    """One ``[calibration.<channel>]`` table: a transducer's certificate. The driver applies
    ``value = scale * decoded + offset (+ the run's zero)`` to the decoded engineering value."""

    serial: str = Field(
        max_length=MAX_NAME_CHARS, description="the transducer's serial number: 1..64 of A-Z a-z 0-9 space . _ / -"
    )
    calibrated: date = Field(description="the calibration's date (a TOML date, unquoted: 2026-06-30)")
    due: date = Field(description="when the next calibration is due (a TOML date, after calibrated)")
    full_scale: float = Field(
        gt=0.0, le=1e9, description="the transducer's range, +-full_scale (the zero's limit is a fraction of it)",
        json_schema_extra=unit("m, Pa or N"),
    )  # fmt: skip
    scale: float = Field(
        1.0, ge=0.5, le=2.0, description="sensitivity correction of the decoded value (the certificate's factor; "
        "beyond 0.5..2 it is the wrong transducer or DBC, not a calibration)",
    )  # fmt: skip
    offset: float = Field(0.0, ge=-1e9, le=1e9, description="added after the scale, at most full_scale in magnitude",
                          json_schema_extra=unit("m, Pa or N"))  # fmt: skip

    @field_validator("serial")
    @classmethod
    def _a_serial(cls, value: str) -> str:
        if _SERIAL.fullmatch(value) is None:
            raise ValueError("a serial is 1..64 of A-Z a-z 0-9 space . _ / - (starting with a letter or digit)")
        return value

    @field_validator("calibrated", "due", mode="before")
    @classmethod
    def _a_date(cls, value: Any) -> Any:
        if isinstance(value, datetime):  # a TOML date-time is a date too in Python: a certificate gives a day
            raise ValueError("a date, not a date and time: write the day alone (2026-06-30)")
        if isinstance(value, str):
            raise ValueError("a TOML date is written unquoted (due = 2027-06-30), not as a string")
        return value


class CalibrationConfig(Section):
    """``[calibration]``: the transducers' calibrations (one table per channel, :data:`CALIBRATED`), what a start
    does when one is past due, and the auto-zero (``hild ctl zero force``; docs/commissioning.md)."""

    past_due: Literal[PAST_DUE_ACTIONS] = Field(  # type: ignore[valid-type]  # the tuple is the one list
        "refuse", description="a start (hild ctl start, autostart) with a calibration past its due date: refuse "
        "(said, naming the channel, serial and date) or warn (an event and a WARNING, the start goes on)",
    )  # fmt: skip
    zero_window: float = Field(
        0.1, ge=0.01, le=2.0, description="the zero averages the reading over this window (its reply waits for it)",
        json_schema_extra=unit("s"),
    )  # fmt: skip
    zero_limit: float = Field(
        0.05, gt=0.0, le=0.2, description="the largest zero (the offset it leaves) as a fraction of full_scale; "
        "a larger reading is a loaded specimen or a damaged transducer: refused",
    )  # fmt: skip
    position: ChannelCalibration | None = Field(None, description="the position transducer (m)")
    p1: ChannelCalibration | None = Field(None, description="chamber 1's pressure transducer (Pa)")
    p2: ChannelCalibration | None = Field(None, description="chamber 2's pressure transducer (Pa)")
    force: ChannelCalibration | None = Field(None, description="the load cell (N)")

    @model_validator(mode="after")
    def _coherent(self) -> Self:
        lines = []
        for name, cal in self.channels().items():
            bound, u, where = *FULL_SCALE_MAX[name], f"calibration.{name}"
            if cal.full_scale > bound:
                lines.append(
                    f"{where}.full_scale = {cal.full_scale!r} {u}: above {bound:g} {u}, the largest {name} transducer "
                    "a rig of this kind carries"
                )
            if cal.due <= cal.calibrated:
                lines.append(f"{where}.due = {cal.due}: must be after {where}.calibrated = {cal.calibrated}")
            if abs(cal.offset) > cal.full_scale:
                lines.append(
                    f"{where}.offset = {cal.offset!r} {u}: beyond +-{where}.full_scale = {cal.full_scale!r} {u}"
                )
        if lines:
            raise ValueError("\n  ".join(lines))
        return self

    def channels(self) -> dict[str, ChannelCalibration]:
        """The calibrated channels, by name."""
        return {k: c for k in CALIBRATED if (c := getattr(self, k)) is not None}


class ConfigFile(Section):
    """A daemon config file, every section optional."""

    rig: RigConfig = RigConfig()
    loop: LoopConfig = LoopConfig()
    realtime: RealtimeConfig = RealtimeConfig()
    can: CanConfig = CanConfig()
    control: ControlConfig = ControlConfig()
    reference: ReferenceConfig = ReferenceConfig()
    safety: SafetyConfig = SafetyConfig()
    telemetry: TelemetrySection = TelemetrySection()
    remote: RemoteSection = RemoteSection()
    sim: SimConfig = SimConfig()
    hydraulics: HydraulicsConfig = HydraulicsConfig()
    interlocks: InterlocksConfig = InterlocksConfig()
    calibration: CalibrationConfig = CalibrationConfig()
    detectors: list[DetectorConfig] = Field(
        default_factory=list, max_length=MAX_DETECTORS,
        description="a [[detectors]] table (name, signal, lower/upper, action, latched, persistence, hysteresis)",
    )  # fmt: skip

    @model_validator(mode="after")
    def _rig_names_its_limits(self) -> Self:
        if is_real_bus(self.can.interface):
            where = f"can.interface = {self.can.interface!r} (a real bus)"
            missing = [k for k in RIG_LIMITS if k not in self.safety.model_fields_set]
            if missing:
                named = ", ".join("safety." + k for k in missing)
                raise ValueError(f"{where} needs the rig's own limits: missing {named}")
            if self.reference.autostart:
                raise ValueError(
                    f"reference.autostart = true is refused with {where}: the axis moves only on an operator's "
                    "start (hild ctl start); set autostart = false"
                )
        return self

    @model_validator(mode="after")
    def _detectors_within_their_ranges(self) -> Self:
        """After ``[safety]`` is whole (a rig's own limits named): the detectors' ranges are made of it. Every
        detector's problems at once; the velocity range needs the model (:func:`config_from_dict`)."""
        lines = detector_problems(self)
        if lines:
            raise ValueError("\n  ".join(lines))
        return self


@dataclass(frozen=True)
class DaemonConfig:
    """A validated daemon configuration, with the files it names already loaded."""

    rig: RigConfig
    loop: LoopConfig
    realtime: RealtimeConfig
    can: CanConfig  # the driver's own config (drivers.can_config), checked by it
    control: ControlConfig
    reference: ReferenceConfig
    safety: SafetyConfig
    telemetry: TelemetryConfig  # hild.telemetry.config, with the rig name of [rig]
    sim: SimConfig
    gains: GainSet
    model: Scenario  # its .nominal is the controller's model
    trajectories: Scenario  # its .trajectories hold the reference
    source: str = ""
    remote: RemoteConfig = field(default_factory=RemoteConfig)  # hild.telemetry.remote; off by default
    digest: str = ""  # sha256 of the config file's bytes (before overrides); "" when not read from a file
    detectors: tuple[DetectorConfig, ...] = ()  # [[detectors]], checked against [safety] and the model
    hydraulics: HydraulicsConfig = field(default_factory=HydraulicsConfig)
    interlocks: InterlocksConfig = field(default_factory=InterlocksConfig)
    calibration: CalibrationConfig = field(default_factory=CalibrationConfig)

    def rate_bounds(self) -> dict[str, float]:
        """The bound of each rate-checked signal's change (:class:`drivers.signals.Signal` ``rate`` ->
        :meth:`IODriver.set_rates <drivers.base.IODriver.set_rates>`), from the nominal model (``control.model``)
        times ``safety.plausibility_margin``:

        * ``max_velocity`` [m/s]: no-load flow at the largest command over the area
          (:func:`hild.model.envelope.velocity_capability`);
        * ``max_pressure_rate`` [Pa/s]: that flow in and the piston's displacement at that velocity, compressing
          the oil: ``2 beta_e / V_t`` per chamber of half the total volume, so ``4 beta_e Q / V_t``, doubled for
          the load pressure;
        * ``max_force_rate`` [N/s], the load cell: the piston's area times the load-pressure bound. The force the
          rod passes to a specimen is the piston's less the mass's, the spring's and the damping's, which change
          no faster.
        """
        p = self.model.nominal
        u_cap = min(self.safety.command_limit, float(p.u_max))
        q = float(p.no_load_flow(u_cap))
        k = self.safety.plausibility_margin
        p_rate = 8.0 * float(p.beta_e) * q / float(p.V_t) * k
        return {"max_velocity": q / float(p.A) * k, "max_pressure_rate": p_rate, "max_force_rate": float(p.A) * p_rate}

    def overridden(self) -> list[str]:
        """One line per key of ``safety.override``, with its value and the bound it lifts: logged as a WARNING at
        start and shown by ``hild check-config``."""
        raw = ConfigFile(can=self.can, loop=self.loop, safety=self.safety, control=self.control)
        bounds = {k: (v, b, u) for k, v, b, u, _, _ in physical_bounds(raw, float(self.model.nominal.P_s))}
        lines = []
        for key in self.safety.override:
            value, bound, unit_ = bounds[key]
            past = "past" if value > bound else "within"
            lines.append(
                f"safety.override: safety.{key} = {_fmt(value)} {unit_} ({past} its bound {_fmt(bound)} {unit_}) "
                "on the rig engineer's responsibility"
            )
        return lines

    def summary(self) -> dict[str, object]:
        """What the daemon reports about its config (status queries, start-up log)."""
        return {
            "overrides": self.overridden(),
            "source": self.source,
            "rig": self.rig.name,
            "rate_hz": self.loop.rate,
            "can": f"{self.can.interface}:{self.can.channel}",
            "controller": self.control.controller,
            "gains": self.gains.name,
            "model": self.model.name,
            "trajectory": self.reference.trajectory,
            "limits": {
                "position_m": [self.safety.position_min, self.safety.position_max],
                "pressure_max_pa": self.safety.pressure_max,
                "command_limit_v": self.safety.command_limit,
                "following_error_m": self.safety.following_error,
            },
        }


def physical_bounds(f: ConfigFile, p_s: float) -> list[tuple[str, float, float, str, str, bool]]:
    """The bounds the plant and the loop put on ``[safety]``: (key, value, bound, unit, why, everywhere). A
    limit past its bound is a check switched off in all but name: it can never trip, or trips only after the
    axis has gone where the check was to keep it from going. ``everywhere``: physical on any bus, not only on a
    rig's (the others keep a virtual config's behaviour)."""
    s, rate = f.safety, f.loop.rate
    cycles_1s = round(rate * MAX_CONFIRM_S)
    return [
        ("pressure_max", s.pressure_max, p_s, "Pa",
         f"the supply pressure P_s of control.model = {f.control.model!r}: a chamber fed from the supply "
         "reaches no more (a load that drives one past it is the rig engineer's to allow)", True),
        ("following_error", s.following_error, (s.position_max - s.position_min) / 2, "m",
         "half the stroke safety.position_min..position_max: a larger error never trips before the axis "
         "is at the other half from its reference", False),
        ("following_error_cycles", s.following_error_cycles, cycles_1s, "cycles",
         f"{MAX_CONFIRM_S:g} s at loop.rate = {rate:g} Hz: a longer confirmation lets a runaway travel on", False),
        ("saturation_cycles", s.saturation_cycles, cycles_1s, "cycles",
         f"{MAX_CONFIRM_S:g} s at loop.rate = {rate:g} Hz: a longer saturation is a lost loop", False),
        ("amp_status_timeout", s.amp_status_timeout, MAX_STATUS_TIMEOUT_S, "s",
         "the amplifier reports every few ms: a second without its status is a lost amplifier", False),
        ("command_rate_limit", s.command_rate_limit, 2.0 * s.command_limit * rate, "V/s",
         f"the full command range (2 x safety.command_limit) in one cycle at loop.rate = {rate:g} Hz: a larger "
         "slew limit never limits a step", False),
    ]  # fmt: skip


def _fmt(x: float) -> str:
    return str(x) if isinstance(x, int) else f"{x:g}"


def physics_problems(f: ConfigFile, p_s: float) -> list[str]:
    """One line per ``[safety]`` key past its :func:`physical_bounds` (on a real bus; ``pressure_max``
    everywhere), unless ``safety.override`` lists it."""
    real = is_real_bus(f.can.interface)
    lines = []
    for key, value, bound, unit_, why, everywhere in physical_bounds(f, p_s):
        if value > bound and (real or everywhere) and key not in f.safety.override:
            lines.append(
                f"safety.{key} = {_fmt(value)} {unit_}: above its bound {_fmt(bound)} {unit_}, {why}; "
                "a rig that needs more lists it in safety.override"
            )
    return lines


#: Keys that name a file or a folder: a relative one is read from the config file's own folder (not the working
#: directory, which is ``/`` under systemd).
PATH_KEYS = (
    ("can", "dbc"), ("safety", "fault_file"), ("rig", "runs_dir"), ("rig", "programs_dir"), ("rig", "drive_dir"),
    ("remote", "tls_ca"), ("remote", "tls_cert"), ("remote", "tls_key"),
)  # fmt: skip
#: Keys that hold a shipped name or a path (:func:`hild.paths.resolve`): a name (no ``.toml`` suffix, no ``/``)
#: is a shipped file, anything else a path, read from the config file's own folder when relative.
NAME_OR_PATH_KEYS = (("control", "model"), ("control", "gains"), ("reference", "scenario"), ("sim", "scenario"))


def paths_beside(raw: dict[str, object], folder: Path) -> None:
    """Join every relative path of a config table (:data:`PATH_KEYS`, and the paths of :data:`NAME_OR_PATH_KEYS`)
    to ``folder``, the config file's own, in place. A value that is not a string, or longer than a path may be,
    is left as it is for the models to refuse by its own value."""
    for keys, name_or_path in ((PATH_KEYS, False), (NAME_OR_PATH_KEYS, True)):
        for section, key in keys:
            table = raw.get(section)
            value = table.get(key) if isinstance(table, dict) else None
            if not isinstance(value, str) or len(value) > MAX_PATH_CHARS:
                continue
            if name_or_path and not paths.is_path(value):
                continue
            assert isinstance(table, dict)
            table[key] = paths.beside(value, folder)


#: What a simulation (``hild sim``, ``hild excite --sim``) replaces in a rig's config (one on a real bus) that it
#: rehearses: it keeps none of the rig's records. Its faults would latch the rig, a reset in it would clear the
#: rig's latch (a person's check before the cylinder moves again), and its program runs would join the rig's, where
#: a resume counts them as the specimen's cycles. ``hild sim --runs DIR`` still records its runs, apart.
REHEARSAL: dict[str, dict[str, Any]] = {"safety": {"fault_file": ""}, "rig": {"runs_dir": ""}}


def load_config(
    path: str | os.PathLike[str],
    overrides: dict[str, dict[str, object]] | None = None,
    defaults: dict[str, dict[str, object]] | None = None,
    rehearsal: dict[str, dict[str, object]] | None = None,
) -> DaemonConfig:
    """Load, validate and resolve a daemon config file. ``overrides`` (section -> key -> value, e.g. from CLI
    options) are applied to the raw table before validation, so they are checked like the file itself;
    ``defaults`` (the same form) only fill keys the file leaves out, and only in a config on the virtual bus
    (``hild sim``'s autostart: a rig's config rehearsed in ``hild sim`` keeps the rig's standby). ``rehearsal``
    (the same form) replaces keys only in a config on a real bus, before ``overrides`` (``hild sim`` keeps none
    of a rig's records: its latch, its run file, its runs). A relative path in the file is read from the file's
    own folder (:func:`paths_beside`); one in ``overrides`` (a command line's) from the working directory."""
    p = paths.resolve(str(path), "", what="config") if not Path(path).exists() else Path(path)
    raw, data = load_toml_bytes(p, what="daemon config")
    digest = hashlib.sha256(data).hexdigest()
    if isinstance(raw, dict):
        paths_beside(raw, p.absolute().parent)
    can = raw.get("can", {})  # the file's own bus: hild sim's overrides put every config on the virtual one
    on_virtual = isinstance(can, dict) and can.get("interface", "virtual") == "virtual"
    for section, values in (defaults or {}).items() if on_virtual else ():
        table = raw.setdefault(section, {})
        if isinstance(table, dict):
            for key, value in values.items():
                table.setdefault(key, value)
    for section, values in (rehearsal or {}).items() if not on_virtual else ():
        table = raw.setdefault(section, {})
        if isinstance(table, dict):
            table.update(values)
    for section, values in (overrides or {}).items():
        raw.setdefault(section, {})
        if not isinstance(raw[section], dict):
            break
        raw[section].update(values)
    return dataclasses.replace(config_from_dict(raw, str(p)), digest=digest)


def read_file(raw: object, source: str = "<config>") -> ConfigFile:
    """The sections of a daemon config table, checked (nothing it names is loaded); ConfigError lists all."""
    if not isinstance(raw, dict):
        raise fail(source, [f"a daemon config must be a table, got {type(raw).__name__}"])
    try:
        return ConfigFile.model_validate(raw)
    except ValidationError as err:
        raise fail(source, _name_detectors(problems(err, ConfigFile), raw)) from err


def config_from_dict(raw: dict[str, object], source: str = "<config>") -> DaemonConfig:
    problems_: list[str] = []
    try:
        f = ConfigFile.model_validate(raw)
    except ValidationError as err:
        raise fail(source, _name_detectors(problems(err, ConfigFile), raw)) from err
    s, r = f.safety, f.reference
    can_cfg = f.can
    if can_cfg.dbc is None:
        can_cfg = can_cfg.model_copy(update={"dbc": paths.config_dir() / "hild.dbc"})
    if can_cfg.dbc is None or not can_cfg.dbc.exists():
        problems_.append(f"can.dbc = {str(can_cfg.dbc)!r}: no such file")
    elif not can_cfg.dbc.is_file():
        problems_.append(f"can.dbc = {str(can_cfg.dbc)!r}: not a regular file (a DBC must be one)")
    ncpu = os.cpu_count() or 1
    for cpu in f.realtime.cpus:
        if cpu >= ncpu:
            problems_.append(f"realtime.cpus: CPU {cpu} does not exist (this host has {ncpu})")
    gains: GainSet | None = None
    model: Scenario | None = None
    traj: Scenario | None = None
    try:
        gains = load_gains(f.control.gains)
        gains.for_controller(f.control.controller)  # the law's section, or its declared defaults
    except ConfigError as err:
        problems_.append(f"control.gains = {f.control.gains!r}: {err}")
    try:
        model = load_scenario(f.control.model)
    except ConfigError as err:
        problems_.append(f"control.model = {f.control.model!r}: {err}")
    try:
        traj = load_scenario(r.scenario)
    except ConfigError as err:
        problems_.append(f"reference.scenario = {r.scenario!r}: {err}")
    if traj is not None and r.mode == "force":
        if r.trajectory not in traj.force_trajectories:
            have = ", ".join(traj.force_trajectories) or "none"
            problems_.append(
                f"reference.trajectory = {r.trajectory!r} with reference.mode = 'force': not a force trajectory of "
                f"scenario {traj.name!r} (defined: {have})"
            )
        if not f.control.force_controller:
            problems_.append("reference.mode = 'force' needs a force law: set control.force_controller")
        if r.offset != 0.0:
            problems_.append(f"reference.offset = {r.offset!r} m with reference.mode = 'force': a force has none")
    elif traj is not None:
        if r.trajectory not in traj.trajectories:
            problems_.append(
                f"reference.trajectory = {r.trajectory!r}: not defined in scenario {traj.name!r} "
                f"(defined: {', '.join(traj.trajectories)})"
            )
        else:
            lo, hi = s.position_min, s.position_max
            peak = traj.trajectories[r.trajectory].peak
            if r.offset - peak < lo or r.offset + peak > hi:
                problems_.append(
                    f"reference.trajectory = {r.trajectory!r} spans "
                    f"{r.offset - peak:+.4f}..{r.offset + peak:+.4f} m,"
                    f" outside safety.position_min/max = {lo}..{hi} m"
                )
    if model is not None:
        problems_.extend(physics_problems(f, float(model.nominal.P_s)))
        problems_.extend(detector_problems(f, _plausible_velocity(f, model)))  # the rest: in ConfigFile
    tel_cfg = None
    try:
        tel_cfg = TelemetryConfig.model_validate({**f.telemetry.model_dump(), "rig": f.rig.name})
    except ValidationError as err:
        problems_.extend(
            line.replace("telemetry.rig", "rig.name") for line in problems(err, TelemetryConfig, "telemetry")
        )
    remote_cfg = None
    try:
        remote_cfg = RemoteConfig.of(f.remote.model_dump())
        if tel_cfg is not None and tel_cfg.enabled:
            tel_cfg = with_remote(tel_cfg, remote_cfg)  # one session: viewers read telemetry over the same TLS
    except ConfigError as err:
        problems_.append(str(err))
    if problems_:
        raise fail(source, problems_)
    assert tel_cfg is not None and remote_cfg is not None
    assert gains is not None and model is not None and traj is not None
    return DaemonConfig(
        rig=f.rig,
        loop=f.loop,
        realtime=f.realtime,
        can=can_cfg,
        control=f.control,
        reference=r,
        safety=s,
        telemetry=tel_cfg,
        sim=f.sim,
        gains=gains,
        model=model,
        trajectories=traj,
        source=source,
        remote=remote_cfg,
        detectors=tuple(f.detectors),
        hydraulics=f.hydraulics,
        interlocks=f.interlocks,
        calibration=f.calibration,
    )


def _plausible_velocity(f: ConfigFile, model: Scenario) -> float:
    """The fastest plausible velocity [m/s] (:meth:`DaemonConfig.rate_bounds`' ``max_velocity``) of ``f`` on
    ``model``'s nominal plant."""
    p = model.nominal
    u_cap = min(f.safety.command_limit, float(p.u_max))
    return float(p.no_load_flow(u_cap)) / float(p.A) * f.safety.plausibility_margin


def _name_detectors(lines: list[str], raw: Any) -> list[str]:
    """Lines about ``detectors[i]`` name the detector too (``detectors[2] 'runaway'.upper = ...``) where its table
    has a valid name, and a detector's own check (``detector 'runaway': ...``) gets its index."""
    tables = raw.get("detectors") if isinstance(raw, dict) else None
    if not isinstance(tables, list):
        return lines
    names = [t.get("name") if isinstance(t, dict) else None for t in tables[: MAX_DETECTORS + 1]]
    names = [n if isinstance(n, str) and _DETECTOR_NAME.fullmatch(n) else None for n in names]

    def tag(m: re.Match[str]) -> str:
        i = int(m.group(1))
        return m.group(0) + (f" {names[i]!r}" if i < len(names) and names[i] is not None else "")

    out = []
    for line in lines:
        line = _INDEXED.sub(tag, line)
        own = _OWN.match(line)
        if own is not None and names.count(own.group(1)) == 1:
            line = f"detectors[{names.index(own.group(1))}] {line.removeprefix('detector ')}"
        out.append(line)
    return out


_INDEXED = re.compile(r"\bdetectors\[(\d+)\](?! ')")
_OWN = re.compile(r"^detector '([A-Za-z0-9_-]+)': ")


def _doc() -> str:
    tables = []
    for name, fld in ConfigFile.model_fields.items():
        section = fld.annotation
        if name == "detectors":
            tables.append(field_table(DetectorConfig, "[[detectors]]"))
            continue
        assert isinstance(section, type)
        tables.append(field_table(section, f"[{name}]"))
        if name == "calibration":
            tables.append(field_table(ChannelCalibration, "[calibration.<position|p1|p2|force>]"))
    return "\n\n".join(tables)


__doc__ = (
    (__doc__ or "")
    + "\nThe keys of each section (generated from the models)::\n\n"
    + "\n".join("    " + line for line in _doc().splitlines())
)
