"""Facts about the plant model and its integrator."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hild.model.ops import ARRAY
from hild.model.params import PlantParams
from hild.model.plant import LoadProfile, Plant


def test_natural_frequency_is_about_100_rad_s() -> None:
    assert PlantParams().natural_frequency == pytest.approx(100.4, abs=0.1)


def test_no_load_flow_at_10_volts_is_a_10_l_min_valve() -> None:
    q = PlantParams().no_load_flow(10.0) * 60_000.0  # L/min
    assert q == pytest.approx(11.57, rel=0.005)
    p = Plant(PlantParams())
    assert p.flow(10.0, 0.0) == pytest.approx(PlantParams().no_load_flow(10.0))


def test_flow_vanishes_when_the_load_pressure_reaches_supply() -> None:
    p = Plant(PlantParams())
    ps = PlantParams().P_s
    assert p.flow(5.0, ps) == 0.0  # radicand P_s - P_L = 0
    assert p.flow(5.0, 1.5 * ps) == 0.0  # clamped, not sqrt of a negative
    assert p.flow(-5.0, -ps) == 0.0
    assert p.flow(-5.0, ps) < 0.0  # reverse flow against a positive load pressure is allowed


def test_rest_is_an_equilibrium() -> None:
    # Without leakage the pressure that balances the spring stays; with it, it would bleed off.
    p = Plant(PlantParams(C_t=0.0))
    p.reset(0.01)  # P_L balances the spring at 10 mm
    for _ in range(100):
        p.step(0.0, 0.0, 1e-3, 1)
    assert p.y == pytest.approx(0.01, abs=1e-9)
    assert abs(p.v) < 1e-9


def test_load_pressure_never_exceeds_supply() -> None:
    stiff = PlantParams(K=5e7)  # a wall: the piston cannot move far, pressure builds up
    p = Plant(stiff)
    for _ in range(2000):
        p.step(10.0, 0.0, 1e-3, 1)
        assert abs(p.p_l) <= stiff.P_s
    assert p.p_l > 0.9 * stiff.P_s


def test_valve_lag_is_first_order() -> None:
    p = Plant(PlantParams(valve_tau=0.002))
    for _ in range(20):  # 2 ms = one time constant, in 0.1 ms steps
        p.step(1.0, 0.0, 1e-4, 1)
    assert p.u_v == pytest.approx(1.0 - math.exp(-1.0), rel=1e-4)


def _drive(p: Plant, substeps: int, n: int = 1000) -> np.ndarray:
    out = np.empty(n)
    load = LoadProfile(50.0, 0.25, ((0.5, 200.0),))
    for k in range(n):
        t = k * 1e-3
        u = 1.5 * math.sin(2 * math.pi * 1.0 * t) + 0.3 * math.copysign(1.0, math.sin(2 * math.pi * 7 * t))
        p.step(u, load.force(t), 1e-3, substeps)
        out[k] = p.y
    return out


@pytest.mark.parametrize("tau", [0.0, 0.002])
def test_rk4_with_one_substep_is_accurate_to_a_hundredth_of_a_micrometre(tau: float) -> None:
    params = PlantParams(valve_tau=tau).scaled(B=1.3, beta_e=0.8)
    coarse = _drive(Plant(params), 1)
    fine = _drive(Plant(params), 64)
    assert np.max(np.abs(coarse - fine)) < 1e-8  # m


def test_array_plant_matches_scalar_plant() -> None:
    base = PlantParams(valve_tau=0.002)
    rng = np.random.default_rng(3)
    plants = base.spread(rng, 4, 0.3, ("B", "K", "beta_e", "C_d"))
    vec = Plant(plants, ARRAY)
    vec.reset(np.zeros(4))
    scalars = [Plant(plants.pick(i)) for i in range(4)]
    for k in range(300):
        u = math.sin(k * 0.02)
        vec.step(np.full(4, u), 10.0, 1e-3, 2)
        for s in scalars:
            s.step(u, 10.0, 1e-3, 2)
    np.testing.assert_allclose(vec.y, [s.y for s in scalars], rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(vec.p_l, [s.p_l for s in scalars], rtol=1e-12, atol=1e-6)


def test_chamber_pressures_sum_to_supply() -> None:
    p = Plant(PlantParams())
    p.reset(0.0, p_l=2e6)
    p1, p2 = p.chamber_pressures()
    assert p1 - p2 == pytest.approx(2e6)
    assert p1 + p2 == pytest.approx(PlantParams().P_s)


def test_load_profile_steps_are_cumulative() -> None:
    load = LoadProfile(0.0, 0.0, ((1.0, 100.0), (2.0, -30.0)))
    assert load.force(0.5) == 0.0
    assert load.force(1.5) == 100.0
    assert load.force(2.5) == 70.0
