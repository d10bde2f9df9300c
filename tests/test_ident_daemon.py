"""Identification runs through the daemon: excitation against the emulator on the virtual bus -> the daemon's
rows -> recording -> identification, closed and open loop; the plan checked against the daemon's limits
before any bus is touched.

Tolerances are those of tests/test_ident_identify.py: through the daemon (sensor frames quantised by the DBC,
1 mV command steps, the command held by the emulated amplifier) the worst error over seeds 1-6 was m 0.25%,
B 0.19%, K 0.65%, flow gain 0.90%, beta_e/V_t 5.7%, C_t 1.8%, valve lag 17.1% (offline: 0.22, 0.25, 0.67,
0.54, 4.3, 1.9, 15.4%): no tolerance needs widening. The input noise is the scenario's 0.1 V per 1 ms control
period, drawn by the emulator as by the offline simulation.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import can
import numpy as np
import pytest

from hild.app.excite import DaemonExcitation, ExciteResult
from hild.cli import main
from hild.commission.estimate import lumped_of
from hild.commission.identify import Identification, IdentifyOptions, identify
from hild.commission.openloop import OpenLoopController
from hild.commission.recording import read_recording
from hild.daemon.supervisor import Fault
from hild.errors import ExcitationError, RecordingError
from hild.model.scenario import load_scenario
from tests.excite_support import daemon_config, excite, plan
from tests.test_ident_identify import BIAS, TOLERANCE


@pytest.fixture(scope="module")
def closed(tmp_path_factory: pytest.TempPathFactory) -> tuple[ExciteResult, Path]:
    log = tmp_path_factory.mktemp("excite") / "run.log"
    return excite(plan(), can_log=log), log


@pytest.fixture(scope="module")
def closed_identified(closed: tuple[ExciteResult, Path]) -> Identification:
    return identify(closed[0].recording(), load_scenario("realistic").nominal)


def test_identification_through_the_daemon_recovers_the_realistic_plant(closed_identified: Identification) -> None:
    sc = load_scenario("realistic")
    truth = lumped_of(sc.truth)
    for name, tol in TOLERANCE.items():
        est = closed_identified.estimates[name]
        assert est.value == pytest.approx(truth[name], rel=tol), name
        if name != "P_s":
            assert est.low * (1 - BIAS) <= truth[name] <= est.high * (1 + BIAS), f"{name}: {truth[name]} vs {est}"
            assert 0.0 < est.rel_halfwidth < 3 * tol, name
    noise = closed_identified.noise
    assert noise["position"].value == pytest.approx(sc.noise.position, rel=0.05)
    assert noise["input"].value == pytest.approx(sc.noise.input, rel=0.15)


def test_the_recording_is_what_the_daemon_sent_and_measured(closed: tuple[ExciteResult, Path]) -> None:
    result, _ = closed
    rec = result.recording()
    rows = result.rows[result.rows["cycle"] >= result.report.active_from_cycle][: rec.n]
    assert rec.n == 20000 and rec.rate == pytest.approx(1000.0) and rec.t[0] == 0.0
    np.testing.assert_array_equal(rec.u, rows["u"].astype(float))
    np.testing.assert_array_equal(rec.y, rows["y"].astype(float))
    np.testing.assert_array_equal(rec.yd, rows["yd"].astype(float))
    # Measured, not the emulator's truth: the difference is the sensor noise.
    assert np.std(rec.y - rows["truth_y"]) == pytest.approx(4e-5, rel=0.05)
    assert rec.meta["mode"] == "closed-loop" and rec.meta["controller"] == "pid" and rec.meta["load"] == "none"
    # The reference is the planned profile, from the first controlled cycle on (the sim config has no soft start).
    _, ref = result.run.plan.excitation.sample(1000.0)
    np.testing.assert_allclose(rec.yd, ref[: rec.n, 0], atol=1e-9)
    assert np.max(np.abs(rec.y - rec.yd)) < result.run.following_error * result.run.plan.limits.margin


@pytest.mark.parametrize("suffix", [".csv", ".parquet"])
def test_candump_log_of_the_run_gives_the_same_samples(
    closed: tuple[ExciteResult, Path], tmp_path: Path, suffix: str
) -> None:
    """The candump log written by the loop's frame tap, read through the codec with its E2E checks, against
    the daemon's own rows written to a file: the same samples within the DBC's quantisation."""
    result, log = closed
    path = tmp_path / f"rec{suffix}"
    result.recording().write(path)
    rows, bus = read_recording(path), read_recording(log)
    assert bus.n == rows.n and "bad_crc 0" in bus.meta["candump_dropped"]
    assert bus.rate == pytest.approx(1000.0, rel=1e-6)
    np.testing.assert_allclose(bus.t, rows.t, atol=1e-9)
    assert np.max(np.abs(bus.u - rows.u)) <= 0.5e-3 + 1e-9  # the command frame's 1 mV steps
    assert np.max(np.abs(bus.y - rows.y)) <= 1e-9  # the same decoded frames (rows keep float32: 0.5 nm)
    assert np.max(np.abs(bus.p1 - rows.p1)) <= 1.0 and np.max(np.abs(bus.p2 - rows.p2)) <= 1.0


@pytest.fixture(scope="module")
def open_loop() -> tuple[DaemonExcitation, ExciteResult]:
    """The open-loop excitation (0.1 V) through the daemon, run once for the tests that assert on it."""
    run = plan(open_loop=True, amplitude_v=0.1)
    return run, excite(run)


def test_open_loop_plays_the_planned_command_with_the_limits_armed(
    open_loop: tuple[DaemonExcitation, ExciteResult],
) -> None:
    run, result = open_loop
    assert isinstance(run.controller(), OpenLoopController)
    assert result.report.fault == "NONE", result.report.reason
    rec = result.recording()
    _, u = run.plan.excitation.sample(1000.0)
    np.testing.assert_allclose(rec.u, u[: rec.n], atol=1e-6)  # float32 rows
    # The reference is a hold at the measured start: the supervisor's following error is the excursion.
    assert np.all(rec.yd == rec.yd[0]) and rec.yd[0] == pytest.approx(rec.y[0], abs=1e-9)
    excursion = np.max(np.abs(rec.y - rec.yd))
    assert 0.5e-3 < excursion < run.cfg.safety.following_error
    assert excursion == pytest.approx(run.following_error, rel=0.3)  # the nominal model's prediction


#: Open loop on the realistic plant: relative tolerance of a first model. The command the following-error
#: bound allows (0.1 V) is as large as the input noise (0.1 V rms), which the open loop integrates into the
#: position: over seeds 1-6 the worst errors were m 1.6%, B 4.1%, K 3.9%, flow gain 10.2%, C_t 13.9%,
#: beta_e/V_t 24%, valve lag 85% (not identified).
OPEN_LOOP_TOLERANCE = {"m": 0.03, "B": 0.06, "K": 0.06, "flow_gain": 0.15, "C_t": 0.20, "beta_over_vt": 0.35}


def test_open_loop_gives_a_first_model_that_the_fit_check_flags(
    open_loop: tuple[DaemonExcitation, ExciteResult],
) -> None:
    """Open loop is for a first model: the motion parameters within a few %, the flow gain and leakage within
    15-20%; the simulated response misses the position by more than the 20% gate, so the default refuses it
    and ``max_nrmse_y=None`` (``--accept-poor-fit``) keeps it."""
    sc = load_scenario("realistic")
    rec = open_loop[1].recording()
    # One identification (the costly part of this test): the default's gate is the same fit compared with
    # max_nrmse_y, and the refusal it raises is asserted in test_ident_identify.
    ident = identify(rec, sc.nominal, IdentifyOptions(max_nrmse_y=None))
    default_gate = IdentifyOptions().max_nrmse_y
    assert default_gate is not None and not ident.fit[ident.method]["nrmse_y"] <= default_gate  # default refuses
    truth = lumped_of(sc.truth)
    for name, tol in OPEN_LOOP_TOLERANCE.items():
        assert ident.estimates[name].value == pytest.approx(truth[name], rel=tol), name
    assert 0.2 < ident.fit[ident.method]["nrmse_y"] < 0.4
    assert ident.noise["input"].value == pytest.approx(sc.noise.input, rel=0.15)


@pytest.mark.parametrize(
    ("safety", "fault"),
    [
        ({}, Fault.FOLLOWING_ERROR),
        ({"following_error": 0.4, "position_min": -0.01}, Fault.POSITION_LIMIT),
    ],
    ids=["following-error", "position-limit"],
)
def test_an_open_loop_axis_that_wanders_off_is_stopped(safety: dict[str, Any], fault: Fault) -> None:
    """The scenario's load (a 200 N step at 4 s) acting on an axis nobody holds: the leakage flow under load
    drives it away at ~8 mm/s; the supervisor stops it and nothing is recorded. The excitation is one period
    (10 s) of the shipped 20 s: the same command up to the stop ramp at 9 s, after the trip."""
    run = plan({"duration": 10.0}, cfg=daemon_config(safety=safety), open_loop=True, amplitude_v=0.1)
    result = excite(run, with_load=True)
    assert result.report.fault == fault.name, result.report.reason
    rows = result.rows
    tripped = rows[rows["fault"] != 0]
    assert tripped.size and np.all(tripped["u"] == 0.0) and np.all(tripped["enable"] == 0)
    assert 4.0 < tripped["t"][0] < 7.0
    with pytest.raises(RecordingError, match=f"tripped the supervisor: {fault.name}"):
        result.recording()


def test_a_plan_outside_the_daemon_limits_is_refused_before_the_bus_is_touched(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    channel = "test-excite-refused"
    cfg = tmp_path / "rig.toml"
    cfg.write_text(
        (Path(__file__).resolve().parents[1] / "configs" / "vcan.toml")
        .read_text()
        .replace('interface = "socketcan"', 'interface = "virtual"')
        .replace('channel = "vcan0"', f'channel = "{channel}"')
        .replace("position_max = 0.05", "position_max = 0.012")
    )
    listener = can.Bus(interface="virtual", channel=channel, ignore_config=True, receive_own_messages=True)
    try:
        out = tmp_path / "rec.parquet"
        args = ["excite", "--run", "--config", str(cfg), "--amplitude", "0.011", "--out", str(out)]
        assert main(args) == 1
        err = capsys.readouterr().err
        assert f"position +11.00 mm + allowance 2.0 mm is above safety.position_max of {cfg} = +12.00 mm" in err
        assert listener.recv(timeout=0.2) is None  # not one frame: no driver was opened
        assert not out.exists()
    finally:
        listener.shutdown()


def test_the_daemon_limits_name_their_keys() -> None:
    chamber = r"load pressure .* exceeds 4.000 MPa \(safety.pressure_max .*per chamber"
    with pytest.raises(ExcitationError, match=chamber):
        plan({"amplitude": 0.02, "f_hi": 25.0}, cfg=daemon_config(safety={"pressure_max": 7e6}))
    tracking = r"tracking error of the safe controller 1.6\d\d mm .*safety.following_error"
    with pytest.raises(ExcitationError, match=tracking):
        plan(cfg=daemon_config(safety={"following_error": 0.002}))
    with pytest.raises(ExcitationError, match=r"command slew .* exceeds safety.command_rate_limit"):
        plan(cfg=daemon_config(safety={"command_rate_limit": 50.0}))
    with pytest.raises(ExcitationError, match=r"excursion from the start position .* x margin 1.5 reaches"):
        plan(open_loop=True, amplitude_v=0.2)


def test_candump_log_of_hild_sim_gives_its_recording(tmp_path: Path) -> None:
    """A plain `hild sim` run (ESO-BSMC on the sine, the scenario's load acting) with --can-log and
    --recording: the log read through the codec gives the samples of the recording."""
    from hild.app.embedded import simulate_in_loop
    from hild.commission.recording import Recording
    from hild.daemon.runmetrics import control_window
    from tests.fakeclock import FakeClock

    cfg = daemon_config(loop={"duration": 2.0})
    clock = FakeClock(read_cost_ns=2_000, keep_sleeps=False)
    log = tmp_path / "sim.log"
    sim = simulate_in_loop(cfg, load_scenario("realistic"), seed=2, can_log=log, clock=clock, sleep=clock.sleep)
    assert sim.summary["bus"]["frames_logged"] == sim.frames_logged > 3 * 2000  # position, pressure, command...
    report = sim.report
    rec = Recording.from_rows(control_window(sim.rows, report, 1000.0, 2.0))
    bus = read_recording(log)
    assert bus.n == rec.n == 2000
    assert np.max(np.abs(bus.u - rec.u)) <= 0.5e-3 + 1e-9
    assert np.max(np.abs(bus.y - rec.y)) <= 1e-9 and np.max(np.abs(bus.p1 - rec.p1)) <= 1.0
