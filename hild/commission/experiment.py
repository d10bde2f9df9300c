"""Run an excitation on a simulated plant and record it exactly as the rig would be recorded.

The sample order is the real-time loop's (see :mod:`hild.model.simulate`): at t_k the sensors are read with their
noise (position, and each chamber pressure separately), the command u_k is computed (the safe controller
tracking the profile, or the open-loop command) and recorded, then held on the plant over [t_k, t_k+1) with
the input noise added, through the valve lag. The recording holds what a rig gives: the command sent and the
noisy sensors; the input noise and the true state stay unknown to identification. On a scenario with a
``[specimen]`` the plant pushes it and the recording carries the load cell's force (the specimen's, with the
scenario's ``noise.force`` and ``force_offset``), drawn after the other noises (a scenario without a specimen
records what it always did).
"""

from __future__ import annotations

import logging
from collections.abc import Callable

import numpy as np

from hild.commission.excitation import ExcitationProfile, OpenLoopCommand
from hild.commission.recording import Recording
from hild.errors import ConfigError
from hild.model import controllers
from hild.model.controllers.base import Controller
from hild.model.gains import load_gains
from hild.model.params import PlantParams
from hild.model.plant import Plant
from hild.model.scenario import Scenario

log = logging.getLogger(__name__)

Progress = Callable[[int, int], None]


def safe_controller(name: str, gains: str, gain_scale: float, nominal: PlantParams, rate: float) -> Controller:
    """Controller ``name`` on the ``nominal`` model at ``rate`` [Hz], with the gains of gain set ``gains``
    (name or path), those the law declares in its ``SCALE`` (its loop gains: kp, ki, kd for the PID, k1, k2, k3
    for the backstepping laws; the observers keep their bandwidths) multiplied by ``gain_scale``."""
    scale = controllers.REGISTRY[name].scale
    if not scale and gain_scale != 1.0:
        raise ConfigError(f"gain_scale = {gain_scale!r}: controller {name!r} declares no SCALE; use 1")
    g = load_gains(gains).for_controller(name)
    g = g.replace(**{k: getattr(g, k) * gain_scale for k in scale})
    return controllers.make(name, g, nominal, 1.0 / rate)


def simulate_excitation(
    scenario: Scenario,
    excitation: ExcitationProfile | OpenLoopCommand,
    controller: Controller | None,
    *,
    seed: int,
    rate: float | None = None,
    with_load: bool = False,
    progress: Progress | None = None,
) -> Recording:
    """Play ``excitation`` on the scenario's true plant with its noise and valve lag; return the recording.

    ``controller`` tracks an :class:`ExcitationProfile` (closed loop); with an :class:`OpenLoopCommand` it
    must be None. The scenario's load profile acts only if ``with_load`` (an unmeasured load biases
    identification).
    """
    closed = isinstance(excitation, ExcitationProfile)
    if closed and controller is None:
        raise ValueError("a closed-loop excitation needs a controller")
    if not closed and controller is not None:
        raise ValueError("an open-loop command is played without a controller")
    rate = scenario.rate if rate is None else rate
    ts = 1.0 / rate
    if controller is not None and abs(controller.ts - ts) > 1e-12:
        raise ValueError(f"controller built for ts = {controller.ts} s, run at {ts} s")
    n = round(excitation.duration * rate) + 1
    rng = np.random.default_rng(seed)
    nz = scenario.noise
    n_y = (rng.standard_normal(n) * nz.position).tolist()
    n_u = (rng.standard_normal(n) * nz.input).tolist()
    n_p1 = (rng.standard_normal(n) * nz.pressure).tolist()
    n_p2 = (rng.standard_normal(n) * nz.pressure).tolist()
    spec = scenario.specimen
    n_f = (rng.standard_normal(n) * nz.force + nz.force_offset).tolist() if spec is not None else None
    truth = scenario.truth
    plant = Plant(truth, specimen=spec)
    profile = excitation if isinstance(excitation, ExcitationProfile) else None
    command = excitation if isinstance(excitation, OpenLoopCommand) else None
    y0 = profile.offset if profile is not None else scenario.initial_position
    plant.reset(y0)
    if controller is not None:
        controller.reset(plant.y, plant.p_l)
    load = scenario.load.force if with_load and not scenario.load.is_zero else None
    u_max = float(truth.u_max)
    ps = float(truth.P_s)
    cols = np.empty((6, n))
    forces = np.empty(n) if n_f is not None else None
    every = max(1, n // 50)
    for k in range(n):
        t = k * ts
        y = plant.y + n_y[k]
        p1 = 0.5 * (ps + plant.p_l) + n_p1[k]
        p2 = 0.5 * (ps - plant.p_l) + n_p2[k]
        if profile is not None and controller is not None:
            ref = profile.eval(t)
            u = controller.step(y, p1 - p2, *ref)
            yd = ref[0]
        elif command is not None:
            u = min(max(command.command(t), -u_max), u_max)
            yd = float("nan")
        cols[:, k] = (t, u, y, p1, p2, yd)
        if forces is not None and n_f is not None:
            forces[k] = plant.specimen_force() + n_f[k]
        plant.step(u + n_u[k], load(t) if load is not None else 0.0, ts, scenario.substeps)
        if progress is not None and k % every == 0:
            progress(k, n)
    meta = {
        "scenario": scenario.name,
        "seed": str(seed),
        "mode": "closed-loop" if closed else "open-loop",
        "controller": controller.name if controller is not None else "none",
        "load": "scenario" if load is not None else "none",
        "excitation": type(excitation.shape).__name__.lower(),
    }
    yd_col = cols[5] if closed else None
    return Recording(
        cols[0], cols[1], cols[2], cols[3], cols[4], yd_col, f"simulation of {scenario.name}", meta, f=forces
    )
