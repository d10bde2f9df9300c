"""The operator's reference moves (hold, resume, stop to home): continuous position and velocity where they
take over, the derivatives they report are those of the position, and the limits they promise hold."""

from __future__ import annotations

import math

from hypothesis import given, settings
from hypothesis import strategies as st

from hild.model.trajectories import ComeToRest, GoHome, MoveTo, Shifted, Sine

pos = st.floats(-0.05, 0.05)
vel = st.floats(-0.2, 0.2)
acc = st.floats(0.05, 5.0)


def _check_derivatives(traj, t_end: float) -> float:
    """Largest gap between each reported derivative and the central difference of the one below it."""
    worst = 0.0
    h = t_end * 1e-5
    for k in range(1, 200):
        t = t_end * k / 200
        lo, hi = traj.eval(t - h), traj.eval(t + h)
        mid = traj.eval(t)
        for i in range(3):
            fd = (hi[i] - lo[i]) / (2 * h)
            scale = max(1.0, abs(mid[i + 1]))
            worst = max(worst, abs(fd - mid[i + 1]) / scale)
    return worst


@settings(max_examples=60, deadline=None)
@given(pos, vel, acc)
def test_come_to_rest_takes_over_bumplessly_and_keeps_its_deceleration(y0: float, v0: float, a: float) -> None:
    r = ComeToRest(y0, v0, a)
    assert r.eval(0.0)[0] == y0 and abs(r.eval(0.0)[1] - v0) < 1e-6
    end = r.eval(r.duration + 1.0)
    assert end == (r.rest, 0.0, 0.0, 0.0)
    assert math.isclose(r.eval(r.duration)[0], r.rest, abs_tol=1e-12)
    peak = max(abs(r.eval(r.duration * k / 400)[2]) for k in range(401))
    assert peak <= a * (1 + 1e-3)
    assert _check_derivatives(r, max(r.duration, 1e-3)) < 1e-3


@settings(max_examples=60, deadline=None)
@given(pos, pos, st.floats(0.001, 0.2), acc)
def test_move_to_keeps_its_velocity_and_acceleration_bounds(y0: float, y1: float, v: float, a: float) -> None:
    m = MoveTo(y0, y1, v, a)
    samples = [m.eval(m.duration * k / 400) for k in range(401)]
    assert abs(samples[0][0] - y0) < 1e-9 and samples[0][1:] == (0.0, 0.0, 0.0)
    assert math.isclose(samples[-1][0], y1, abs_tol=1e-12)
    assert max(abs(s[1]) for s in samples) <= v * (1 + 1e-3)
    assert max(abs(s[2]) for s in samples) <= a * (1 + 1e-3)
    assert _check_derivatives(m, max(m.duration, 1e-3)) < 1e-3


@settings(max_examples=40, deadline=None)
@given(pos, vel, pos)
def test_go_home_ends_at_home_at_rest_with_continuous_velocity(y0: float, v0: float, home: float) -> None:
    g = GoHome(y0, v0, home, v_max=0.01, a_max=0.5)
    start = g.eval(0.0)
    assert abs(start[0] - y0) < 1e-9 and abs(start[1] - v0) < 1e-6
    assert g.eval(g.duration + 0.1) == (home, 0.0, 0.0, 0.0)
    h = 1e-6
    before, after = g.eval(g.t_move - h), g.eval(g.t_move + h)
    assert abs(after[0] - before[0]) < 1e-8 and abs(after[1] - before[1]) < 1e-5


def test_shifted_is_the_inner_reference_later() -> None:
    s = Sine(0.01, 1.0)
    assert Shifted(s, 0.3).eval(0.2) == s.eval(0.5)
