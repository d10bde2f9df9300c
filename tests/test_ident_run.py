"""The parts of an identification run through the daemon: the daemon's limits as an excitation's envelope,
the open-loop controller and its reference, the lead-in, the recording from the daemon's rows, the bus path
(``hild excite --run``) against the emulator in lock-step, and the CLI."""

from __future__ import annotations

import dataclasses
import math
import re
from pathlib import Path

import can
import numpy as np
import pytest

from drivers.can_driver import CanDriver
from drivers.codec import Protocol
from hild.app.excite import excite_on_bus, recording_from_rows
from hild.cli import main
from hild.commission.excitation import Multisine, OpenLoopCommand
from hild.commission.grid import MAX_FILL
from hild.commission.limits import Limits
from hild.commission.openloop import LeadIn, OpenLoopController
from hild.commission.recording import read_recording
from hild.commission.safety import daemon_limits
from hild.daemon.loop import RunReport
from hild.errors import ConfigError, RecordingError
from hild.model.params import PlantParams
from hild.model.scenario import load_scenario
from hild.model.trajectories import Sine
from hild.telemetry.schema import DTYPE
from sim_target.emulator import Emulator
from tests.excite_support import daemon_config, plan
from tests.fakeclock import FakeClock

P = PlantParams()


def test_daemon_limits_take_the_tighter_and_name_its_key() -> None:
    safety = daemon_config("rig").safety  # -40..40 mm, 9.5 MPa, 10 V, 2000 V/s
    lim = daemon_limits(safety, P, Limits(position_min=-0.03), "rig.toml")
    assert (lim.position_min, lim.label("position_min")) == (-0.03, "limits.position_min")
    assert (lim.position_max, lim.label("position_max")) == (0.04, "safety.position_max of rig.toml")
    # |P_L| is limited by the chambers: P_1 = (P_s + P_L)/2 reaches 9.5 MPa at P_L = 9 MPa; the excitation
    # config's 6 MPa is tighter still.
    assert lim.pressure_max == 6e6 and lim.label("pressure_max") == "limits.pressure_max"
    loose = daemon_limits(safety, P, Limits(pressure_max=20e6))
    assert loose.pressure_max == pytest.approx(9e6) and "per chamber" in loose.label("pressure_max")
    assert lim.command_rate_max == 2000.0 and lim.label("command_rate_max") == "safety.command_rate_limit of rig.toml"
    assert lim.velocity_max == Limits().velocity_max and lim.margin == Limits().margin
    low = safety.model_copy(update={"pressure_max": 4.9e6})
    with pytest.raises(ConfigError, match=r"safety.pressure_max = 4.9e\+06 Pa: .* no excitation fits"):
        daemon_limits(low, P, Limits())


def test_open_loop_controller_plays_its_samples_from_each_reset() -> None:
    cmd = OpenLoopCommand(Multisine(1.0, 10.0, 1.0, 10, 0.0), 0.5, 2.0, 0.2)
    ctrl = OpenLoopController(cmd, P, 1e-3, u_max=10.0)
    assert math.isnan(ctrl.reference.eval(0.0)[0])
    ctrl.reset(0.0042, 1e5)
    assert ctrl.reference.eval(7.0) == (0.0042, 0.0, 0.0, 0.0)
    got = [ctrl.step(1.0, 0.0, 0.0, 0.0, 0.0, 0.0) for _ in range(2001)]
    assert got == pytest.approx([cmd.command(k * 1e-3) for k in range(2001)], abs=1e-12)
    assert ctrl.samples == 2001 and ctrl.step(0.0, 0.0, 0.0, 0.0, 0.0, 0.0) == 0.0  # after its end
    ctrl.reset(-0.001)
    assert ctrl.samples == 0 and ctrl.step(0.0, 0.0, 0.0, 0.0, 0.0, 0.0) == got[0]
    assert ctrl.reference.position == -0.001
    clipped = OpenLoopController(dataclasses.replace(cmd, amplitude_v=8.0), P, 1e-3, u_max=2.0)
    clipped.reset()
    assert max(abs(clipped.step(0, 0, 0, 0, 0, 0)) for _ in range(2001)) == 2.0


def test_lead_in_holds_the_start_then_plays_the_profile() -> None:
    sine = Sine(0.002, 1.0, 0.001)
    ref = LeadIn(sine, 0.5)
    assert ref.eval(0.0) == ref.eval(0.4999) == (0.001, 0.0, 0.0, 0.0)
    assert ref.eval(0.75) == sine.eval(0.25) and ref.peak == sine.peak
    with pytest.raises(ValueError, match="lead-in -1"):
        LeadIn(sine, -1.0)


def _rows(n: int, skip: tuple[int, ...] = (), stop_at: int | None = None) -> np.ndarray:
    """Telemetry rows of ``n`` cycles from cycle 0 (t = 10 ms + c ms), cycles in ``skip`` not run, control
    (a finite reference) ending at ``stop_at``; u = c ms in V, y = yd."""
    cycles = np.array([c for c in range(n) if c not in skip])
    rows = np.zeros(cycles.size, dtype=DTYPE)
    rows["cycle"] = np.arange(cycles.size)
    rows["t"] = 0.010 + cycles * 1e-3
    rows["yd"] = np.where(cycles < (stop_at if stop_at is not None else n), np.sin(rows["t"]) * 1e-3, np.nan)
    rows["y"] = rows["yd"]
    rows["u"] = cycles * 1e-3
    rows["p1"], rows["p2"] = 6e6, 4e6
    return rows


def test_recording_from_rows_puts_skipped_cycles_on_the_grid() -> None:
    report = RunReport(active_from_cycle=0, overruns=2)
    rows = _rows(3000, skip=(1000, 1001, 2000))
    rec = recording_from_rows(rows, report, 1000.0, lead=0.5, duration=2.0, source="x", meta={"rig": "r"})
    assert rec.n == 2000 and rec.t[0] == 0.0 and rec.t[-1] == pytest.approx(1.999)
    assert rec.meta["cycles_filled"] == "3" and rec.meta["rig"] == "r" and rec.meta["lead_in_s"] == "0.5"
    # Sample i is cycle 500 + i; a skipped cycle holds the command and interpolates the sensors.
    assert rec.u[499] == pytest.approx(0.999) and rec.u[500] == rec.u[501] == rec.u[499]
    assert rec.y[500] == pytest.approx(math.sin(0.010 + 1.000) * 1e-3, abs=1e-8)
    with pytest.raises(RecordingError, match=r"ended after 1\.199 s of control, before the excitation's end at 2\.5 s"):
        recording_from_rows(_rows(3000, stop_at=1200), report, 1000.0, lead=0.5, duration=2.0)
    with pytest.raises(RecordingError, match="never started control"):
        recording_from_rows(rows, RunReport(), 1000.0, lead=0.0, duration=1.0)
    # The window's last cycle skipped: filled from the cycle after it, the recording keeps its length.
    tail = recording_from_rows(_rows(3000, skip=(2499,)), report, 1000.0, lead=0.5, duration=2.0)
    assert tail.n == 2000 and tail.u[-1] == pytest.approx(2.498) and tail.meta["cycles_filled"] == "1"
    holes = recording_from_rows(_rows(3000, skip=tuple(range(1000, 1001 + MAX_FILL))), report, 1000.0, 0.0, 2.0)
    assert np.isnan(holes.u[1000 : 1001 + MAX_FILL]).all()


def test_the_bus_path_with_a_soft_start_records_the_profile_after_the_lead_in() -> None:
    """``hild excite --run``'s path, on a virtual channel with the emulator stepped by the loop: the axis rests
    3 mm away from the profile's start; the soft start brings it there during the lead-in, then the profile
    plays as planned and is what gets recorded."""
    cfg = daemon_config(reference={"soft_start": 0.5})
    run = plan({"duration": 6.0, "period": 5.0}, cfg=cfg)
    assert run.lead == 0.5 and run.cfg.loop.duration == 6.5 and run.cfg.reference.autostart
    protocol = Protocol.load(cfg.can.dbc)
    sc = load_scenario("realistic")
    sc = sc.with_overrides(initial_position=0.003, load=dataclasses.replace(sc.load, sine_amplitude=0.0, steps=()))
    emu_bus = can.Bus(interface="virtual", channel=cfg.can.channel, ignore_config=True, rx_queue_size=4096)
    emulator = Emulator(sc, emu_bus, protocol, seed=3)
    driver = CanDriver(cfg.can, protocol)
    driver.open()
    clock = FakeClock(read_cost_ns=2_000, keep_sleeps=False)
    try:
        result = excite_on_bus(
            run, driver=driver, plant=emulator, clock=clock, sleep=clock.sleep, install_signals=False
        )
    finally:
        emu_bus.shutdown()
    assert result.report.fault == "NONE", result.report.reason
    controlled = result.rows[np.isfinite(result.rows["yd"])]
    assert controlled["y"][0] == pytest.approx(0.003, abs=2e-4)
    assert controlled["yd"][0] == pytest.approx(controlled["y"][0], abs=1e-9)  # the soft start begins at y
    rec = result.recording()
    assert rec.n == 6000 and rec.meta["lead_in_s"] == "0.5" and rec.meta["bus"] == f"virtual:{cfg.can.channel}"
    _, ref = run.plan.excitation.sample(1000.0)
    np.testing.assert_allclose(rec.yd, ref[:6000, 0], atol=1e-9)
    assert abs(rec.y[0]) < 0.5e-3  # 3 mm away before the lead-in; the half-gain PID still settling


def test_cli_check_against_a_daemon_config(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["excite", "--check", "--config", "rig"]) == 0
    err = capsys.readouterr().err
    assert "tracking error of the safe controller 1.6" in err and "inside safety.following_error 3 mm" in err
    assert main(["excite", "--check", "--config", "rig", "--open-loop", "--amplitude-v", "0.1"]) == 1
    assert "reaches safety.following_error of" in capsys.readouterr().err
    assert main(["excite", "--run", "--scenario", "paper", "--out", "x.csv"]) == 2
    assert "--scenario is not for --run" in capsys.readouterr().err
    assert main(["excite", "--run", "--can-log", "x.log", "--out", "x.csv"]) == 2
    assert "with --sim only" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["excite", "--sim", "--run", "--out", "x.csv"])


@pytest.mark.parametrize(
    "clock",
    [pytest.param("real", marks=pytest.mark.realtime), "fast"],  # on the real clock a stalled host skips cycles
)
def test_cli_sim_plays_it_in_real_time_and_writes_recording_and_log(
    clock: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The whole command, briefly: a 2 s excitation, on the real clock (realtime) and with --fast on the
    simulated one. The shipped sim config without SCHED_FIFO and mlockall (not for the test process), its stall
    tolerances widened to 0.5 s (this VM stops processes for up to ~170 ms, which the supervisor rightly trips
    on)."""
    excite = tmp_path / "short.toml"
    excite.write_text(
        "[excite]\nduration = 2.0\nperiod = 1.0\nramp = 0.5\nf_lo = 1.0\nf_hi = 10.0\namplitude = 0.002\n"
    )
    text = (Path(__file__).resolve().parents[1] / "configs" / "sim.toml").read_text()
    for key, value in (
        ("sched_fifo", "false"),
        ("mlockall", "false"),
        ("overrun_streak_trip", "500"),
        ("stale_cycles", "500"),
        ("amp_status_timeout", "0.5"),
        ("amp_watchdog", "0.5"),
    ):
        text, n = re.subn(rf"^{key} = .*$", f"{key} = {value}", text, flags=re.MULTILINE)
        assert n == 1, f"configs/sim.toml sets {key} {n} times, expected once"
    cfg = tmp_path / "sim.toml"
    cfg.write_text(text)
    out, log = tmp_path / "rec.parquet", tmp_path / "run.log"
    args = ["excite", "--sim", "--config", str(cfg), "--excite", str(excite), "--out", str(out), "--can-log", str(log)]
    code = main([*args, *(["--fast"] if clock == "fast" else []), "--quiet"])
    assert code == 0, capsys.readouterr().err
    back, bus = read_recording(out), read_recording(log)
    assert back.n == 2000 and back.meta["mode"] == "closed-loop" and back.meta["scenario"] == "realistic"
    assert bus.n >= back.n and "bad_crc 0" in bus.meta["candump_dropped"]


def test_cli_sim_fast_runs_on_the_simulated_clock(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """--fast: the same lock-step path with every deadline met, as fast as it computes (the run's 10 s of
    control and its start in a fraction of that), open loop here."""
    out, log = tmp_path / "rec.csv", tmp_path / "run.log"
    args = ["excite", "--sim", "--fast", "--open-loop", "--amplitude-v", "0.1", "--duration", "10"]
    code = main([*args, "--out", str(out), "--can-log", str(log), "--quiet"])
    assert code == 0, capsys.readouterr().err
    err = capsys.readouterr().err
    assert "daemon: 10023 cycles, 0 overruns, 0 skipped; STOPPED NONE" in err and "0 skipped cycles filled" in err
    back, bus = read_recording(out), read_recording(log)
    assert back.n == bus.n == 10000 and back.meta["mode"] == "open-loop"
    assert bus.rate == pytest.approx(1000.0, rel=1e-6)  # the log's timestamps are the simulated clock's
    assert np.max(np.abs(bus.u - back.u)) <= 0.5e-3 + 1e-9
    assert main(["excite", "--run", "--fast", "--out", str(out)]) == 2
    assert "--fast is for --sim" in capsys.readouterr().err
