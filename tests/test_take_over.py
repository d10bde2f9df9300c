"""A position law taking over from another loop's last command (a switch from force control) is bumpless: its
first steps holding the measured state give that command back, where a plain reset would start from 0 V."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hild.model import controllers
from hild.model.gains import load_gains
from hild.model.scenario import load_scenario

NOMINAL = load_scenario("realistic").nominal


@pytest.mark.parametrize("law", ["eso-bsmc", "pid"])
@settings(max_examples=30, deadline=None)
@given(
    y0=st.floats(-0.04, 0.04),
    p_l0=st.floats(-5e6, 5e6),
    u0=st.floats(-8.0, 8.0),
)
def test_take_over_holds_the_last_command(law: str, y0: float, p_l0: float, u0: float) -> None:
    ctrl = controllers.make(law, load_gains("tuned").for_controller(law), NOMINAL, 1e-3)
    ctrl.take_over(y0, p_l0, u0)
    u = ctrl.step(y0, p_l0, y0, 0.0, 0.0, 0.0)
    assert u == pytest.approx(u0, abs=0.05 + 0.01 * abs(u0))
    fresh = controllers.make(law, load_gains("tuned").for_controller(law), NOMINAL, 1e-3)
    fresh.reset(y0, p_l0)
    if abs(u0) > 1.0 and law == "pid":  # a plain reset forgets the command: the bump take_over avoids
        assert abs(fresh.step(y0, p_l0, y0, 0.0, 0.0, 0.0) - u0) > 0.5
