"""An identification run, planned: the excitation built from its config and checked against the limits.

This is what ``hild excite`` does before it plays anything. Through the daemon,
:func:`hild.app.excite.plan_for_daemon` calls it with the daemon config's ``[safety]`` limits (and checks the
following error too), then arms the daemon with the result::

    plan = plan_excitation(load_config(path), nominal, rate, limits=supervisor_limits)  # raises if unsafe
    if plan.closed_loop:
        reference = plan.excitation          # a Trajectory: eval(t) -> (yd, yd', yd'', yd''')
        controller = plan.controller(nominal, rate)
    else:
        command = plan.excitation.command    # t -> u [V]: hild.commission.openloop.OpenLoopController plays it
    ...  # run plan.duration s from rest at plan.start_position, log t, u, y, p1, p2, yd every cycle
    Recording.from_rows(rows, source="rig A").write("run.parquet")
"""

from __future__ import annotations

from dataclasses import dataclass

from hild.commission.config import ExciteConfig
from hild.commission.excitation import ExcitationProfile, OpenLoopCommand
from hild.commission.experiment import safe_controller
from hild.commission.limits import Limits, Prediction, check, predict_closed_loop, predict_open_loop
from hild.errors import ConfigError
from hild.model.controllers.base import Controller
from hild.model.params import PlantParams
from hild.model.specimen import SpecimenParams


@dataclass(frozen=True)
class ExcitationPlan:
    """A checked excitation: what to play, what the nominal model predicts, the safe controller to use."""

    excitation: ExcitationProfile | OpenLoopCommand
    prediction: Prediction
    description: str
    limits: Limits
    controller_name: str = ""
    gains: str = ""
    gain_scale: float = 1.0

    @property
    def closed_loop(self) -> bool:
        return isinstance(self.excitation, ExcitationProfile)

    @property
    def duration(self) -> float:
        return self.excitation.duration

    @property
    def start_position(self) -> float | None:
        """Where the axis must rest when the run starts [m] (closed loop; None open loop: wherever it is)."""
        return self.excitation.offset if isinstance(self.excitation, ExcitationProfile) else None

    def controller(self, nominal: PlantParams, rate: float) -> Controller:
        """The safe controller that tracks a closed-loop excitation, built for ``rate`` [Hz]."""
        if not self.closed_loop:
            raise ConfigError("an open-loop excitation is played without a controller")
        return safe_controller(self.controller_name, self.gains, self.gain_scale, nominal, rate)


def plan_excitation(
    cfg: ExciteConfig,
    nominal: PlantParams,
    rate: float,
    *,
    limits: Limits | None = None,
    open_loop: bool = False,
    amplitude_v: float | None = None,
    y0: float = 0.0,
    specimen: SpecimenParams | None = None,
) -> ExcitationPlan:
    """Build the excitation of ``cfg`` and check it on ``nominal`` against ``limits`` (default: the config's);
    with a ``specimen`` the prediction pushes it (the pressure and the command carry its force).

    Raises :class:`~hild.errors.ConfigError` for a band the rate cannot carry and
    :class:`~hild.errors.ExcitationError` naming every limit the prediction breaks; nothing is returned then.
    """
    v = cfg.values
    if v["f_hi"] >= 0.45 * rate:
        raise ConfigError(f"excite.f_hi = {v['f_hi']:g} Hz: must stay below 0.45 x the {rate:g} Hz rate")
    lim = cfg.limits if limits is None else limits
    band = f"{v['f_lo']:g}-{v['f_hi']:g} Hz over {v['duration']:g} s"
    if open_loop:
        command = cfg.open_loop(amplitude_v)
        pred = predict_open_loop(command, nominal, rate, y0, specimen)
        what = f"open-loop {v['kind']} of {command.amplitude_v:g} V, {band}"
        check(pred, lim, nominal, what)
        return ExcitationPlan(command, pred, what, lim)
    if amplitude_v is not None:
        raise ConfigError("amplitude_v is the open-loop command amplitude: it needs open_loop")
    profile = cfg.profile()
    pred = predict_closed_loop(profile, nominal, rate, specimen)
    what = f"closed-loop {v['kind']} of {v['amplitude'] * 1e3:g} mm, {band}"
    check(pred, lim, nominal, what)
    return ExcitationPlan(profile, pred, what, lim, v["controller"], v["gains"], v["gain_scale"])
