"""The supervisor's envelope, and what the nominal model says a reference takes to stay in it.

Pure (no IO): used by ``hild excite`` (through :mod:`hild.commission.limits` and
:mod:`hild.commission.safety`, which re-export and call these) and by test programs
(:mod:`hild.model.program_check`) before they are armed.

Closed loop, the reference is assumed tracked exactly and the nominal model gives what that takes (eq. 3-4)::

    P_L = (m y'' + B y' + K y) / A,      P_L' = (m y''' + B y'' + K y') / A
    Q_L = A y' + C_t P_L + V_t / (4 beta_e) P_L'
    u   = Q_L / (flow_gain sqrt(P_s - sign(Q_L) P_L))

The plant's capability, in plain numbers: the fastest it can move is the no-load flow at supply pressure
with the largest command over the piston area (:func:`velocity_capability`); the hardest it can accelerate is
the force of the largest load pressure over the moving mass (:func:`acceleration_capability`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from pydantic import Field, field_validator

from hild.configcore import unit
from hild.errors import ConfigError, ExcitationError
from hild.model.params import PlantParams
from hild.model.specimen import SpecimenParams
from hild.tables import Section


class LimitsTable(Section):
    """``[limits]`` of an excitation config: the envelope an excitation must stay in, SI."""

    position_min: float = Field(-0.05, ge=-0.5, le=0.5, json_schema_extra=unit("m"))
    position_max: float = Field(0.05, ge=-0.5, le=0.5, json_schema_extra=unit("m"))
    pressure_max: float = Field(6.0e6, gt=0.0, le=40e6, json_schema_extra=unit("Pa, |P_L|"))
    command_max: float = Field(10.0, gt=0.0, le=10.0, json_schema_extra=unit("V"))
    velocity_max: float = Field(0.5, gt=0.0, le=10.0, json_schema_extra=unit("m/s"))
    margin: float = Field(1.5, ge=1.0, le=10.0, description="peaks are multiplied by this", json_schema_extra=unit("x"))
    position_allowance: float = Field(
        0.002, ge=0.0, le=0.1, description="added to the position peaks on each side", json_schema_extra=unit("m")
    )


class Limits(LimitsTable):
    """The envelope an excitation must stay in: ``[limits]``, or the supervisor's (``daemon_limits``), SI."""

    #: Steepest command the supervisor passes unchanged [V/s] (its slew limit; none in an excitation config).
    command_rate_max: float = Field(math.inf, gt=0.0, allow_inf_nan=True, json_schema_extra=unit("V/s"))
    #: Where each limit came from, for the messages: ``(("position_min", "safety.position_min of rig.toml"),)``;
    #: a limit not listed is named ``limits.<name>``.
    labels: tuple[tuple[str, str], ...] = ()

    @field_validator("command_rate_max")
    @classmethod
    def _not_nan(cls, value: float) -> float:
        if math.isnan(value):
            raise ValueError("must be a number > 0 (inf: no slew limit)")
        return value

    def label(self, name: str) -> str:
        """The config key limit ``name`` came from."""
        return dict(self.labels).get(name, f"limits.{name}")

    @classmethod
    def from_table(cls, table: LimitsTable) -> Limits:
        lim = cls(**table.model_dump())
        if lim.position_max - lim.position_min <= 2.0 * lim.position_allowance:
            raise ConfigError(
                f"limits.position_min = {lim.position_min!r}, limits.position_max = {lim.position_max!r}: "
                f"the range "
                f"must exceed twice limits.position_allowance = {lim.position_allowance!r} [m]"
            )
        return lim


class SafetyLimits(Protocol):
    """What :func:`supervisor_limits` reads of a daemon's ``[safety]`` section (``SafetyConfig`` has it)."""

    @property
    def position_min(self) -> float: ...
    @property
    def position_max(self) -> float: ...
    @property
    def pressure_max(self) -> float: ...
    @property
    def command_limit(self) -> float: ...
    @property
    def command_rate_limit(self) -> float: ...


def supervisor_limits(safety: SafetyLimits, nominal: PlantParams, base: Limits, source: str = "") -> Limits:
    """The tighter of ``base`` and the supervisor's limits ``safety``, each labelled with the key it came from.

    ``safety.pressure_max`` holds per chamber and on ``|P_L|``: with ``P_i = (P_s +- P_L) / 2`` a chamber
    reaches it at ``|P_L| = 2 pressure_max - P_s``. Raises :class:`ConfigError` when nothing fits.
    """
    where = f" of {source}" if source else ""
    p_s = float(nominal.P_s)
    chamber = 2.0 * safety.pressure_max - p_s
    if chamber <= 0.0:
        raise ConfigError(
            f"safety.pressure_max{where} = {safety.pressure_max:g} Pa: at the nominal supply pressure "
            f"P_s = {p_s:g} Pa both chambers are at {p_s / 2:g} Pa at rest and one of them reaches it at "
            f"|P_L| = {chamber:g} Pa: no excitation fits"
        )
    pl_cap = min(safety.pressure_max, chamber)
    labels: dict[str, str] = dict(base.labels)
    values: dict[str, float] = {}

    def tighter(name: str, ours: float, key: str, lower_is_tighter: bool = True) -> None:
        theirs = getattr(base, name)
        if (ours < theirs) if lower_is_tighter else (ours > theirs):
            values[name] = ours
            labels[name] = f"{key}{where}"

    tighter("position_min", safety.position_min, "safety.position_min", lower_is_tighter=False)
    tighter("position_max", safety.position_max, "safety.position_max")
    pressure_key = "safety.pressure_max"
    if chamber < safety.pressure_max:
        pressure_key += f" (per chamber: reached at |P_L| = {chamber / 1e6:.3g} MPa with P_s = {p_s / 1e6:g} MPa)"
    tighter("pressure_max", pl_cap, pressure_key)
    tighter("command_max", safety.command_limit, "safety.command_limit")
    tighter("command_rate_max", safety.command_rate_limit, "safety.command_rate_limit")
    lim = Limits(
        **{
            f: values.get(f, getattr(base, f))
            for f in (
                "position_min",
                "position_max",
                "pressure_max",
                "command_max",
                "velocity_max",
                "margin",
                "position_allowance",
                "command_rate_max",
            )
        },
        labels=tuple(sorted(labels.items())),
    )
    if lim.position_max - lim.position_min <= 2.0 * lim.position_allowance:
        raise ConfigError(
            f"{lim.label('position_min')} = {lim.position_min:g} m and {lim.label('position_max')} = "
            f"{lim.position_max:g} m leave no room for the excitation's position allowance "
            f"{lim.position_allowance:g} m on each side"
        )
    return lim


@dataclass(frozen=True)
class Prediction:
    """Peaks the nominal model predicts for an excitation (before margins), each with the time it occurs."""

    position: tuple[float, float]  # (min, max) m
    velocity: float  # m/s
    pressure: float  # |P_L| Pa
    command: float  # |u| V
    t_pressure: float
    t_command: float
    slew: float = 0.0  # max |du/dt| V/s
    t_slew: float = 0.0

    def lines(self) -> list[str]:
        return [
            f"position {self.position[0] * 1e3:+.2f} .. {self.position[1] * 1e3:+.2f} mm",
            f"velocity {self.velocity * 1e3:.1f} mm/s",
            f"load pressure {self.pressure / 1e6:.3f} MPa (at {self.t_pressure:.2f} s)",
            f"command {self.command:.3f} V (at {self.t_command:.2f} s), slew {self.slew:.3g} V/s",
        ]


def predict_tracking(
    t: np.ndarray, ref: np.ndarray, p: PlantParams, rate: float, specimen: SpecimenParams | None = None
) -> Prediction:
    """What tracking the sampled reference ``ref`` (rows ``(y, y', y'', y''')`` at times ``t``, uniform at
    ``rate``) exactly takes from the nominal plant ``p``, pushing ``specimen`` if there is one (its force is a
    load the pressure carries: 5 mm on a 1e6 N/m specimen is 16 MPa on a 3.14 cm^2 piston)."""
    y, y1, y2, y3 = ref.T
    p_l = (p.m * y2 + p.B * y1 + p.K * y) / p.A
    p_l1 = (p.m * y3 + p.B * y2 + p.K * y1) / p.A
    if specimen is not None:
        f_s = np.asarray(specimen.force(y, y1), dtype=float)
        p_l = p_l + f_s / p.A
        if f_s.size > 1:
            p_l1 = p_l1 + np.gradient(f_s, 1.0 / rate) / p.A
    q = p.A * y1 + p.C_t * p_l + p.V_t / (4.0 * p.beta_e) * p_l1
    rad = np.maximum(np.where(q >= 0.0, p.P_s - p_l, p.P_s + p_l), 1e-3 * p.P_s)
    u = q / (p.flow_gain * np.sqrt(rad))
    ip, iu = int(np.argmax(np.abs(p_l))), int(np.argmax(np.abs(u)))
    return Prediction(
        (float(y.min()), float(y.max())),
        float(np.max(np.abs(y1))),
        float(abs(p_l[ip])),
        float(abs(u[iu])),
        float(t[ip]),
        float(t[iu]),
        *slew(u, t, rate),
    )


def slew(u: np.ndarray, t: np.ndarray, rate: float) -> tuple[float, float]:
    """Steepest step of the command per second [V/s] and when it occurs [s]."""
    if u.size < 2:
        return 0.0, 0.0
    du = np.abs(np.diff(u)) * rate
    i = int(np.argmax(du))
    return float(du[i]), float(t[i])


def velocity_capability(p: PlantParams, limits: Limits) -> float:
    """Fastest the nominal plant moves [m/s]: no-load flow at supply pressure, the largest command, over A."""
    u_cap = min(limits.command_max, float(p.u_max))
    return float(p.no_load_flow(u_cap)) / float(p.A)


def acceleration_capability(p: PlantParams, limits: Limits) -> float:
    """Hardest the nominal plant accelerates its mass [m/s^2]: the largest load pressure's force over m."""
    p_cap = min(limits.pressure_max, float(p.P_s))
    return float(p.A) * p_cap / float(p.m)


def limit_problems(pred: Prediction, limits: Limits, p: PlantParams) -> list[str]:
    """One line per limit the prediction (with margins) breaks; empty when it fits."""
    m, a = limits.margin, limits.position_allowance
    problems = []
    lo, hi = pred.position
    if lo - a < limits.position_min:
        problems.append(
            f"position {lo * 1e3:+.2f} mm - allowance {a * 1e3:.1f} mm is below {limits.label('position_min')} "
            f"= {limits.position_min * 1e3:+.2f} mm"
        )
    if hi + a > limits.position_max:
        problems.append(
            f"position {hi * 1e3:+.2f} mm + allowance {a * 1e3:.1f} mm is above {limits.label('position_max')} "
            f"= {limits.position_max * 1e3:+.2f} mm"
        )
    if pred.velocity * m > limits.velocity_max:
        problems.append(
            f"velocity {pred.velocity:.3f} m/s x margin {m:g} exceeds {limits.label('velocity_max')} = "
            f"{limits.velocity_max:g} m/s"
        )
    p_cap = min(limits.pressure_max, float(p.P_s))
    if pred.pressure * m > p_cap:
        problems.append(
            f"load pressure {pred.pressure / 1e6:.3f} MPa at t = {pred.t_pressure:.2f} s x margin {m:g} "
            f"exceeds {p_cap / 1e6:.3f} MPa ({limits.label('pressure_max')}, capped at the supply pressure)"
        )
    u_cap = min(limits.command_max, float(p.u_max))
    if pred.command * m > u_cap:
        problems.append(
            f"command {pred.command:.3f} V at t = {pred.t_command:.2f} s x margin {m:g} exceeds "
            f"{u_cap:g} V ({limits.label('command_max')}, capped at the amplifier range)"
        )
    if pred.slew * m > limits.command_rate_max:
        problems.append(
            f"command slew {pred.slew:.4g} V/s at t = {pred.t_slew:.2f} s x margin {m:g} exceeds "
            f"{limits.label('command_rate_max')} = {limits.command_rate_max:g} V/s"
        )
    if not all(math.isfinite(x) for x in (lo, hi, pred.velocity, pred.pressure, pred.command, pred.slew)):
        problems.append("the nominal model's prediction is not finite")
    return problems


def check(pred: Prediction, limits: Limits, p: PlantParams, what: str = "excitation") -> None:
    """Raise :class:`ExcitationError` listing every limit the prediction (with margins) breaks."""
    problems = limit_problems(pred, limits, p)
    if problems:
        raise ExcitationError(f"{what} leaves the limits on the nominal model:\n  " + "\n  ".join(problems))
