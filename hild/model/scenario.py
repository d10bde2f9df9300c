"""Scenarios: what plant is simulated or emulated, against which nominal model, with what noise, load and
trajectories. A scenario is a TOML file; the shipped ones live in ``configs/scenarios/`` (``paper``,
``realistic``) and a user may write their own. Loading validates every key, type and range and rejects unknown
keys; a bad file raises :class:`~hild.errors.ScenarioError` listing every problem, and nothing runs.

File layout (all SI; every section optional except ``[scenario]``)::

    [scenario]      name, description, duration [s], rate [Hz], substeps (RK4 steps per control period; at
                    least what keeps a step within 1 ms), seeds, trajectory (default)
    [nominal]       the controllers' model: values override the project's parameter set (or the [nominal]
                    table of the file scenario.nominal_file names, e.g. a model ``hild identify`` wrote; a
                    relative path is relative to the scenario file); scale = {B = 1.1}
    [truth]         the plant: values override the nominal model; scale = {...} multiplies
    [noise]         position [m rms], input [V rms], pressure [Pa rms per chamber]
    [load]          sine_amplitude [N], sine_frequency [Hz], steps = [[t s, F N], ...] (cumulative)
    [trajectories.NAME]  type = sine | square | multisine | chirp | waypoints, and its parameters
    [monte_carlo]   spread (relative, +-), parameters (names of PlantParams fields), seed
    [emulator]      sensor frame rates, amplifier watchdog, used by the CAN plant emulator
    [[faults]]      scripted fault injection for the emulator (kind, target, at, duration, ...)
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hild import paths
from hild.errors import ConfigError, ScenarioError
from hild.model.params import UNCERTAIN, PlantParams, params_from_table, params_spec
from hild.model.plant import LoadProfile
from hild.model.trajectories import Chirp, MultiSine, Sine, Square, Trajectory, filtered_waypoints
from hild.schema import Field, load_toml, positive, validate

#: The longest RK4 step of the offline plant [s]: the realistic scenario's at 1 kHz (substeps = 1).
MAX_INTEGRATION_STEP = 1e-3
TRAJECTORY_TYPES = ("sine", "square", "multisine", "chirp", "waypoints")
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
)
FAULT_TARGETS = ("position", "pressure", "valve_status", "all")


SCENARIO_SPEC: dict[str, Any] = {
    "scenario": {
        "name": Field(str),
        "description": Field(str, default=""),
        "duration": positive(float, 10.0, max=3600.0, unit="s"),
        "rate": Field(float, default=1000.0, min=50.0, max=20000.0, unit="Hz"),
        "substeps": Field(int, default=2, min=1, max=64),
        "seeds": Field(list, default=[1, 2, 3], item=int, min=0),
        "trajectory": Field(str, default="sine"),
        "initial_position": Field(float, default=0.0, min=-0.5, max=0.5, unit="m"),
        "nominal_file": Field(str, default=""),
    },
    "nominal": params_spec(),
    "truth": params_spec(),
    "noise": {
        "position": Field(float, default=0.0, min=0.0, max=0.01, unit="m rms"),
        "input": Field(float, default=0.0, min=0.0, max=5.0, unit="V rms"),
        "pressure": Field(float, default=0.0, min=0.0, max=5e6, unit="Pa rms"),
    },
    "load": {
        "sine_amplitude": Field(float, default=0.0, min=-1e6, max=1e6, unit="N"),
        "sine_frequency": Field(float, default=0.0, min=0.0, max=1000.0, unit="Hz"),
        "steps": Field(list, default=[], item=list),
    },
    "monte_carlo": {
        "spread": Field(float, default=0.3, min=0.0, max=0.9, unit="relative"),
        "parameters": Field(list, default=list(UNCERTAIN), item=str),
        "seed": Field(int, default=7, min=0),
    },
    "emulator": {
        "position_rate": Field(float, default=1000.0, min=1.0, max=10000.0, unit="Hz"),
        "pressure_rate": Field(float, default=1000.0, min=1.0, max=10000.0, unit="Hz"),
        "status_rate": Field(float, default=100.0, min=1.0, max=1000.0, unit="Hz"),
        "watchdog": Field(float, default=0.005, min=0.0005, max=1.0, unit="s"),
        "integration_rate": Field(float, default=2000.0, min=1.0 / MAX_INTEGRATION_STEP, max=20000.0, unit="Hz"),
        "sensor_latency": Field(float, default=0.0, min=0.0, max=0.1, unit="s"),
    },
}

_TRAJ_SPECS: dict[str, dict[str, Field]] = {
    "sine": {
        "amplitude": Field(float, default=0.01, min=-0.5, max=0.5, unit="m"),
        "frequency": positive(float, 1.0, unit="Hz"),
        "offset": Field(float, default=0.0, unit="m"),
    },
    "square": {
        "amplitude": Field(float, default=0.01, min=-0.5, max=0.5, unit="m"),
        "frequency": positive(float, 0.5, unit="Hz"),
        "prefilter": positive(float, 20.0, unit="rad/s"),
    },
    "multisine": {"components": Field(list, default=[[0.005, 0.5], [0.003, 1.0], [0.002, 2.0]], item=list)},
    "chirp": {
        "amplitude": Field(float, default=0.005, min=-0.5, max=0.5, unit="m"),
        "f0": positive(float, 0.1, unit="Hz"),
        "f1": positive(float, 5.0, unit="Hz"),
        "sweep": positive(float, 10.0, unit="s"),
    },
    "waypoints": {"points": Field(list, item=list), "prefilter": positive(float, 20.0, unit="rad/s")},
}

FAULT_SPEC: dict[str, Field] = {
    "kind": Field(str, choices=FAULT_KINDS),
    "target": Field(str, default="all", choices=FAULT_TARGETS),
    "at": Field(float, default=0.0, min=0.0, unit="s"),
    "duration": Field(float, default=0.0, min=0.0, unit="s (0: until the end)"),
    "probability": Field(float, default=1.0, min=0.0, max=1.0),
    "delay": Field(float, default=0.0, min=0.0, max=1.0, unit="s"),
    "value": Field(float, default=0.0, unit="m or Pa"),
    "period": Field(float, default=0.0, min=0.0, unit="s"),
}

DEFAULT_TRAJECTORIES: dict[str, Trajectory] = {
    "sine": Sine(),
    "square": Square(),
    "multisine": MultiSine(),
    "chirp": Chirp(),
}


@dataclass(frozen=True)
class Noise:
    position: float = 0.0  # m rms
    input: float = 0.0  # V rms
    pressure: float = 0.0  # Pa rms, each chamber


@dataclass(frozen=True)
class MonteCarloSpec:
    spread: float = 0.3
    parameters: tuple[str, ...] = UNCERTAIN
    seed: int = 7


@dataclass(frozen=True)
class EmulatorSpec:
    position_rate: float = 1000.0
    pressure_rate: float = 1000.0
    status_rate: float = 100.0
    watchdog: float = 0.005
    integration_rate: float = 2000.0
    sensor_latency: float = 0.0


@dataclass(frozen=True)
class FaultSpec:
    kind: str
    target: str = "all"
    at: float = 0.0
    duration: float = 0.0
    probability: float = 1.0
    delay: float = 0.0
    value: float = 0.0
    period: float = 0.0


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

    def with_overrides(self, **values: Any) -> Scenario:
        return dataclasses.replace(self, **values)


def load_scenario(name_or_path: str) -> Scenario:
    """Load a shipped scenario by name (``realistic``) or a scenario file by path."""
    try:
        path = paths.resolve(name_or_path, "scenarios")
        raw = load_toml(path)
    except ConfigError as err:
        raise ScenarioError(str(err)) from err
    return scenario_from_dict(raw, str(path))


def scenario_from_dict(raw: dict[str, Any], source: str = "<scenario>") -> Scenario:
    """Validate a scenario table (as read from TOML) and build the :class:`Scenario`; all-or-nothing."""
    raw = dict(raw)
    trajectories_raw = raw.pop("trajectories", {})
    faults_raw = raw.pop("faults", [])
    problems: list[str] = []
    try:
        v = validate(raw, SCENARIO_SPEC, source)
    except ConfigError as err:
        problems.extend(_lines(err, source))
        v = None
    trajectories = dict(DEFAULT_TRAJECTORIES)
    if not isinstance(trajectories_raw, dict):
        problems.append("[trajectories] must be a table of [trajectories.NAME] tables")
        trajectories_raw = {}
    for tname, table in trajectories_raw.items():
        try:
            trajectories[tname] = _trajectory(tname, table, source)
        except ConfigError as err:
            problems.extend(_lines(err, source))
    faults: list[FaultSpec] = []
    if not isinstance(faults_raw, list):
        problems.append("faults must be an array of tables ([[faults]])")
        faults_raw = []
    for i, table in enumerate(faults_raw):
        try:
            faults.append(FaultSpec(**validate(table, FAULT_SPEC, source, f"faults[{i}]")))
        except ConfigError as err:
            problems.extend(_lines(err, source))
    nominal_base = PlantParams()
    if v is not None:
        problems.extend(_semantic_checks(v, trajectories))
        if v["scenario"]["nominal_file"]:
            try:
                nominal_base = load_nominal_file(_beside(v["scenario"]["nominal_file"], source))
            except ConfigError as err:
                problems.append(f"scenario.nominal_file: {err}")
    if problems:
        raise ScenarioError(f"{source}: " + ("\n  " if len(problems) > 1 else "") + "\n  ".join(problems))
    assert v is not None
    s = v["scenario"]
    nominal = params_from_table(v["nominal"], nominal_base)
    truth = params_from_table(v["truth"], nominal)
    load = v["load"]
    mc = v["monte_carlo"]
    return Scenario(
        name=s["name"],
        description=s["description"],
        nominal=nominal,
        truth=truth,
        noise=Noise(**v["noise"]),
        load=LoadProfile(
            load["sine_amplitude"], load["sine_frequency"], tuple((float(a), float(b)) for a, b in load["steps"])
        ),
        trajectories=trajectories,
        trajectory=s["trajectory"],
        duration=s["duration"],
        rate=s["rate"],
        substeps=s["substeps"],
        seeds=tuple(s["seeds"]),
        initial_position=s["initial_position"],
        monte_carlo=MonteCarloSpec(mc["spread"], tuple(mc["parameters"]), mc["seed"]),
        emulator=EmulatorSpec(**v["emulator"]),
        faults=tuple(faults),
        source=source,
    )


def load_nominal_file(path: str | Path) -> PlantParams:
    """The ``[nominal]`` table of a TOML file (a model written by ``hild identify``, or any file with one),
    validated like a scenario's ``[nominal]``, over the project's parameter set."""
    raw = load_toml(path)
    if "nominal" not in raw:
        raise ConfigError(f"{path}: no [nominal] table")
    return params_from_table(validate(raw["nominal"], params_spec(), str(path), "nominal"), PlantParams())


def _beside(name: str, source: str) -> Path:
    p = Path(name)
    if p.is_absolute() or source.startswith("<"):
        return p
    return Path(source).parent / p


def _lines(err: ConfigError, source: str) -> list[str]:
    text = str(err)
    if text.startswith(source + ": "):
        text = text[len(source) + 2 :]
    return [line.strip() for line in text.splitlines() if line.strip()]


def _finite_number(x: object) -> bool:
    """A TOML number that is finite (NaN and inf are TOML numbers too)."""
    return isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x)


def _semantic_checks(v: dict[str, Any], trajectories: dict[str, Trajectory]) -> list[str]:
    problems = []
    s = v["scenario"]
    if s["trajectory"] not in trajectories:
        problems.append(
            f"scenario.trajectory = {s['trajectory']!r}: not a trajectory of this scenario "
            f"(defined: {', '.join(trajectories)})"
        )
    if not s["seeds"]:
        problems.append("scenario.seeds = []: expected at least one seed")
    for i, step in enumerate(v["load"]["steps"]):
        if len(step) != 2 or not all(_finite_number(x) for x in step):
            problems.append(f"load.steps[{i}] = {step!r}: expected finite numbers [time s, force N]")
        elif step[0] < 0:
            problems.append(f"load.steps[{i}] = {step!r}: time must be >= 0 s")
    names = {f.name for f in dataclasses.fields(PlantParams)}
    for p in v["monte_carlo"]["parameters"]:
        if p not in names:
            problems.append(
                f"monte_carlo.parameters: {p!r} is not a plant parameter (one of {', '.join(sorted(names))})"
            )
    for section in ("nominal", "truth"):
        tau = v[section].get("valve_tau")
        if tau is not None and tau > 0.05:
            problems.append(f"{section}.valve_tau = {tau!r}: out of range, expected number in [0, 0.05] [s]")
    return problems


def _trajectory(name: str, table: Any, source: str) -> Trajectory:
    where = f"trajectories.{name}"
    if not isinstance(table, dict):
        raise ConfigError(f"{source}: [{where}] must be a table")
    kind = table.get("type")
    if kind not in TRAJECTORY_TYPES:
        raise ConfigError(f"{source}: {where}.type = {kind!r}: expected one of {', '.join(TRAJECTORY_TYPES)}")
    spec = {"type": Field(str), **_TRAJ_SPECS[kind]}
    v = validate(table, spec, source, where)
    if kind == "sine":
        return Sine(v["amplitude"], v["frequency"], v["offset"])
    if kind == "square":
        return Square(v["amplitude"], v["frequency"], v["prefilter"])
    if kind == "chirp":
        return Chirp(v["amplitude"], v["f0"], v["f1"], v["sweep"])
    pairs = v["components"] if kind == "multisine" else v["points"]
    key = "components" if kind == "multisine" else "points"
    checked = []
    for i, pair in enumerate(pairs):
        if len(pair) != 2 or not all(_finite_number(x) for x in pair):
            what = "[amplitude m, frequency Hz]" if kind == "multisine" else "[time s, position m]"
            what = "finite numbers " + what
            raise ConfigError(f"{source}: {where}.{key}[{i}] = {pair!r}: expected {what}")
        checked.append((float(pair[0]), float(pair[1])))
    if not checked:
        raise ConfigError(f"{source}: {where}.{key} is empty")
    if kind == "multisine":
        return MultiSine(tuple(checked))
    return filtered_waypoints(checked, v["prefilter"])


def scenario_path_names() -> list[str]:
    return sorted(p.stem for p in (paths.config_dir() / "scenarios").glob("*.toml"))
