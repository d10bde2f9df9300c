"""The emulated power unit (ramp, watchdog, fault input, manual unit) on the simulated clock, the rig I/O node, and
both as the daemon-side CanDriver sees them through the emulator, with every fault of their inputs injected."""

from __future__ import annotations

import math

import pytest
from can.interfaces.virtual import VirtualBus
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.codec import FrameStatus
from drivers.e2e import E2ESender
from drivers.states import HpuFault, HpuLevel, HpuState, HildState
from hild.errors import ScenarioError
from hild.model.scenario import FaultSpec, Noise, PowerUnitSpec, RigIoSpec, Scenario, load_scenario
from sim_target.emulator import Emulator
from sim_target.errors import FaultSpecError, SimConfigError
from sim_target.power_unit import PowerUnit
from tests.emu_support import MS, PROTOCOL, LockStep, Snapshot, new_channel, variant

REQ, HB = PROTOCOL["HPU_REQUEST"], PROTOCOL["HILD_HEARTBEAT"]
HIGH = 10e6
S = 1_000_000_000


class Controller:
    """The controller's side of the power unit's bus, packed with the project's codec: requests and heartbeats."""

    def __init__(self, unit: PowerUnit) -> None:
        self.unit = unit
        self.req, self.hb = E2ESender(), E2ESender()

    def request(self, level: int, t_ns: int) -> FrameStatus:
        return self.unit.receive(REQ.frame_id, REQ.pack(self.req.next(), level), t_ns)

    def heartbeat(self, t_ns: int) -> FrameStatus:
        return self.unit.receive(HB.frame_id, HB.pack(self.hb.next(), 0, 30, int(HildState.ACTIVE)), t_ns)

    def run(self, level: int | None, t0: int, t1: int, step: int = 10 * MS, external: bool = False) -> None:
        """Every ``step`` from ``t0`` to ``t1`` (exclusive): heartbeat and (if ``level`` is not None) the request,
        then the unit ticks at 0.5 ms."""
        t = t0
        while t < t1:
            if t % step == 0:
                self.heartbeat(t)
                if level is not None:
                    self.request(level, t)
            self.unit.tick(t, external)
            t += 500_000


def unit(**spec: object) -> tuple[PowerUnit, Controller]:
    pu = PowerUnit(REQ, HB, HIGH, PowerUnitSpec(**spec))  # type: ignore[arg-type]
    return pu, Controller(pu)


def test_supply_ramps_first_order_to_low_then_high_then_down_in_order() -> None:
    pu, ctl = unit(tau=0.2, low_fraction=0.3)
    assert (pu.state, pu.supply, pu.ready) == (HpuState.OFF, 0.0, 0)
    ctl.run(HpuLevel.LOW, 0, 1)  # the request at t = 0
    ctl.run(HpuLevel.LOW, 500_000, round(0.2 * S) + 500_000)  # one time constant: 63 % of the way to low
    assert pu.supply == pytest.approx(0.3 * HIGH * (1 - math.exp(-1)), rel=1e-9)
    assert (pu.state, pu.ready) == (HpuState.STARTING, 0)
    ctl.run(HpuLevel.LOW, round(0.2 * S) + 500_000, 2 * S)
    assert (pu.state, pu.ready) == (HpuState.LOW, 1) and pu.supply == pytest.approx(0.3 * HIGH, abs=1e3)
    ctl.run(HpuLevel.HIGH, 2 * S, 2 * S + 100 * MS)
    assert (pu.state, pu.ready) == (HpuState.STARTING, 0) and 0.3 * HIGH < pu.supply < HIGH
    ctl.run(HpuLevel.HIGH, 2 * S + 100 * MS, 4 * S)
    assert (pu.state, pu.ready) == (HpuState.HIGH, 1) and pu.supply == pytest.approx(HIGH, abs=1e3)
    ctl.run(HpuLevel.LOW, 4 * S, 4 * S + 50 * MS)
    assert pu.state == HpuState.STOPPING and pu.supply > 0.3 * HIGH
    ctl.run(HpuLevel.OFF, 4 * S + 50 * MS, 4 * S + 100 * MS)
    assert pu.state == HpuState.STOPPING
    ctl.run(HpuLevel.OFF, 4 * S + 100 * MS, 6 * S)
    assert (pu.state, pu.fault, pu.trips) == (HpuState.OFF, 0, 0) and pu.supply == pytest.approx(0.0, abs=1e3)
    ctl.run(HpuLevel.OFF, 6 * S, 8 * S)
    assert pu.supply == 0.0  # within 1 Pa the supply is its target exactly


def test_a_controller_that_stops_heartbeating_takes_the_pressure_down_latched() -> None:
    pu, ctl = unit(tau=0.1, watchdog=0.05)
    ctl.run(HpuLevel.HIGH, 0, 2 * S)
    assert pu.state == HpuState.HIGH
    # Requests go on but the heartbeat stops (a stalled loop whose request thread lives is no better).
    t = 2 * S
    while t < 2 * S + 40 * MS:
        if t % (10 * MS) == 0:
            ctl.request(HpuLevel.HIGH, t)
        pu.tick(t)
        t += 500_000
    assert pu.state == HpuState.HIGH and pu.trips == 0  # the last heartbeat at 1.99 s: 49.5 ms ago
    pu.tick(1_990 * MS + 50 * MS)
    assert (pu.state, pu.fault, pu.ready, pu.trip_ns) == (HpuState.FAULT, HpuFault.WATCHDOG, 0, 2040 * MS)
    for k in range(1, 401):
        pu.tick(2040 * MS + k * 500_000)
    assert pu.supply == pytest.approx(HIGH * math.exp(-2.005), rel=1e-6)  # 200.5 ms = 2.005 tau toward 0
    # The latch holds: a HIGH request with the heartbeat back does not restart it, nor an OFF without it.
    ctl.run(HpuLevel.HIGH, 3 * S, 3 * S + 200 * MS)
    assert pu.state == HpuState.FAULT and pu.clears == 0
    ctl.request(HpuLevel.OFF, 3 * S + 500 * MS)  # the heartbeat stopped 300 ms ago
    assert pu.fault == HpuFault.WATCHDOG
    ctl.run(HpuLevel.OFF, 4 * S, 4 * S + 20 * MS)  # heartbeat and OFF: the reset
    assert pu.fault == 0 and pu.clears == 1 and pu.state in (HpuState.OFF, HpuState.STOPPING)
    ctl.run(HpuLevel.LOW, 5 * S, 7 * S)
    assert pu.state == HpuState.LOW


def test_a_request_for_pressure_without_any_heartbeat_trips_at_once() -> None:
    pu, ctl = unit()
    ctl.request(HpuLevel.LOW, 0)
    pu.tick(0)
    assert (pu.state, pu.fault, pu.supply) == (HpuState.FAULT, HpuFault.WATCHDOG, 0.0)


def test_requests_that_stop_trip_the_watchdog_too() -> None:
    pu, ctl = unit(watchdog=0.05)
    ctl.run(HpuLevel.LOW, 0, S)
    ctl.run(None, S, S + 60 * MS)  # heartbeats only
    assert pu.fault == HpuFault.WATCHDOG and pu.trips == 1


def test_the_fault_input_latches_external_until_it_is_gone_and_off_is_requested() -> None:
    pu, ctl = unit(tau=0.1)
    ctl.run(HpuLevel.HIGH, 0, S)
    ctl.run(HpuLevel.HIGH, S, S + 10 * MS, external=True)
    assert (pu.state, pu.fault) == (HpuState.FAULT, HpuFault.EXTERNAL)
    ctl.run(HpuLevel.OFF, S + 10 * MS, S + 100 * MS, external=True)  # OFF while the input is still on
    assert pu.fault == HpuFault.EXTERNAL and pu.clears == 0
    ctl.run(HpuLevel.HIGH, S + 100 * MS, 2 * S)  # input gone, but no OFF yet: still latched, pressure down
    assert pu.state == HpuState.FAULT and pu.supply < 0.01 * HIGH
    ctl.run(HpuLevel.OFF, 2 * S, 2 * S + 20 * MS)
    assert (pu.fault, pu.state, pu.clears) == (0, HpuState.OFF, 1)


def test_a_unit_switched_by_hand_holds_its_level_and_watches_no_heartbeat() -> None:
    pu, ctl = unit(manual="high", tau=0.1)
    t = 0
    while t < S:
        pu.tick(t)
        t += 500_000
    assert (pu.state, pu.trips) == (HpuState.HIGH, 0) and pu.supply == pytest.approx(HIGH, abs=1e3)
    ctl.request(HpuLevel.OFF, S)  # counted, not obeyed
    pu.tick(S + MS)
    assert pu.state == HpuState.HIGH and pu.requests == 1


def test_bad_request_and_heartbeat_frames_are_counted_and_change_nothing() -> None:
    pu, ctl = unit()
    ctl.run(HpuLevel.LOW, 0, 2 * S)
    before = (pu.state, pu.requested, pu.supply)
    good = REQ.pack(ctl.req.next(), HpuLevel.OFF)
    hostile = [
        good[:-1],  # wrong DLC
        good + b"\x00",
        good[:-1] + bytes((good[-1] ^ 0x01,)),  # bad CRC
        b"",
        bytes(8),
    ]
    statuses = [pu.receive(REQ.frame_id, data, 2 * S) for data in hostile]
    assert statuses == [FrameStatus.WRONG_DLC, FrameStatus.WRONG_DLC, FrameStatus.BAD_CRC, FrameStatus.WRONG_DLC,
                        FrameStatus.WRONG_DLC]
    assert (pu.state, pu.requested, pu.supply) == before and pu.bad == 5
    # a level of 3 with a good CRC: out of range, refused
    raw = bytes(((ctl.req.next() << 4) | 3,))
    from drivers.crc import e2e_crc

    assert pu.receive(REQ.frame_id, raw + bytes((e2e_crc(REQ.frame_id, raw),)), 2 * S) is FrameStatus.OUT_OF_RANGE
    assert pu.requested == HpuLevel.LOW
    assert pu.receive(HB.frame_id, b"\xff\xff\xff\xff", 2 * S) is FrameStatus.BAD_CRC


def test_power_unit_spec_refuses_bad_values_naming_the_key(tmp_path) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(
        '[scenario]\nname = "x"\n[emulator.hpu]\ntau = -1.0\nlow_fraction = 1.5\nmanual = "medium"\nwatchdog = nan\n'
        "[emulator.rig_io]\nspare = 16\nestop_closed = 1\nbogus = 2\n"
    )
    with pytest.raises(ScenarioError) as err:
        load_scenario(str(path))
    text = str(err.value)
    for key in ("emulator.hpu.tau", "emulator.hpu.low_fraction", "emulator.hpu.manual", "emulator.hpu.watchdog",
                "emulator.rig_io.spare", "emulator.rig_io.estop_closed", "emulator.rig_io.bogus"):
        assert key in text, key


# -- through the emulator and the driver -------------------------------------------------------------------


def station(base: Scenario, faults: tuple[FaultSpec, ...] = (), **hpu: object) -> Scenario:
    return variant(
        base,
        noise=Noise(),
        faults=faults,
        hpu=PowerUnitSpec(**{"tau": 0.05, **hpu}),  # type: ignore[arg-type]
        rig_io=RigIoSpec(),
    )


def run_station(
    scenario: Scenario, cycles: int, level: int | None = HpuLevel.HIGH, heartbeat_until: int | None = None
) -> tuple[list[Snapshot], LockStep]:
    """Lock-step at 1 kHz: the driver heartbeats (until cycle ``heartbeat_until``) and requests ``level``; the
    valve stays at null and disabled."""
    rig = LockStep(scenario, start_latched=False)
    ms = []
    for k in range(cycles):
        now = rig.now
        m = rig.cycle(0.0, enable=False)
        if heartbeat_until is None or k < heartbeat_until:
            rig.driver.heartbeat(int(HildState.READY), 0, 0.0, now)
            if level is not None:
                rig.driver.request_hydraulics(level, now)
        ms.append(m)
    rig.close()
    return ms, rig


def test_without_the_tables_the_emulator_sends_what_it_sent_and_the_supply_stays_nominal(realistic: Scenario) -> None:
    rig = LockStep(variant(realistic, noise=Noise()), monitor=True, start_latched=False)
    for _ in range(200):
        rig.cycle(0.0, enable=False)
        rig.driver.heartbeat(int(HildState.READY), 0, 0.0, rig.now)
    ids = {msg.arbitration_id for msg in rig.frames()}
    emu = rig.emulator
    rig.close()
    assert ids == {0x100, 0x110, 0x111, 0x120, 0x130}
    assert emu.power_unit is None and len(emu.transmitters) == 3
    assert emu._node.supplied and emu._node.plant.supply == realistic.truth.P_s
    assert emu.stats.ignored > 0  # the heartbeats, as before
    assert "power_unit" not in emu.summary()


def test_the_driver_reads_the_new_frames_at_their_rates_and_the_plant_gets_the_unit_pressure(
    realistic: Scenario,
) -> None:
    ms, rig = run_station(station(realistic), 600)
    emu = rig.emulator
    io_tx, hpu_tx = emu.transmitters[3:]
    assert (io_tx.name, hpu_tx.name) == ("RIG_IO", "HPU_STATUS")
    assert io_tx.sent == hpu_tx.sent == 60  # 100 Hz over 0.6 s
    assert rig.driver.stats.rx_frames[0x128] == rig.driver.stats.rx_frames[0x148] == 60
    assert rig.driver.stats.tx_frames[0x140] == 61  # the request at its 10 ms cycle, and the OFF of close
    last = ms[-1]
    assert last.hpu.valid and last.hpu.state == HpuState.HIGH and last.hpu.ready == 1 and last.hpu.fault == 0
    assert last.hpu.supply == pytest.approx(emu.power_unit.supply, abs=500.0)  # 1 kPa resolution
    io = last.rig_io
    assert io.valid and (io.estop_closed, io.guard_closed, io.hpu_ready) == (1, 1, 1)
    assert last.rig_io.spare == 0 and last.rig_io.age_ns <= 10 * MS
    # the chamber pressures follow the unit's supply: P1 + P2 = P_s
    assert last.pressure.p1 + last.pressure.p2 == pytest.approx(realistic.truth.P_s, abs=3000.0)
    early = ms[20]  # 20 ms in: the supply is still coming up (tau 50 ms)
    assert early.hpu.state == HpuState.STARTING and early.hpu.ready == 0 and early.rig_io.hpu_ready == 0
    assert early.pressure.p1 + early.pressure.p2 < 0.5 * realistic.truth.P_s
    assert emu.summary()["power_unit"]["state"] == "HIGH"


def test_before_any_request_the_unit_is_off_and_the_cylinder_holds(realistic: Scenario) -> None:
    ms, rig = run_station(station(realistic), 300, level=None)
    assert ms[-1].hpu.state == HpuState.OFF and ms[-1].hpu.supply == 0.0
    assert ms[-1].position.y == ms[10].position.y  # no pressure, no drift under the load: held


def test_a_daemon_that_stops_takes_the_emulated_pressure_down(realistic: Scenario) -> None:
    ms, rig = run_station(station(realistic, watchdog=0.03), 800, heartbeat_until=400)
    unit = rig.emulator.power_unit
    assert unit is not None and unit.trips == 1
    assert 419 * MS <= unit.trip_ns <= 421 * MS  # the last heartbeat and request at 390 ms, + 30 ms
    assert ms[-1].hpu.state == HpuState.FAULT and ms[-1].hpu.fault == HpuFault.WATCHDOG
    assert ms[-1].hpu.supply < 0.01 * realistic.truth.P_s


def test_close_sends_off_to_the_unit(realistic: Scenario) -> None:
    rig = LockStep(station(realistic), start_latched=False)
    for _ in range(300):
        now = rig.now
        rig.cycle(0.0, enable=False)
        rig.driver.heartbeat(int(HildState.READY), 0, 0.0, now)
        rig.driver.request_hydraulics(HpuLevel.LOW, now)
    unit = rig.emulator.power_unit
    assert unit is not None and unit.state == HpuState.LOW
    rig.driver.close()
    rig.emulator.step(rig.now)
    assert unit.requested == HpuLevel.OFF
    rig.bus.shutdown()


def fault(kind: str, target: str = "rig_io", **fields: float) -> FaultSpec:
    return FaultSpec(kind=kind, target=target, **fields)


@pytest.mark.parametrize(
    ("kind", "field"),
    [("estop_open", "estop_closed"), ("guard_open", "guard_closed"), ("hpu_not_ready", "hpu_ready")],
)
def test_each_contact_fault_reads_open_in_its_window_only(realistic: Scenario, kind: str, field: str) -> None:
    scenario = station(realistic, (fault(kind, at=0.2, duration=0.1),), tau=0.01)
    ms, rig = run_station(scenario, 500)
    seen = [getattr(m.rig_io, field) for m in ms]
    assert seen[150] == 1 and seen[260] == 0 and seen[400] == 1
    opened = [k for k, v in enumerate(seen) if v == 0 and k > 100]
    assert opened[0] == 200 and opened[-1] in range(299, 310)  # from the first frame of the window, in the cycle
    assert all(m.rig_io.valid for m in ms[100:])  # an open contact is a valid reading, not a bad frame
    assert rig.emulator.faults.faults[0].hits == 10


def test_io_fault_marks_the_inputs_unusable(realistic: Scenario) -> None:
    ms, _ = run_station(station(realistic, (fault("io_fault", at=0.2, duration=0.05),)), 400)
    assert ms[150].rig_io.valid and ms[150].rig_io.sensor == 0
    assert not ms[220].rig_io.valid and ms[220].rig_io.sensor == 1
    assert ms[300].rig_io.valid


@pytest.mark.parametrize("target", ["rig_io", "hpu_status"])
def test_stale_missing_frozen_and_corrupt_frames_of_the_new_messages(realistic: Scenario, target: str) -> None:
    name = "rig_io" if target == "rig_io" else "hpu"
    faults = (
        fault("silent", target, at=0.1, duration=0.1),
        fault("freeze", target, at=0.3, duration=0.05),
        fault("corrupt_crc", target, at=0.4, duration=0.02),
        fault("wrong_dlc", target, at=0.5, duration=0.02),
        fault("drop", target, at=0.55, duration=0.02),
    )
    ms, _ = run_station(station(realistic, faults), 600)
    samples = [getattr(m, name) for m in ms]
    assert samples[195].age_ns >= 90 * MS  # silent: no frame for 100 ms, the sample grows stale
    assert samples[95].age_ns <= 10 * MS and samples[215].age_ns <= 10 * MS
    assert samples[300].status is FrameStatus.REPEATED_COUNTER and not samples[300].valid
    assert samples[400].status is FrameStatus.BAD_CRC and not samples[400].valid
    assert samples[500].status is FrameStatus.WRONG_DLC and not samples[500].valid
    assert samples[569].age_ns == 29 * MS and samples[569].valid  # 550 and 560 lost on the way: stale, not bad
    assert samples[570].lost == 2 and samples[570].status is FrameStatus.OK and samples[590].valid


def test_hpu_fault_is_seen_as_fault_state_and_bit_and_the_pressure_falls(realistic: Scenario) -> None:
    ms, rig = run_station(station(realistic, (fault("hpu_fault", "hpu_status", at=0.4, duration=0.05),)), 700)
    assert ms[390].hpu.state == HpuState.HIGH
    assert ms[420].hpu.state == HpuState.FAULT and ms[420].hpu.fault == HpuFault.EXTERNAL and ms[420].hpu.ready == 0
    assert ms[420].rig_io.hpu_ready == 0  # the I/O node wires the unit's own ready contact
    assert ms[699].hpu.state == HpuState.FAULT and ms[699].hpu.supply < 0.01 * realistic.truth.P_s  # latched


def test_faults_on_a_message_the_scenario_does_not_send_are_refused(realistic: Scenario) -> None:
    bus = VirtualBus(channel=new_channel("refused"), rx_queue_size=16)
    try:
        specs = (fault("estop_open"), fault("drop", "rig_io"), fault("hpu_fault", "all"), fault("silent", "hpu_status"))
        for spec in specs:
            with pytest.raises(SimConfigError, match=r"configure \[emulator\.(rig_io|hpu)\]"):
                Emulator(variant(realistic, faults=(spec,)), bus, PROTOCOL)
        with pytest.raises(FaultSpecError, match="estop_open sets an input of rig_io, expected that or 'all'"):
            Emulator(variant(realistic, faults=(fault("estop_open", "position"),), rig_io=RigIoSpec()), bus, PROTOCOL)
    finally:
        bus.shutdown()


@pytest.mark.parametrize(
    ("snippet", "key"),
    [
        ("[emulator]\nhpu = 3\n", "emulator.hpu"),
        ('[emulator]\nrig_io = "closed"\n', "emulator.rig_io"),
        ("[emulator.hpu]\ntau = 1e300\n", "emulator.hpu.tau"),
        ('[emulator.hpu]\ntau = "0.5"\n', "emulator.hpu.tau"),
        ("[emulator.hpu]\nstatus_rate = inf\n", "emulator.hpu.status_rate"),
        ("[emulator.hpu]\nready_band = 0.0\n", "emulator.hpu.ready_band"),
        ("[emulator.hpu.nested]\nx = 1\n", "emulator.hpu.nested"),
        ("[emulator.hpu]\nmanual = 2\n", "emulator.hpu.manual"),
        ("[emulator.rig_io]\nrate = 0.0\n", "emulator.rig_io.rate"),
        ("[emulator.rig_io]\nspare = -1\n", "emulator.rig_io.spare"),
        ("[emulator.rig_io]\nhpu_ready = [true]\n", "emulator.rig_io.hpu_ready"),
        ('[emulator.rig_io]\nguard_closed = "yes"\n', "emulator.rig_io.guard_closed"),
    ],
)
def test_hostile_station_tables_are_refused_naming_the_key(tmp_path, snippet: str, key: str) -> None:
    path = tmp_path / "s.toml"
    path.write_text('[scenario]\nname = "s"\n' + snippet)
    with pytest.raises(ScenarioError, match=key.replace(".", r"\.")):
        load_scenario(str(path))


def test_the_input_fault_kinds_in_the_fault_syntax() -> None:
    from sim_target.faults import describe, parse_fault

    spec = parse_fault("estop_open:rig_io:at=1:duration=0.2")
    assert (spec.kind, spec.target, spec.at, spec.duration) == ("estop_open", "rig_io", 1.0, 0.2)
    assert describe(spec) == "estop_open:rig_io:at=1:duration=0.2"
    assert parse_fault("hpu_fault:at=2").target == "all"
    for text, problem in (
        ("estop_open:position", "estop_open sets an input of rig_io"),
        ("hpu_fault:rig_io", "hpu_fault sets an input of hpu_status"),
        ("guard_open:rig_io:value=1", "value = 1.0: only offset and spike use it"),
        ("hpu_not_ready:rig_io:probability=0.5", "does not draw per frame"),
        ("io_fault:rig_io:at=nan", "not a finite number"),
    ):
        with pytest.raises(FaultSpecError, match=problem):
            parse_fault(text)


@settings(max_examples=200, deadline=None)
@given(
    st.lists(
        st.tuples(st.sampled_from([REQ.frame_id, HB.frame_id]), st.binary(max_size=9), st.integers(0, 5 * MS)),
        max_size=60,
    ),
    st.sampled_from([None, "off", "low", "high"]),
)
def test_any_frames_in_any_state_never_raise_and_keep_the_unit_sane(
    frames: list[tuple[int, bytes, int]], manual: str | None
) -> None:
    pu, ctl = unit(manual=manual, tau=0.01)
    ctl.run(HpuLevel.HIGH, 0, 100 * MS)  # pressure up (or the manual level)
    t = 100 * MS
    for frame_id, data, dt in frames:
        t += dt
        status = pu.receive(frame_id, data, t)
        assert isinstance(status, FrameStatus)
        supply = pu.tick(t, external=dt % 7 == 0)
        assert math.isfinite(supply) and 0.0 <= supply <= HIGH
        assert pu.state in set(HpuState) and pu.ready in (0, 1) and pu.fault in (0, 1, 2, 3)
        assert pu.requested in (0, 1, 2)


def test_the_plant_integrates_with_the_supply_it_is_given(realistic: Scenario) -> None:
    from hild.model.plant import Plant, vector_plant

    a, b = Plant(realistic.truth), Plant(realistic.truth)
    a.reset(0.01)
    b.reset(0.01)
    b.set_supply(realistic.truth.P_s)  # the same supply: the same numbers, to the bit
    for k in range(200):
        a.step(1.5, 100.0, 1e-3)
        b.step(1.5, 100.0, 1e-3)
    assert (a.y, a.v, a.p_l) == (b.y, b.v, b.p_l)
    b.set_supply(2e6)
    b.step(1.5, 100.0, 1e-3)
    assert abs(b.p_l) <= 2e6 and b.supply == 2e6 and sum(b.chamber_pressures()) == pytest.approx(2e6)
    for bad in (math.nan, math.inf, -1.0, "1e6", None):
        with pytest.raises(ValueError, match="supply pressure"):
            b.set_supply(bad)  # type: ignore[arg-type]
    assert b.supply == 2e6  # a refused supply changes nothing
    with pytest.raises(ValueError, match="only a scalar plant"):
        vector_plant(realistic.truth).set_supply(1e6)
