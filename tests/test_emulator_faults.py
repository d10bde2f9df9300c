"""Every fault kind as the daemon-side CanDriver sees it, on the same virtual channel, and the fault syntax."""

from __future__ import annotations

from collections import Counter

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drivers.base import NO_SAMPLE_AGE_NS, BusState
from drivers.codec import FrameStatus
from hild.model.scenario import FaultSpec, Noise, Scenario, load_scenario
from sim_target.amplifier import AmpState
from sim_target.errors import FaultSpecError
from sim_target.faults import describe, parse_fault
from tests.emu_support import MS, LockStep, Snapshot, variant

OK, REPEATED, BAD_CRC, WRONG_DLC, JUMP = (
    FrameStatus.OK,
    FrameStatus.REPEATED_COUNTER,
    FrameStatus.BAD_CRC,
    FrameStatus.WRONG_DLC,
    FrameStatus.COUNTER_JUMP,
)
IDS = {"position": 0x110, "pressure": 0x111, "valve_status": 0x120}


def fault(kind: str, target: str = "all", **fields: float) -> FaultSpec:
    return FaultSpec(kind=kind, target=target, **fields)


def run(
    base: Scenario, faults: list[FaultSpec], cycles: int = 120, *, monitor: bool = False
) -> tuple[list[Snapshot], list[dict[str, float]], LockStep]:
    """Lock-step run with the amplifier enabled and a steady command: (measurements, truths, rig); with
    ``monitor``, ``rig.seen`` holds every frame on the channel."""
    scenario = variant(base, noise=Noise(), faults=faults, status_rate=1000.0)
    rig = LockStep(scenario, monitor=monitor, start_latched=False)
    ms, truths = [], []
    for _ in range(cycles):
        ms.append(rig.cycle(0.8))
        truths.append(rig.emulator.truth.as_dict())
    rig.seen = rig.frames() if monitor else []
    rig.close()
    return ms, truths, rig


def test_drop_makes_the_position_stale_then_a_counter_jump(realistic: Scenario) -> None:
    ms, _, rig = run(realistic, [fault("drop", "position", at=0.05, duration=0.02)])
    assert all(m.position.age_ns == 0 and m.position.valid for m in ms[:50])
    assert [ms[k].position.age_ns for k in (50, 60, 69)] == [1 * MS, 11 * MS, 20 * MS]
    assert all(m.pressure.age_ns == 0 for m in ms)
    assert ms[70].position.status is JUMP and not ms[70].position.valid  # 20 frames lost > E2EMaxLostFrames
    assert ms[71].position.valid
    assert rig.emulator.transmitters[0].dropped == 20 and rig.emulator.faults.faults[0].hits == 20


def test_drop_with_probability_loses_about_that_share(realistic: Scenario) -> None:
    ms, _, rig = run(realistic, [fault("drop", "position", at=0.0, probability=0.5)], cycles=2000)
    dropped = rig.emulator.transmitters[0].dropped
    assert 850 < dropped < 1150
    assert sum(m.position.lost for m in ms) > 200  # the driver infers the losses from the counter
    assert max(m.position.age_ns for m in ms) >= 2 * MS


def test_delay_holds_frames_back_the_daemon_sees_the_gap(realistic: Scenario) -> None:
    ms, truths, rig = run(realistic, [fault("delay", "position", at=0.05, duration=0.1, delay=0.01)], cycles=130)
    assert [ms[k].position.age_ns for k in (50, 59)] == [1 * MS, 10 * MS]  # nothing new for 10 ms
    assert ms[60].position.age_ns == 0  # then the frame sampled at 50 ms arrives
    assert ms[60].position.y == pytest.approx(truths[50]["y"], abs=0.5e-7)
    assert ms[60].position.y != pytest.approx(truths[60]["y"], abs=1e-6)
    assert rig.emulator.outbox.held_peak == 10


def test_freeze_repeats_payload_and_counter(realistic: Scenario) -> None:
    ms, _, rig = run(realistic, [fault("freeze", "position", at=0.05, duration=0.02)])
    frozen_value = ms[49].position.y
    for m in ms[50:70]:
        assert m.position.status is REPEATED and not m.position.valid
        assert m.position.y == frozen_value
    assert ms[70].position.status is OK and ms[70].position.valid  # resumes in sequence
    assert rig.emulator.transmitters[0].frozen == 20


@pytest.mark.parametrize(("kind", "status"), [("corrupt_crc", BAD_CRC), ("wrong_dlc", WRONG_DLC)])
def test_corrupted_frames_show_their_status(realistic: Scenario, kind: str, status: FrameStatus) -> None:
    ms, _, rig = run(realistic, [fault(kind, "pressure", at=0.05, duration=0.01)])
    assert all(m.pressure.status is status and not m.pressure.valid for m in ms[50:60])
    assert all(m.position.valid for m in ms)
    assert rig.driver.stats.rx_bad[status] == 10


def test_silent_node_goes_stale_and_resumes_in_sequence(realistic: Scenario) -> None:
    ms, _, _ = run(realistic, [fault("silent", "position", at=0.05, duration=0.03)])
    assert ms[79].position.age_ns == 30 * MS
    assert ms[80].position.status is OK and ms[80].position.valid and ms[80].position.lost == 0


def test_silent_from_the_start_never_gives_a_sample(realistic: Scenario) -> None:
    ms, _, _ = run(realistic, [fault("silent", "valve_status")], cycles=20)
    assert all(m.amp.age_ns == NO_SAMPLE_AGE_NS and m.amp.state == -1 for m in ms)


def test_error_frames_put_the_daemon_error_passive(realistic: Scenario) -> None:
    ms, _, rig = run(realistic, [fault("error_frames", at=0.05, duration=0.05, period=0.01)])
    assert all(m.bus_state is BusState.ACTIVE for m in ms[:50])
    assert all(m.bus_state is BusState.ERROR_PASSIVE for m in ms[50:100])
    assert all(m.bus_state is BusState.ACTIVE for m in ms[100:])
    stats = rig.driver.stats
    assert stats.error_passive_events == 1
    assert stats.error_frames == 2 + 4 + 1  # warning + passive, bus errors at 60/70/80/90 ms, back to active
    assert all(m.position.valid for m in ms)  # error passive still communicates


def test_bus_off_reports_bus_off_silences_the_bus_and_the_amplifier_latches(realistic: Scenario) -> None:
    ms, truths, rig = run(realistic, [fault("bus_off", at=0.05, duration=0.02)])
    assert all(m.bus_state is BusState.BUS_OFF for m in ms[50:70])
    assert all(m.bus_state is BusState.ACTIVE for m in ms[70:])
    assert ms[69].position.age_ns == ms[69].pressure.age_ns == 20 * MS  # nothing arrives while bus-off
    assert rig.driver.stats.bus_off_events == 1
    # the commands sent meanwhile never reached the amplifier: its watchdog latched
    assert rig.emulator.amplifier.trips == 1 and truths[60]["u_amp"] == 0.0
    assert ms[80].amp.state == AmpState.WATCHDOG_LATCHED
    assert rig.emulator.stats.commands_in_bus_off == 20


def test_offsets_shift_the_readings(realistic: Scenario) -> None:
    faults = [fault("offset", "position", at=0.05, duration=0.02, value=1e-3)]
    faults.append(fault("offset", "pressure", at=0.05, duration=0.02, value=2e5))
    ms, truths, _ = run(realistic, faults)
    for k in (40, 49, 70, 90):
        assert ms[k].position.y == pytest.approx(truths[k]["y"], abs=1e-7)
    for k in range(50, 70):
        assert ms[k].position.y - truths[k]["y"] == pytest.approx(1e-3, abs=1e-7)
        assert ms[k].pressure.p1 - truths[k]["p1"] == pytest.approx(2e5, abs=600.0)  # P1 only, 1 kPa resolution
        assert ms[k].pressure.p2 == pytest.approx(truths[k]["p2"], abs=600.0)


@pytest.mark.parametrize(("period", "spiked"), [(0.0, [50]), (0.01, [50, 60, 70, 80])])
def test_spikes_hit_one_sample_each(realistic: Scenario, period: float, spiked: list[int]) -> None:
    ms, truths, _ = run(realistic, [fault("spike", "position", at=0.05, duration=0.035, value=5e-3, period=period)])
    hits = [k for k, m in enumerate(ms) if abs(m.position.y - truths[k]["y"]) > 1e-3]
    assert hits == spiked
    assert all(ms[k].position.valid for k in spiked)  # a spike is a plausible frame: only its value tells


def test_target_all_acts_on_every_message(realistic: Scenario) -> None:
    ms, _, _ = run(realistic, [fault("freeze", at=0.05, duration=0.01)])
    for m in ms[50:60]:
        assert m.position.status is m.pressure.status is m.amp.status is REPEATED


def test_faults_of_the_shipped_fault_scenario_all_show(realistic: Scenario) -> None:
    scenario = load_scenario("faults")
    with LockStep(scenario) as rig:
        rig.rearm()
        states: Counter[BusState] = Counter()
        for _ in range(12_000):
            m = rig.cycle(0.2)
            states[m.bus_state] += 1
            if m.amp.state == AmpState.WATCHDOG_LATCHED:
                rig.rearm()
        emu, stats = rig.emulator, rig.driver.stats
    assert all(f["frames"] + f["error_frames"] > 0 for f in emu.faults.summary()), emu.faults.summary()
    bad = stats.rx_bad
    assert bad[FrameStatus.BAD_CRC] > 0 and bad[FrameStatus.WRONG_DLC] > 0 and bad[FrameStatus.REPEATED_COUNTER] > 0
    # error passive twice: the error_frames fault, and on the way to bus-off (warning, passive, bus-off)
    assert stats.error_passive_events == 2 and stats.bus_off_events == 1
    assert states[BusState.ERROR_PASSIVE] == 200 and states[BusState.BUS_OFF] == 20
    assert emu.amplifier.trips == 1  # the bus-off


window_kinds = st.sampled_from(["drop", "silent", "corrupt_crc", "wrong_dlc", "freeze"])


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    kind=window_kinds,
    target=st.sampled_from(["position", "pressure", "valve_status", "all"]),
    at_us=st.integers(min_value=0, max_value=150_000),
    duration_us=st.integers(min_value=0, max_value=150_000),
)
def test_fault_windows_act_on_exactly_the_frames_inside(
    realistic: Scenario, kind: str, target: str, at_us: int, duration_us: int
) -> None:
    spec = fault(kind, target, at=at_us * 1e-6, duration=duration_us * 1e-6)
    cycles = 150
    inside = [at_us <= k * 1000 < (at_us + duration_us if duration_us else 10**12) for k in range(cycles)]
    n_in = sum(inside)
    ms, _, rig = run(realistic, [spec], cycles=cycles, monitor=True)
    seen = Counter(msg.arbitration_id for msg in rig.seen if not msg.is_error_frame and msg.arbitration_id != 0x100)
    targets = list(IDS) if target == "all" else [target]
    bad = rig.driver.stats.rx_bad
    for name, ident in IDS.items():
        hit = name in targets
        if kind in ("drop", "silent") or (kind == "freeze" and inside[0]):
            assert seen[ident] == cycles - (n_in if hit else 0), name
        else:
            assert seen[ident] == cycles, name
        tx = rig.emulator.transmitters[list(IDS).index(name)]
        assert tx.sent + tx.dropped + tx.suppressed + tx.failed == cycles  # every instant accounted for
    expected_status = {"corrupt_crc": BAD_CRC, "wrong_dlc": WRONG_DLC, "freeze": REPEATED}.get(kind)
    if expected_status is not None and not (kind == "freeze" and inside[0]):
        assert bad[expected_status] == n_in * len(targets)
    assert len(ms) == cycles  # nothing raised into the caller


@pytest.mark.parametrize(
    "text",
    [
        "drop:position:at=2:duration=0.1:probability=0.5",
        "bus_off:at=1:duration=0.05",
        "spike:pressure:at=3:value=2e+06:period=0.25",
        "delay:valve_status:delay=0.02",
        "error_frames:period=0.01",
    ],
)
def test_fault_syntax_round_trips(text: str) -> None:
    assert describe(parse_fault(text)) == text


@pytest.mark.parametrize(
    ("text", "named"),
    [
        ("", "missing the kind"),
        ("explode:position", "kind 'explode' is not one of"),
        ("drop:positon", "target = 'positon'"),
        ("drop:position:at=soon", "at = 'soon' is not a number"),
        ("drop:position:at=-1", "at = -1.0: out of range"),
        ("drop:position:probability=2", "probability = 2.0: out of range"),
        ("drop:position:whence=1", "unknown key 'whence'"),
        ("drop:position:at", "'at' is not KEY=VALUE"),
        ("drop:position:at=1:at=2", "at is given twice"),
        ("drop:position:at=nan", "at = 'nan' is not a finite number"),
        ("freeze:position:probability=0.5", "freeze does not draw per frame"),
        ("delay:position", "a delay fault needs a delay"),
        ("drop:position:delay=0.1", "only the kind 'delay' uses it"),
        ("offset:position", "offset needs a finite, non-zero value"),
        ("offset:valve_status:value=1", "expected 'position' or 'pressure'"),
        ("bus_off:position", "bus_off acts on the whole bus"),
        ("drop:position:period=1", "only spike and error_frames use it"),
        ("drop:position:value=3", "only offset and spike use it"),
    ],
)
def test_bad_fault_syntax_names_the_bad_part(text: str, named: str) -> None:
    with pytest.raises(FaultSpecError, match=named.replace("(", r"\(").replace(".", r"\.")) as err:
        parse_fault(text)
    assert "--fault" in str(err.value)


def test_a_bad_fault_of_a_scenario_is_refused_naming_its_index(realistic: Scenario) -> None:
    faults = [fault("drop", "position"), fault("offset", "all", value=1.0)]
    with pytest.raises(FaultSpecError, match=r"faults\[1\] \(offset\): target = 'all'"):
        LockStep(variant(realistic, faults=faults))


def test_readings_beyond_the_encodable_range_are_clamped_and_flagged(realistic: Scenario) -> None:
    faults = [fault("offset", "position", at=0.02, duration=0.01, value=1.0)]
    faults.append(fault("offset", "pressure", at=0.02, duration=0.01, value=50e6))
    ms, _, _ = run(realistic, faults, cycles=40)
    for m in ms[20:30]:
        assert m.position.y == 0.5 and m.position.sensor == 1 and not m.position.valid
        assert m.pressure.p1 == 40e6 and m.pressure.sensor == 1 and not m.pressure.valid
    assert ms[30].position.valid and ms[30].pressure.valid
