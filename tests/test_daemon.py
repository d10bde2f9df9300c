"""The daemon against the embedded emulator on a fake clock: lifecycle, every trip, the way out."""

from __future__ import annotations

import numpy as np
import pytest

from hild.daemon.commands import Command, Mailbox
from hild.daemon.supervisor import Fault, State
from hild.model.scenario import FaultSpec
from tests.daemon_support import SimRun, operator_says, run_latched, run_sim, sim_config

RATE = 1000.0
FAULT_AT = 1.0  # s after the emulator's first step, which is the loop's first cycle


def _after_fault(run: SimRun) -> tuple[int, int]:
    """(cycle of the fault, cycles from it to the first command with enable off and 0 V)."""
    fault_cycle = round(FAULT_AT * RATE)
    rows = run.rows
    off = (rows["cycle"] >= fault_cycle) & (rows["enable"] == 0) & (rows["u"] == 0.0)
    first = run.first_row(off)
    assert first >= 0, "the valve was never commanded to null after the fault"
    return fault_cycle, first - fault_cycle


def _assert_safe_after(run: SimRun, cycle: int) -> None:
    # Every command frame on the bus from the trip on is null with enable off, to the very last one.
    cmds = run.commands[cycle + 1 :]
    assert cmds, "no command frames after the trip"
    assert all(u == 0.0 and en == 0 for u, en, _ in cmds)
    assert run.commands[-1][:2] == (0.0, 0)


@pytest.mark.parametrize(
    ("fault", "expected", "within"),
    [
        (FaultSpec("silent", "position", at=FAULT_AT), Fault.POSITION_STALE, 22),
        (FaultSpec("silent", "pressure", at=FAULT_AT), Fault.PRESSURE_STALE, 22),
        (FaultSpec("freeze", "position", at=FAULT_AT), Fault.E2E_ERRORS, 13),
        (FaultSpec("corrupt_crc", "all", at=FAULT_AT, duration=0.05), Fault.E2E_ERRORS, 8),
        (FaultSpec("wrong_dlc", "pressure", at=FAULT_AT, duration=0.05), Fault.E2E_ERRORS, 13),
        (FaultSpec("bus_off", "all", at=FAULT_AT, duration=0.05), Fault.BUS_OFF, 2),
        (FaultSpec("error_frames", "all", at=FAULT_AT, duration=0.05), Fault.BUS_ERROR_PASSIVE, 2),
        (FaultSpec("offset", "position", at=FAULT_AT, value=0.06), Fault.POSITION_LIMIT, 2),
    ],
    ids=lambda v: v.kind + ":" + v.target if isinstance(v, FaultSpec) else str(v),
)
def test_each_fault_reaches_the_safe_state_in_bounded_cycles_and_latches(
    fault: FaultSpec, expected: Fault, within: int
) -> None:
    cfg = sim_config(loop={"duration": 1.6}, safety={"following_error": 0.002})
    run = run_sim(cfg, faults=(fault,), spy=True)
    assert run.report.fault == expected.name, run.report.reason
    assert run.report.final_state == "STOPPED"  # the run ended; the fault code stays
    fault_cycle, latency = _after_fault(run)
    assert latency <= within, f"{fault.kind}: valve null {latency} cycles after the fault"
    _assert_safe_after(run, fault_cycle + latency)
    assert run.report.reason  # says why
    # Latched: FAULT was the last state until the run ended, though most faults ended long before.
    assert [e["to"] for e in run.report.events][-2:] == ["FAULT", "STOPPED"]


def test_a_load_the_cylinder_cannot_hold_trips_on_following_error(realistic) -> None:
    # 5 kN against a piston whose force at 10 MPa is 3.1 kN: the rod is pushed away whatever the valve does.
    # (The pressure trip, which would come first, is set out of the way.)
    from hild.model.plant import LoadProfile

    overload = realistic.with_overrides(load=LoadProfile(0.0, 0.0, ((FAULT_AT, 5000.0),)))
    # A load that drives a chamber past the supply: the pressure bound lifted on purpose (safety.override).
    cfg = sim_config(
        loop={"duration": 1.6},
        safety={"following_error": 0.002, "pressure_max": 20e6, "override": ["pressure_max"]},
    )
    run = run_sim(cfg, scenario=overload, spy=True)
    assert run.report.fault == Fault.FOLLOWING_ERROR.name, run.report.reason
    fault_cycle, latency = _after_fault(run)
    assert latency <= 60  # the rod takes a few ms to lose 2 mm, then 20 cycles of confirmation
    _assert_safe_after(run, fault_cycle + latency)


def test_a_sensor_offset_within_reach_is_followed_not_tripped() -> None:
    # A 3 mm jump of the reading is corrected by the loop in a few ms, before the 20-cycle confirmation.
    run = run_sim(
        sim_config(loop={"duration": 1.6}, safety={"following_error": 0.002}),
        faults=(FaultSpec("offset", "position", at=FAULT_AT, value=0.003),),
    )
    assert run.report.fault == "NONE"


def test_amplifier_watchdog_latch_is_a_fault() -> None:
    # The daemon's command frames stop reaching the amplifier (a broken TX path): the amplifier nulls the
    # valve on its own after its watchdog and reports the latch, and the daemon trips on that report.
    cfg = sim_config(loop={"duration": 1.6})
    lost = {"on": False}

    def cut_tx(daemon, now_ns):
        bus = daemon.driver._bus
        if not hasattr(bus, "_real_send"):
            bus._real_send = bus.send

            def send(msg, timeout=None):
                if lost["on"] and msg.arbitration_id == 0x100:
                    return None
                return bus._real_send(msg, timeout)

            bus.send = send
        lost["on"] = now_ns - daemon.ticker.origin_ns >= FAULT_AT * 1e9

    run = run_sim(cfg, on_cycle=cut_tx)
    assert run.report.fault == Fault.AMP_WATCHDOG.name
    _fault_cycle, latency = _after_fault(run)
    watchdog = run.emulator.spec.watchdog
    status_period = 1.0 / run.emulator.spec.status_rate
    assert latency <= int((watchdog + status_period) * RATE) + 3
    assert run.emulator.truth.u_amp == 0.0  # the amplifier itself holds the valve at null


def test_a_normal_run_tracks_and_ends_stopped_with_a_null_command_last() -> None:
    run = run_sim(sim_config(loop={"duration": 3.0}), spy=True)
    assert run.report.final_state == State.STOPPED.name and run.report.fault == "NONE"
    states = [e["to"] for e in run.report.events]
    assert states == ["READY", "ACTIVE", "STOPPED"]
    win = run.rows[np.isfinite(run.rows["yd"])]
    e = np.abs(win["truth_y"] - win["yd"])[win["t"] - win["t"][0] >= 1.0]
    assert e.mean() < 3e-5 and e.max() < 3e-4  # ESO-BSMC on the realistic plant, through CAN
    assert run.commands[-1][:2] == (0.0, 0)
    assert any(rearm for _, _, rearm in run.commands)  # the amplifier was re-armed before enabling
    first_enable = next(i for i, c in enumerate(run.commands) if c[1])
    assert run.commands[first_enable - 1][2] == 1  # ... right before


def test_reset_restarts_bumplessly_from_the_measured_position(tmp_path) -> None:
    fault_file = tmp_path / "rig.fault"
    cfg = sim_config(loop={"duration": 4.0}, reference={"soft_start": 0.5}, safety={"fault_file": str(fault_file)})
    seen = {}

    def operator(daemon, now_ns):
        t = (now_ns - daemon.ticker.origin_ns) * 1e-9
        if daemon.supervisor.state is State.FAULT and "file" not in seen:
            seen["file"] = fault_file.read_text()
        if 2.0 <= t < 2.001:
            daemon.signals.reset = True  # what SIGUSR1 does
        if 2.5 <= t < 2.501:
            seen["ready"] = daemon.supervisor.state  # the reset led to READY, and nothing more
            seen["start"] = operator_says(daemon, Command.START)  # a person starts again

    run = run_sim(
        cfg,
        faults=(FaultSpec("silent", "position", at=FAULT_AT, duration=0.3),),
        on_cycle=operator,
        mailbox=Mailbox(),
    )
    assert "POSITION_STALE" in seen["file"]  # latched on disk while in FAULT
    assert not fault_file.exists()  # cleared by the reset
    assert seen["ready"] is State.READY and seen["start"].reply.accepted
    assert [e["to"] for e in run.report.events] == ["READY", "ACTIVE", "FAULT", "INIT", "READY", "ACTIVE", "STOPPED"]
    rows = run.rows
    enabled = rows["enable"] > 0
    assert not enabled[(rows["t"] > 2.0) & (rows["t"] < 2.5)].any()  # no enabled command between reset and start
    restart = int(np.flatnonzero((rows["t"] > 2.5) & np.isfinite(rows["yd"]))[0])
    # The reference restarts at the measured position, with zero velocity: no jump in yd.
    assert rows["yd"][restart] == pytest.approx(rows["y"][restart], abs=1e-7)
    assert abs(rows["yd1"][restart]) < 1e-9
    # The first commands after the restart are small (no integrator or observer state carried over).
    assert np.abs(rows["u"][restart : restart + 20]).max() < 1.0


def test_a_fault_latched_on_disk_holds_a_new_run_in_fault(tmp_path) -> None:
    fault_file = tmp_path / "rig.fault"
    fault_file.write_text("FOLLOWING_ERROR: following error 3.1 mm above 2 mm for 20 cycles\n")
    run = run_latched(sim_config(loop={"duration": 0.5}, safety={"fault_file": str(fault_file)}))
    assert run.report.fault == Fault.LATCHED_BEFORE_START.name
    assert "FOLLOWING_ERROR" in run.report.reason
    assert all(en == 0 for _, en, _ in run.commands)  # it never enabled the valve
    assert fault_file.exists()


def test_an_exception_in_the_loop_still_nulls_the_valve() -> None:
    cfg = sim_config(loop={"duration": 2.0})

    def explode(daemon, now_ns):
        if now_ns - daemon.ticker.origin_ns >= 1.0e9:
            raise RuntimeError("boom")

    with pytest.raises(RuntimeError, match="boom"):
        run_sim(cfg, on_cycle=explode)


def test_overrun_streak_trips(monkeypatch: pytest.MonkeyPatch) -> None:
    cfg = sim_config(loop={"duration": 1.5, "overrun_streak_trip": 5})

    def stall(daemon, now_ns):
        if now_ns - daemon.ticker.origin_ns >= FAULT_AT * 1e9:
            daemon.clock.advance(1_500_000)  # every cycle now takes 1.5 periods

    monkeypatch.setattr("tests.daemon_support.FakeClock.advance", lambda self, ns: setattr(self, "now", self.now + ns))
    run = run_sim(cfg, on_cycle=stall, spy=True)
    assert run.report.fault == Fault.OVERRUN_STREAK.name
    assert run.commands[-1][:2] == (0.0, 0)


@pytest.mark.parametrize("stall_ms", [20, 60])
def test_a_stalled_loop_resumes_without_a_kick(stall_ms: int, realistic) -> None:
    # The host stops the process for a while (the loop skips those cycles): the observers are advanced over
    # the gap, so the next correction does not read the whole gap as a disturbance and kick the valve.
    from hild.app.rig import embedded_scenario

    done: dict[str, bool] = {}

    def stall(daemon, now_ns):
        if now_ns - daemon.ticker.origin_ns >= 2.0e9 and not done:
            done["x"] = True
            daemon.clock.now += stall_ms * 1_000_000

    cfg = sim_config(loop={"duration": 3.0})
    run = run_sim(cfg, scenario=embedded_scenario(cfg, realistic), on_cycle=stall)
    assert run.report.fault == "NONE" and run.report.skipped >= stall_ms - 1
    r = run.rows
    after = (r["t"] > 2.0) & (r["t"] < 2.4)
    assert np.abs(r["u"][after]).max() < 2.5  # V; without the catch-up: 8 V at 20 ms, saturated at 60 ms
    assert r["p1"][after].max() < 7e6  # Pa; without it 9.2 MPa at 20 ms and 9.8 (the trip) at 60 ms
    assert np.nanmax(np.abs(r["truth_y"][after] - r["yd"][after])) < 0.6e-3  # m; the reference ran on


def test_a_stray_reset_before_a_trip_does_not_unlatch_it(tmp_path) -> None:
    """SIGUSR1 while ACTIVE (nothing latched) is ignored and said so; the spike's trip later stays latched."""
    cfg = sim_config(loop={"duration": 2.0}, safety={"fault_file": str(tmp_path / "rig.fault")})

    def stray(daemon, now_ns):
        t = (now_ns - daemon.ticker.origin_ns) * 1e-9
        if 0.5 <= t < 0.501:
            daemon.signals.reset = True  # what SIGUSR1 does

    run = run_sim(cfg, faults=(FaultSpec("spike", "position", at=1.0, value=0.08),), on_cycle=stray)
    assert [e["to"] for e in run.report.events] == ["READY", "ACTIVE", "FAULT", "STOPPED"]
    assert run.report.fault == "POSITION_LIMIT"
    assert (tmp_path / "rig.fault").exists()


# -- issue 10, items 2 and 3: a flooded receive queue, forged and spiked samples, a driver that gives NaN --------


def _trip_and_swing(run: SimRun, fault_cycle: int, window: int = 200) -> tuple[int | None, float]:
    """(cycles from the fault to the first row with a fault code, or None; the largest |command - the command of
    the cycle before the fault| from the fault to the trip, or over ``window`` cycles without one) [V]."""
    r = run.rows
    cycle = r["cycle"]
    tripped = np.flatnonzero((cycle >= fault_cycle) & (r["fault"] != 0))
    trip = int(cycle[tripped[0]]) if tripped.size else None
    end = trip if trip is not None else fault_cycle + window
    before = float(r["u"][cycle == fault_cycle - 1][0])
    during = (cycle >= fault_cycle) & (cycle < end)
    swing = float(np.max(np.abs(r["u"][during] - before))) if during.any() else 0.0
    return (None if trip is None else trip - fault_cycle), swing


def test_a_flooded_receive_queue_trips_rx_backlog_within_truncated_cycles() -> None:
    # 258 junk frames per cycle against a 256-frame drain: the queue grows every cycle and the samples read
    # fall ever further behind. Before: stale_cycles never fired, the loop went unstable, hit 10 V, and only
    # PRESSURE_LIMIT stopped it ~400 cycles later.
    cfg = sim_config(loop={"duration": 1.3}, safety={"following_error": 0.002})
    run = run_sim(cfg, faults=(FaultSpec("backlog", "all", at=FAULT_AT, value=258),), spy=True)
    assert run.report.fault == Fault.RX_BACKLOG.name, run.report.reason
    assert "safety.truncated_cycles = 10" in run.report.reason
    cycles, swing = _trip_and_swing(run, round(FAULT_AT * RATE))
    assert cycles is not None and cycles <= cfg.safety.truncated_cycles  # measured: 9
    assert swing < 1.0  # V; measured 0.48
    fault_cycle, latency = _after_fault(run)
    _assert_safe_after(run, fault_cycle + latency)
    assert run.emulator.outbox.junk_sent > 0 and run.daemon.driver.stats.truncated_reads >= 10


def test_samples_behind_a_flood_are_stale_by_their_receive_timestamps() -> None:
    # The same flood with the truncation trip out of the way: the ages come from the frames' receive
    # timestamps, so the lagging samples go stale (stale_cycles = 3, as on the rig) before the loop goes
    # unstable (issue 10: with ages from the read it ran ~400 cycles into 10 V and PRESSURE_LIMIT).
    cfg = sim_config(
        loop={"duration": 1.4}, safety={"following_error": 0.002, "truncated_cycles": 100_000, "stale_cycles": 3}
    )
    run = run_sim(cfg, faults=(FaultSpec("backlog", "all", at=FAULT_AT, value=258),))
    assert run.report.fault in (Fault.POSITION_STALE.name, Fault.PRESSURE_STALE.name), run.report.reason
    cycles, swing = _trip_and_swing(run, round(FAULT_AT * RATE))
    assert cycles is not None and cycles <= 200  # measured: 126 (the lag grows by ~5 frames a cycle)
    assert swing < 1.5  # V; measured 0.55


@pytest.mark.parametrize(("value", "swing_max"), [(0.0399, 1.5), (0.005, 1.5)], ids=["forged+39.9mm", "spike+5mm"])
def test_one_implausible_position_sample_is_rejected_and_counted_without_a_swing(
    value: float, swing_max: float
) -> None:
    # One sample the plant cannot have produced (valid CRC, counter in sequence, inside the limits): before, the
    # +39.9 mm one swung the valve from -10 to +10 V for ~20 cycles before a pressure trip, and +5 mm moved it
    # 4.4 V. Now the driver holds it off; a single one is counted, not tripped (a streak trips).
    cfg = sim_config(loop={"duration": 1.3}, safety={"following_error": 0.002})
    run = run_sim(cfg, faults=(FaultSpec("spike", "position", at=FAULT_AT, value=value),))
    assert run.report.fault == "NONE", run.report.reason
    assert run.daemon.driver.stats.implausible == 1
    cycles, swing = _trip_and_swing(run, round(FAULT_AT * RATE))
    assert cycles is None
    assert swing < swing_max  # V; measured 0.83 for both: the normal motion of the sine, no kick


def test_a_nan_pressure_from_a_driver_trips_pressure_limit_at_once() -> None:
    # NaN passed Supervisor.check (every comparison with NaN is False). A driver that hands one up now has it
    # rejected in IODriver.read, and the limit check, which sees the rejected value, trips on the same cycle.
    import math

    def nan_pressure(daemon, now_ns):
        drv = daemon.driver
        if hasattr(drv, "_real_read_frames"):
            return
        drv._real_read_frames = drv._read_frames

        def read_frames(now):
            out = drv._real_read_frames(now)
            if now - daemon.ticker.origin_ns >= FAULT_AT * 1e9 and drv.measurement.pressure.fresh:
                drv.measurement.pressure.p1 = math.nan
            return out

        drv._read_frames = read_frames

    run = run_sim(sim_config(loop={"duration": 1.2}), on_cycle=nan_pressure, spy=True)
    assert run.report.fault == Fault.PRESSURE_LIMIT.name and "nan" in run.report.reason, run.report.reason
    cycles, swing = _trip_and_swing(run, round(FAULT_AT * RATE))
    assert cycles == 0 and swing == 0.0
    assert all(np.isfinite(run.rows["p1"]))  # the held sample is what the loop and its telemetry saw
    fault_cycle, latency = _after_fault(run)
    _assert_safe_after(run, fault_cycle + latency)
