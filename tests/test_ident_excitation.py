"""Excitation profiles: exact derivatives, soft start and stop, flat spectrum, config errors, limit checks."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hild.cli import main
from hild.commission import jets
from hild.commission.config import config_from_dict
from hild.commission.excitation import ExcitationProfile, Multisine, OpenLoopCommand, Sweep
from hild.commission.limits import Limits, check, predict_closed_loop, predict_open_loop
from hild.commission.plan import plan_excitation
from hild.errors import ConfigError, ExcitationError
from hild.model.params import PlantParams

PROFILES = {
    "multisine": ExcitationProfile(Multisine(0.2, 20.0, 10.0, 40, 1.0), 0.005, 20.0, 1.0, 0.001),
    "log chirp": ExcitationProfile(Sweep(0.2, 20.0, 20.0, "log", 0.5), 0.004, 20.0, 1.0),
    "linear chirp": ExcitationProfile(Sweep(0.5, 10.0, 20.0, "linear", 1.0), 0.003, 20.0, 2.0),
}


PEAKS = {name: np.max(np.abs(p.sample(1000.0)[1]), axis=0) for name, p in PROFILES.items()}


@pytest.mark.parametrize("name", list(PROFILES))
@settings(max_examples=40, deadline=None)
@given(t=st.floats(0.01, 19.99))
def test_derivatives_match_finite_differences(name: str, t: float) -> None:
    """Each derivative is the central difference of the one below, to 1e-6 of its peak over the profile."""
    prof = PROFILES[name]
    h = 1e-6
    fd = (np.array(prof.eval(t + h)) - np.array(prof.eval(t - h))) / (2 * h)
    if min(abs(t - prof.ramp), abs(t - (prof.duration - prof.ramp))) < 1e-5:
        return  # y'' steps at the ramp ends (documented in jets.raised_cosine): no derivative there
    exact = np.array(prof.eval(t))
    assert np.all(np.abs(fd[:3] - exact[1:]) <= 1e-6 * PEAKS[name][1:])


@pytest.mark.parametrize("name", list(PROFILES))
def test_starts_and_ends_at_rest_and_stays_within_the_amplitude(name: str) -> None:
    prof = PROFILES[name]
    for t in (0.0, prof.duration):
        y, y1, _, _ = prof.eval(t)
        assert y == pytest.approx(prof.offset, abs=1e-12)
        assert y1 == pytest.approx(0.0, abs=1e-12)
    _, ref = prof.sample(1000.0)
    assert np.max(np.abs(ref[:, 0] - prof.offset)) <= prof.amplitude * (1 + 1e-9)
    assert np.max(np.abs(ref[:, 0] - prof.offset)) > 0.3 * prof.amplitude


def test_raised_cosine_is_smooth_at_the_ramp_ends() -> None:
    for t in (1.0, 19.0):
        left, right = jets.raised_cosine(t - 1e-9, 20.0, 1.0), jets.raised_cosine(t + 1e-9, 20.0, 1.0)
        assert left[0] == pytest.approx(right[0], abs=1e-8)
        assert left[1] == pytest.approx(right[1], abs=1e-7)


def test_multisine_spectrum_is_flat_over_its_band_and_empty_outside() -> None:
    ms = Multisine(1.0, 50.0, 2.0, 60, slope=0.0)
    fs, n = 1000.0, 2000  # exactly one period
    t = np.arange(n) / fs
    x = np.array([ms.jet(float(ti))[0] for ti in t])
    spec = np.abs(np.fft.rfft(x)) / (n / 2)
    f = np.fft.rfftfreq(n, 1 / fs)
    lines = np.isin(np.round(f, 6), np.round(ms.frequencies, 6))
    assert np.ptp(spec[lines]) < 1e-6 * spec[lines].max()  # every line the same amplitude
    assert spec[~lines].max() < 1e-9
    rng = np.random.default_rng(0)
    w = 2 * np.pi * np.array(ms.frequencies)
    a = np.array(ms.amplitudes)
    random = [
        np.max(np.abs(y := np.sin(np.outer(t, w) + rng.uniform(0, 2 * np.pi, w.size)) @ a)) / np.std(y)
        for _ in range(20)
    ]
    assert ms.crest_factor < 2.0 < np.median(random)  # random phases: ~3
    assert ms.frequencies[0] == pytest.approx(1.0) and ms.frequencies[-1] == pytest.approx(50.0)


def test_velocity_shaped_multisine_has_flat_velocity() -> None:
    ms = Multisine(0.5, 20.0, 10.0, 30, slope=1.0)
    vel = np.array(ms.amplitudes) * np.array(ms.frequencies)
    assert np.ptp(vel) < 1e-9 * vel.max()


def test_config_errors_name_the_key() -> None:
    with pytest.raises(ConfigError, match=r"excite.f_hi = 0.1: must be above excite.f_lo = 0.2"):
        config_from_dict({"excite": {"f_hi": 0.1}})
    with pytest.raises(ConfigError, match=r"unknown key 'excite.amplitud'"):
        config_from_dict({"excite": {"amplitud": 0.01}})
    with pytest.raises(ConfigError, match=r"excite.ramp = 6.0: two ramps must fit in excite.duration = 10.0"):
        config_from_dict({"excite": {"ramp": 6.0, "duration": 10.0, "period": 5.0}})
    with pytest.raises(ConfigError, match=r"excite.kind = 'prbs': expected string one of"):
        config_from_dict({"excite": {"kind": "prbs"}})
    with pytest.raises(ConfigError, match=r"limits.position_min"):
        config_from_dict({"limits": {"position_min": 0.01, "position_max": 0.012}})


def test_shipped_config_passes_the_limits() -> None:
    cfg = config_from_dict({})
    p = PlantParams()
    pred = predict_closed_loop(cfg.profile(), p, 1000.0)
    check(pred, cfg.limits, p)
    assert 0.001 < pred.command < 5.0
    assert pred.position[1] == pytest.approx(0.005, rel=1e-3)


def test_predicted_pressure_is_what_the_model_needs() -> None:
    """A pure sine (no ramps, whose derivative terms add to the peak): P_L = (m y'' + B y' + K y) / A peaks at
    a/A sqrt((K - m w^2)^2 + (B w)^2)."""
    p = PlantParams()
    a, f = 0.004, 3.0
    prof = ExcitationProfile(Multisine(f, f, 1.0 / f, 1, 0.0), a, 20.0, 0.0)
    pred = predict_closed_loop(prof, p, 2000.0)
    w = 2 * math.pi * f
    assert pred.pressure == pytest.approx(a / p.A * math.hypot(p.K - p.m * w * w, p.B * w), rel=2e-3)


def test_limit_violations_are_named() -> None:
    p = PlantParams()
    big = ExcitationProfile(Multisine(0.2, 20.0, 10.0, 40, 1.0), 0.06, 20.0, 1.0)
    with pytest.raises(ExcitationError) as info:
        check(predict_closed_loop(big, p, 1000.0), Limits(), p, "big")
    text = str(info.value)
    assert "position +60.00 mm + allowance 2.0 mm is above limits.position_max = +50.00 mm" in text
    assert "load pressure" in text and "exceeds 6.000 MPa" in text
    tight = Limits(command_max=0.5)
    with pytest.raises(ExcitationError, match=r"command .* V at t = .* exceeds 0.5 V \(limits.command_max"):
        check(predict_closed_loop(PROFILES["multisine"], p, 1000.0), tight, p)


def test_open_loop_prediction_simulates_the_nominal_plant() -> None:
    p = PlantParams()
    cmd = OpenLoopCommand(Multisine(0.2, 20.0, 10.0, 40, 0.0), 0.2, 20.0, 1.0)
    pred = predict_open_loop(cmd, p, 1000.0)
    assert pred.command == pytest.approx(0.2, rel=1e-3)
    assert (
        1e-4 < max(abs(pred.position[0]), pred.position[1]) < 0.02
    )  # mm-scale drift, as the integrator gives
    check(pred, Limits(), p)
    with pytest.raises(ExcitationError, match="position"):
        check(
            predict_open_loop(
                OpenLoopCommand(Multisine(0.2, 20.0, 10.0, 40, 0.0), 5.0, 20.0, 1.0), p, 1000.0
            ),
            Limits(),
            p,
        )


def test_cli_refuses_inconsistent_options(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["excite", "--amplitude-v", "0.1", "--check"]) == 2
    assert "give --open-loop with it" in capsys.readouterr().err
    assert main(["excite", "--simulate"]) == 2
    assert "--simulate needs --out" in capsys.readouterr().err
    assert main(["excite", "--check", "--amplitude", "0.08"]) == 1
    assert "above limits.position_max" in capsys.readouterr().err
    assert main(["excite", "--check", "--f-hi", "600"]) == 2


def test_cli_check_prints_the_prediction(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["excite", "--check", "--kind", "chirp", "--quiet"]) == 0
    err = capsys.readouterr().err
    assert "closed-loop chirp of 5 mm, 0.2-20 Hz over 20 s" in err
    assert "inside the limits" in err


def test_plan_is_what_the_daemon_arms() -> None:
    cfg = config_from_dict({})
    p = PlantParams()
    plan = plan_excitation(cfg, p, 1000.0)
    assert plan.closed_loop and plan.start_position == 0.0 and plan.duration == 20.0
    assert plan.excitation.eval(0.0) == (0.0, 0.0, 0.0, 0.0)
    ctrl = plan.controller(p, 1000.0)
    assert ctrl.name == "pid" and ctrl.gains.kp == pytest.approx(0.5 * 1000.0)
    # The daemon passes its supervisor's limits; a tighter envelope refuses the same profile.
    with pytest.raises(ExcitationError, match=r"above limits.position_max = \+4.00 mm"):
        plan_excitation(cfg, p, 1000.0, limits=Limits(position_min=-0.004, position_max=0.004))
    open_plan = plan_excitation(cfg, p, 1000.0, open_loop=True, amplitude_v=0.1)
    assert not open_plan.closed_loop and open_plan.start_position is None
    assert open_plan.excitation.command(10.0) != 0.0
    with pytest.raises(ConfigError, match="an open-loop excitation is played without a controller"):
        open_plan.controller(p, 1000.0)
    with pytest.raises(ConfigError, match="needs open_loop"):
        plan_excitation(cfg, p, 1000.0, amplitude_v=0.1)
