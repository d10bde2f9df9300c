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

The envelope, the exact-tracking prediction and the check are pure and live in :mod:`hild.model.envelope` (test
programs use them too); they are re-exported here.
"""

from __future__ import annotations

import numpy as np

from hild.commission.excitation import ExcitationProfile, OpenLoopCommand
from hild.model.envelope import Limits, LimitsTable, Prediction, check, limit_problems, predict_tracking, slew
from hild.model.params import PlantParams
from hild.model.plant import Plant
from hild.model.specimen import SpecimenParams

__all__ = [
    "Limits",
    "LimitsTable",
    "Prediction",
    "check",
    "limit_problems",
    "predict_closed_loop",
    "predict_open_loop",
]

def predict_closed_loop(
    profile: ExcitationProfile, p: PlantParams, rate: float, specimen: SpecimenParams | None = None
) -> Prediction:
    """What tracking ``profile`` exactly takes from the nominal plant ``p`` (sampled at ``rate``), pushing
    ``specimen`` if there is one."""
    t, ref = profile.sample(rate)
    return predict_tracking(t, ref, p, rate, specimen)


def predict_open_loop(
    command: OpenLoopCommand, p: PlantParams, rate: float, y0: float = 0.0, specimen: SpecimenParams | None = None
) -> Prediction:
    """Simulate the nominal plant ``p`` (and ``specimen``, if there is one) driven by ``command`` from rest at
    ``y0``."""
    t, u = command.sample(rate)
    plant = Plant(p, specimen=specimen)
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
        *slew(u, t, rate),
    )
