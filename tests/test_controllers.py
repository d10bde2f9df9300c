"""Control-law properties: analytic partials, observer poles and convergence, bounded outputs, one code path."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hild.errors import ConfigError, GainsError
from hild.model import controllers
from hild.model.controllers.backstepping import BacksteppingLaw
from hild.model.controllers.eso_bsmc import EsoBsmc, EsoBsmcGains
from hild.model.controllers.observer import design
from hild.model.controllers.pid import PID, PIDGains
from hild.model.gains import GainSet, gains_from_dict
from hild.model.ops import ARRAY, FLOAT
from hild.model.params import PlantParams
from hild.model.scenario import Scenario
from hild.model.simulate import build_controller, closed_loop

NOMINAL = PlantParams()


def _law(rho2: float = 0.8) -> BacksteppingLaw:
    g = EsoBsmcGains(k1=80, k2=70, k3=60, omega_o1=100, omega_o2=600, mu2=1.5, eps2=0.05, delta2=rho2 / 1.5)
    return BacksteppingLaw(NOMINAL, g, FLOAT)


finite = st.floats(-1.0, 1.0, allow_nan=False)


@settings(max_examples=200, deadline=None)
@given(x1=finite, x2=finite, d2=finite, yd=finite, yd1=finite, yd2=finite)
def test_alpha2_partials_match_finite_differences(x1, x2, d2, yd, yd1, yd2) -> None:
    law = _law()
    x1, yd = 0.02 * x1, 0.02 * yd  # positions within +-20 mm, velocities +-1 m/s
    _, _, _, a2, da_x1, da_x2, da_yd, da_yd1 = law.alpha2_terms(x1, x2, d2, yd, yd1, yd2)

    def alpha(**kw: float) -> float:
        args = {"x1": x1, "x2": x2, "d2": d2, "yd": yd, "yd1": yd1, "yd2": yd2, **kw}
        return law.alpha2_terms(**args)[3]

    for name, analytic, h in (("x1", da_x1, 1e-7), ("x2", da_x2, 1e-6), ("yd", da_yd, 1e-7), ("yd1", da_yd1, 1e-6)):
        base = {"x1": x1, "x2": x2, "yd": yd, "yd1": yd1}[name]
        numeric = (alpha(**{name: base + h}) - alpha(**{name: base - h})) / (2 * h)
        assert numeric == pytest.approx(analytic, rel=1e-5, abs=1e-3), name
    assert (alpha(yd2=yd2 + 1e-3) - a2) / 1e-3 == pytest.approx(1.0, rel=1e-6)
    assert (alpha(d2=d2 + 1e-3) - a2) / 1e-3 == pytest.approx(-1.0, rel=1e-6)


@pytest.mark.parametrize("omega", [50.0, 100.0, 600.0])
def test_observer_error_poles_are_at_exp_minus_omega_ts(omega: float) -> None:
    b, c = NOMINAL.B / NOMINAL.m, NOMINAL.K / NOMINAL.m
    obs = design(np.array([[0, 1, 0], [-c, -b, 1], [0, 0, 0]]), np.array([0, 1, 0]), 1e-3, omega)
    eig = np.linalg.eigvals(obs.error_matrix)
    # A triple pole is numerically ill-conditioned (spread ~ eps^(1/3)); the characteristic polynomial is exact.
    np.testing.assert_allclose(np.poly(eig), np.poly([math.exp(-omega * 1e-3)] * 3), atol=1e-9)


def test_eso_estimates_converge_to_the_true_lumped_disturbances(realistic: Scenario, tuned: GainSet) -> None:
    quiet = realistic.with_overrides(noise=type(realistic.noise)())  # no noise: estimates vs truth alone
    r = closed_loop(quiet, "sine", build_controller("eso-bsmc", tuned, quiet, 1000.0), seed=1, record=True)
    tr = r.traces
    assert tr is not None
    settled = ((tr.t > 0.5) & (tr.t < 3.95)) | (tr.t > 4.3)  # away from the start and the 200 N load step
    d2_err = np.sqrt(np.mean((tr.d2_hat - tr.d2_true)[settled] ** 2))
    d3_err = np.sqrt(np.mean((tr.d3_hat - tr.d3_true)[settled] ** 2))
    assert np.ptp(tr.d2_true[settled]) > 0.5  # there is something to estimate (m/s^2) ...
    assert d2_err < 0.02 * np.ptp(tr.d2_true[settled])  # ... and the estimate follows it
    assert np.ptp(tr.d3_true[settled]) > 20.0  # m/s^3
    assert d3_err < 0.05 * np.ptp(tr.d3_true[settled])
    v_err = np.sqrt(np.mean((tr.v_hat - tr.v)[settled] ** 2))
    assert v_err < 1e-3  # m/s, against a 63 mm/s peak


def test_eso_estimates_a_constant_load_exactly() -> None:
    # Exact model, constant 300 N load from t = 0: d2 = -F/m, d3 = 0 once settled.
    from hild.model.plant import Plant

    ts = 1e-3
    c = EsoBsmc(EsoBsmcGains(80, 80, 80, 100, 600), NOMINAL, ts)
    p = Plant(NOMINAL)
    for _ in range(3000):
        u = c.step(p.y, p.p_l, 0.0, 0.0, 0.0, 0.0)
        p.step(u, 300.0, ts, 2)
    assert c.d2_hat == pytest.approx(-300.0 / NOMINAL.m, rel=1e-3)
    assert abs(c.d3_hat) < 0.05
    assert abs(p.y) < 1e-7  # and it holds position against the load


states = st.tuples(
    st.floats(-0.2, 0.2),
    st.floats(-1.2e7, 1.2e7),
    st.floats(-0.2, 0.2),
    st.floats(-2.0, 2.0),
    st.floats(-100.0, 100.0),
    st.floats(-1e4, 1e4),
)


@pytest.mark.parametrize("name", controllers.NAMES)
@settings(max_examples=100, deadline=None)
@given(seq=st.lists(states, min_size=1, max_size=20))
def test_commands_are_finite_and_within_limits_for_any_state(name: str, seq: list, tuned: GainSet) -> None:
    c = controllers.make(name, tuned.for_controller(name), NOMINAL, 1e-3)
    c.reset(seq[0][0], seq[0][1])
    for y, p_l, yd, yd1, yd2, yd3 in seq:
        u = c.step(y, p_l, yd, yd1, yd2, yd3)
        assert math.isfinite(u)
        assert abs(u) <= c.u_max


@pytest.mark.parametrize("name", controllers.NAMES)
def test_array_controller_runs_the_same_law_as_the_scalar_one(name: str, tuned: GainSet) -> None:
    scalar = controllers.make(name, tuned.for_controller(name), NOMINAL, 1e-3, FLOAT)
    vector = controllers.make(name, tuned.for_controller(name), NOMINAL, 1e-3, ARRAY)
    rng = np.random.default_rng(0)
    offsets = np.array([0.0, 1e-4, -2e-4])
    scalars = [controllers.make(name, tuned.for_controller(name), NOMINAL, 1e-3, FLOAT) for _ in offsets]
    vector.reset(offsets.copy(), np.zeros(3))
    for s, off in zip(scalars, offsets, strict=True):
        s.reset(float(off), 0.0)
    del scalar
    for k in range(400):
        t = k * 1e-3
        ref = (0.01 * math.sin(6.28 * t), 0.0628 * math.cos(6.28 * t), -0.39 * math.sin(6.28 * t), 0.0)
        y = offsets + 1e-3 * rng.standard_normal(3)
        pl = 1e5 * rng.standard_normal(3)
        uv = vector.step(y, pl, *ref)
        us = [s.step(float(y[i]), float(pl[i]), *ref) for i, s in enumerate(scalars)]
        np.testing.assert_allclose(uv, us, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("section", ["backstepping", "eso_bsmc", "eso_force"])
@pytest.mark.parametrize(("key", "tiny"), [("eps2", 1e-120), ("eps3", 1e-170)])
def test_a_vanishing_saturation_width_is_refused_naming_the_key(
    section: str, key: str, tiny: float, tuned: GainSet
) -> None:
    # sat(s) = s / sqrt(s^2 + eps^2), its slope eps^2 / (s^2 + eps^2)^1.5: with such an eps (> 0, so it was
    # accepted) eps^2 or eps^3 underflows and the law divides 0 by 0 at s = 0, as at every start from rest: the
    # loop's step raised ZeroDivisionError. A width that makes the robust term a sign function is refused at load.
    name = section.replace("_", "-")
    raw = {section: {**tuned.for_controller(name).model_dump(), key: tiny}}
    with pytest.raises(GainsError, match=rf"{section}\.{key} = {tiny!r}"):
        gains_from_dict(raw, "g", "g.toml")
    raw[section][key] = 1e-3  # a narrow but usable width still loads
    c = controllers.make(name, gains_from_dict(raw, "g", "g.toml").for_controller(name), NOMINAL, 1e-3)
    u = c.step(0.0, 0.0, 0.0, 0.0, 0.0, 0.0) if c.mode == "position" else c.step(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    assert math.isfinite(u)


def test_pid_integrator_holds_while_saturated_in_the_direction_of_the_error() -> None:
    g = PIDGains(kp=1e4, ki=1e5, kd=0.0)
    c = PID(g, NOMINAL, 1e-3)
    for _ in range(100):
        u = c.step(0.0, 0.0, 0.01, 0.0, 0.0, 0.0)  # 10 mm error: P alone saturates
    assert u == 10.0
    held = c.i_term
    c.step(0.0, 0.0, 0.01, 0.0, 0.0, 0.0)
    assert c.i_term == held  # no wind-up
    c.step(0.0, 0.0, -0.01, 0.0, 0.0, 0.0)
    assert c.i_term < held  # integrates again once the error turns


def test_pid_integrator_holds_while_the_supervisor_limits_the_command_below_u_max() -> None:
    # The supervisor clamps the command at 1 V (its command limit, below the law's 10 V): the valve gets 1 V and
    # the loop is told through applied(). The integrator must stop where the demand passes what was sent, not
    # wind up to u_max, or it takes seconds of reversed error to unwind once the limit lets go.
    c = PID(PIDGains(kp=200.0, ki=1e4, kd=0.0), NOMINAL, 1e-3)
    for _ in range(2000):
        u = c.step(0.0, 0.0, 0.001, 0.0, 0.0, 0.0)  # 1 mm error: P gives 0.2 V
        if u != min(u, 1.0):
            c.applied(1.0)
    assert c.i_term < 1.0  # held once p + i reached the 1 V that was sent
    held = c.i_term
    c.step(0.0, 0.0, -0.001, 0.0, 0.0, 0.0)
    assert c.i_term < held  # integrates again once the error turns
    # the slew limit too: a command held below the demand holds the integrator in that direction
    s = PID(PIDGains(kp=200.0, ki=1e4, kd=0.0), NOMINAL, 1e-3)
    for k in range(50):
        s.step(0.0, 0.0, 0.001, 0.0, 0.0, 0.0)
        s.applied(0.001 * k)  # 1 V/s, far below what the demand asks
    assert s.i_term < 0.06


def test_pid_derivative_acts_on_measurement_not_on_reference_steps() -> None:
    c = PID(PIDGains(kp=0.0, ki=0.0, kd=5.0), NOMINAL, 1e-3)
    c.step(0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    assert c.step(0.0, 0.0, 0.01, 0.0, 0.0, 0.0) == 0.0  # a reference step: no kick
    assert c.step(1e-4, 0.0, 0.01, 0.0, 0.0, 0.0) < 0.0  # moving up: damping pushes down


def test_applied_command_feeds_the_pressure_observer() -> None:
    a = EsoBsmc(EsoBsmcGains(80, 80, 80, 100, 600), NOMINAL, 1e-3)
    b = EsoBsmc(EsoBsmcGains(80, 80, 80, 100, 600), NOMINAL, 1e-3)
    ua = a.step(0.0, 0.0, 0.001, 0.0, 0.0, 0.0)
    b.step(0.0, 0.0, 0.001, 0.0, 0.0, 0.0)
    b.applied(0.0)  # the supervisor sent null instead
    a2, b2 = a.step(0.0, 0.0, 0.001, 0.0, 0.0, 0.0), b.step(0.0, 0.0, 0.001, 0.0, 0.0, 0.0)
    assert ua != 0.0
    assert a.d3_hat != b.d3_hat  # the observer saw a different input
    assert math.isfinite(a2) and math.isfinite(b2)


@pytest.mark.parametrize("name", controllers.NAMES)
def test_skip_keeps_the_estimates_on_time(name: str, tuned: GainSet) -> None:
    # A plant coasting under a held command, sampled every period by one controller and with a 15-period gap
    # by another that is told of the gap: their estimates agree after the gap, within what one correction
    # removes; without skip() the second one's velocity estimate would be off by the whole gap.
    from hild.model.plant import Plant

    ts = 1e-3
    a = controllers.make(name, tuned.for_controller(name), NOMINAL, ts)
    b = controllers.make(name, tuned.for_controller(name), NOMINAL, ts)
    c = controllers.make(name, tuned.for_controller(name), NOMINAL, ts)
    p = Plant(NOMINAL)
    ref = (0.0, 0.0, 0.0, 0.0)
    for _ in range(300):
        for ctrl in (a, b, c):
            ctrl.step(p.y, p.p_l, *ref)
            ctrl.applied(0.5)
        p.step(0.5, 0.0, ts, 2)
    for _ in range(15):
        a.step(p.y, p.p_l, *ref)
        a.applied(0.5)
        p.step(0.5, 0.0, ts, 2)
    b.skip(15)
    for ctrl in (a, b, c):
        ctrl.step(p.y, p.p_l, *ref)
    assert abs(b.v_hat - a.v_hat) < 0.2 * abs(c.v_hat - a.v_hat) + 1e-4


@pytest.mark.parametrize("name", controllers.NAMES)
def test_each_law_sets_the_signals_it_declares_and_the_base_carries_none(name: str, tuned: GainSet) -> None:
    c = controllers.make(name, tuned.for_controller(name), NOMINAL, 1e-3)
    declared = [sig.name for sig in type(c).SIGNALS]
    assert declared and len(set(declared)) == len(declared)
    c.reset(1e-3, 1e5)
    assert all(math.isfinite(v) for v in c.signals().values())  # reset sets every one
    c.step(1e-3, 1e5, 2e-3, 0.0, 0.0, 0.0)
    assert set(c.signals()) == set(declared)
    for column in ("y_hat", "v_hat", "s1", "s2", "s3", "d2_hat", "d3_hat", "p_term", "i_term", "d_term"):
        assert not hasattr(controllers.Controller, column)
        if column not in declared:
            assert math.isnan(c.signal(column))  # "no such signal", off the hot path only
    for sig in type(c).SIGNALS:
        assert sig.unit and sig.doc


def test_the_registry_is_lazy_and_names_the_known_laws_for_an_unknown_one() -> None:
    import subprocess
    import sys

    code = (
        "import sys; from hild.model import controllers as c; "
        "assert 'hild.model.controllers.pid' not in sys.modules; "
        "assert c.NAMES == ('pid', 'backstepping', 'eso-bsmc'); "
        "c.REGISTRY['pid']; assert 'hild.model.controllers.pid' in sys.modules; "
        "assert 'hild.model.controllers.eso_bsmc' not in sys.modules"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)
    with pytest.raises(ConfigError, match="unknown controller 'lqr': expected one of pid, backstepping, eso-bsmc"):
        controllers.make("lqr", None, NOMINAL, 1e-3)
    entry = controllers.REGISTRY["eso-bsmc"]
    assert (entry.cls, entry.gains, entry.section) == (EsoBsmc, EsoBsmcGains, "eso_bsmc")


def test_a_law_is_added_by_one_entry_and_bad_entries_are_refused_with_the_name() -> None:
    reg = controllers.Registry(
        {
            **controllers.BACKENDS,
            "pid2": "hild.model.controllers.pid:PID",
            "nope": "hild.model.controllers.pid:Nope",
            "nomodule": "hild.no_such_module:Law",
            "notalaw": "hild.model.params:PlantParams",
            "bare": "hild.model.controllers.pid",
        }
    )
    assert reg["pid2"].cls is PID and "pid2" in reg and len(reg) == 8
    with pytest.raises(ConfigError, match=r"controller 'nope': cannot load 'hild\.model\.controllers\.pid:Nope'"):
        reg["nope"]
    with pytest.raises(ConfigError, match="controller 'nomodule': cannot load"):
        reg["nomodule"]
    with pytest.raises(ConfigError, match=r"controller 'notalaw': .* is not a Controller subclass"):
        reg["notalaw"]
    with pytest.raises(ConfigError, match=r"controller 'bare': target .* is not 'module:Class'"):
        reg["bare"]
