"""Scenarios: what plant is simulated or emulated, against which nominal model, with what noise, load and
trajectories. A scenario is a TOML file; the shipped ones live in ``configs/scenarios/`` (``paper``,
``realistic``) and a user may write their own. Loading checks the whole file against the models below (each key
declared once, with its type, bound, default and unit; every number finite, every list bounded by
:data:`MAX_ITEMS` or less) and rejects unknown keys; a bad file raises :class:`~hild.errors.ScenarioError`
listing every problem, and nothing runs: a NaN waypoint or ``m = inf`` fails at load, not at the first cycle.

File layout (all SI; every section optional except ``[scenario]``)::

    [scenario]      name, description, duration [s], rate [Hz], substeps (RK4 steps per control period; at
                    least what keeps a step within 1 ms), seeds, trajectory (default)
    [nominal]       the controllers' model: values override the project's parameter set (or the [nominal]
                    table of the file scenario.nominal_file names, e.g. a model ``hild identify`` wrote; a
                    relative path is relative to the scenario file); scale = {B = 1.1}
    [truth]         the plant: values override the nominal model; scale = {...} multiplies
    [noise]         position [m rms], input [V rms], pressure [Pa rms per chamber], force [N rms, load cell],
                    force_offset [N, the load cell's zero offset]
    [specimen]      a specimen between the rod and a reaction frame (hild.model.specimen): k [N/m], c [N s/m],
                    y0 [m], softening, x_ref [m], damage, damage_cycles, hysteresis [m], failure_force [N],
                    failure_cycles, residual; without it, no specimen (the plant as before, to the last bit)
    [load]          sine_amplitude [N], sine_frequency [Hz], steps = [[t s, F N], ...] (cumulative)
    [trajectories.NAME]  type = sine | square | multisine | chirp | waypoints, and its parameters: a segment of
                    a test program (hild.model.segments) that plays from t = 0 until the run ends, unfaded
    [force_trajectories.NAME]  a force reference for the force laws (only with a [specimen]): type = "sine",
                    mean [N], amplitude [N], frequency [Hz], rise [s] (hild.model.force_reference)
    [monte_carlo]   spread (relative, +-), parameters (names of PlantParams fields), seed
    [emulator]      sensor frame rates, amplifier watchdog, used by the CAN plant emulator; [emulator.hpu] a
                    power unit feeding the plant's supply, [emulator.rig_io] the rig I/O node
    [[faults]]      scripted fault injection for the emulator (kind, target, at, duration, ...)
"""

from __future__ import annotations

import dataclasses
import math
import reprlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, ClassVar, Literal

from pydantic import Field, ValidationError, field_validator

from hild import paths
from hild.configcore import _Shown, problems, unit
from hild.errors import ConfigError, ScenarioError
from hild.model.force_reference import ForceSine, ForceSineSection
from hild.model.params import UNCERTAIN, ParamsTable, PlantParams, params_from_table
from hild.model.plant import LoadProfile
from hild.model.program import _beside, scenario_reference
from hild.model.segments import OPEN, TRAJECTORY_MODELS, TRAJECTORY_TYPES
from hild.model.specimen import SpecimenParams, step_problems
from hild.model.trajectories import Trajectory
from hild.tables import Section, check, fail, load_toml

#: The longest RK4 step of the offline plant [s]: the realistic scenario's at 1 kHz (substeps = 1).
MAX_INTEGRATION_STEP = 1e-3
FAULT_KINDS = (
    "drop",
    "delay",
    "freeze",
    "corrupt_crc",
    "wrong_dlc",
    "silent",
    "error_frames",
    "bus_off",
    "offset",
    "spike",
    "backlog",
    "estop_open",
    "guard_open",
    "hpu_not_ready",
    "io_fault",
    "hpu_fault",
)
FAULT_TARGETS = ("position", "pressure", "valve_status", "rig_io", "hpu_status", "all")
#: The power unit's levels as a scenario names them (``[emulator.hpu] manual``), in HPUREQ_Level order.
HPU_LEVELS = ("off", "low", "high")


def _f(default: Any = ..., desc: str = "", unit_: str = "", **bounds: Any) -> Any:
    return Field(default, description=desc, json_schema_extra=unit(unit_), **bounds)


#: The most seeds, load steps, waypoints or multisine lines a scenario may hold (each is a loop or an array).
MAX_ITEMS = 100_000

Pair = Annotated[list[float], Field(min_length=2, max_length=2)]


class ScenarioSection(Section):
    """``[scenario]``."""

    name: str = _f(desc="the scenario's name")
    description: str = _f("", "free text")
    duration: float = _f(10.0, "simulated time", "s", gt=0.0, le=3600.0)
    rate: float = _f(1000.0, "control rate", "Hz", ge=50.0, le=20000.0)
    substeps: int = _f(2, "RK4 steps per control period", ge=1, le=64)
    seeds: list[Annotated[int, Field(ge=0, le=2**63 - 1)]] = _f(
        [1, 2, 3], "noise seeds (integers >= 0), one run each", min_length=1, max_length=1000
    )
    trajectory: str = _f("sine", "the default trajectory")
    initial_position: float = _f(0.0, "", "m", ge=-0.5, le=0.5)
    nominal_file: str = _f("", "a model file whose [nominal] is the base (relative to this file)")


class Noise(Section):
    """``[noise]``: sensor and input noise."""

    position: float = _f(0.0, "", "m rms", ge=0.0, le=0.01)
    input: float = _f(0.0, "", "V rms", ge=0.0, le=5.0)
    pressure: float = _f(0.0, "each chamber", "Pa rms", ge=0.0, le=5e6)
    force: float = _f(0.0, "load cell (read only with a [specimen])", "N rms", ge=0.0, le=1e4)
    force_offset: float = _f(0.0, "load cell's zero offset (bridge imbalance): what `hild ctl zero force` removes",
                             "N", ge=-1e6, le=1e6)  # fmt: skip


class SpecimenSection(Section):
    """``[specimen]``: a spring and damper between the rod and a reaction frame (:mod:`hild.model.specimen`)."""

    k: float = _f(desc="initial stiffness k_s0", unit_="N/m", gt=0.0, le=1e10)
    c: float = _f(0.0, "damping c_s", "N s/m", ge=0.0, le=1e7)
    y0: float | None = _f(
        None, "rod position where it is mounted unloaded (default scenario.initial_position)", "m", ge=-0.5, le=0.5
    )
    softening: float = _f(0.0, "alpha in F = k x (1 - alpha |x| / x_ref), flat beyond its peak", "", ge=0.0, le=1.0)
    x_ref: float = _f(0.01, "displacement the softening refers to", "m", gt=0.0, le=1.0)
    damage: float = _f(0.0, "stiffness fraction lost over damage_cycles", "", ge=0.0, le=1.0)
    damage_cycles: float = _f(1e6, "cycles over which damage is lost (N_ref)", "cycles", ge=1.0, le=1e12)
    hysteresis: float = _f(1e-5, "a reversal is a move back by more than this", "m", gt=0.0, le=0.01)
    failure_force: float | None = _f(None, "|F_s| at which it fails (none: never)", "N", gt=0.0, le=1e7)
    failure_cycles: float | None = _f(None, "cycles at which it fails (none: never)", "cycles", ge=0.5, le=1e12)
    residual: float = _f(0.0, "fraction of k_s and c_s left after failure", "", ge=0.0, le=1.0)

    def params(self, initial_position: float) -> SpecimenParams:
        return SpecimenParams(
            k=self.k,
            c=self.c,
            y0=initial_position if self.y0 is None else self.y0,
            softening=self.softening,
            x_ref=self.x_ref,
            damage=self.damage,
            damage_cycles=self.damage_cycles,
            hysteresis=self.hysteresis,
            failure_force=math.inf if self.failure_force is None else self.failure_force,
            failure_cycles=math.inf if self.failure_cycles is None else self.failure_cycles,
            residual=self.residual,
        )


class LoadSection(Section):
    """``[load]``: external force, a sine plus cumulative steps."""

    sine_amplitude: float = _f(0.0, "", "N", ge=-1e6, le=1e6)
    sine_frequency: float = _f(0.0, "", "Hz", ge=0.0, le=1000.0)
    steps: list[Pair] = _f([], "[time s, force N] pairs, cumulative", max_length=MAX_ITEMS)

    @field_validator("steps")
    @classmethod
    def _times(cls, steps: list[list[float]]) -> list[list[float]]:
        for i, (t, f) in enumerate(steps):
            if t < 0.0 or abs(f) > 1e7:
                raise ValueError(f"step {i} = {[t, f]!r}: time must be >= 0 s and |force| <= 1e7 N")
        return steps


class MonteCarloSpec(Section):
    """``[monte_carlo]``."""

    positional: ClassVar[tuple[str, ...]] = ("spread", "parameters", "seed")

    spread: float = _f(0.3, "relative spread, +-", "relative", ge=0.0, le=0.9)
    parameters: tuple[str, ...] = Field(UNCERTAIN, strict=False, max_length=64, description="PlantParams fields spread")
    seed: int = _f(7, "", ge=0, le=2**63 - 1)

    @field_validator("parameters")
    @classmethod
    def _names(cls, names: tuple[str, ...]) -> tuple[str, ...]:
        known = {f.name for f in dataclasses.fields(PlantParams)}
        for p in names:
            if p not in known:
                raise ValueError(f"{p!r} is not a plant parameter (one of {', '.join(sorted(known))})")
        return names


class PowerUnitSpec(Section):
    """``[emulator.hpu]``: the emulated hydraulic power unit, whose supply pressure the plant then gets (without
    this table the supply is the plant's ``P_s`` always). High pressure is the plant's ``P_s``."""

    low_fraction: float = _f(0.3, "low pressure as a fraction of high", "", gt=0.0, lt=1.0)
    tau: float = _f(0.5, "first-order time constant of the supply pressure", "s", ge=0.001, le=60.0)
    watchdog: float = _f(0.05, "heartbeat and request timeout while pressure is requested", "s", ge=0.005, le=10.0)
    status_rate: float = _f(100.0, "HPU_STATUS frames", "Hz", ge=1.0, le=1000.0)
    ready_band: float = _f(0.02, "settled (ready) within this fraction of high; off below it", "", gt=0.0, le=0.5)
    #: a unit switched by hand: it holds this level whatever the controller requests, and watches no heartbeat
    manual: Literal[HPU_LEVELS] | None = Field(  # type: ignore[valid-type]
        None, description="level of a unit switched by hand"
    )


class RigIoSpec(Section):
    """``[emulator.rig_io]``: the emulated rig I/O node (RIG_IO frames; without this table none are sent)."""

    rate: float = _f(100.0, "RIG_IO frames", "Hz", ge=1.0, le=1000.0)
    estop_closed: bool = Field(True, description="the e-stop chain is closed (all e-stops released)")
    guard_closed: bool = Field(True, description="the guard switch is closed")
    #: None: the power unit's ready bit with [emulator.hpu], else ready
    hpu_ready: bool | None = Field(None, description="the power unit's ready contact (default: the unit's own)")
    spare: int = Field(0, ge=0, le=15, description="the four spare inputs, bit 0 first")


class EmulatorSpec(Section):
    """``[emulator]``: what the CAN plant emulator sends and how it integrates."""

    position_rate: float = _f(1000.0, "position frames", "Hz", ge=1.0, le=10000.0)
    pressure_rate: float = _f(1000.0, "pressure frames", "Hz", ge=1.0, le=10000.0)
    status_rate: float = _f(100.0, "valve status frames", "Hz", ge=1.0, le=1000.0)
    watchdog: float = _f(0.005, "amplifier command watchdog", "s", ge=0.0005, le=1.0)
    integration_rate: float = _f(2000.0, "RK4 steps per second", "Hz", ge=1.0 / MAX_INTEGRATION_STEP, le=20000.0)
    sensor_latency: float = _f(0.0, "", "s", ge=0.0, le=0.1)
    #: A host that cannot keep the emulator's real time (a VM stalling it for tens of ms) would otherwise run the
    #: plant open loop on the held command over the whole stall: over a gap longer than this, the plant is held
    #: (time stops for it) and only the last ``max_gap`` is integrated.
    max_gap: float = _f(1.0, "longest gap in the emulator's steps integrated in full", "s", ge=0.001, le=60.0)
    #: true: the cylinder holds at initial_position until the amplifier is first enabled (a rig whose pump comes
    #: on with the first enable); false (default): the plant is integrated from the start, drifting under its load.
    hydraulics_on_enable: bool = Field(False, description="hydraulics come on with the amplifier's first enable")
    hpu: PowerUnitSpec | None = Field(None, description="the power unit ([emulator.hpu]; none: supply at P_s)")
    rig_io: RigIoSpec | None = Field(None, description="the rig I/O node ([emulator.rig_io]; none: not sent)")


class FaultSpec(Section):
    """A ``[[faults]]`` table: one scripted fault of the emulator (see :mod:`sim_target.faults`)."""

    positional: ClassVar[tuple[str, ...]] = ("kind", "target")

    kind: Literal[FAULT_KINDS] = _f(desc="what goes wrong")  # type: ignore[valid-type]
    target: Literal[FAULT_TARGETS] = _f("all", "which message(s)")  # type: ignore[valid-type]
    at: float = _f(0.0, "start, after the emulator's first step", "s", ge=0.0, le=1e6)
    duration: float = _f(0.0, "0: until the end", "s", ge=0.0, le=1e6)
    probability: float = _f(1.0, "per frame", ge=0.0, le=1.0)
    delay: float = _f(0.0, "", "s", ge=0.0, le=1.0)
    value: float = _f(0.0, "offset or spike", "m or Pa", ge=-1e9, le=1e9)
    period: float = _f(0.0, "repeat period (0: once)", "s", ge=0.0, le=1e6)


class ScenarioFile(Section):
    """A scenario file but its ``[trajectories.NAME]`` tables (dispatched on their ``type``)."""

    scenario: ScenarioSection
    nominal: ParamsTable = Field(default_factory=ParamsTable)  # type: ignore[valid-type]
    truth: ParamsTable = Field(default_factory=ParamsTable)  # type: ignore[valid-type]
    noise: Noise = Noise()
    specimen: SpecimenSection | None = None
    load: LoadSection = LoadSection()
    monte_carlo: MonteCarloSpec = MonteCarloSpec()
    emulator: EmulatorSpec = EmulatorSpec()
    faults: list[FaultSpec] = Field([], max_length=1000, description="scripted faults")


#: The trajectories every scenario has (a file's [trajectories.NAME] of the same name replaces one).
DEFAULT_TRAJECTORIES: dict[str, dict[str, Any]] = {
    "sine": {"type": "sine", "amplitude": 0.01, "frequency": 1.0},
    "square": {"type": "square", "amplitude": 0.01, "frequency": 0.5},
    "multisine": {"type": "multisine", "components": [[0.005, 0.5], [0.003, 1.0], [0.002, 2.0]]},
    "chirp": {"type": "chirp", "amplitude": 0.005, "f0": 0.1, "f1": 5.0, "sweep": 10.0},
}


@dataclass(frozen=True)
class Scenario:
    """A validated scenario. ``trajectories`` maps names to trajectory objects."""

    name: str
    description: str
    nominal: PlantParams
    truth: PlantParams
    noise: Noise
    load: LoadProfile
    trajectories: dict[str, Trajectory]
    trajectory: str
    duration: float
    rate: float
    substeps: int
    seeds: tuple[int, ...]
    initial_position: float = 0.0
    monte_carlo: MonteCarloSpec = field(default_factory=MonteCarloSpec)
    emulator: EmulatorSpec = field(default_factory=EmulatorSpec)
    faults: tuple[FaultSpec, ...] = ()
    source: str = ""
    specimen: SpecimenParams | None = None
    #: the force references of the force laws, by name (a scenario with a specimen may have them)
    force_trajectories: dict[str, ForceSine] = field(default_factory=dict)

    def substeps_at(self, rate: float) -> int:
        """RK4 steps per control period at ``rate`` [Hz]: ``substeps``, or more where the period would make a
        step longer than :data:`MAX_INTEGRATION_STEP` (at 100 Hz, 10 ms steps diverge on the 2 ms valve lag and
        the hydraulic mode; at 1 kHz and above nothing changes)."""
        return max(self.substeps, math.ceil(1.0 / (rate * MAX_INTEGRATION_STEP) - 1e-9))

    def trajectory_named(self, name: str) -> Trajectory:
        try:
            return self.trajectories[name]
        except KeyError as err:
            raise ScenarioError(
                f"scenario {self.name!r}: no trajectory {name!r}; it has {', '.join(self.trajectories)}"
            ) from err

    def force_trajectory_named(self, name: str) -> ForceSine:
        try:
            return self.force_trajectories[name]
        except KeyError as err:
            have = ", ".join(self.force_trajectories) or "none"
            raise ScenarioError(f"scenario {self.name!r}: no force trajectory {name!r}; it has {have}") from err

    def with_overrides(self, **values: object) -> Scenario:
        return dataclasses.replace(self, **values)


def load_scenario(name_or_path: str) -> Scenario:
    """Load a shipped scenario by name (``realistic``) or a scenario file by path."""
    try:
        path = paths.resolve(name_or_path, "scenarios")
        raw = load_toml(path)
    except ConfigError as err:
        raise ScenarioError(str(err)) from err
    return scenario_from_dict(raw, str(path))


def scenario_from_dict(raw: dict[str, object], source: str = "<scenario>") -> Scenario:
    """Validate a scenario table (as read from TOML) and build the :class:`Scenario`; all-or-nothing."""
    raw = dict(raw)
    trajectories_raw = raw.pop("trajectories", {})
    force_raw = raw.pop("force_trajectories", None)
    problems_: list[str] = []
    v: ScenarioFile | None = None
    try:
        v = ScenarioFile.model_validate(raw)
    except ValidationError as err:
        problems_.extend(problems(err, ScenarioFile))
    trajectories = {name: _trajectory(name, table) for name, table in DEFAULT_TRAJECTORIES.items()}
    if not isinstance(trajectories_raw, dict):
        problems_.append("[trajectories] must be a table of [trajectories.NAME] tables")
        trajectories_raw = {}
    for tname, table in trajectories_raw.items():
        try:
            trajectories[tname] = _trajectory(tname, table)
        except ValueError as err:
            problems_.extend(str(err).splitlines())
    force_trajectories = _force_trajectories(force_raw, problems_)
    if force_trajectories and v is not None and v.specimen is None:
        problems_.append("[force_trajectories]: a force reference needs a [specimen] for the load cell to read")
    nominal_base = PlantParams()
    if v is not None:
        problems_.extend(_semantic_checks(v, trajectories))
        if v.scenario.nominal_file:
            try:
                nominal_base = load_nominal_file(_beside(v.scenario.nominal_file, source))
            except ConfigError as err:
                problems_.append(f"scenario.nominal_file: {err}")
    if problems_:
        raise fail(source, problems_, ScenarioError)
    assert v is not None
    s = v.scenario
    nominal = params_from_table(v.nominal, nominal_base)
    truth = params_from_table(v.truth, nominal)
    return Scenario(
        name=s.name,
        description=s.description,
        nominal=nominal,
        truth=truth,
        noise=v.noise,
        load=LoadProfile(v.load.sine_amplitude, v.load.sine_frequency, tuple((a, b) for a, b in v.load.steps)),
        trajectories=trajectories,
        trajectory=s.trajectory,
        duration=s.duration,
        rate=s.rate,
        substeps=s.substeps,
        seeds=tuple(s.seeds),
        initial_position=s.initial_position,
        monte_carlo=v.monte_carlo,
        emulator=v.emulator,
        faults=tuple(v.faults),
        source=source,
        specimen=v.specimen.params(s.initial_position) if v.specimen is not None else None,
        force_trajectories=force_trajectories,
    )


#: The most force references one scenario holds.
MAX_FORCE_TRAJECTORIES = 64


def _force_trajectories(raw: Any, problems_: list[str]) -> dict[str, ForceSine]:
    """The ``[force_trajectories.NAME]`` tables, each checked; problems appended naming the key."""
    if raw is None:
        return {}
    if not isinstance(raw, dict):
        problems_.append(f"[force_trajectories] must be a table of tables, got {type(raw).__name__}")
        return {}
    if len(raw) > MAX_FORCE_TRAJECTORIES:
        problems_.append(f"[force_trajectories]: {len(raw)} tables, at most {MAX_FORCE_TRAJECTORIES}")
        return {}
    out = {}
    for name, table in raw.items():
        where = f"force_trajectories.{reprlib.repr(name)[1:-1]}"
        if not isinstance(table, dict):
            problems_.append(f"[{where}] must be a table, got {type(table).__name__}")
            continue
        try:
            out[name] = ForceSineSection.model_validate(table).trajectory(name)
        except ValidationError as err:
            problems_.extend(problems(err, ForceSineSection, where))
    return out


def load_nominal_file(path: str | Path) -> PlantParams:
    """The ``[nominal]`` table of a TOML file (a model written by ``hild identify``, or any file with one),
    validated like a scenario's ``[nominal]``, over the project's parameter set."""
    raw = load_toml(path)
    if "nominal" not in raw:
        raise ConfigError(f"{path}: no [nominal] table")
    return params_from_table(check(ParamsTable, raw["nominal"], str(path), "nominal"), PlantParams())


def _semantic_checks(v: ScenarioFile, trajectories: dict[str, Trajectory]) -> list[str]:
    problems_ = []
    if v.scenario.trajectory not in trajectories:
        problems_.append(
            f"scenario.trajectory = {v.scenario.trajectory!r}: not a trajectory of this scenario "
            f"(defined: {', '.join(trajectories)})"
        )
    for section in ("nominal", "truth"):
        tau = getattr(v, section).valve_tau
        if tau is not None and tau > 0.05:
            problems_.append(f"{section}.valve_tau = {tau!r}: out of range, expected number in [0, 0.05] [s]")
    if v.specimen is not None and not problems_:
        problems_.extend(_specimen_checks(v))
    return problems_


def _specimen_checks(v: ScenarioFile) -> list[str]:
    """The specimen's own mode resolved by the offline and the emulator's integration steps."""
    sp = v.specimen
    assert sp is not None
    truth = params_from_table(v.truth, params_from_table(v.nominal, PlantParams()))
    m = float(truth.m)
    sub = max(v.scenario.substeps, math.ceil(1.0 / (v.scenario.rate * MAX_INTEGRATION_STEP) - 1e-9))
    h = max(1.0 / (v.scenario.rate * sub), 1.0 / v.emulator.integration_rate)
    return step_problems(sp.k, sp.c, m, h)


def _trajectory(name: str, table: Any) -> Trajectory:
    """A ``[trajectories.NAME]`` table as a one-segment program (:func:`hild.model.program.scenario_reference`),
    checked by the program's segment model of its ``type``; ValueError lists the problems."""
    where = f"trajectories.{name}"
    if not isinstance(table, dict):
        raise ValueError(f"[{where}] must be a table")
    kind = table.get("type")
    if not isinstance(kind, str) or kind not in TRAJECTORY_MODELS:  # a list or a table is no key of the models
        raise ValueError(f"{where}.type = {_Shown(kind)!r}: expected one of {', '.join(TRAJECTORY_TYPES)}")
    model = TRAJECTORY_MODELS[kind]
    try:
        return scenario_reference(model.model_validate(table, context=OPEN))
    except ValidationError as err:
        lines = [line if where in line else f"{where}: {line}" for line in problems(err, model, where)]
        if any(line.startswith("missing key") for line in lines):  # the form before: a default for each key
            lines.append(f"{where}: a trajectory table names every parameter its segment of a program needs")
        raise ValueError("\n".join(lines)) from err
