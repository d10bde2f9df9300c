"""Scenario and gains files: the shipped ones load; wrong ones are refused with the message a user needs."""

from __future__ import annotations

import math
import re

import struct
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hild.errors import GainsError, ScenarioError
from hild.model.gains import gains_to_toml, load_gains
from hild.model.scenario import load_scenario, scenario_from_dict
from hild.model.reference import ProgramReference, follow
from hild.model.trajectories import (
    MAX_TRANSIENT_STEPS,
    Chirp,
    FilteredSteps,
    MultiSine,
    Sine,
    Square,
    Trajectory,
    filtered_waypoints,
    square_prefilter_floor,
)


def test_shipped_scenarios() -> None:
    r = load_scenario("realistic")
    assert pytest.approx(1.3 * r.nominal.B) == r.truth.B
    assert r.truth.valve_tau == 0.002
    assert r.noise.position == 4e-5
    assert r.load.force(5.0) == pytest.approx(250.0)  # 200 N step + 50 N sin(2.5 pi)
    p = load_scenario("paper")
    assert p.truth == p.nominal
    assert p.load.is_zero
    assert set(r.trajectories) >= {"sine", "square", "multisine", "chirp"}


def _write(tmp_path: Path, text: str) -> Path:
    f = tmp_path / "s.toml"
    f.write_text(text)
    return f


def test_unknown_key_is_named(tmp_path: Path) -> None:
    f = _write(tmp_path, '[scenario]\nname = "x"\n[noise]\npostion = 1e-5\n')
    known = "force, force_offset, input, position"
    with pytest.raises(ScenarioError, match=rf"unknown key 'noise.postion'.*known keys here: {known}"):
        load_scenario(str(f))


def test_wrong_type_names_key_and_expected_type(tmp_path: Path) -> None:
    f = _write(tmp_path, '[scenario]\nname = "x"\nrate = "fast"\n')
    with pytest.raises(ScenarioError, match=r"scenario.rate = 'fast': expected number in \[50, 20000\] \[Hz\]"):
        load_scenario(str(f))


def test_out_of_range_names_the_limit(tmp_path: Path) -> None:
    f = _write(tmp_path, '[scenario]\nname = "x"\n[truth]\nscale = { B = -1.0 }\n')
    with pytest.raises(ScenarioError, match=r"truth.scale.B = -1.0: out of range, expected number in \(0, inf\]"):
        load_scenario(str(f))
    # the emulator's RK4 step is at most 1 ms, as the offline plant's (hild.model.scenario.MAX_INTEGRATION_STEP)
    f = _write(tmp_path, '[scenario]\nname = "x"\n[emulator]\nintegration_rate = 500.0\n')
    with pytest.raises(ScenarioError, match=r"emulator.integration_rate = 500.0: out of range, .* \[1000, 20000\]"):
        load_scenario(str(f))


def test_every_problem_is_listed_at_once(tmp_path: Path) -> None:
    f = _write(tmp_path, '[scenario]\nduration = -1\n[noise]\ninput = "a"\n[load]\nsteps = [[1.0]]\n')
    with pytest.raises(ScenarioError) as info:
        load_scenario(str(f))
    text = str(info.value)
    assert "missing key 'scenario.name'" in text
    assert "scenario.duration = -1" in text
    assert "noise.input = 'a'" in text


def test_bad_trajectory_definitions(tmp_path: Path) -> None:
    base = '[scenario]\nname = "x"\n'
    with pytest.raises(ScenarioError, match=r"trajectories.t.type = 'ramp': expected one of sine, square"):
        load_scenario(str(_write(tmp_path, base + '[trajectories.t]\ntype = "ramp"\n')))
    with pytest.raises(ScenarioError, match=r"trajectories.w.points\[1\] = \[1.0\]: expected \[time s, position m\]"):
        load_scenario(str(_write(tmp_path, base + '[trajectories.w]\ntype = "waypoints"\npoints = [[0, 0], [1.0]]\n')))
    with pytest.raises(ScenarioError, match=r"scenario.trajectory = 'nope': not a trajectory of this scenario"):
        load_scenario(str(_write(tmp_path, '[scenario]\nname = "x"\ntrajectory = "nope"\n')))
    # a type that is not a string (a list or a table cannot be looked up; a 20,000-bit integer has no decimal repr)
    for value, shown in (("[1]", "[1]"), ("{a = 1}", "{'a': 1}"), ("0x" + "f" * 5000, "an integer of 20000 bits")):
        with pytest.raises(ScenarioError, match=re.escape(f"trajectories.t.type = {shown}: expected one of sine")):
            load_scenario(str(_write(tmp_path, base + f"[trajectories.t]\ntype = {value}\n")))


def test_user_trajectories(tmp_path: Path) -> None:
    f = _write(
        tmp_path,
        '[scenario]\nname = "x"\ntrajectory = "w"\n'
        '[trajectories.w]\ntype = "waypoints"\npoints = [[0, 0.0], [1, 0.005], [2, -0.002]]\n'
        '[trajectories.m]\ntype = "multisine"\ncomponents = [[0.001, 3.0]]\n',
    )
    s = load_scenario(str(f))
    for name, kind in (("w", FilteredSteps), ("m", MultiSine)):  # a one-segment program of the trajectory
        ref = s.trajectories[name]
        assert isinstance(ref, ProgramReference) and len(ref.pieces) == 1 and isinstance(ref.pieces[0].ref, kind)
    assert s.trajectories["w"](1.9)[0] == pytest.approx(0.005, abs=1e-6)
    assert (s.trajectories["w"].name, s.trajectories["m"].name) == ("steps", "multisine")


def _bits(r: tuple[float, ...]) -> bytes:
    return struct.pack("4d", *r)


amp = st.floats(-0.5, 0.5)
freq = st.floats(0.01, 100.0)
def _square(amplitude: float, frequency: float, u: float, default: bool) -> tuple[dict[str, float], Square]:
    """A square's table: the prefilter left to its default where that keeps the transient within
    MAX_TRANSIENT_STEPS edges (and ``default`` says so), else drawn (``u``) from what does, up to 2000 rad/s."""
    lo = max(0.5, square_prefilter_floor(frequency))
    d = {"amplitude": amplitude, "frequency": frequency}
    if default and lo <= 20.0:
        return d, Square(amplitude, frequency, 20.0)
    d["prefilter"] = min(2000.0, lo + u * (2000.0 - lo))
    return d, Square(amplitude, frequency, d["prefilter"])


TABLES = {
    "sine": st.fixed_dictionaries(
        {"amplitude": amp, "frequency": freq}, optional={"offset": st.floats(-0.4, 0.4)}
    ).map(lambda d: (d, Sine(d["amplitude"], d["frequency"], d.get("offset", 0.0)))),
    "square": st.tuples(amp, freq, st.floats(0.0, 1.0), st.booleans()).map(lambda c: _square(*c)),
    "multisine": st.lists(st.tuples(st.floats(-0.01, 0.01), freq), min_size=1, max_size=32).map(
        lambda c: ({"components": [list(x) for x in c]}, MultiSine(tuple(c)))
    ),
    "chirp": st.tuples(amp, freq, freq, st.floats(0.1, 3600.0)).map(
        lambda c: (dict(zip(("amplitude", "f0", "f1", "sweep"), c, strict=True)), Chirp(*c))
    ),
    "waypoints": st.lists(st.tuples(st.floats(0.0, 100.0), amp), min_size=1, max_size=MAX_TRANSIENT_STEPS).map(
        lambda p: ({"points": [list(x) for x in p]}, filtered_waypoints(p, 20.0))
    ),
}


@settings(max_examples=60, deadline=None)
@given(
    case=st.sampled_from(sorted(TABLES)).flatmap(lambda k: TABLES[k].map(lambda c: (k, *c))),
    times=st.lists(st.floats(0.0, 3600.0), min_size=1, max_size=50),
)
def test_a_scenario_trajectory_is_a_one_segment_program_bit_for_bit_the_plain_trajectory(
    case: tuple[str, dict[str, object], Trajectory], times: list[float]
) -> None:
    """The same references as the trajectories scenarios built before they were programs: every sample, every
    derivative, bit for bit (the offline simulation and the paper's figures follow from these)."""
    kind, table, plain = case
    s = scenario_from_dict({"scenario": {"name": "x", "trajectory": "t"}, "trajectories": {"t": {"type": kind, **table}}})
    ref = s.trajectory_named("t")
    assert isinstance(ref, ProgramReference) and ref.top_frequency == plain.top_frequency
    # the peak is a bound, not a sample: the program's is taken from the evaluated ends, which a filtered
    # waypoint's quintic can put an ulp past the level it declares (0.37500000000000006 for 0.375)
    assert ref.peak >= plain.peak and math.isclose(ref.peak, plain.peak, rel_tol=1e-12, abs_tol=1e-15)
    for t in [0.0, *times, *(k / 1000.0 for k in range(200))]:
        assert _bits(ref.eval(t)) == _bits(plain.eval(t)), (kind, table, t)
    followed = follow(ref, name=ref.name, home=0.0, stop_velocity=0.01, acceleration=0.5)
    assert followed.pieces[0].ref is ref.pieces[0].ref  # the daemon's config program: one layer, not two


def test_the_built_in_and_shipped_trajectories_are_the_plain_ones_bit_for_bit() -> None:
    plain = {"sine": Sine(), "square": Square(), "multisine": MultiSine(), "chirp": Chirp()}
    for scenario in ("paper", "realistic", "faults"):
        for name, ref in load_scenario(scenario).trajectories.items():
            for k in range(20_000):
                assert _bits(ref.eval(k * 1e-3)) == _bits(plain[name].eval(k * 1e-3)), (scenario, name, k)


def test_a_trajectory_table_of_the_program_language_is_refused_where_a_scenario_cannot_play_it(tmp_path: Path) -> None:
    base = '[scenario]\nname = "x"\n[trajectories.t]\n'
    for extra, named in (
        ('type = "sine"\namplitude = 0.01\nfrequency = 1.0\ncycles = 5\n', "cycles"),
        ('type = "chirp"\namplitude = 0.01\nf0 = 1.0\nf1 = 2.0\nsweep = 5.0\nblend = 0.5\n', "blend"),
        ('type = "square"\namplitude = 0.01\nfrequency = 1.0\noffset = 0.002\n', "offset"),
    ):
        with pytest.raises(ScenarioError, match=rf"{named}: a scenario's trajectory plays from t = 0 until the run"):
            load_scenario(str(_write(tmp_path, base + extra)))
    with pytest.raises(ScenarioError, match=r"missing key 'trajectories.t.amplitude'(.|\n)*names every parameter"):
        load_scenario(str(_write(tmp_path, base + 'type = "sine"\nfrequency = 1.0\n')))  # no defaults any more
    with pytest.raises(ScenarioError, match=r"trajectories.t.frequency = 200.0: out of range"):
        load_scenario(str(_write(tmp_path, base + 'type = "sine"\namplitude = 0.01\nfrequency = 200.0\n')))


def test_a_prefiltered_reference_with_more_steps_in_its_transient_than_a_cycle_sums_is_refused() -> None:
    """A square sums one step response per edge still in the prefilter's transient, every cycle: a 40 Hz square at
    the default 20 rad/s has 162 (about 240 us a call, a quarter of a 1 kHz period). Refused, naming the keys and
    the prefilter that would do; the same for waypoints packed more densely than the transient."""

    def table(tab: dict[str, object]) -> dict[str, object]:
        return {"scenario": {"name": "x", "trajectory": "t"}, "trajectories": {"t": tab}}

    floor = square_prefilter_floor(40.0)
    with pytest.raises(ScenarioError, match=rf"trajectories.t: frequency = 40 Hz through prefilter = 20 rad/s keeps "
                       rf"162 edges .* at most {MAX_TRANSIENT_STEPS} .* at least {floor:.3g} rad/s"):  # fmt: skip
        scenario_from_dict(table({"type": "square", "amplitude": 0.01, "frequency": 40.0}))
    ok = scenario_from_dict(table({"type": "square", "amplitude": 0.01, "frequency": 40.0, "prefilter": 229.0}))
    assert Square(0.01, 40.0, 229.0).transient_steps() <= MAX_TRANSIENT_STEPS and ok.trajectory_named("t")
    dense = [[i * 0.1, 0.001 * (i % 2)] for i in range(MAX_TRANSIENT_STEPS + 1)]  # 17 within 2 s (20 rad/s)
    with pytest.raises(ScenarioError, match=rf"trajectories.t: 17 waypoints within 2 s .* at most 16"):
        scenario_from_dict(table({"type": "waypoints", "points": dense}))
    spaced = [[i * 2.5, 0.001 * (i % 2)] for i in range(1000)]
    assert scenario_from_dict(table({"type": "waypoints", "points": spaced})).trajectory_named("t")


@settings(max_examples=80, deadline=None)
@given(
    points=st.lists(st.tuples(st.floats(0.0, 20.0), st.floats(-0.5, 0.5)), min_size=1, max_size=40),
    prefilter=st.sampled_from([0.5, 5.0, 20.0, 200.0]),
    times=st.lists(st.floats(-1.0, 40.0), min_size=1, max_size=20),
)
def test_waypoints_evaluate_as_the_sum_of_every_step_through_the_prefilter(
    points: list[tuple[float, float]], prefilter: float, times: list[float]
) -> None:
    """The bisection that skips the settled steps gives the definition: the sum over every step taken so far of
    its jump times the prefilter's step response (value and three derivatives)."""
    from hild.model.trajectories import _step_response

    w = filtered_waypoints(points, prefilter)
    for t in [*times, *w.times]:
        want = [0.0, 0.0, 0.0, 0.0]
        prev = 0.0
        for ti, level in zip(w.times, w.levels, strict=True):
            if ti > t:
                break
            r = _step_response(prefilter, t - ti)
            for i in range(4):
                want[i] += (level - prev) * r[i]
            prev = level
        got = w.eval(t)
        for i, (g, x) in enumerate(zip(got, want, strict=True)):
            assert math.isclose(g, x, rel_tol=1e-9, abs_tol=1e-9 * prefilter**i), (i, t, got, want)


def test_syntax_error_and_missing_file(tmp_path: Path) -> None:
    with pytest.raises(ScenarioError, match="not valid TOML"):
        load_scenario(str(_write(tmp_path, "[scenario\n")))
    with pytest.raises(ScenarioError, match="does not exist"):
        load_scenario(str(tmp_path / "missing.toml"))
    with pytest.raises(ScenarioError, match=r"no scenario named 'nope': shipped ones are faults, paper, realistic"):
        load_scenario("nope")


def test_faults_are_validated() -> None:
    s = scenario_from_dict({"scenario": {"name": "f"}, "faults": [{"kind": "drop", "target": "position", "at": 1.0}]})
    assert s.faults[0].kind == "drop"
    with pytest.raises(ScenarioError, match=r"faults\[0\].kind = 'explode': expected string one of 'drop'"):
        scenario_from_dict({"scenario": {"name": "f"}, "faults": [{"kind": "explode"}]})


def test_gains_round_trip_and_errors(tmp_path: Path) -> None:
    g = load_gains("tuned")
    f = tmp_path / "g.toml"
    f.write_text(gains_to_toml(g, "copy"))
    assert load_gains(str(f)).gains == g.gains
    f.write_text(gains_to_toml(g).replace("k1 = 80.0", "k1 = -80.0"))
    with pytest.raises(GainsError, match=r"eso_bsmc.k1 = -80.0: out of range, expected number in \(0, inf\] \[1/s\]"):
        load_gains(str(f))
    f.write_text("[pid]\nkp = 1.0\nki = 1.0\nkd = 1.0\n[esobsmc]\nk1 = 1.0\n")
    with pytest.raises(GainsError, match=r"\[esobsmc\]: no controller has this section \(expected \[pid\], "):
        load_gains(str(f))  # a typo never falls back to defaults
    f.write_text("[pid]\nkp = 1.0\nki = 1.0\nkd = 1.0\n")  # a file holds the sections of the laws it tunes
    assert load_gains(str(f)).for_controller("pid").kp == 1.0
    with pytest.raises(GainsError, match=r"no \[eso_bsmc\] section for controller 'eso-bsmc', which declares no "
                       r"default gains \(it needs k1, k2, k3, omega_o1, omega_o2\)"):  # fmt: skip
        load_gains(str(f)).for_controller("eso-bsmc")
