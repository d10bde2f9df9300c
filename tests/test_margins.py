"""The tuned PID's stability margins on the nominal plant, as the gains file and docs/control.md state them."""

from __future__ import annotations

import numpy as np
from scipy.signal import cont2discrete

from hild.model.gains import GainSet
from hild.model.params import PlantParams


def test_tuned_pid_has_6_db_gain_and_40_degrees_phase_margin(tuned: GainSet) -> None:
    p, ts = PlantParams(), 1e-3
    g = tuned.for_controller("pid")
    kq, ch = p.flow_gain * p.P_s**0.5, 4 * p.beta_e / p.V_t  # linearised at P_L = 0
    a = np.array([[0, 1, 0], [-p.K / p.m, -p.B / p.m, p.A / p.m], [0, -ch * p.A, -ch * p.C_t]])
    b = np.array([[0], [0], [ch * kq]])
    ad, bd, cd, _, _ = cont2discrete((a, b, np.array([[1.0, 0, 0]]), np.zeros((1, 1))), ts, "zoh")
    w = np.logspace(-1, np.log10(np.pi / ts * 0.999), 40000)
    z = np.exp(1j * w * ts)
    plant = np.array([(cd @ np.linalg.solve(zi * np.eye(3) - ad, bd))[0, 0] for zi in z])
    f = np.exp(-ts / g.derivative_tau)
    pid = g.kp + g.ki * ts / (1 - 1 / z) + g.kd * (1 - f) * (1 - 1 / z) / ts / (1 - f / z)
    loop = pid * plant
    mag, phase = np.abs(loop), np.degrees(np.unwrap(np.angle(loop)))
    crossover = np.flatnonzero(np.diff(np.sign(mag - 1)))
    assert crossover.size == 1
    phase_margin = 180 + phase[crossover[0]]
    w180 = np.flatnonzero(np.diff(np.sign(phase + 180)))
    gain_margin_db = -20 * np.log10(mag[w180[0]])
    assert phase_margin >= 40.0, phase_margin
    assert gain_margin_db >= 6.0, gain_margin_db
