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
from hild.errors import ExcitationError
from hild.model.controllers.base import Controller
from hild.model.envelope import supervisor_limits
from hild.model.params import PlantParams
from hild.model.plant import Plant


def daemon_limits(safety: SafetyConfig, nominal: PlantParams, base: Limits, source: str = "") -> Limits:
    """The envelope of an excitation run by a daemon with ``safety``: the tighter of ``base`` (the excitation
    config's ``[limits]``) and the supervisor's limits, each labelled with the key it came from
    (:func:`hild.model.envelope.supervisor_limits`)."""
    return supervisor_limits(safety, nominal, base, source)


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
