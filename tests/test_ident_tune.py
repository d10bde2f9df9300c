"""The tuner: its plants, its cost, one small but real optimisation, the check and the CLI.

The real optimisation here is small (8 plants x 2 s, one trajectory, 16 evaluations, ~10 s) and starts from
gains 4x too low on a plant the hand-tuned gains were not made for (flow gain x2), identified from a
recording. It must reach a mean error within 1.5x of what the hand-tuned gains reach on the realistic
scenario, and stay stable in a Monte Carlo with and without 2 samples of extra delay. The full-size check (48
plants x 5 s inside the optimiser, 128 plants x 10 s after, three trajectories) runs in
benchmarks/bench_commissioning.py.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from hild.cli import main
from hild.commission.identify import Identification
from hild.commission.model import load_model, model_toml
from hild.commission.stack import stack
from hild.commission.tune import Tuner, TuneSpec, get_gain, set_gains, tuning_plants
from hild.commission.tune_check import Variant, check, monte_carlo_plants, tuning_scenario
from hild.model import controllers
from hild.model.gains import load_gains
from hild.model.ops import ARRAY
from hild.model.params import PlantParams
from hild.model.scenario import Scenario, load_scenario
from hild.model.simulate import Group, batch, batch_groups, closed_loop


def test_plants_spread_within_the_wider_of_spread_and_interval() -> None:
    p = PlantParams(valve_tau=0.002)
    plants = tuning_plants(p, {"beta_e": 0.5, "B": 0.01}, 0.1, ("B", "beta_e", "valve_tau"), 400, 3)
    for name, rel in (("B", 0.1), ("beta_e", 0.5), ("valve_tau", 0.1)):
        x = np.asarray(getattr(plants, name)) / getattr(p, name)
        assert x.min() >= 1 - rel and x.max() <= 1 + rel and np.ptp(x) > 1.8 * rel, name
    assert np.all(np.asarray(plants.m) == p.m)  # not spread: every plant has the nominal value


def test_k_sets_all_three_backstepping_gains() -> None:
    space = controllers.REGISTRY["eso-bsmc"].search
    g = set_gains(load_gains("tuned").for_controller("eso-bsmc"), space, {"k": 55.0, "omega_o1": 90.0})
    assert (g.k1, g.k2, g.k3, g.omega_o1) == (55.0, 55.0, 55.0, 90.0)
    assert get_gain(g, space[0]) == 55.0


@pytest.fixture(scope="module")
def small_tuner(realistic: Scenario) -> Tuner:
    g0 = load_gains("tuned").for_controller("eso-bsmc")
    spec = TuneSpec("eso-bsmc", ("sine",), plants=8, duration=2.0, delay=2, evaluations=4)
    return Tuner(realistic, g0, spec, monte_carlo_plants(realistic, None, 8, 0.3, 1))


def test_cost_is_deterministic_and_penalises_instability(small_tuner: Tuner) -> None:
    g0 = small_tuner.start
    again = small_tuner.evaluate(g0)
    assert small_tuner._cost(again) == pytest.approx(small_tuner.start_eval.cost, rel=1e-12)
    assert small_tuner.start_eval.unstable == 0 and small_tuner.start_eval.unstable_delayed == 0
    # The position ESO on 0.04 mm noise:
    wild = small_tuner.evaluate(set_gains(g0, small_tuner.space, {"omega_o1": 800.0}))
    assert wild.unstable + wild.unstable_delayed > 0
    assert small_tuner._cost(wild) > small_tuner.start_eval.cost + 5.0


def test_tuning_from_poor_gains_on_an_identified_plant(
    flow2_identified: tuple[Scenario, Identification], tmp_path: Path
) -> None:
    sc, ident = flow2_identified
    path = tmp_path / "model.toml"
    path.write_text(model_toml(ident))
    model = load_model(path)
    tsc = tuning_scenario(sc, model)
    hand = load_gains("tuned").for_controller("eso-bsmc")
    poor = hand.replace(k1=20.0, k2=20.0, k3=20.0, omega_o1=25.0, omega_o2=150.0)
    spec = TuneSpec("eso-bsmc", ("sine",), plants=8, duration=2.0, delay=2, evaluations=16)
    tuner = Tuner(tsc, poor, spec, monte_carlo_plants(sc, model, 8, 0.3, spec.seed))
    best = tuner.run()
    assert best.cost < 0.5 * tuner.start_eval.cost
    # On the true plant (not the model), against the hand-tuned gains on the scenario they were tuned for.
    c = controllers.make("eso-bsmc", best.gains, model.nominal, 1e-3)
    mu_tuned = closed_loop(sc, "sine", c, seed=1, duration=5.0).metrics.mu_mm
    realistic = load_scenario("realistic")
    c = controllers.make("eso-bsmc", hand, realistic.nominal, 1e-3)
    mu_hand = closed_loop(realistic, "sine", c, seed=1, duration=5.0).metrics.mu_mm
    assert mu_tuned <= 1.5 * mu_hand, (mu_tuned, mu_hand)
    plants = monte_carlo_plants(sc, model, 16, 0.3, seed=99)
    for delay in (0, 2):
        c = controllers.make("eso-bsmc", best.gains, model.nominal, 1e-3, ARRAY)
        res = batch(tsc, "sine", c, plants, seed=3, duration=3.0, delay=delay)
        assert not res.unstable.any(), f"delay {delay}: {int(res.unstable.sum())} unstable"


def test_check_rows_compare_variants(realistic: Scenario) -> None:
    sc = realistic.with_overrides(duration=2.0)
    gains = load_gains("tuned")
    variants = [
        Variant("a", "pid", gains.for_controller("pid"), sc.nominal),
        Variant("b", "eso-bsmc", gains.for_controller("eso-bsmc"), sc.nominal),
    ]
    rows = check(variants, sc, sc, monte_carlo_plants(sc, None, 4, 0.3, 1), ("sine",), seeds=(1,))
    assert [r["variant"] for r in rows] == ["a", "b"]
    assert rows[1]["mu_mm"] < rows[0]["mu_mm"]  # ESO-BSMC beats PID, as everywhere
    assert rows[0]["mc_n"] == 4 and rows[1]["mc_unstable_delayed"] == 0


def test_cli_tune_writes_a_gain_set_that_loads(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out, report, js = tmp_path / "g.toml", tmp_path / "r.txt", tmp_path / "r.json"
    code = main(
        [
            "tune",
            "--controller",
            "pid",
            "--evaluations",
            "3",
            "--plants",
            "4",
            "--duration",
            "2",
            "--trajectory",
            "sine",
            "--check-plants",
            "4",
            "--check-duration",
            "2",
            "--check-trajectories",
            "sine",
            "--out",
            str(out),
            "--report",
            str(report),
            "--json",
            str(js),
            "--quiet",
        ]
    )
    assert code == 0
    g = load_gains(str(out))
    assert g.for_controller("eso-bsmc") == load_gains("tuned").for_controller("eso-bsmc")  # untouched sections
    text = report.read_text()
    assert "pid: cost" in text and "pid tuned / nominal" in text and "MC p95 mu" in text
    assert capsys.readouterr().out.strip().startswith("pid: cost")


def test_cli_tune_names_bad_arguments(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["tune", "--trajectory", "zigzag", "--no-check"]) == 2
    assert "no trajectory 'zigzag'" in capsys.readouterr().err
    assert main(["tune", "--out", "g.json", "--no-check"]) == 2


@pytest.mark.parametrize(
    "name", [n for n, e in controllers.REGISTRY.items() if e.search and controllers.REGISTRY.mode_of(n) == "position"]
)
def test_candidates_side_by_side_are_each_run_alone(realistic: Scenario, name: str) -> None:
    """The tuner evaluates gain vectors in one vectorised simulation (stacked controllers, grouped runs): every
    candidate's every run is bit for bit what a batch of its own gives (a law keeping a per-gain number where
    the stacking does not see it fails here)."""
    g0 = load_gains("tuned").for_controller(name)
    space = controllers.REGISTRY[name].search
    g1 = set_gains(g0, space, {p.name: get_gain(g0, p) * 1.3 for p in space})
    plants = monte_carlo_plants(realistic, None, 5, 0.3, 3)
    groups = [Group("sine", 0), Group("square", 2)]
    ctrl = stack([controllers.make(name, g, realistic.nominal, 1e-3, ARRAY) for g in (g0, g1)], 10)
    side = batch_groups(realistic, groups * 2, ctrl, plants, seed=4, duration=0.6)
    for res, (g, grp) in zip(side, [(g, grp) for g in (g0, g1) for grp in groups], strict=True):
        c = controllers.make(name, g, realistic.nominal, 1e-3, ARRAY)
        alone = batch(realistic, str(grp.trajectory), c, plants, seed=4, duration=0.6, delay=grp.delay)
        for key, v in alone.metrics.items():
            np.testing.assert_array_equal(res.metrics[key], v, err_msg=f"{name} {grp} {key}")


def test_the_cost_covers_the_band_with_a_chirp(realistic: Scenario) -> None:
    """The default cost has a chirp beside the sine and the square, its sweep fitted into the tuning runs: the
    whole 0.1-5 Hz band is in the cost however short they are."""
    spec = TuneSpec("pid", plants=2, duration=2.0, delay=0, evaluations=1)
    assert "chirp" in spec.trajectories
    plants = monte_carlo_plants(realistic, None, 2, 0.3, 1)
    tuner = Tuner(realistic, load_gains("tuned").for_controller("pid"), spec, plants)
    chirp = tuner.trajectory("chirp")
    assert (chirp.f0, chirp.f1, chirp.sweep) == (0.1, 5.0, 2.0)
    assert set(tuner.start_eval.per_trajectory) == {"sine", "square", "chirp"}
    assert tuner.start_eval.per_trajectory["chirp"]["mu_p95"] > 0


def test_tracking_is_not_traded_for_chatter_or_margin(small_tuner: Tuner) -> None:
    """A pressure observer 4x slower chatters less and keeps more delay margin, and tracks worse: the cost
    charges 5 per % that its median or p95 error is above the starting gains' (keep_tracking, the default)."""
    assert small_tuner.spec.keep_tracking
    slow = small_tuner.evaluate(set_gains(small_tuner.start, small_tuner.space, {"omega_o2": 150.0}))
    ref = small_tuner.start_eval.per_trajectory["sine"]
    worse = sum(slow.per_trajectory["sine"][k] / ref[k] - 1.0 for k in ("mu_p50", "mu_p95"))
    assert worse > 0.05
    charged = small_tuner._cost(slow)
    small_tuner._reference = None
    try:
        free = small_tuner._cost(slow)
    finally:
        small_tuner._reference = small_tuner.start_eval.per_trajectory
    assert charged == pytest.approx(free + 5.0 * 100.0 * worse, rel=1e-9)
    assert charged > small_tuner.start_eval.cost
