"""The specimen from an excitation with the load cell's force: identified with intervals, carried by the model
file, and what `hild tune` tunes a force law on (a model without one is refused for it).

On the shipped specimen scenario (1e6 N/m, softening 0.1 at 3 mm, 200 N s/m, load cell 5 N rms) a 20 s, 1 mm
excitation gives the stiffness within 0.5% and an interval of at most +-0.54% that holds it (three seeds); the
damping's interval holds 0 (0.6% of critical is not resolved by 20 s), so the model leaves it out.
"""

from __future__ import annotations

import dataclasses
import json
import math
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import tomli_w

from hild.cli import main
from hild.commission.checks import basic_problems
from hild.commission.config import config_from_dict
from hild.commission.identify import Identification, identify
from hild.commission.model import load_model, model_from_dict, model_toml
from hild.commission.plan import plan_excitation
from hild.commission.recording import Recording, read_recording
from hild.commission.specimen_fit import fit_specimen
from hild.commission.stack import stack
from hild.commission.tune import (
    FORCE_WEIGHTS,
    Tuner,
    TuneSpec,
    band_mid,
    force_trajectories,
    get_gain,
    set_gains,
    spread_specimen,
)
from hild.commission.tune_check import monte_carlo_plants, tuning_scenario
from hild.errors import ConfigError, ExcitationError, RecordingError
from hild.model import controllers
from hild.model.gains import load_gains
from hild.model.ops import ARRAY
from hild.model.scenario import Scenario, load_scenario
from hild.model.simulate import Group, force_batch_groups
from tests.ident_support import SPECIMEN_AMPLITUDE, record_specimen

SEEDS = (1, 2, 3)
#: The stiffness's tolerance on one 20 s run (the worst of the three seeds is -0.48%).
K_TOL = 0.02


@pytest.fixture(scope="module")
def recordings() -> dict[int, tuple[Scenario, Recording]]:
    return {s: record_specimen(s) for s in SEEDS}


@pytest.fixture(scope="module")
def identified(recordings: dict[int, tuple[Scenario, Recording]]) -> Identification:
    sc, rec = recordings[1]
    return identify(rec, sc.nominal)


@pytest.fixture(scope="module")
def model_file(identified: Identification, tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("specimen") / "model.toml"
    path.write_text(model_toml(identified, "test"))
    return path


@pytest.mark.parametrize("seed", SEEDS)
def test_stiffness_within_tolerance_and_its_interval_holds_the_truth(
    recordings: dict[int, tuple[Scenario, Recording]], seed: int
) -> None:
    sc, rec = recordings[seed]
    assert sc.specimen is not None and rec.f is not None
    fit = fit_specimen(rec)
    k = fit.estimates["specimen_k"]
    assert k.value == pytest.approx(sc.specimen.k, rel=K_TOL)
    assert k.contains(sc.specimen.k), k
    assert 0.0 < k.rel_halfwidth < K_TOL
    # the damping and the softening: intervals that hold the truth (the damping's holds 0 too: not resolved)
    assert fit.estimates["specimen_c"].contains(sc.specimen.c)
    assert fit.estimates["specimen_softening"].contains(sc.specimen.a)
    assert fit.nrmse_force < 0.05


def test_identify_carries_the_specimen_into_the_model_file(identified: Identification, model_file: Path) -> None:
    sc = load_scenario("specimen")
    assert sc.specimen is not None and identified.specimen is not None
    model = load_model(model_file)
    assert model.specimen is not None
    assert model.specimen.k == pytest.approx(identified.specimen.k, rel=1e-12)
    assert model.specimen.k == pytest.approx(sc.specimen.k, rel=K_TOL)
    assert model.specimen.c == 0.0  # not resolved: left out, not a guess
    assert model.specimen.damage == 0.0 and math.isinf(model.specimen.failure_force)
    assert 0.0 < model.uncertainty["specimen_k"] < K_TOL
    assert model.estimates["specimen_k"].contains(sc.specimen.k)
    # the hydraulics still fit with the specimen in the simulated response
    assert identified.fit["combined"]["nrmse_y"] < 0.1
    # and the force laws are tuned on it: the tuning scenario's specimen is the model's
    tsc = tuning_scenario(sc, model)
    assert tsc.specimen == model.specimen


def test_csv_round_trip_keeps_the_force_in_any_unit(
    recordings: dict[int, tuple[Scenario, Recording]], tmp_path: Path
) -> None:
    _, rec = recordings[1]
    path = tmp_path / "rec.csv"
    rec.write_csv(path)
    back = read_recording(path)
    assert back.f is not None and np.allclose(back.f, rec.f)
    text = path.read_text().replace(",f_N", ",f_kN")
    lines = text.splitlines()
    head = next(i for i, ln in enumerate(lines) if ln.startswith("t_s"))
    rows = [",".join([*ln.split(",")[:-1], repr(float(ln.split(",")[-1]) / 1e3)]) for ln in lines[head + 1 :]]
    kn = tmp_path / "kn.csv"
    kn.write_text("\n".join([*lines[: head + 1], *rows]) + "\n")
    assert np.allclose(read_recording(kn).f, rec.f)  # type: ignore[arg-type]


def _with_force(rec: Recording, f: Any) -> Recording:
    return dataclasses.replace(rec, f=np.asarray(f, dtype=float))


def test_a_force_that_does_not_follow_the_position_is_refused(
    recordings: dict[int, tuple[Scenario, Recording]],
) -> None:
    _, rec = recordings[1]
    assert rec.f is not None
    rng = np.random.default_rng(0)
    with pytest.raises(RecordingError, match="no specimen to identify"):
        fit_specimen(_with_force(rec, 5.0 * rng.standard_normal(rec.n)))  # a load cell with nothing on it
    with pytest.raises(RecordingError, match=r"specimen stiffness of -.* expected 0 < k"):
        fit_specimen(_with_force(rec, -rec.f))  # the sign wrong
    with pytest.raises(RecordingError, match=r"expected 0 < k <= 1e\+10"):
        fit_specimen(_with_force(rec, rec.f * 1e6))  # MN read as N
    with pytest.raises(RecordingError, match="no force column"):
        fit_specimen(dataclasses.replace(rec, f=None))
    bad = rec.f.copy()
    bad[100] = math.nan
    bad[200] = math.inf
    problems = basic_problems(_with_force(rec, bad), 10.0)
    assert problems == ["f: 2 NaN or infinite sample(s), first at sample 100 (t = 0.1 s)"]
    assert "different lengths" in basic_problems(_with_force(rec, rec.f[:-5]), 10.0)[0]


def _model_doc(model_file: Path) -> dict[str, Any]:
    return tomllib.loads(model_file.read_text())


@pytest.mark.parametrize(
    ("table", "key", "value", "match"),
    [
        ("specimen", "k", math.nan, "specimen.k"),
        ("specimen", "k", math.inf, "specimen.k"),
        ("specimen", "k", -1.0e6, "specimen.k"),
        ("specimen", "k", 0.0, "specimen.k"),
        ("specimen", "k", 1e300, "specimen.k"),
        ("specimen", "k", "stiff", "specimen.k"),
        ("specimen", "k", [1.0e6], "specimen.k"),
        ("specimen", "k", {"value": 1.0e6}, "specimen.k"),
        ("specimen", "k", True, "specimen.k"),
        ("specimen", "c", -200.0, "specimen.c"),
        ("specimen", "c", math.nan, "specimen.c"),
        ("specimen", "softening", 2.0, "specimen.softening"),
        ("specimen", "x_ref", 0.0, "specimen.x_ref"),
        ("specimen", "stiffness", 1.0e6, "stiffness"),
        ("uncertainty", "specimen_k", -0.1, "uncertainty.specimen_k"),
        ("uncertainty", "specimen_k", math.nan, "uncertainty.specimen_k"),
        ("uncertainty", "specimen_k", 1e9, "uncertainty.specimen_k"),
        ("uncertainty", "specimen_k", "small", "uncertainty.specimen_k"),
    ],
)
def test_hostile_specimen_keys_of_a_model_file_are_refused(
    model_file: Path, table: str, key: str, value: Any, match: str
) -> None:
    doc = _model_doc(model_file)
    doc[table][key] = value
    with pytest.raises(ConfigError, match=match):
        model_from_dict(doc, "model.toml")


def test_hostile_specimen_tables_are_refused(model_file: Path) -> None:
    for bad in ("a string", 3.0, [1.0, 2.0], {"k": {"k": {"k": 1.0}}}):
        doc = _model_doc(model_file)
        doc["specimen"] = bad
        with pytest.raises(ConfigError, match="specimen"):
            model_from_dict(doc, "model.toml")
    doc = _model_doc(model_file)
    doc["estimates"]["specimen_k"]["value"] = math.inf
    with pytest.raises(ConfigError, match="specimen_k"):
        model_from_dict(doc, "model.toml")


def test_a_model_without_a_specimen_refuses_force_tuning(
    model_file: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    doc = _model_doc(model_file)
    del doc["specimen"]
    path = tmp_path / "hydraulics.toml"
    path.write_text(tomli_w.dumps(doc))
    assert load_model(path).specimen is None
    for law in ("eso-force", "pid-force"):
        assert main(["tune", "--controller", law, "--model", str(path), "--no-check", "--quiet"]) == 2
        err = capsys.readouterr().err
        assert "no [specimen]" in err and "force law" in err and "f_N" in err
    assert main(["tune", "--controller", "eso-force", "--scenario", "realistic", "--no-check", "--quiet"]) == 2
    assert "no [specimen] and no --model with one" in capsys.readouterr().err
    assert main(["tune", "--controller", "pid-force", "--trajectory", "sine", "--no-check", "--quiet"]) == 2
    assert "no force trajectory 'sine'; it has sine1hz, sine10hz" in capsys.readouterr().err
    sc = load_scenario("realistic")  # no specimen either
    spec = TuneSpec("pid-force", ("sine1hz",), 2, 1.0, 2, 1, weights=FORCE_WEIGHTS)
    with pytest.raises(ConfigError, match=r"'pid-force' is a force law: .*needs a \[specimen\]"):
        Tuner(sc, load_gains("tuned").for_controller("pid-force"), spec, monte_carlo_plants(sc, None, 2, 0.3, 1))


@pytest.mark.parametrize("law", ["eso-force", "pid-force"])
def test_force_candidates_side_by_side_are_each_run_alone(law: str) -> None:
    """The tuner runs a force law's gain vectors in one vectorised simulation too (stacked controllers, grouped
    force references, one specimen stiffness per plant): every candidate's every run is bit for bit what a batch
    of its own gives."""
    sc = load_scenario("specimen")
    g0 = load_gains("tuned").for_controller(law)
    space = controllers.REGISTRY[law].search
    g1 = set_gains(g0, space, {p.name: get_gain(g0, p) * 1.3 for p in space})
    plants = monte_carlo_plants(sc, None, 4, 0.3, 3)
    ssc = spread_specimen(sc, 0.3, 4, 3)
    groups = [Group("sine1hz", 0), Group("sine10hz", 2)]
    ctrl = stack([controllers.make(law, g, sc.nominal, 1e-3, ARRAY) for g in (g0, g1)], 8)
    side = force_batch_groups(ssc, groups * 2, ctrl, plants, seed=4, duration=0.6)  # type: ignore[arg-type]
    for res, (g, grp) in zip(side, [(g, grp) for g in (g0, g1) for grp in groups], strict=True):
        c = controllers.make(law, g, sc.nominal, 1e-3, ARRAY)
        alone = force_batch_groups(ssc, [grp], c, plants, seed=4, duration=0.6)[0]  # type: ignore[arg-type]
        for key, v in alone.metrics.items():
            np.testing.assert_array_equal(res.metrics[key], v, err_msg=f"{law} {grp} {key}")
        assert np.all(np.isfinite(res.metrics["mu_N"]))


def test_force_tuning_cost_is_in_newtons_on_the_force_references() -> None:
    sc = spread_specimen(load_scenario("specimen"), 0.3, 3, 1)
    assert force_trajectories(sc) == ("sine1hz", "sine10hz", "band-mid")  # 1 and 10 Hz: a decade, the mid added
    assert band_mid(sc).frequency == pytest.approx(math.sqrt(10.0), abs=1e-3)
    spec = TuneSpec("eso-force", force_trajectories(sc), 3, 1.0, 2, 1, weights=FORCE_WEIGHTS)
    tuner = Tuner(sc, load_gains("tuned").for_controller("eso-force"), spec, monte_carlo_plants(sc, None, 3, 0.3, 1))
    per = tuner.start_eval.per_trajectory
    assert set(per) == {"sine1hz", "sine10hz", "band-mid"}
    assert all(0.5 < per[t]["mu_p50"] < 500.0 and per[t]["unstable"] == 0 for t in per)  # N, not mm
    with pytest.raises(ConfigError, match="no \\[force_trajectories\\]"):
        force_trajectories(load_scenario("realistic"))


@pytest.mark.parametrize("law", ["eso-force", "pid-force"])
def test_cli_tunes_a_force_law_on_the_identified_specimen(
    model_file: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], law: str
) -> None:
    out, js = tmp_path / "g.toml", tmp_path / "g.json"
    args = ["tune", "--controller", law, "--model", str(model_file), "--evaluations", "3", "--plants", "4"]
    args += ["--duration", "1.5", "--check-plants", "4", "--check-duration", "1.5", "--check-trajectories"]
    args += ["sine1hz", "--out", str(out), "--json", str(js), "--quiet"]
    assert main(args) == 0
    text = capsys.readouterr().out
    model = load_model(model_file)
    assert model.specimen is not None
    assert f"{law}: cost" in text and f"{model.specimen.k:.6g} N/m" in text and "mu N" in text
    assert f"{law} tuned / identified" in text
    tuned, shipped = load_gains(str(out)), load_gains("tuned")
    g = tuned.for_controller(law)
    assert tuned.for_controller("eso-bsmc") == shipped.for_controller("eso-bsmc")  # other laws untouched
    if law == "eso-force":
        assert g.specimen_stiffness == pytest.approx(model.specimen.k)  # the law's model is the identified one
    result = json.loads(js.read_text())
    assert result["tuning"][law]["cost"] <= result["tuning"][law]["start_cost"]
    assert all(math.isfinite(r["mu_N"]) for r in result["check"])


def test_the_excitation_check_pushes_the_specimen() -> None:
    """The default 5 mm excitation is 5 kN on the specimen, more than the supply pushes: the check, which
    predicts on the nominal model and the specimen, refuses it; at 1 mm it passes, its pressure carrying the
    specimen's force."""
    sc = load_scenario("specimen")
    assert sc.specimen is not None
    with pytest.raises(ExcitationError, match=r"load pressure .* exceeds .*limits.pressure_max"):
        plan_excitation(config_from_dict({}), sc.nominal, sc.rate, specimen=sc.specimen)
    plain = plan_excitation(config_from_dict({}), sc.nominal, sc.rate)  # the hydraulics alone: it would pass
    assert plain.prediction.pressure < 3e6
    cfg = config_from_dict({"excite": {"amplitude": SPECIMEN_AMPLITUDE}})
    plan = plan_excitation(cfg, sc.nominal, sc.rate, specimen=sc.specimen)
    free = plan_excitation(cfg, sc.nominal, sc.rate)
    assert plan.prediction.pressure > free.prediction.pressure + 0.8 * sc.specimen.k * SPECIMEN_AMPLITUDE / sc.nominal.A
    opened = plan_excitation(cfg, sc.nominal, sc.rate, open_loop=True, specimen=sc.specimen)
    assert math.isfinite(opened.prediction.pressure)


def test_through_the_daemon_the_recording_has_the_load_cell_and_gives_the_stiffness() -> None:
    """`hild excite --sim` on the specimen scenario: the daemon's rows carry the load cell's force, the recording
    its f column, and the stiffness comes out as offline; the plan (checked with the model's specimen) refuses
    the default 5 mm there."""
    from tests.excite_support import daemon_config, excite, plan

    cfg = daemon_config(control={"model": "specimen"}, sim={"scenario": "specimen"})
    assert cfg.model.specimen is not None
    with pytest.raises(ExcitationError, match="load pressure"):
        plan(None, cfg)
    sc = load_scenario("specimen")
    assert sc.specimen is not None
    result = excite(plan({"amplitude": SPECIMEN_AMPLITUDE}, cfg), sc)
    rec = result.recording()
    assert rec.f is not None and np.all(np.isfinite(rec.f)) and rec.f.shape == rec.y.shape
    k = fit_specimen(rec).estimates["specimen_k"]
    assert k.value == pytest.approx(sc.specimen.k, rel=K_TOL) and k.contains(sc.specimen.k)


@pytest.mark.parametrize(
    ("header", "value", "match"),
    [
        ("f_lbf", "1.0", "unit 'lbf' is not a unit of f"),
        ("f_N", "abc", r"line 2: f_N \(field 6\) is not a number"),
        ("f_N", "[1.0]", r"line 2: f_N \(field 6\) is not a number"),
        ("f_N,f_kN", "1.0,1.0", "signal 'f' appears twice"),
    ],
)
def test_hostile_force_columns_are_refused(tmp_path: Path, header: str, value: str, match: str) -> None:
    rows = [f"{k * 1e-3},0.0,0.0,5e6,5e6,{value}" for k in range(10)]
    path = tmp_path / "rec.csv"
    path.write_text("\n".join([f"t_s,u_V,y_m,p1_Pa,p2_Pa,{header}", *rows]) + "\n")
    with pytest.raises(RecordingError, match=match):
        read_recording(path)
