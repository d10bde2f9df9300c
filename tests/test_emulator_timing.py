"""Message schedules: rates on the emulator's own clock whatever the step pattern, phase, latency, E2E."""

from __future__ import annotations

import itertools
from collections import Counter
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drivers.codec import FrameStatus
from drivers.e2e import E2EReceiver
from hild.model.scenario import Noise, Scenario
from sim_target.errors import SimConfigError
from sim_target.sensors import Schedule
from tests.emu_support import MS, PROTOCOL, US, LockStep, decode, variant

POS, PRES, STATUS = 0x110, 0x111, 0x120


def run_with_steps(rig: LockStep, intervals_us: list[int], end_ns: int) -> None:
    """Step the emulator alone from 0 to exactly ``end_ns``, at intervals taken in turn from ``intervals_us``."""
    t = 0
    rig.emulator.step(0)
    for dt in itertools.cycle(intervals_us):
        t += dt * US
        if t >= end_ns:
            break
        rig.emulator.step(t)
    rig.emulator.step(end_ns)


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(intervals=st.lists(st.integers(min_value=100, max_value=5000), min_size=1, max_size=50))
def test_counts_over_one_second_do_not_depend_on_the_step_pattern(realistic: Scenario, intervals: list[int]) -> None:
    scenario = variant(realistic, position_rate=1000.0, pressure_rate=500.0, status_rate=100.0)
    with LockStep(scenario, monitor=True) as rig:
        run_with_steps(rig, intervals, 1000 * MS)
        counts = Counter(msg.arbitration_id for msg in rig.frames())
    # instants 0, 1/rate, ..., 1 s inclusive
    assert counts == {POS: 1001, PRES: 501, STATUS: 101}


def test_every_frame_passes_e2e_with_consecutive_counters(realistic: Scenario) -> None:
    with LockStep(variant(realistic, position_rate=1000.0, pressure_rate=500.0), monitor=True) as rig:
        for _ in range(300):
            rig.emulator.step(rig.now)
            rig.now += 700 * US  # not a divisor of the message periods
        receivers = {c.frame_id: E2EReceiver(c) for c in PROTOCOL.values()}
        counters: dict[int, list[int]] = {POS: [], PRES: [], STATUS: []}
        for msg in rig.frames():
            assert receivers[msg.arbitration_id].receive(bytes(msg.data)) is FrameStatus.OK
            counters[msg.arbitration_id].append(decode(msg)[1])
    for ident, seen in counters.items():
        assert seen == [k % 16 for k in range(len(seen))], hex(ident)
    assert receivers[POS].lost == receivers[PRES].lost == 0


def test_the_daemon_sees_one_fresh_sample_per_cycle_at_equal_rates(realistic: Scenario) -> None:
    with LockStep(realistic) as rig:
        rig.rearm()
        for _ in range(200):
            m = rig.cycle(0.5)
            assert m.position.valid and m.pressure.valid
            assert m.position.age_ns == m.pressure.age_ns == 0
            assert m.overwritten == 0 and m.position.lost == 0
        assert rig.driver.stats.rx_bad == dict.fromkeys(rig.driver.stats.rx_bad, 0)


def test_sensor_phase_moves_the_sensor_schedule_not_the_status(realistic: Scenario) -> None:
    scenario = variant(realistic, integration_rate=10000.0)
    with LockStep(scenario, monitor=True, sensor_phase=0.3e-3) as rig:
        rig.emulator.step(0)
        assert [m.arbitration_id for m in rig.frames()] == [STATUS]
        rig.emulator.step(250 * US)
        assert rig.frames() == []
        rig.emulator.step(350 * US)
        assert sorted(m.arbitration_id for m in rig.frames()) == [POS, PRES]
        rig.emulator.step(1250 * US)
        assert rig.frames() == []
        rig.emulator.step(1300 * US)
        assert sorted(m.arbitration_id for m in rig.frames()) == [POS, PRES]


def test_samples_off_the_grid_are_taken_at_the_next_grid_instant(realistic: Scenario) -> None:
    scenario = variant(realistic, noise=Noise(), integration_rate=2000.0, position_rate=300.0)
    with LockStep(scenario, monitor=True) as rig:
        rig.emulator.step(0)
        rig.frames()
        rig.emulator.step(3_400 * US)  # position due at 3.333 ms: the grid is at 3.0 ms, not yet sampled
        assert POS not in [m.arbitration_id for m in rig.frames()]
        rig.emulator.step(3_500 * US)
        assert [m.arbitration_id for m in rig.frames()].count(POS) == 1


def test_sensor_latency_holds_each_frame_back_and_keeps_its_sample(realistic: Scenario) -> None:
    scenario = variant(realistic, noise=Noise(), sensor_latency=0.002)
    with LockStep(scenario, monitor=True, start_latched=False) as rig:
        truth_at: dict[int, float] = {}
        for k in range(40):
            rig.emulator.step(k * MS)
            truth_at[k] = rig.emulator.truth.y
            frames = [m for m in rig.frames() if m.arbitration_id == POS]
            if k < 2:
                assert frames == []
            else:
                assert len(frames) == 1
                # the frame sent at k ms carries the sample of k - 2 ms
                assert decode(frames[0])[2][0] == pytest.approx(truth_at[k - 2], abs=0.5e-7 + 1e-12)
            rig.driver.write(1.0, True, now_ns=k * MS)
        assert rig.emulator.outbox.held_peak >= 2


def test_schedule_skip_and_advance() -> None:
    s = Schedule(300.0)
    assert [s.due] == [0]
    s.advance()
    assert s.due == 3_333_333
    assert s.skip_before(10_000_000) == 2  # 6.667 ms skipped, 10 ms is next
    assert s.due == 10_000_000
    assert s.skip_before(5) == 0


@pytest.mark.parametrize(
    ("key", "value"),
    [("max_frames_per_step", 0), ("max_gap", 0.0), ("max_backlog", 5.0), ("sensor_phase", 1.0), ("max_gap", "1")],
)
def test_bad_emulator_arguments_name_the_argument(realistic: Scenario, key: str, value: object) -> None:
    kwargs: dict[str, Any] = {key: value}
    with pytest.raises(SimConfigError, match=rf"emulator {key} = {value!r}"):
        LockStep(realistic, **kwargs)


def test_the_emulator_refuses_a_protocol_without_its_messages(tmp_path: Path) -> None:
    from drivers.codec import Protocol
    from hild.paths import shipped_dbc as default_dbc_path
    from sim_target.sensors import message_codec

    shipped = default_dbc_path().read_text()
    renamed = tmp_path / "renamed_message.dbc"
    renamed.write_text(shipped.replace("VALVE_STATUS", "AMP_STATUS"))
    with pytest.raises(SimConfigError, match="the DBC has no message 'VALVE_STATUS'"):
        message_codec(Protocol.load(renamed), "VALVE_STATUS")
    other_signal = tmp_path / "renamed_signal.dbc"
    other_signal.write_text(shipped.replace("HB_Fault", "HB_FaultCode"))
    with pytest.raises(SimConfigError, match="message 'HILD_HEARTBEAT' has signals"):
        message_codec(Protocol.load(other_signal), "HILD_HEARTBEAT")
    assert message_codec(PROTOCOL, "VALVE_STATUS").signal_names == PROTOCOL["VALVE_STATUS"].signal_names
