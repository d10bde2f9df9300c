"""Closed-loop results: the headline figures of the offline comparison, and the vectorised runs."""

from __future__ import annotations

import json
import statistics
from pathlib import Path

import numpy as np
import pytest

from hild.cli import main
from hild.model.gains import GainSet
from hild.model.metrics import PAPER_TABLE1
from hild.model.scenario import Noise, Scenario
from hild.model.simulate import batch, build_controller, closed_loop, spread_plants, summarize_batch

ORDER = ("pid", "backstepping", "eso-bsmc")


def _mean_metrics(sc: Scenario, traj: str, name: str, gains: GainSet, seeds: tuple[int, ...]) -> dict[str, float]:
    runs = [closed_loop(sc, traj, build_controller(name, gains, sc, sc.rate), seed=s).metrics for s in seeds]
    return {k: statistics.fmean(getattr(m, k) for m in runs) for k in ("mu_mm", "sigma_mm", "E_mm")}


def test_realistic_sine_reaches_the_targets_and_beats_the_paper(realistic: Scenario, tuned: GainSet) -> None:
    res = {c: _mean_metrics(realistic, "sine", c, tuned, (1, 2, 3)) for c in ORDER}
    assert res["eso-bsmc"]["mu_mm"] <= 0.03
    assert res["eso-bsmc"]["E_mm"] <= 0.03
    for c in ORDER:
        assert res[c]["mu_mm"] < PAPER_TABLE1[c][0], c
    for k in ("mu_mm", "sigma_mm", "E_mm"):
        assert res["pid"][k] > res["backstepping"][k] > res["eso-bsmc"][k], k


@pytest.mark.parametrize("traj", ["square", "multisine", "chirp"])
def test_ordering_holds_on_every_trajectory(realistic: Scenario, tuned: GainSet, traj: str) -> None:
    res = {c: _mean_metrics(realistic, traj, c, tuned, (1,)) for c in ORDER}
    for k in ("mu_mm", "sigma_mm", "E_mm"):
        assert res["pid"][k] > res["backstepping"][k] > res["eso-bsmc"][k], k


def test_vectorised_batch_matches_scalar_runs(realistic: Scenario, tuned: GainSet) -> None:
    quiet = realistic.with_overrides(noise=Noise(), duration=2.0)  # noise is drawn differently in the two paths
    plants = spread_plants(quiet, 3, 0.2, seed=5)
    for name in ORDER:
        res = batch(quiet, "sine", build_controller(name, tuned, quiet, 1000.0, vector=True), plants, seed=0)
        for i in range(3):
            single = closed_loop(
                quiet, "sine", build_controller(name, tuned, quiet, 1000.0), seed=0, truth=plants.pick(i)
            )
            assert res.metrics["mu_mm"][i] == pytest.approx(single.metrics.mu_mm, rel=1e-9), name
            assert res.metrics["chatter"][i] == pytest.approx(single.metrics.chatter, rel=1e-6, abs=1e-12), name


def test_monte_carlo_flags_unstable_plants(realistic: Scenario, tuned: GainSet) -> None:
    short = realistic.with_overrides(duration=2.0)
    plants = spread_plants(short, 8, 0.3)
    ok = summarize_batch(
        batch(short, "sine", build_controller("eso-bsmc", tuned, short, 1000.0, vector=True), plants, seed=1)
    )
    assert ok["unstable"] == 0 and ok["saturated"] == 0
    assert ok["mu_p95_mm"] < 0.05
    # 20 samples of extra loop delay destabilise it: the batch must say so rather than report a mean.
    bad = batch(
        short, "sine", build_controller("eso-bsmc", tuned, short, 1000.0, vector=True), plants, seed=1, delay=20
    )
    assert bad.unstable.all()
    assert bad.saturated.all()


def test_simulate_cli_writes_json_rows_and_a_plot(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out, png = tmp_path / "rows.json", tmp_path / "fig.png"
    rc = main(
        [
            "simulate",
            "--scenario",
            "paper",
            "--trajectory",
            "all",
            "--controller",
            "eso-bsmc",
            "--seeds",
            "1",
            "--duration",
            "1.5",
            "--json",
            str(out),
            "--plot",
            str(png),
            "--quiet",
        ]
    )
    assert rc == 0
    rows = json.loads(out.read_text())
    assert {r["trajectory"] for r in rows} == {"sine", "square", "multisine", "chirp"}
    for r in rows:
        assert {
            "scenario",
            "trajectory",
            "controller",
            "gains",
            "mu_mm",
            "sigma_mm",
            "E_mm",
            "max_mm",
            "max_ss_mm",
        } <= set(r)
        assert r["scenario"] == "paper" and r["gains"] == "tuned"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    text = capsys.readouterr().out
    assert "eso-bsmc" in text and "mu mm" in text


def test_simulate_cli_monte_carlo_reports_percentiles(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "mc.json"
    assert (
        main(
            [
                "simulate",
                "--controller",
                "pid",
                "--seeds",
                "1",
                "--duration",
                "1",
                "--monte-carlo",
                "4",
                "--json",
                str(out),
                "--quiet",
            ]
        )
        == 0
    )
    mc = [r for r in json.loads(out.read_text()) if r["kind"] == "monte_carlo"]
    assert len(mc) == 1
    assert {"mu_p50_mm", "mu_p95_mm", "mu_max_mm", "unstable", "saturated"} <= set(mc[0])
    assert mc[0]["n"] == 4


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--scenario", "nope"], "no scenario named 'nope'"),
        (["--gains", "nope"], "no gain named 'nope'"),
        (["--trajectory", "zigzag"], "no trajectory 'zigzag'"),
        (["--rate", "-5"], "argument --rate: '-5' is outside [10, 100000] Hz"),
        (["--controller", "lqr"], "invalid choice"),
    ],
)
def test_bad_arguments_are_refused_by_name(
    args: list[str], message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    try:  # in this process: a second interpreter's start-up is most of what this test would cost
        code = main(["simulate", *args, "--quiet"])
    except SystemExit as exit_:  # argparse's own refusals
        code = exit_.code
    assert code == 2
    out, err = capsys.readouterr()
    assert message in err
    assert out == ""  # nothing ran


def test_delay_margin_of_the_tuned_eso_bsmc(realistic: Scenario, tuned: GainSet) -> None:
    short = realistic.with_overrides(duration=3.0)
    for delay in (0, 2):
        r = closed_loop(short, "sine", build_controller("eso-bsmc", tuned, short, 1000.0), seed=1, delay=delay)
        assert r.metrics.mu_mm < 0.05
        assert np.isfinite(r.metrics.hf_mm) and r.metrics.hf_mm < 0.05


def test_low_control_rates_keep_the_plant_integration_step_within_1_ms(realistic: Scenario, tuned: GainSet) -> None:
    """At 100 Hz one RK4 step per period (10 ms) diverged on the 2 ms valve lag: every controller gave NaN."""
    assert [realistic.substeps_at(r) for r in (2000.0, 1000.0, 300.0, 100.0)] == [1, 1, 4, 10]
    assert realistic.with_overrides(substeps=3).substeps_at(1000.0) == 3
    for name, bound_mm in (("pid", 1.0), ("backstepping", 0.5), ("eso-bsmc", 0.2)):
        m = closed_loop(realistic, "sine", build_controller(name, tuned, realistic, 100.0), seed=1, rate=100.0).metrics
        assert m.mu_mm < bound_mm, name


def test_the_vcan_runs_100_hz_pid_keeps_its_delay_margin(realistic: Scenario, tuned: GainSet) -> None:
    """The kernel-vcan test runs PID at 100 Hz in a VM where the daemon sees stale positions for 2-3 cycles at
    times: the shipped PID saturates a chamber with 2 extra samples of delay, the VM's gains hold with 6."""
    from hild.model.gains import gains_from_dict
    from tests.vcan_support import MU_BOUND_MM, VM_GAINS, tomllib

    vm = gains_from_dict(tomllib.loads(VM_GAINS), "vm", "")
    short = realistic.with_overrides(duration=5.0)

    def run(gains: GainSet, delay: int) -> tuple[float, float]:
        r = closed_loop(short, "sine", build_controller("pid", gains, short, 100.0), seed=1, rate=100.0,
                        delay=delay, record=True)  # fmt: skip
        return r.metrics.mu_mm, float(np.max(np.abs(r.traces.p_l)))

    mu, p_l = run(tuned, 2)
    assert mu > 5.0 and p_l > 9.5e6  # the shipped gains: no margin for the VM
    for delay in (0, 3, 6):
        mu, p_l = run(vm, delay)
        assert mu < MU_BOUND_MM and p_l < 3e6, (delay, mu, p_l)


def test_a_diverged_run_is_named_not_compared(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    stiff = tmp_path / "stiff.toml"
    stiff.write_text('[scenario]\nname = "stiff"\nduration = 1.0\n[truth]\nscale = {beta_e = 10000.0}\n')
    assert main(["simulate", "--scenario", str(stiff), "--controller", "pid", "--seeds", "1"]) == 0
    out = capsys.readouterr().out
    assert "diverged: stiff / sine / pid (gains tuned, 1000 Hz): the simulated state became non-finite" in out
    assert "RK4 steps of 0.5 ms" in out and "the paper's" not in out
