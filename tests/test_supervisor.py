"""The supervisor's lifecycle and every trip, on an injected clock."""

from __future__ import annotations

import math

import pytest

from drivers.base import Measurement
from hild.daemon.config import SafetyConfig
from hild.daemon.supervisor import AmpState, BusState, Fault, State, Supervisor

PERIOD = 1e-3
NS = 1_000_000  # one cycle in ns
LIMITS = SafetyConfig()


class Rig:
    """Good inputs, one cycle at a time, in one Measurement reused as the driver does; tests spoil one input and
    watch the supervisor."""

    def __init__(self, limits: SafetyConfig = LIMITS) -> None:
        self.sup = Supervisor(limits, PERIOD, overrun_streak_trip=5)
        self.measurement = Measurement()
        self.now = 0
        self.inputs = dict(
            position=0.0,
            p1=5e6,
            p2=5e6,
            position_age_ns=200_000,
            pressure_age_ns=300_000,
            sensor_fault=False,
            bad_frames=0,
            bus_state=BusState.ACTIVE,
            amp_state=AmpState.DISABLED,
            amp_age_ns=2 * NS,
            overrun_streak=0,
            truncated=False,
            implausible=0,
            y_rejected=math.nan,
            pressure_implausible=0,
            p1_rejected=math.nan,
        )

    def cycle(self, **changes: object) -> bool:
        self.now += NS
        args = {**self.inputs, **changes}
        m = self.measurement
        m.position.y, m.pressure.p1, m.pressure.p2 = args["position"], args["p1"], args["p2"]  # type: ignore[assignment]
        m.position.age_ns, m.pressure.age_ns = args["position_age_ns"], args["pressure_age_ns"]  # type: ignore[assignment]
        m.position.sensor = int(bool(args["sensor_fault"]))
        m.pressure.sensor = 0
        m.bad = args["bad_frames"]  # type: ignore[assignment]
        m.bus_state = args["bus_state"]  # type: ignore[assignment]
        m.amp.state, m.amp.age_ns = args["amp_state"], args["amp_age_ns"]  # type: ignore[assignment]
        m.truncated = bool(args["truncated"])
        # An implausible sample as IODriver.read leaves it: counted, its value in *_rejected, the held one kept.
        m.implausible = m.position.implausible = int(args["implausible"])  # type: ignore[call-overload]
        m.position.y_rejected = args["y_rejected"]  # type: ignore[assignment]
        m.pressure.implausible = int(args["pressure_implausible"])  # type: ignore[call-overload]
        m.pressure.p1_rejected, m.pressure.p2_rejected = args["p1_rejected"], args["p2"]  # type: ignore[assignment]
        m.implausible += m.pressure.implausible
        return self.sup.check(self.now, m, args["overrun_streak"])  # type: ignore[arg-type]

    def to_active(self) -> None:
        for _ in range(LIMITS.ready_cycles):
            self.cycle()
        assert self.sup.state is State.READY
        self.sup.request_start()
        assert self.cycle()
        self.inputs["amp_state"] = AmpState.ENABLED
        assert self.sup.state is State.ACTIVE


def test_init_to_ready_needs_ready_cycles_of_good_inputs() -> None:
    r = Rig()
    for _ in range(LIMITS.ready_cycles - 1):
        assert not r.cycle()
    r.cycle(position_age_ns=10**12)  # one stale cycle restarts the count
    for _ in range(LIMITS.ready_cycles - 1):
        r.cycle()
    assert r.sup.state is State.INIT
    r.cycle()
    assert r.sup.state is State.READY
    assert [e.state for e in r.sup.take_events()] == [State.READY]


def test_ready_waits_for_a_start_request_then_activates_once() -> None:
    r = Rig()
    for _ in range(LIMITS.ready_cycles + 10):
        assert not r.cycle()
    assert r.sup.state is State.READY
    r.sup.request_start()
    assert r.cycle()
    assert r.sup.just_activated and r.sup.arming
    assert r.cycle(amp_state=AmpState.ENABLED)
    assert not r.sup.just_activated


TRIPS = [
    (dict(position_age_ns=LIMITS.stale_cycles * NS + 1), Fault.POSITION_STALE),
    (dict(pressure_age_ns=LIMITS.stale_cycles * NS + 1), Fault.PRESSURE_STALE),
    (dict(sensor_fault=True), Fault.SENSOR_FAULT),
    (dict(bus_state=BusState.BUS_OFF), Fault.BUS_OFF),
    (dict(bus_state=BusState.ERROR_PASSIVE), Fault.BUS_ERROR_PASSIVE),
    (dict(position=LIMITS.position_max + 1e-6), Fault.POSITION_LIMIT),
    (dict(p1=LIMITS.pressure_max + 1.0), Fault.PRESSURE_LIMIT),
    (dict(p1=9.7e6, p2=0.0), Fault.NONE),  # P_L = 9.7 MPa < 9.8: fine
    (dict(amp_state=AmpState.WATCHDOG_LATCHED), Fault.AMP_WATCHDOG),
    (dict(amp_state=AmpState.FAULT), Fault.AMP_FAULT),
    (dict(amp_age_ns=int(LIMITS.amp_status_timeout * 1e9) + 1), Fault.AMP_STATUS_STALE),
    (dict(overrun_streak=5), Fault.OVERRUN_STREAK),
    (dict(bad_frames=LIMITS.e2e_errors + 1), Fault.E2E_ERRORS),
]


@pytest.mark.parametrize(("bad", "fault"), TRIPS)
def test_each_input_trip_latches_with_its_reason(bad: dict, fault: Fault) -> None:
    r = Rig()
    r.to_active()
    for _ in range(60):  # past the arming window
        assert r.cycle()
    r.sup.take_events()
    allowed = r.cycle(**bad)
    if fault is Fault.NONE:
        assert allowed and r.sup.state is State.ACTIVE
        return
    assert not allowed
    assert r.sup.state is State.FAULT and r.sup.fault is fault
    (ev,) = r.sup.take_events()
    assert ev.fault is fault and ev.reason and ev.previous is State.ACTIVE
    for _ in range(100):  # good inputs again: still latched
        assert not r.cycle()
    assert r.sup.state is State.FAULT and r.sup.fault is fault


def test_the_amplifier_may_report_its_old_latch_while_arming() -> None:
    r = Rig()
    r.to_active()
    for _ in range(r.sup.arm_cycles - 1):
        assert r.cycle(amp_state=AmpState.WATCHDOG_LATCHED)
    assert r.cycle(amp_state=AmpState.ENABLED)


def test_an_amplifier_that_never_enables_trips() -> None:
    r = Rig()
    r.to_active()
    r.inputs["amp_state"] = AmpState.DISABLED
    for _ in range(r.sup.arm_cycles + 1):
        r.cycle()
    assert r.sup.fault is Fault.AMP_NOT_ENABLED


def test_e2e_errors_count_within_a_sliding_window() -> None:
    lim = SafetyConfig(e2e_errors=3, e2e_window=10)
    r = Rig(lim)
    r.to_active()
    for _ in range(5):  # 3 bad frames every 10 cycles stays at the limit, never above
        r.cycle(bad_frames=3)
        for _ in range(9):
            assert r.cycle()
    assert r.sup.state is State.ACTIVE
    r.cycle(bad_frames=2)
    r.cycle(bad_frames=2)
    assert r.sup.fault is Fault.E2E_ERRORS


def test_reset_goes_back_through_init_and_needs_a_new_start() -> None:
    r = Rig()
    r.to_active()
    r.cycle(sensor_fault=True)
    assert r.sup.state is State.FAULT
    r.sup.request_reset()
    assert not r.cycle()
    assert r.sup.state is State.INIT and r.sup.fault is Fault.NONE
    r.inputs["amp_state"] = AmpState.DISABLED
    for _ in range(LIMITS.ready_cycles + 5):
        assert not r.cycle()
    assert r.sup.state is State.READY


def test_stop_wins_from_any_state() -> None:
    for make_state in ("init", "active", "fault"):
        r = Rig()
        if make_state != "init":
            r.to_active()
        if make_state == "fault":
            r.cycle(bus_state=BusState.BUS_OFF)
        r.sup.request_stop()
        assert not r.cycle()
        assert r.sup.state is State.STOPPED
        r.sup.request_reset()
        assert not r.cycle()
        assert r.sup.state is State.STOPPED


def _active_rig(**limits: object) -> Rig:
    r = Rig(SafetyConfig(**limits))
    r.to_active()
    return r


def test_shape_clamps_magnitude_and_slew() -> None:
    r = _active_rig(command_limit=5.0, command_rate_limit=1000.0)  # 1 V per cycle
    sup = r.sup
    assert sup.shape(0.5, 0.0, 0.0, r.now) == 0.5
    assert sup.shape(9.0, 0.0, 0.0, r.now) == pytest.approx(1.5)  # slew
    for _ in range(5):
        u = sup.shape(9.0, 0.0, 0.0, r.now)
    assert u == 5.0  # magnitude


def test_sustained_saturation_trips() -> None:
    r = _active_rig(saturation_cycles=10, command_rate_limit=1e6)
    for _ in range(9):
        assert r.sup.shape(-20.0, 0.0, 0.0, r.now) == -10.0
    assert r.sup.shape(-20.0, 0.0, 0.0, r.now) == 0.0
    assert r.sup.fault is Fault.COMMAND_SATURATED


def test_following_error_trips_after_its_cycles() -> None:
    r = _active_rig(following_error=0.001, following_error_cycles=3)
    r.sup.shape(0.1, 0.0015, 0.0, r.now)
    r.sup.shape(0.1, 0.0015, 0.0, r.now)
    r.sup.shape(0.1, 0.0, 0.0, r.now)  # back inside: the count restarts
    r.sup.shape(0.1, 0.0015, 0.0, r.now)
    r.sup.shape(0.1, 0.0015, 0.0, r.now)
    assert r.sup.state is State.ACTIVE
    assert r.sup.shape(0.1, 0.0015, 0.0, r.now) == 0.0
    assert r.sup.fault is Fault.FOLLOWING_ERROR
    assert "1.500 mm" in r.sup.reason


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_output_trips(bad: float) -> None:
    r = _active_rig()
    assert r.sup.shape(bad, 0.0, 0.0, r.now) == 0.0
    assert r.sup.fault is Fault.NONFINITE_OUTPUT


def test_send_failures_in_a_row_trip() -> None:
    r = _active_rig(send_failures=3)
    r.sup.sent(False, r.now)
    r.sup.sent(False, r.now)
    r.sup.sent(True, r.now)
    r.sup.sent(False, r.now)
    r.sup.sent(False, r.now)
    assert r.sup.state is State.ACTIVE
    r.sup.sent(False, r.now)
    assert r.sup.fault is Fault.SEND_FAILURES


def test_a_fault_latched_by_a_previous_run_holds_until_reset() -> None:
    r = Rig()
    r.sup.latch_from_previous_run("position limit", 0)
    for _ in range(50):
        assert not r.cycle()
    assert r.sup.fault is Fault.LATCHED_BEFORE_START and "position limit" in r.sup.reason


def test_a_reset_before_a_trip_is_not_remembered() -> None:
    """A stray SIGUSR1 while nothing is latched must not clear the next trip a cycle later."""
    r = Rig()
    r.to_active()
    assert r.sup.request_reset() is False  # nothing latched: not taken
    r.cycle(sensor_fault=True)
    assert r.sup.state is State.FAULT
    for _ in range(50):
        assert not r.cycle()
    assert r.sup.state is State.FAULT and r.sup.fault is Fault.SENSOR_FAULT
    assert r.sup.request_reset() is True  # latched: taken, once
    r.cycle()
    assert r.sup.state is State.INIT


def test_a_start_requested_just_before_a_trip_is_not_remembered_past_the_reset() -> None:
    """A start asked for in READY and tripped before it was taken (a sensor fault in the next cycle): the reset
    leads to READY and stays there; only a new start goes ACTIVE."""
    r = Rig()
    for _ in range(LIMITS.ready_cycles):
        r.cycle()
    assert r.sup.state is State.READY
    r.sup.request_start()
    assert not r.cycle(sensor_fault=True)
    assert r.sup.state is State.FAULT
    assert r.sup.request_reset() is True
    for _ in range(LIMITS.ready_cycles + 50):
        assert not r.cycle()
    assert r.sup.state is State.READY
    r.sup.request_start()
    assert r.cycle() and r.sup.state is State.ACTIVE


@pytest.mark.parametrize("timeout_s", [0.05, 0.2])
def test_the_arm_window_is_the_amplifier_status_timeout(timeout_s: float) -> None:
    """The enable round trip may take amp_status_timeout (the status rate and the bus): not a fixed 50 ms."""
    r = Rig(LIMITS.replace(amp_status_timeout=timeout_s))
    assert r.sup.arm_cycles == round(timeout_s / PERIOD)
    r.to_active()
    r.inputs["amp_state"] = AmpState.DISABLED
    for _ in range(r.sup.arm_cycles):
        assert r.cycle()  # still arming
    r.cycle()
    assert r.sup.fault is Fault.AMP_NOT_ENABLED
    assert f"{timeout_s * 1e3:.0f} ms" in r.sup.reason and "amp_status_timeout" in r.sup.reason


def test_nan_pressure_trips_pressure_limit() -> None:
    # Every comparison with NaN is False: "p1 > pmax" let it pass; the check is now written so that it fails.
    r = Rig()
    r.to_active()
    assert not r.cycle(p1=math.nan)
    assert r.sup.fault is Fault.PRESSURE_LIMIT and "nan" in r.sup.reason


@pytest.mark.parametrize(
    ("changes", "fault"),
    [
        (dict(implausible=1, y_rejected=LIMITS.position_max + 0.01), Fault.POSITION_LIMIT),
        (dict(implausible=1, y_rejected=math.nan), Fault.POSITION_LIMIT),
        (dict(pressure_implausible=1, p1_rejected=math.nan), Fault.PRESSURE_LIMIT),
        (dict(pressure_implausible=1, p1_rejected=LIMITS.pressure_max + 1.0), Fault.PRESSURE_LIMIT),
    ],
)
def test_a_rejected_sample_beyond_the_limits_trips_at_once(changes: dict, fault: Fault) -> None:
    # The driver holds the previous value, but a reading beyond the limits (or not a number) is not waited out.
    r = Rig()
    r.to_active()
    assert not r.cycle(**changes)
    assert r.sup.fault is fault, r.sup.reason


def test_a_streak_of_implausible_samples_trips_and_one_does_not() -> None:
    r = Rig()
    r.to_active()
    for _ in range(60):
        assert r.cycle()
    for _ in range(3):  # isolated ones, between good cycles, are counted by the driver, not tripped
        assert r.cycle(implausible=1, y_rejected=0.02)
        assert r.cycle()
    for _ in range(LIMITS.implausible_cycles - 1):
        assert r.cycle(implausible=1, y_rejected=0.02)
    assert not r.cycle(implausible=1, y_rejected=-0.02)
    assert r.sup.fault is Fault.IMPLAUSIBLE_SAMPLE
    assert f"{LIMITS.implausible_cycles} cycles in a row" in r.sup.reason and "implausible_cycles" in r.sup.reason


def test_truncated_drains_trip_rx_backlog_after_truncated_cycles_in_a_row() -> None:
    r = Rig()
    for _ in range(LIMITS.truncated_cycles - 1):  # also before READY: a flooded queue is no way to start
        r.cycle(truncated=True)
    r.cycle()  # one complete drain restarts the count
    assert r.sup.state is not State.FAULT
    for _ in range(LIMITS.truncated_cycles - 1):
        r.cycle(truncated=True)
    assert r.sup.state is not State.FAULT
    r.cycle(truncated=True)
    assert r.sup.fault is Fault.RX_BACKLOG and "safety.truncated_cycles" in r.sup.reason


@pytest.mark.parametrize("y", [LIMITS.position_max + 1e-3, LIMITS.position_min - 1e-3, math.nan])
def test_a_reset_outside_the_limits_latches_again_from_init_and_never_reports_ready(y: float) -> None:
    """After a reset the piston may have drifted beyond the limits: INIT -> FAULT POSITION_LIMIT, not READY."""
    r = Rig()
    r.to_active()
    r.sup.trip(Fault.OPERATOR_ABORT, "abort", r.now)
    r.sup.take_events()
    assert r.sup.request_reset()
    for _ in range(LIMITS.ready_cycles + 5):
        assert not r.cycle(position=y)
    events = r.sup.take_events()
    assert [(e.previous, e.state) for e in events] == [(State.FAULT, State.INIT), (State.INIT, State.FAULT)]
    assert r.sup.fault is Fault.POSITION_LIMIT and "not ready" in r.sup.reason
