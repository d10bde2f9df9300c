"""Identification recovers known plants from simulated 20 s excitation runs with the realistic noise.

Tolerances per parameter on one 20 s run (measured over 6 seeds: the worst error seen, with room): m 1%, B 2%,
K 3%, flow gain 4%, C_t 8% and P_s 0.1% are well excited. beta_e/V_t (12%) is set by the compressibility flow,
a small difference of two large flows near the 16 Hz resonance; the valve lag (30%) by the phase it adds, 14
degrees at the excitation's top 20 Hz. Input noise (15%) is inferred from the pressure equation's residual.

The 95% intervals cover the truth up to a bias of 0.3% (BIAS) that the intervals do not include: m and B come
out 0.1-0.3% low because the loop feeds the position noise back into the pressure the motion equation
regresses on.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from hild.cli import main
from hild.commission.equation_error import equation_error
from hild.commission.estimate import lumped_of
from hild.commission.identify import Identification, IdentifyOptions, identify
from hild.commission.model import load_model, model_toml
from hild.commission.noise import sensor_noise
from hild.commission.recording import Recording
from hild.errors import ConfigError, ScenarioError
from hild.model.scenario import Noise, Scenario, load_scenario, scenario_from_dict
from tests.ident_support import record

BIAS = 0.003
TOLERANCE = {
    "m": 0.01,
    "B": 0.02,
    "K": 0.03,
    "flow_gain": 0.04,
    "beta_over_vt": 0.12,
    "C_t": 0.08,
    "valve_tau": 0.30,
    "P_s": 0.001,
}


def test_recovers_the_realistic_true_plant(realistic_identified: Identification) -> None:
    truth = lumped_of(load_scenario("realistic").truth)
    for name, tol in TOLERANCE.items():
        est = realistic_identified.estimates[name]
        assert est.value == pytest.approx(truth[name], rel=tol), name
        if name != "P_s":
            assert est.low * (1 - BIAS) <= truth[name] <= est.high * (1 + BIAS), (
                f"{name}: {truth[name]} vs {est}"
            )
            assert 0.0 < est.rel_halfwidth < 3 * tol, name


def test_recovers_the_noise_levels(
    realistic_recording: tuple[Scenario, Recording], realistic_identified: Identification
) -> None:
    noise = realistic_identified.noise
    # the sensors' noise is the recording's own measurement (test_pressure_noise_is_measured_from_p1_plus_p2)
    measured = sensor_noise(realistic_recording[1])
    assert (noise["position"], noise["pressure"]) == (measured["position"], measured["pressure"])
    assert noise["position"].value == pytest.approx(4e-5, rel=0.05)
    assert noise["input"].value == pytest.approx(0.1, rel=0.15)
    assert (
        noise["pressure"].value < 1e3
    )  # the realistic scenario has none; 1 kPa is the transducer resolution


def test_pressure_noise_is_measured_from_p1_plus_p2() -> None:
    # identify's figure is sensor_noise's, unchanged (test_recovers_the_noise_levels): the measurement alone here,
    # not the fits of a whole identification that asserts nothing more
    _, rec = record("realistic", noise=Noise(position=4e-5, input=0.1, pressure=3e4))
    pressure = sensor_noise(rec)["pressure"]
    assert pressure.value == pytest.approx(3e4, rel=0.05)
    assert pressure.rel_halfwidth < 0.05


def test_fit_quality_is_reported_and_better_than_equation_error(realistic_identified: Identification) -> None:
    fit = realistic_identified.fit
    assert set(fit) == {"ee", "combined"}
    assert fit["combined"]["nrmse_y"] < 0.1
    assert fit["combined"]["nrmse_p_l"] < fit["ee"]["nrmse_p_l"]
    r = realistic_identified.response
    assert r.y_sim.shape == r.y.shape and r.y.shape[0] >= 15


def test_equation_error_is_exact_without_noise_and_biased_with_it(
    realistic_recording: tuple[Scenario, Recording],
) -> None:
    """Why the pressure parameters come from output error: the pressure equation's regressors carry noise."""
    sc, clean = record("realistic", noise=Noise())
    truth = lumped_of(sc.truth)
    est = equation_error(clean, sc.nominal.A, float(sc.truth.P_s)).estimates
    for name in ("m", "B", "K", "flow_gain", "beta_over_vt", "C_t"):
        assert est[name].value == pytest.approx(truth[name], rel=0.01), name
    sc, noisy = realistic_recording  # record("realistic"): the scenario's own noise, seed 1
    est = equation_error(noisy, sc.nominal.A, float(sc.truth.P_s)).estimates
    assert est["m"].value == pytest.approx(truth["m"], rel=0.01)  # the motion equation has no process noise
    assert est["beta_over_vt"].value < 0.8 * truth["beta_over_vt"]  # the pressure equation is biased


def test_given_mass_is_kept_and_the_rest_still_fits(realistic_recording: tuple[Scenario, Recording]) -> None:
    sc, rec = realistic_recording
    ident = identify(rec, sc.nominal, IdentifyOptions(mass=300.0, method="ee"))
    assert ident.estimates["m"].value == 300.0 and ident.estimates["m"].interval == "given"
    truth = lumped_of(sc.truth)
    assert ident.estimates["B"].value == pytest.approx(truth["B"], rel=0.02)
    assert ident.estimates["K"].value == pytest.approx(truth["K"], rel=0.03)


def test_a_plant_far_from_nominal_is_recovered(flow2_identified: tuple[Scenario, Identification]) -> None:
    sc, ident = flow2_identified
    truth = lumped_of(sc.truth)
    assert ident.estimates["flow_gain"].value == pytest.approx(truth["flow_gain"], rel=0.05)
    assert ident.params.C_d == pytest.approx(sc.truth.C_d, rel=0.05)
    assert ident.params.beta_e == pytest.approx(sc.truth.beta_e, rel=0.2)


def test_model_file_round_trips_and_scenarios_read_it(
    realistic_identified: Identification, tmp_path: Path
) -> None:
    path = tmp_path / "model.toml"
    path.write_text(model_toml(realistic_identified, "test"))
    model = load_model(path)
    for f in ("m", "B", "K", "C_d", "beta_e", "C_t", "valve_tau", "P_s", "A", "V_t"):
        assert getattr(model.nominal, f) == pytest.approx(
            getattr(realistic_identified.params, f), rel=1e-12
        ), f
    assert model.noise["position"] == pytest.approx(realistic_identified.noise["position"].value)
    assert 0 < model.uncertainty["beta_e"] < 0.3 and "A" not in model.uncertainty
    sc = scenario_from_dict(
        {"scenario": {"name": "x", "nominal_file": "model.toml"}, "nominal": {"scale": {"B": 2.0}}},
        str(tmp_path / "s.toml"),
    )
    assert sc.nominal.m == pytest.approx(model.nominal.m)
    assert pytest.approx(2.0 * model.nominal.B) == sc.nominal.B  # the scenario's own [nominal] applies on top
    assert sc.truth == sc.nominal


def test_scenario_names_a_bad_nominal_file(tmp_path: Path) -> None:
    with pytest.raises(ScenarioError, match=r"scenario.nominal_file: .*missing.toml: no such .*file"):
        scenario_from_dict({"scenario": {"name": "x", "nominal_file": str(tmp_path / "missing.toml")}})
    bad = tmp_path / "bad.toml"
    bad.write_text("[nominal]\nm = -3.0\n")
    with pytest.raises(ScenarioError, match=r"nominal.m = -3.0: out of range"):
        scenario_from_dict({"scenario": {"name": "x", "nominal_file": str(bad)}})
    bad.write_text("[model]\n")
    with pytest.raises(ConfigError, match="not a model file"):
        load_model(bad)


def test_cli_identify_writes_model_plot_and_json(
    realistic_recording: tuple[Scenario, Recording], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    _, rec = realistic_recording
    rec_path = tmp_path / "rec.parquet"
    rec.write(rec_path)
    out, png, js = tmp_path / "m.toml", tmp_path / "fit.png", tmp_path / "e.json"
    code = main(
        [
            "identify",
            str(rec_path),
            "--method",
            "ee",
            "--truth",
            "realistic",
            "--out",
            str(out),
            "--plot",
            str(png),
            "--json",
            str(js),
            "--quiet",
        ]
    )
    assert code == 0
    text = capsys.readouterr().out
    assert "beta_over_vt" in text and "in CI" in text and "nrmse position" in text
    assert load_model(out).info["method"] == "ee"
    assert png.stat().st_size > 10_000 and js.stat().st_size > 1000
    # The simulate CLI takes the model as the controllers' nominal model.
    code = main(
        [
            "simulate",
            "--nominal",
            str(out),
            "--controller",
            "pid",
            "--seeds",
            "1",
            "--duration",
            "1",
            "--quiet",
        ]
    )
    assert code == 0


def test_cli_identify_names_a_missing_recording(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["identify", str(tmp_path / "nope.csv")]) == 2  # a bad input, like a bad argument
    assert "nope.csv' does not exist" in capsys.readouterr().err
    assert main(["identify", str(tmp_path / "nope.csv"), "--out", "x.json"]) == 2
    assert "--out x.json: expected a .toml path" in capsys.readouterr().err


def test_an_unmeasured_changing_load_is_refused_not_identified() -> None:
    """The realistic scenario's load (50 N sine + 200 N step) acting during the run: no model explains it."""
    from hild.commission.config import config_from_dict
    from hild.commission.experiment import safe_controller, simulate_excitation
    from hild.errors import RecordingError

    sc = load_scenario("realistic")
    ctrl = safe_controller("pid", "tuned", 0.5, sc.nominal, sc.rate)
    rec = simulate_excitation(sc, config_from_dict({}).profile(), ctrl, seed=1, with_load=True)
    with pytest.raises(RecordingError, match=r"does not explain the recording: position nrmse 0\.\d+"):
        identify(rec, sc.nominal, IdentifyOptions(method="ee"))
