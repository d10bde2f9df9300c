"""An excitation checked against the daemon's own supervisor: ``[safety]`` of a daemon config as
:class:`~hild.commission.limits.Limits`, and the following-error check the supervisor runs on every cycle.

What the supervisor enforces (:mod:`hild.daemon.supervisor`) and how it maps onto an excitation's envelope:

=====================================  ======================================================================
``safety.position_min/max``            ``Limits.position_min/max`` (the tighter of these and the excitation
                                       config's ``[limits]``)
``safety.pressure_max``                per chamber *and* on ``|P_L|``: with ``P_i = (P_s +- P_L) / 2`` a
                                       chamber reaches it at ``|P_L| = 2 pressure_max - P_s``, so
                                       ``Limits.pressure_max = min(pressure_max, 2 pressure_max - P_s)``
``safety.command_limit``               ``Limits.command_max``
``safety.command_rate_limit``          ``Limits.command_rate_max`` (the supervisor slews a steeper command)
``safety.following_error``             :func:`check_following_error`: the predicted peak ``|y - y_d|`` times
                                       the margin must stay below it
=====================================  ======================================================================

The velocity limit, the margin and the position allowance stay the excitation config's. Following error,
closed loop: the nominal plant is simulated with the safe controller tracking the profile (the prediction of
:func:`~hild.commission.limits.predict_closed_loop` assumes exact tracking, which a half-gain PID does not do at
20 Hz). Open loop the daemon's reference is a hold at the position the run starts from
(:class:`hild.commission.openloop.StartHold`), so the supervisor's following error is the excursion from the start:
the predicted excursion times the margin must stay below it, and a valve null offset or a load that makes the
axis wander further trips the run.
"""

from __future__ import annotations

import math

import numpy as np

from hild.commission.excitation import ExcitationProfile
from hild.commission.limits import Limits, Prediction
from hild.daemon.config import SafetyConfig
from hild.errors import ConfigError, ExcitationError
from hild.model.controllers.base import Controller
from hild.model.params import PlantParams
from hild.model.plant import Plant


def daemon_limits(safety: SafetyConfig, nominal: PlantParams, base: Limits, source: str = "") -> Limits:
    """The envelope of an excitation run by a daemon with ``safety``: the tighter of ``base`` (the excitation
    config's ``[limits]``) and the supervisor's limits, each labelled with the key it came from."""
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


def closed_loop_following_error(
    profile: ExcitationProfile, controller: Controller, nominal: PlantParams, rate: float, substeps: int = 2
) -> tuple[float, float]:
    """Peak ``|y - y_d|`` [m] and its time [s] of ``controller`` tracking ``profile`` on the noise-free
    ``nominal`` plant from rest at the profile's start (the command held over each period, as on the rig)."""
    t, ref = profile.sample(rate)
    plant = Plant(nominal)
    y0 = float(ref[0, 0])
    plant.reset(y0)
    controller.reset(y0, plant.p_l)
    ts = 1.0 / rate
    err = np.empty(t.size)
    for k, (yd, yd1, yd2, yd3) in enumerate(ref.tolist()):
        y = plant.y
        err[k] = y - yd
        u = controller.step(y, plant.p_l, yd, yd1, yd2, yd3)
        plant.step(u, 0.0, ts, substeps)
    i = int(np.argmax(np.abs(err)))
    return float(abs(err[i])), float(t[i])


def open_loop_excursion(pred: Prediction, y0: float) -> float:
    """The largest distance [m] from the start ``y0`` that an open-loop prediction reaches."""
    lo, hi = pred.position
    return max(hi - y0, y0 - lo)


def check_following_error(
    peak: float, at: str, margin: float, safety: SafetyConfig, what: str, source: str = "", open_loop: bool = False
) -> None:
    """Raise :class:`ExcitationError` if ``peak`` [m] times ``margin`` reaches ``safety.following_error``."""
    limit = safety.following_error
    if math.isfinite(peak) and peak * margin < limit:
        return
    where = f" of {source}" if source else ""
    if open_loop:
        fix = "lower the command amplitude (--amplitude-v) or raise safety.following_error for the run"
        quantity = "excursion from the start position (the reference is held there)"
    else:
        fix = "lower the amplitude or excite.f_hi, or raise the safe controller's excite.gain_scale"
        quantity = "tracking error of the safe controller"
    raise ExcitationError(
        f"{what} leaves the limits on the nominal model:\n  predicted {quantity} {peak * 1e3:.3f} mm {at}"
        f"x margin {margin:g} reaches safety.following_error{where} = {limit * 1e3:.3f} mm, which trips "
        f"the supervisor: {fix}"
    )
