"""Will an excitation stay inside the supervisor's envelope? A check on the nominal model, before anything
moves.

Closed loop, the reference is assumed tracked exactly and the nominal model gives what that takes (eq. 3-4)::

    P_L = (m y'' + B y' + K y) / A,      P_L' = (m y''' + B y'' + K y') / A
    Q_L = A y' + C_t P_L + V_t / (4 beta_e) P_L'
    u   = Q_L / (flow_gain sqrt(P_s - sign(Q_L) P_L))

Open loop, the nominal plant is simulated with the command. Peak pressure and command are multiplied by
``margin`` (model error, tracking error, valve lag) before they are compared with the limits; positions get
``position_allowance`` on each side. A profile that fails raises :class:`~hild.errors.ExcitationError` naming
the
quantity, its predicted peak, the time it occurs and the limit (by the key it came from: ``limits.*`` of an
excitation config, or ``safety.*`` of a daemon config when :func:`hild.commission.safety.daemon_limits` built them).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from pydantic import Field, field_validator

from drivers.config_model import unit
from hild.commission.excitation import ExcitationProfile, OpenLoopCommand
from hild.errors import ConfigError, ExcitationError
from hild.model.params import PlantParams
from hild.model.plant import Plant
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


def predict_closed_loop(profile: ExcitationProfile, p: PlantParams, rate: float) -> Prediction:
    """What tracking ``profile`` exactly takes from the nominal plant ``p`` (sampled at ``rate``)."""
    t, ref = profile.sample(rate)
    y, y1, y2, y3 = ref.T
    p_l = (p.m * y2 + p.B * y1 + p.K * y) / p.A
    p_l1 = (p.m * y3 + p.B * y2 + p.K * y1) / p.A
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
        *_slew(u, t, rate),
    )


def _slew(u: np.ndarray, t: np.ndarray, rate: float) -> tuple[float, float]:
    """Steepest step of the command per second [V/s] and when it occurs [s]."""
    if u.size < 2:
        return 0.0, 0.0
    du = np.abs(np.diff(u)) * rate
    i = int(np.argmax(du))
    return float(du[i]), float(t[i])


def predict_open_loop(command: OpenLoopCommand, p: PlantParams, rate: float, y0: float = 0.0) -> Prediction:
    """Simulate the nominal plant ``p`` driven by ``command`` from rest at ``y0``."""
    t, u = command.sample(rate)
    plant = Plant(p)
    plant.reset(y0)
    n = len(t)
    ys, vs, pls = np.empty(n), np.empty(n), np.empty(n)
    for k in range(n):
        ys[k], vs[k], pls[k] = plant.y, plant.v, plant.p_l
        plant.step(float(u[k]), 0.0, 1.0 / rate, 2)
    ip, iu = int(np.argmax(np.abs(pls))), int(np.argmax(np.abs(u)))
    return Prediction(
        (float(ys.min()), float(ys.max())),
        float(np.max(np.abs(vs))),
        float(abs(pls[ip])),
        float(abs(u[iu])),
        float(t[ip]),
        float(t[iu]),
        *_slew(u, t, rate),
    )


def check(pred: Prediction, limits: Limits, p: PlantParams, what: str = "excitation") -> None:
    """Raise :class:`ExcitationError` listing every limit the prediction (with margins) breaks."""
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
    if problems:
        raise ExcitationError(f"{what} leaves the limits on the nominal model:\n  " + "\n  ".join(problems))
