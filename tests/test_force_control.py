"""Force control offline: the force laws (PID and the ESO-based law), their registry, gains and references, the
force runs of ``hild simulate`` and the figure the issue asks of them (ESO mean |e| at least 5x below PID's at
1 Hz and at 10 Hz on the realistic specimen, 3 seeds).

The scenario and the gains are read from this tree's ``configs/`` by path, whatever HILD_CONFIG_DIR says.
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hild.cli import main
from hild.errors import ConfigError, GainsError, ScenarioError
from hild.model import controllers
from hild.model.controllers import FORCE_NAMES, NAMES, REGISTRY, Registry
from hild.model.controllers.base import ForceController
from hild.model.controllers.force import EsoForce, EsoForceGains, PIDForce, PIDForceGains
from hild.model.force_reference import ForceSine, smooth_step
from hild.model.gains import gains_from_dict, load_gains
from hild.model.ops import ARRAY, FLOAT
from hild.model.params import PlantParams
from hild.model.scenario import load_scenario, scenario_from_dict
from hild.model.simulate import build_controller, force_loop

REPO = Path(__file__).resolve().parents[1]
SPECIMEN = str(REPO / "configs" / "scenarios" / "specimen.toml")
TUNED = str(REPO / "configs" / "gains" / "tuned.toml")
NOMINAL = PlantParams()


@pytest.fixture(scope="module")
def specimen() -> Any:
    return load_scenario(SPECIMEN)


@pytest.fixture(scope="module")
def gains() -> Any:
    return load_gains(TUNED)


def _law(name: str, ops: Any = FLOAT) -> ForceController:
    law = controllers.make(name, REGISTRY[name].defaults, NOMINAL, 1e-3, ops)
    assert isinstance(law, ForceController)
    return law


# -- registry and gains -----------------------------------------------------------------------------------------


def test_force_laws_are_registered_as_force_laws_and_the_position_names_are_unchanged() -> None:
    assert NAMES == ("pid", "backstepping", "eso-bsmc")  # what the daemon's config, hild sim and tune accept
    assert FORCE_NAMES == ("pid-force", "eso-force")
    for name in FORCE_NAMES:
        e = REGISTRY[name]
        assert e.mode == "force" and e.cls.mode == "force" and issubclass(e.cls, ForceController)
        assert e.defaults is not None and e.required == ()  # a gains file needs no section for it
    for name in NAMES:
        assert REGISTRY[name].mode == "position" and REGISTRY[name].cls.mode == "position"
    assert (REGISTRY["eso-force"].section, REGISTRY["pid-force"].section) == ("eso_force", "pid_force")


def test_a_law_registered_under_the_wrong_mode_is_refused_naming_it() -> None:
    reg = Registry({"f": "hild.model.controllers.pid:PID", "p": "hild.model.controllers.force:EsoForce"}, {"f"})
    with pytest.raises(ConfigError, match=r"controller 'f': .*controls 'position', registered as a force law"):
        reg["f"]
    with pytest.raises(ConfigError, match=r"controller 'p': .*controls 'force', registered as a position law"):
        reg["p"]


def test_gains_files_without_the_force_sections_load_and_the_laws_run_on_their_defaults() -> None:
    paper = load_gains(str(REPO / "configs" / "gains" / "paper.toml"))  # no force sections
    assert paper.available() == ["pid", "backstepping", "eso-bsmc"]  # position, as before
    assert paper.available("force") == ["pid-force", "eso-force"]
    assert paper.for_controller("eso-force") == REGISTRY["eso-force"].defaults
    tuned = load_gains(TUNED)
    for name in FORCE_NAMES:  # the shipped tuned sections are the declared defaults
        assert tuned.gains[name] == REGISTRY[name].defaults


FORCE_KEYS = [(REGISTRY[n].section, k) for n in FORCE_NAMES for k in REGISTRY[n].gains.model_fields]
HOSTILE = [math.nan, math.inf, -math.inf, -1.0, 1e300, "fast", True, [1.0], {"deep": {"deeper": 1.0}}, None]


@pytest.mark.parametrize(("section", "key"), FORCE_KEYS)
def test_every_hostile_force_gain_is_refused_naming_its_section_and_key(section: str, key: str) -> None:
    for bad in HOSTILE:
        if key in ("mu2", "mu3") and bad == -1.0:
            continue  # also refused, but by its bound >= 1 (checked with the others below)
        raw = {section: {key: bad}}
        with pytest.raises(GainsError, match=rf"{section}\.{key} = "):
            gains_from_dict(raw, "g", "g.toml")
    with pytest.raises(GainsError, match=rf"\[{section}\] must be a table, got list"):
        gains_from_dict({section: [1, 2]}, "g", "g.toml")
    with pytest.raises(GainsError, match=rf"{section}\.nope"):
        gains_from_dict({section: {"nope": 1.0}}, "g", "g.toml")


# -- the laws: pure, finite, bumpless ---------------------------------------------------------------------------

good = st.tuples(
    st.floats(-0.05, 0.05),  # y, m
    st.floats(-1e7, 1e7),  # p_l, Pa
    st.floats(-5e3, 5e3),  # f, N
    st.floats(-5e3, 5e3),  # fd
    st.floats(-1e5, 1e5),
    st.floats(-1e7, 1e7),
    st.floats(-1e9, 1e9),
)
hostile_value = st.sampled_from([math.nan, math.inf, -math.inf, 1e300, -1e300, 1e17])  # beyond every bound
hostile = st.tuples(st.integers(0, 6), hostile_value)


@pytest.mark.parametrize("name", FORCE_NAMES)
@settings(max_examples=80, deadline=None)
@given(seq=st.lists(st.tuples(good, st.one_of(st.none(), hostile)), min_size=1, max_size=25))
def test_commands_are_finite_and_bounded_and_a_hostile_sample_nulls_the_valve_keeping_the_state(
    name: str, seq: list
) -> None:
    """Any sample: a finite command within +-u_max. A sample with a non-finite or absurd value: 0 V, counted,
    and the state moves on exactly as a skipped period with the valve nulled (a twin law told so agrees)."""
    law, twin = _law(name), _law(name)
    law.reset(0.0, 0.0, 0.0, 0.0)
    twin.reset(0.0, 0.0, 0.0, 0.0)
    refused = 0
    for sample, bad in seq:
        args = list(sample)
        if bad is not None:
            args[bad[0]] = bad[1]
        u = law.step(*args)
        assert type(u) is float and math.isfinite(u) and abs(u) <= law.u_max  # a plain float: no numpy scalar
        if bad is not None:
            refused += 1
            assert u == 0.0
            twin.skip(1)
            twin.applied(0.0)
        else:
            assert twin.step(*args) == u
    assert law.refused == refused


@pytest.mark.parametrize("name", FORCE_NAMES)
@settings(max_examples=100, deadline=None)
@given(y0=st.floats(-0.05, 0.05), p_l0=st.floats(-8e6, 8e6), f0=st.floats(-3e3, 3e3), u0=st.floats(-10.0, 10.0))
def test_reset_is_bumpless_from_the_measured_values_and_the_last_command(
    name: str, y0: float, p_l0: float, f0: float, u0: float
) -> None:
    """The new loop starts from the measured values and the old loop's output: holding the measured force gives
    the old command back, on the first step and the next."""
    law = _law(name)
    law.reset(y0, p_l0, f0, u0)
    for _ in range(3):
        assert law.step(y0, p_l0, f0, f0, 0.0, 0.0, 0.0) == pytest.approx(u0, abs=1e-9)
    assert all(math.isfinite(v) for v in law.signals().values())


@pytest.mark.parametrize("name", FORCE_NAMES)
def test_each_argument_is_refused_just_beyond_its_bound(name: str) -> None:
    from hild.model.controllers import base

    bounds = (base.POSITION_BOUND, base.PRESSURE_BOUND, base.FORCE_BOUND, base.FORCE_BOUND, *base.RATE_BOUNDS)
    law = _law(name)
    for i, bound in enumerate(bounds):
        for sign in (1.0, -1.0):
            args = [0.0] * 7
            args[i] = sign * bound
            law.step(*args)  # at the bound: taken
            assert law.refused == 0, i
            args[i] = sign * bound * 1.001
            assert law.step(*args) == 0.0 and law.refused == 1, i
            law.reset()


@pytest.mark.parametrize("name", FORCE_NAMES)
def test_a_reset_forgets_the_past_and_the_refused_count(name: str) -> None:
    a, b = _law(name), _law(name)
    for k in range(50):
        a.step(0.0, 1e6 + 1e4 * k, 300.0 + k, 500.0, 1e3, 0.0, 0.0)
    a.step(math.nan, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    a.reset(1e-3, 2e6, 600.0, 0.5)
    b.reset(1e-3, 2e6, 600.0, 0.5)
    assert a.refused == 0
    for k in range(20):
        s = (1e-3, 2e6 + 1e3 * k, 600.0 + k, 700.0, 0.0, 0.0, 0.0)
        assert a.step(*s) == b.step(*s)


@pytest.mark.parametrize("name", FORCE_NAMES)
def test_the_array_law_runs_the_scalar_law(name: str) -> None:
    vec = _law(name, ARRAY)
    offsets = np.array([0.0, 50.0, -80.0])
    scalars = [_law(name) for _ in offsets]
    vec.reset(np.zeros(3), np.full(3, 1e6), 300.0 + offsets, np.zeros(3))
    for s, off in zip(scalars, offsets, strict=True):
        s.reset(0.0, 1e6, 300.0 + float(off), 0.0)
    rng = np.random.default_rng(0)
    for k in range(300):
        t = k * 1e-3
        ref = (800.0 + 200.0 * math.sin(6.28 * t), 1256.0 * math.cos(6.28 * t), 0.0, 0.0)
        f = 300.0 + offsets + 5.0 * rng.standard_normal(3) + 2e3 * t
        p_l = 1e6 + 1e5 * rng.standard_normal(3)
        u = vec.step(np.zeros(3), p_l, f, *ref)
        for i, s in enumerate(scalars):
            assert s.step(0.0, float(p_l[i]), float(f[i]), *ref) == pytest.approx(float(u[i]), rel=1e-9, abs=1e-12)


def test_the_eso_law_is_the_eso_bsmc_on_the_force_coordinate() -> None:
    """EsoForce on (f, fd) is EsoBsmc on q = f / k_s with the specimen added to the nominal stiffness."""
    g = EsoForceGains(specimen_stiffness=2e6, specimen_damping=300.0)
    law = EsoForce(g, NOMINAL, 1e-3)
    assert law.inner.nominal.K == NOMINAL.K + 2e6 and law.inner.nominal.B == NOMINAL.B + 300.0
    assert law.inner.gains.k1 == g.k1 and law.inner.gains.omega_o1 == g.omega_o1
    law.step(0.0, 1e6, 400.0, 500.0, 0.0, 0.0, 0.0)
    assert law.f_hat == pytest.approx(law.inner.y_hat * 2e6)


def test_pid_force_gains_are_in_volts_per_newton() -> None:
    law = PIDForce(PIDForceGains(kp=1e-3, ki=0.0, kd=0.0), NOMINAL, 1e-3)
    assert law.step(0.0, 0.0, 100.0, 600.0, 0.0, 0.0, 0.0) == pytest.approx(0.5)  # 500 N x 1e-3 V/N


# -- force references -------------------------------------------------------------------------------------------


@settings(max_examples=100, deadline=None)
@given(t=st.floats(0.0, 2.0), f=st.floats(0.1, 20.0), rise=st.floats(0.05, 1.0))
def test_force_sine_derivatives_match_finite_differences(t: float, f: float, rise: float) -> None:
    ref = ForceSine(1000.0, 500.0, f, rise)
    h = 1e-6
    if abs(t - rise) < 1e-4 or t < h:
        return  # the smooth step's C3 corner (its 4th derivative jumps) and the start
    up, down = ref.eval(t + h), ref.eval(t - h)
    for i in range(3):
        scale = (1000.0 + 500.0) * (2 * math.pi * max(f, 1.0 / rise)) ** (i + 1)
        assert (up[i] - down[i]) / (2 * h) == pytest.approx(ref.eval(t)[i + 1], abs=1e-5 * scale)


def test_the_force_sine_starts_from_rest_and_is_the_sine_after_its_rise() -> None:
    ref = ForceSine(1000.0, 500.0, 10.0, 0.5)
    assert ref.eval(0.0) == (0.0, 0.0, 0.0, 0.0)
    assert smooth_step(0.5, 0.5) == (1.0, 0.0, 0.0, 0.0)
    t = 0.73
    w = 2 * math.pi * 10.0
    assert ref.eval(t)[0] == pytest.approx(1000.0 + 500.0 * math.sin(w * t))
    assert ref.peak == 1500.0 and ref.top_frequency == 10.0


def test_the_specimen_scenario_has_the_1_and_10_hz_force_sines(specimen: Any) -> None:
    sines = specimen.force_trajectories
    assert {n: (s.mean, s.amplitude, s.frequency) for n, s in sines.items()} == {
        "sine1hz": (1000.0, 500.0, 1.0),
        "sine10hz": (1000.0, 500.0, 10.0),
    }
    assert max(s.peak for s in sines.values()) < specimen.specimen.failure_force  # 1.5 kN < 2.8 kN
    assert load_scenario(str(REPO / "configs" / "scenarios" / "realistic.toml")).force_trajectories == {}


FORCE_TABLE_CASES = [
    ({"type": "sine", "amplitude": math.nan, "frequency": 1.0}, "force_trajectories.f.amplitude = nan"),
    ({"type": "sine", "amplitude": 1.0, "frequency": math.inf}, "force_trajectories.f.frequency = inf"),
    ({"type": "sine", "amplitude": 1e300, "frequency": 1.0}, "force_trajectories.f.amplitude = 1e+300"),
    ({"type": "sine", "amplitude": 9e5, "mean": 9e5, "frequency": 1.0}, "|mean| + amplitude = 1800000.0 N"),
    ({"type": "sine", "amplitude": -1.0, "frequency": 1.0}, "force_trajectories.f.amplitude = -1.0"),
    ({"type": "sine", "amplitude": "big", "frequency": 1.0}, "force_trajectories.f.amplitude = 'big'"),
    ({"type": "sine", "amplitude": True, "frequency": 1.0}, "force_trajectories.f.amplitude = True"),
    ({"type": "sine", "amplitude": {"a": {"b": 1}}, "frequency": 1.0}, "force_trajectories.f.amplitude = {"),
    ({"type": "sine", "amplitude": 1.0, "frequency": 1.0, "rise": 0.0}, "force_trajectories.f.rise = 0.0"),
    ({"type": "sine", "amplitude": 1.0, "frequency": 1.0, "phase": 1.0}, "force_trajectories.f.phase"),
    ({"type": "square", "amplitude": 1.0, "frequency": 1.0}, "force_trajectories.f.type = 'square'"),
    ({"amplitude": 1.0, "frequency": 1.0}, "force_trajectories.f.type"),
    ([1, 2], "[force_trajectories.f] must be a table, got list"),
    ("sine", "[force_trajectories.f] must be a table, got str"),
]


@pytest.mark.parametrize(("table", "named"), FORCE_TABLE_CASES)
def test_a_hostile_force_trajectory_is_refused_naming_its_key(table: Any, named: str) -> None:
    raw = {"scenario": {"name": "x"}, "specimen": {"k": 1e5}, "force_trajectories": {"f": table}}
    with pytest.raises(ScenarioError, match=re.escape(named)):
        scenario_from_dict(raw, "s.toml")


def test_the_force_laws_module_reads_no_clock_and_writes_nothing() -> None:
    import ast

    import hild.model.controllers.force as mod

    tree = ast.parse(Path(mod.__file__).read_text())
    imported = {a.name.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    imported |= {n.module.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module}
    assert not imported & {"time", "logging", "os", "socket", "numpy", "threading", "datetime"}, imported


def test_a_huge_force_trajectory_name_is_named_short() -> None:
    raw = {"scenario": {"name": "x"}, "specimen": {"k": 1e5}, "force_trajectories": {"n" * 100_000: {"type": "x"}}}
    with pytest.raises(ScenarioError) as err:
        scenario_from_dict(raw, "s.toml")
    assert "force_trajectories.nnnn" in str(err.value) and len(str(err.value)) < 500


def test_force_trajectories_need_a_specimen_and_a_table_of_tables() -> None:
    sine = {"type": "sine", "amplitude": 1.0, "frequency": 1.0}
    with pytest.raises(ScenarioError, match=r"a force reference needs a \[specimen\]"):
        scenario_from_dict({"scenario": {"name": "x"}, "force_trajectories": {"f": sine}}, "s.toml")
    with pytest.raises(ScenarioError, match=r"\[force_trajectories\] must be a table of tables, got int"):
        scenario_from_dict({"scenario": {"name": "x"}, "specimen": {"k": 1e5}, "force_trajectories": 3}, "s.toml")
    many = {f"f{i}": sine for i in range(10_000)}
    with pytest.raises(ScenarioError, match=r"10000 tables, at most 64"):
        scenario_from_dict({"scenario": {"name": "x"}, "specimen": {"k": 1e5}, "force_trajectories": many}, "s.toml")


# -- the figure: ESO >= 5x better than PID at 1 and 10 Hz, 3 seeds --------------------------------------------


def test_the_eso_force_law_beats_pid_5x_at_1_and_10_hz_on_every_seed(specimen: Any, gains: Any) -> None:
    """The issue's first "done when", on the scenario's own seeds and the full 10 s (about 0.15 s a run)."""
    mu: dict[tuple[str, str], list[float]] = {}
    for traj in ("sine1hz", "sine10hz"):
        for name in FORCE_NAMES:
            for seed in specimen.seeds:
                r = force_loop(specimen, traj, build_controller(name, gains, specimen, specimen.rate), seed=seed)
                assert r.mode == "force" and not r.specimen_failed
                mu.setdefault((traj, name), []).append(r.metrics.mu_N)
    for traj in ("sine1hz", "sine10hz"):
        pid, eso = mu[(traj, "pid-force")], mu[(traj, "eso-force")]
        assert all(p > 5.0 * e for p, e in zip(pid, eso, strict=True)), (traj, pid, eso)
    assert max(mu[("sine1hz", "eso-force")]) < 5.0  # N, on a 500 N amplitude
    assert max(mu[("sine10hz", "eso-force")]) < 30.0


def test_a_stiffness_error_of_the_law_leaves_it_stable_and_ahead(specimen: Any, gains: Any) -> None:
    """The law assumes 0.8x and 1.25x the specimen's stiffness: still far ahead of PID at 1 Hz, bounded at 10 Hz."""
    for factor in (0.8, 1.25):
        g = gains.gains["eso-force"].model_copy(update={"specimen_stiffness": 1e6 * factor})
        for traj, bound in (("sine1hz", 5.0), ("sine10hz", 80.0)):
            law = EsoForce(g, specimen.nominal, 1.0 / specimen.rate)
            r = force_loop(specimen, traj, law, seed=1, duration=4.0)
            assert r.metrics.mu_N < bound and r.metrics.saturation == 0.0, (factor, traj, r.metrics)


def test_force_loop_refuses_a_position_law_and_a_scenario_without_a_specimen(specimen: Any, gains: Any) -> None:
    realistic = load_scenario(str(REPO / "configs" / "scenarios" / "realistic.toml"))
    eso = build_controller("eso-force", gains, realistic, 1000.0)
    with pytest.raises(ScenarioError, match="has no \\[specimen\\]"):
        force_loop(realistic, ForceSine(), eso, seed=1)  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="needs a force law"):
        pid = build_controller("pid", gains, specimen, 1000.0)
        force_loop(specimen, "sine1hz", pid, seed=1)  # type: ignore[arg-type]


# -- hild simulate ----------------------------------------------------------------------------------------------


def test_simulate_runs_the_force_laws_on_a_specimen_scenario_in_newtons(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "rows.json"
    args = ["simulate", "--scenario", SPECIMEN, "--gains", TUNED, "--controller", "all", "--seeds", "1"]
    assert main([*args, "--duration", "2", "--json", str(out), "--quiet"]) == 0
    rows = json.loads(out.read_text())
    force = [r for r in rows if r["mode"] == "force"]
    position = [r for r in rows if r["mode"] == "position"]
    assert {(r["trajectory"], r["controller"]) for r in force} == {
        (t, c) for t in ("sine1hz", "sine10hz") for c in ("pid-force", "eso-force")
    }
    assert [r["controller"] for r in position] == ["pid", "backstepping", "eso-bsmc"]
    for r in force:
        assert {"mu_N", "sigma_N", "E_N", "max_N", "max_ss_N", "hf_N", "u_rms", "specimen_failed"} <= set(r)
        assert not any(k.endswith("_mm") for k in r) and 0.0 < r["mu_N"] < r["max_N"]
    for r in position:
        assert "mu_mm" in r and not any(k.endswith("_N") for k in r)
    text = capsys.readouterr().out
    assert "Force control (errors in N" in text and "mu N" in text and "eso-force" in text


def test_simulate_mode_force_runs_only_the_force_laws_and_position_scenarios_are_unchanged(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "f.json"
    args = ["simulate", "--scenario", SPECIMEN, "--gains", TUNED, "--seeds", "1", "--duration", "1", "--quiet"]
    assert main([*args, "--mode", "force", "--force-trajectory", "sine10hz", "--json", str(out)]) == 0
    rows = json.loads(out.read_text())
    assert [(r["mode"], r["trajectory"], r["controller"]) for r in rows] == [
        ("force", "sine10hz", "pid-force"),
        ("force", "sine10hz", "eso-force"),
    ]
    assert main([*args, "--controller", "eso-force", "--json", str(out)]) == 0  # the law's mode implied
    assert {r["controller"] for r in json.loads(out.read_text())} == {"eso-force"}
    capsys.readouterr()
    realistic = str(REPO / "configs" / "scenarios" / "realistic.toml")
    assert main(["simulate", "--scenario", realistic, "--gains", TUNED, "--seeds", "1", "--duration", "1",
                 "--quiet", "--json", str(out)]) == 0  # fmt: skip
    rows = json.loads(out.read_text())
    assert [(r["mode"], r["controller"]) for r in rows] == [("position", n) for n in NAMES]
    assert "Force control" not in capsys.readouterr().out


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--mode", "torque"], "invalid choice: 'torque'"),
        (["--controller", "pid", "--mode", "force"], "--controller pid is a position law; --mode force does not run"),
        (["--controller", "eso-force", "--mode", "position"], "--controller eso-force is a force law"),
        (["--force-trajectory", "sine99"], "no force trajectory 'sine99'; it has sine1hz, sine10hz"),
        (["--force-trajectory", "x" * 10_000], "no force trajectory"),
        (["--scenario", "REALISTIC", "--mode", "force"], "has no [force_trajectories] (nor a [specimen])"),
        (["--scenario", "REALISTIC", "--controller", "pid-force"], "no force reference for the force laws"),
    ],
)
def test_bad_force_arguments_are_refused_by_name(
    args: list[str], message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    args = [str(REPO / "configs/scenarios/realistic.toml") if a == "REALISTIC" else a for a in args]
    base = ["simulate", "--gains", TUNED, "--seeds", "1", "--duration", "0.5", "--quiet"]
    if "--scenario" not in args:
        base += ["--scenario", SPECIMEN]
    try:
        code = main([*base, *args])
    except SystemExit as exit_:
        code = exit_.code
    assert code == 2
    out, err = capsys.readouterr()
    assert message in err and "Traceback" not in err
    assert out == ""
