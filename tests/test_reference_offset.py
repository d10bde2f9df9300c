"""``[reference] offset`` is added to the config's trajectory (as its description and the envelope check say):
the loop follows the sine about the offset, and the program's home is the offset."""

from __future__ import annotations

import numpy as np

from hild.model.trajectories import Offset, Sine
from tests.daemon_support import run_sim, sim_config


def test_an_offset_shifts_the_position_and_keeps_the_derivatives() -> None:
    inner = Sine(0.004, 2.0)
    shifted = Offset(inner, 0.003)
    for t in (0.0, 0.1, 0.37):
        y, y1, y2, y3 = shifted.eval(t)
        r = inner.eval(t)
        assert y == r[0] + 0.003 and (y1, y2, y3) == r[1:]
    assert shifted.peak == inner.peak + 0.003


def test_the_loop_follows_the_config_trajectory_about_its_offset() -> None:
    cfg = sim_config(loop={"duration": 3.0}, reference={"offset": 0.005, "soft_start": 0.5})
    run = run_sim(cfg)
    assert run.report.fault == "NONE", run.report.reason
    active = run.rows[run.rows["enable"] > 0]
    late = active[len(active) // 2 :]  # past the soft start
    half = (late["yd"].max() - late["yd"].min()) / 2
    assert abs((late["yd"].max() + late["yd"].min()) / 2 - 0.005) < 0.05 * half
    assert np.mean(np.abs(late["y"] - late["yd"])) < 1e-3
