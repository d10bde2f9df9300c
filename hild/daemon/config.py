"""The daemon's configuration: one TOML file, typed and validated at start-up, unknown keys rejected.

Shipped: ``configs/rig.toml`` (a real rig on can0), ``configs/vcan.toml`` (daemon and ``hild-sim`` on vcan0),
``configs/sim.toml`` (the embedded simulation on the in-process virtual bus). ``hild check-config PATH`` checks one.
Loading is all-or-nothing: a :class:`~hild.errors.ConfigError` lists every problem, naming the key, the value and
the expected type or range, and the daemon touches nothing (no bus is opened) before a config has passed.
No environment variable changes a loaded config (``HILD_CONFIG_DIR`` only moves where shipped names resolve).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

from drivers.can_config import CanConfig
from drivers.errors import DriverConfigError
from hild import paths
from hild.errors import ConfigError
from hild.model import controllers
from hild.model.gains import GainSet, load_gains
from hild.model.scenario import Scenario, load_scenario
from hild.schema import Field, load_toml, positive, validate
from hild.telemetry.config import TELEMETRY_SPEC, TelemetryConfig
from hild.telemetry.remote import REMOTE_SPEC, RemoteConfig, with_remote

#: "auto": sleep, then spin the last ``spin_margin`` under SCHED_FIFO; plain sleep when FIFO was refused (a
#: spinning thread under the normal policy uses up its share and is preempted: more overruns, not fewer).
WAIT_STRATEGIES = ("auto", "sleep", "sleep+spin", "spin")
EMULATOR_MODES = ("lockstep", "thread")


CONFIG_SPEC: dict[str, Any] = {
    "rig": {
        "name": Field(str, default="rig"),
        "description": Field(str, default=""),
    },
    "loop": {
        "rate": Field(float, default=1000.0, min=100.0, max=10000.0, unit="Hz"),
        "wait": Field(str, default="auto", choices=WAIT_STRATEGIES),
        "spin_margin": Field(float, default=200e-6, min=0.0, max=0.01, unit="s"),
        "overrun_streak_trip": Field(int, default=20, min=1, max=100000, unit="cycles"),
        "duration": Field(float, default=0.0, min=0.0, unit="s (0: until stopped)"),
    },
    "realtime": {
        "sched_fifo": Field(bool, default=True),
        "priority": Field(int, default=80, min=1, max=99),
        "cpus": Field(list, default=[], item=int, min=0),
        "mlockall": Field(bool, default=True),
        "gc": Field(str, default="freeze", choices=("freeze", "default")),
    },
    "can": {
        "interface": Field(str, default="socketcan"),
        "channel": Field(str, default="can0"),
        "bitrate": Field(int, default=1_000_000, min=10_000, max=1_000_000, unit="bit/s"),
        "dbc": Field(str, default="", unit="path; empty: the shipped configs/hild.dbc"),
        "bus_options": Field(dict, default={}, unit="extra keyword arguments for can.Bus"),
        "rx_queue_size": Field(int, default=4096, min=16, max=1_000_000, unit="frames (virtual bus)"),
        "max_frames_per_read": Field(int, default=256, min=4, max=100_000),
        "max_lost_frames": Field(
            int, default=None, min=0, max=14, unit="lost frames in a row still OK (absent: the DBC's)"
        ),
    },
    "control": {
        "controller": Field(str, default="eso-bsmc", choices=controllers.NAMES),
        "gains": Field(str, default="tuned", unit="name or path"),
        "model": Field(str, default="realistic", unit="scenario name or path whose [nominal] is the model"),
    },
    "reference": {
        "scenario": Field(str, default="realistic", unit="scenario name or path defining the trajectories"),
        "trajectory": Field(str, default="sine"),
        "soft_start": Field(float, default=1.0, min=0.0, max=60.0, unit="s"),
        "autostart": Field(bool, default=True),
        "offset": Field(float, default=0.0, min=-0.5, max=0.5, unit="m, added to the trajectory"),
    },
    "safety": {
        "position_min": Field(float, default=-0.05, min=-0.5, max=0.5, unit="m"),
        "position_max": Field(float, default=0.05, min=-0.5, max=0.5, unit="m"),
        "pressure_max": positive(float, 9.8e6, max=40e6, unit="Pa (each chamber and |P_L|)"),
        "command_limit": positive(float, 10.0, max=10.0, unit="V"),
        "command_rate_limit": positive(float, 5000.0, unit="V/s"),
        "saturation_cycles": Field(int, default=500, min=1, unit="cycles at the limit that trip"),
        "following_error": positive(float, 0.005, max=0.5, unit="m"),
        "following_error_cycles": Field(int, default=20, min=1, unit="cycles"),
        "stale_cycles": Field(int, default=5, min=1, max=1000, unit="cycles without a fresh valid sample"),
        "e2e_errors": Field(int, default=10, min=1, unit="bad frames within e2e_window that trip"),
        "e2e_window": Field(int, default=1000, min=1, unit="cycles"),
        "amp_status_timeout": positive(float, 0.05, max=10.0, unit="s"),
        "ready_cycles": Field(int, default=20, min=1, unit="fresh valid cycles before READY"),
        "send_failures": Field(int, default=10, min=1, unit="consecutive failed command sends that trip"),
        "fault_file": Field(str, default="", unit="path that keeps a fault latched across restarts"),
    },
    "telemetry": {k: f for k, f in TELEMETRY_SPEC.items() if k != "rig"},  # the rig is [rig].name
    "remote": REMOTE_SPEC,  # remote control over Zenoh with mutual TLS; off by default
    "sim": {
        "scenario": Field(str, default="realistic", unit="scenario name or path of the emulated plant"),
        "emulator": Field(str, default="lockstep", choices=EMULATOR_MODES),
        "amp_watchdog": Field(
            float, default=0.0, min=0.0, max=1.0, unit="s; > 0 replaces the scenario's [emulator] watchdog"
        ),
    },
}


@dataclass(frozen=True)
class Section:
    """Base of the typed sections: built from a validated table."""

    @classmethod
    def of(cls, table: dict[str, Any]) -> Any:
        return cls(**{f.name: table[f.name] for f in fields(cls)})


@dataclass(frozen=True)
class RigConfig(Section):
    name: str
    description: str


@dataclass(frozen=True)
class LoopConfig(Section):
    rate: float
    wait: str
    spin_margin: float
    overrun_streak_trip: int
    duration: float

    @property
    def period_ns(self) -> int:
        return round(1e9 / self.rate)


@dataclass(frozen=True)
class RealtimeConfig(Section):
    sched_fifo: bool
    priority: int
    cpus: list[int]
    mlockall: bool
    gc: str


@dataclass(frozen=True)
class ControlConfig(Section):
    controller: str
    gains: str
    model: str


@dataclass(frozen=True)
class ReferenceConfig(Section):
    scenario: str
    trajectory: str
    soft_start: float
    autostart: bool
    offset: float


@dataclass(frozen=True)
class SafetyConfig(Section):
    position_min: float
    position_max: float
    pressure_max: float
    command_limit: float
    command_rate_limit: float
    saturation_cycles: int
    following_error: float
    following_error_cycles: int
    stale_cycles: int
    e2e_errors: int
    e2e_window: int
    amp_status_timeout: float
    ready_cycles: int
    send_failures: int
    fault_file: str


@dataclass(frozen=True)
class SimConfig(Section):
    scenario: str
    emulator: str
    amp_watchdog: float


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

    def summary(self) -> dict[str, Any]:
        """What the daemon reports about its config (status queries, start-up log)."""
        return {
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


def load_config(path: str | os.PathLike[str], overrides: dict[str, dict[str, Any]] | None = None) -> DaemonConfig:
    """Load, validate and resolve a daemon config file. ``overrides`` (section -> key -> value, e.g. from CLI
    options) are applied to the raw table before validation, so they are checked like the file itself."""
    p = paths.resolve(str(path), "", what="config") if not Path(path).is_file() else Path(path)
    raw = load_toml(p)
    for section, values in (overrides or {}).items():
        raw.setdefault(section, {})
        if not isinstance(raw[section], dict):
            break
        raw[section].update(values)
    return config_from_dict(raw, str(p))


def config_from_dict(raw: dict[str, Any], source: str = "<config>") -> DaemonConfig:
    v = validate(raw, CONFIG_SPEC, source)
    problems: list[str] = []
    s = v["safety"]
    if s["position_min"] >= s["position_max"]:
        problems.append(
            f"safety.position_min = {s['position_min']!r} must be below safety.position_max = {s['position_max']!r}"
        )
    can_table = {k: val for k, val in v["can"].items() if val is not None and val != ""}
    can_cfg = None
    if "dbc" not in can_table:
        can_table["dbc"] = str(paths.config_dir() / "hild.dbc")
    if not Path(can_table["dbc"]).is_file():
        problems.append(f"can.dbc = {can_table['dbc']!r}: no such file")
    else:
        try:
            can_cfg = CanConfig(**can_table)
        except DriverConfigError as err:
            problems.append(str(err).replace("CAN config ", "can."))
    ncpu = os.cpu_count() or 1
    for cpu in v["realtime"]["cpus"]:
        if cpu >= ncpu:
            problems.append(f"realtime.cpus: CPU {cpu} does not exist (this host has {ncpu})")
    gains: GainSet | None = None
    model: Scenario | None = None
    traj: Scenario | None = None
    try:
        gains = load_gains(v["control"]["gains"])
    except ConfigError as err:
        problems.append(f"control.gains = {v['control']['gains']!r}: {err}")
    try:
        model = load_scenario(v["control"]["model"])
    except ConfigError as err:
        problems.append(f"control.model = {v['control']['model']!r}: {err}")
    try:
        traj = load_scenario(v["reference"]["scenario"])
    except ConfigError as err:
        problems.append(f"reference.scenario = {v['reference']['scenario']!r}: {err}")
    if traj is not None:
        r = v["reference"]
        if r["trajectory"] not in traj.trajectories:
            problems.append(
                f"reference.trajectory = {r['trajectory']!r}: not defined in scenario {traj.name!r} "
                f"(defined: {', '.join(traj.trajectories)})"
            )
        else:
            lo, hi = s["position_min"], s["position_max"]
            peak = traj.trajectories[r["trajectory"]].peak
            if r["offset"] - peak < lo or r["offset"] + peak > hi:
                problems.append(
                    f"reference.trajectory = {r['trajectory']!r} spans "
                    f"{r['offset'] - peak:+.4f}..{r['offset'] + peak:+.4f} m,"
                    f" outside safety.position_min/max = {lo}..{hi} m"
                )
    tel_cfg = None
    try:
        tv = dict(v["telemetry"])
        tel_cfg = TelemetryConfig(
            rig=v["rig"]["name"], **{**tv, "listen": tuple(tv["listen"]), "connect": tuple(tv["connect"])}
        )
    except ConfigError as err:
        problems.append(str(err).replace("telemetry.rig", "rig.name"))
    remote_cfg = None
    try:
        remote_cfg = RemoteConfig.of(v["remote"])
        if tel_cfg is not None and tel_cfg.enabled:
            tel_cfg = with_remote(tel_cfg, remote_cfg)  # one session: viewers read telemetry over the same TLS
    except ConfigError as err:
        problems.append(str(err))
    if problems:
        raise ConfigError(f"{source}: " + ("\n  " if len(problems) > 1 else "") + "\n  ".join(problems))
    assert tel_cfg is not None and remote_cfg is not None
    assert gains is not None and model is not None and traj is not None and can_cfg is not None
    return DaemonConfig(
        rig=RigConfig.of(v["rig"]),
        loop=LoopConfig.of(v["loop"]),
        realtime=RealtimeConfig.of(v["realtime"]),
        can=can_cfg,
        control=ControlConfig.of(v["control"]),
        reference=ReferenceConfig.of(v["reference"]),
        safety=SafetyConfig.of(v["safety"]),
        telemetry=tel_cfg,
        sim=SimConfig.of(v["sim"]),
        gains=gains,
        model=model,
        trajectories=traj,
        source=source,
        remote=remote_cfg,
    )
