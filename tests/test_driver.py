"""CanDriver on python-can's in-process ``virtual`` bus, against a fake rig node on the same channel."""

from __future__ import annotations

import errno
import itertools
import math
from collections.abc import Iterator
from typing import Any

import can
import pytest
from can.interfaces.virtual import VirtualBus
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers import crc
from drivers.base import NO_SAMPLE_AGE_NS, BusState, IODriver
from drivers.busload import BusLoad, frame_bits
from drivers.can_config import CanConfig
from drivers.can_driver import CanDriver
from drivers.codec import FrameStatus, Protocol
from drivers.e2e import E2ESender
from drivers.errors import DriverConfigError, DriverInitError, DriverOperationError, EncodeError, ProtocolError
from drivers.signals import Input, Signal
from tests.conftest import DBC_PATH
from tests.worker_support import hold_other_threads, release_other_threads

PROTOCOL = Protocol.load(DBC_PATH)
MS = 1_000_000
_channels = itertools.count()


def new_channel() -> str:
    return f"test-driver-{next(_channels)}"


class FakeRig:
    """The sensor node and valve amplifier: sends sensor frames with its own alive counters.

    Its frames carry ``stamp`` [s] as their receive timestamp, and ``rx_now`` [s] is the receive clock the
    ``driver`` fixture reads (both 0 unless a test moves them): queue lags are the test's, not the host's."""

    def __init__(self, channel: str, rx_queue_size: int = 0) -> None:
        self.bus = VirtualBus(channel=channel, rx_queue_size=rx_queue_size, preserve_timestamps=True)
        self.alive = {name: E2ESender() for name in PROTOCOL}
        self.stamp = self.rx_now = 0.0

    def frame(self, name: str, *values: Any, counter: int | None = None) -> bytes:
        if counter is None:
            counter = self.alive[name].next()
        return PROTOCOL[name].pack(counter, *values)

    def send(self, name: str, *values: Any, counter: int | None = None) -> None:
        self.raw(PROTOCOL[name].frame_id, self.frame(name, *values, counter=counter))

    def raw(self, frame_id: int, data: bytes, **flags: Any) -> None:
        flags.setdefault("is_extended_id", False)
        self.bus.send(can.Message(arbitration_id=frame_id, data=data, timestamp=self.stamp, **flags))

    def error_frame(self, error_class: int, data1: int = 0) -> None:
        self.bus.send(
            can.Message(
                arbitration_id=error_class,
                is_error_frame=True,
                is_extended_id=False,
                data=bytes([0, data1, 0, 0, 0, 0, 0, 0]),
                timestamp=self.stamp,
            )
        )

    def received(self) -> list[can.Message]:
        out = []
        while (msg := self.bus.recv(0)) is not None:
            out.append(msg)
        return out


@pytest.fixture
def channel() -> str:
    return new_channel()


@pytest.fixture
def rig(channel: str) -> Iterator[FakeRig]:
    node = FakeRig(channel)
    yield node
    node.bus.shutdown()


@pytest.fixture
def driver(channel: str, rig: FakeRig) -> Iterator[CanDriver]:
    drv = CanDriver(CanConfig(channel=channel), PROTOCOL, rx_clock=lambda: rig.rx_now)
    drv.open()
    yield drv
    drv.close()


def send_all(rig: FakeRig, position: float = 0.0123, p1: float = 12.5e6, p2: float = 3.25e6) -> None:
    rig.send("SENSOR_POSITION", position, 0)
    rig.send("SENSOR_PRESSURE", p1, p2, 0)
    rig.send("VALVE_STATUS", -1.5, 0, 1)


def test_round_trip_with_a_fake_sensor_node(driver: CanDriver, rig: FakeRig) -> None:
    send_all(rig)
    m = driver.read(5 * MS)
    assert m.position.y == pytest.approx(0.0123, abs=0.5e-7)
    assert (m.pressure.p1, m.pressure.p2) == (12.5e6, 3.25e6)
    assert (m.amp.state, m.amp.applied, m.amp.rx_errors) == (1, pytest.approx(-1.5), 0)
    assert m.position.valid and m.pressure.valid and m.amp.valid
    assert m.position.age_ns == m.pressure.age_ns == m.amp.age_ns == 0
    assert m.frames == 3 and m.overwritten == 0 and not m.truncated
    assert driver.stats.rx_frames == {0x110: 1, 0x111: 1, 0x120: 1}

    assert driver.write(2.5, True, now_ns=5 * MS)
    assert driver.write(-0.001, True, rearm=True, now_ns=6 * MS)
    sent = rig.received()
    decoded = [PROTOCOL.database.decode_message(msg.arbitration_id, msg.data) for msg in sent]
    assert [d["VALVE_Command"] for d in decoded] == [2.5, -0.001]
    assert [d["VALVE_Enable"] for d in decoded] == ["ENABLE", "ENABLE"]
    assert [d["VALVE_Rearm"] for d in decoded] == ["NO_REARM", "REARM"]
    assert [d["VALVE_Counter"] for d in decoded] == [0, 1]
    assert all(msg.data[-1] == crc.e2e_crc(0x100, bytes(msg.data[:-1])) for msg in sent)
    assert driver.stats.tx_frames == {0x100: 2}


def test_before_any_frame_nothing_is_valid(driver: CanDriver) -> None:
    m = driver.read(0)
    assert not (m.position.valid or m.pressure.valid or m.amp.valid)
    assert m.position.age_ns == m.pressure.age_ns == m.amp.age_ns == NO_SAMPLE_AGE_NS
    assert m.amp.state == -1 and m.frames == 0


def test_newest_sample_is_kept_and_overwritten_ones_counted(driver: CanDriver, rig: FakeRig) -> None:
    for position in (0.1, 0.2, 0.3):
        rig.send("SENSOR_POSITION", position, 0)
    m = driver.read(1 * MS)
    assert m.position.y == pytest.approx(0.3)
    assert m.overwritten == 2 and driver.stats.overwritten == 2
    rig.send("SENSOR_POSITION", 0.4, 0)
    assert driver.read(2 * MS).overwritten == 0


def test_age_grows_on_the_loop_clock_when_nothing_arrives(driver: CanDriver, rig: FakeRig) -> None:
    send_all(rig)
    driver.read(10 * MS)
    m = driver.read(17 * MS)
    assert m.position.age_ns == m.pressure.age_ns == m.amp.age_ns == 7 * MS
    assert m.position.y == pytest.approx(0.0123, abs=1e-7)  # the sample stays, its age tells it is stale
    assert m.frames == 0


def corrupted(data: bytes) -> bytes:
    out = bytearray(data)
    out[0] ^= 0x01
    return bytes(out)


def out_of_range_position(counter: int) -> bytes:
    x = (5_000_001 & 0xFFFFFF) | (counter << 28)
    payload = x.to_bytes(4, "little")
    return payload + bytes([crc.e2e_crc(0x110, payload)])


@pytest.mark.parametrize(
    ("kind", "expected"),
    [
        ("wrong_dlc", FrameStatus.WRONG_DLC),
        ("bad_crc", FrameStatus.BAD_CRC),
        ("out_of_range", FrameStatus.OUT_OF_RANGE),
        ("repeated", FrameStatus.REPEATED_COUNTER),
        ("jump", FrameStatus.COUNTER_JUMP),
    ],
)
def test_bad_position_frame_is_an_invalid_measurement(
    driver: CanDriver, rig: FakeRig, kind: str, expected: FrameStatus
) -> None:
    rig.send("SENSOR_POSITION", 0.05, 0)  # counter 0
    assert driver.read(1 * MS).position.valid
    bad = {
        "wrong_dlc": lambda: rig.frame("SENSOR_POSITION", 0.06, 0)[:4],
        "bad_crc": lambda: corrupted(rig.frame("SENSOR_POSITION", 0.06, 0)),
        "out_of_range": lambda: out_of_range_position(1),
        "repeated": lambda: rig.frame("SENSOR_POSITION", 0.06, 0, counter=0),
        "jump": lambda: rig.frame("SENSOR_POSITION", 0.06, 0, counter=9),
    }[kind]()
    rig.raw(0x110, bad)
    m = driver.read(2 * MS)
    assert m.position.status is expected
    assert not m.position.valid
    assert m.position.bad == 1
    assert m.position.y == pytest.approx(0.05)  # the last good sample is not replaced
    assert m.position.age_ns == 1 * MS
    assert driver.stats.rx_bad[expected] == 1
    assert m.pressure.status is FrameStatus.OK  # other inputs unaffected


def test_frames_outside_the_protocol_are_unknown_and_harmless(driver: CanDriver, rig: FakeRig) -> None:
    rig.raw(0x7FF, bytes(8))
    rig.raw(0x110, rig.frame("SENSOR_POSITION", 0.1, 0), is_extended_id=True)  # 29-bit, same number
    rig.raw(0x110, b"", is_remote_frame=True)
    rig.send("VALVE_COMMAND", 1.0, 1, 0)  # another node commanding the valve
    m = driver.read(1 * MS)
    assert m.frames == 4 and not m.position.valid
    assert driver.stats.rx_bad[FrameStatus.UNKNOWN_ID] == 3
    assert driver.stats.foreign_frames == 1


def test_lost_frames_within_the_bound_are_ok_but_counted(driver: CanDriver, rig: FakeRig) -> None:
    rig.send("SENSOR_POSITION", 0.1, 0, counter=4)
    rig.send("SENSOR_POSITION", 0.2, 0, counter=7)  # 5 and 6 lost: E2EMaxLostFrames = 2
    m = driver.read(1 * MS)
    assert m.position.valid and m.position.y == pytest.approx(0.2)
    assert m.position.lost == 2 and driver.stats.lost_frames == 2
    assert driver.read(2 * MS).position.lost == 0


def test_sensor_fault_makes_the_sample_invalid(driver: CanDriver, rig: FakeRig) -> None:
    rig.send("SENSOR_POSITION", 0.1, 1)
    rig.send("SENSOR_PRESSURE", 1e6, 1e6, 1)
    m = driver.read(1 * MS)
    assert m.position.status is FrameStatus.OK and m.position.sensor == 1 and not m.position.valid
    assert m.pressure.sensor == 1 and not m.pressure.valid


@pytest.mark.parametrize(
    ("frames", "expected"),
    [
        ([(0x004, 0x10)], BusState.ERROR_PASSIVE),  # CRTL, RX passive
        ([(0x004, 0x20)], BusState.ERROR_PASSIVE),  # CRTL, TX passive
        ([(0x040, 0)], BusState.BUS_OFF),
        ([(0x040, 0), (0x100, 0)], BusState.ACTIVE),  # bus-off, then restarted
        ([(0x004, 0x20), (0x004, 0x40)], BusState.ACTIVE),  # passive, then back to active
        # passive, then down to warning: error-active again (the kernel's frame names the new state only)
        ([(0x004, 0x20), (0x004, 0x08)], BusState.ACTIVE),
        ([(0x004, 0x10), (0x004, 0x04)], BusState.ACTIVE),
        ([(0x004, 0x10), (0x004, 0x24)], BusState.ERROR_PASSIVE),  # RX warning, TX still passive
        ([(0x004, 0x08)], BusState.ACTIVE),  # TX warning only
        ([(0x008, 0)], BusState.ACTIVE),  # protocol error only
    ],
)
def test_error_frames_set_the_bus_state(
    driver: CanDriver, rig: FakeRig, frames: list[tuple[int, int]], expected: BusState
) -> None:
    for error_class, data1 in frames:
        rig.error_frame(error_class, data1)
    m = driver.read(1 * MS)
    assert m.bus_state is expected and driver.stats.bus_state is expected
    assert driver.stats.error_frames == len(frames)
    assert driver.stats.rx_frames == {}  # error frames are not data frames


def test_bus_off_and_passive_entries_and_overflows_are_counted(driver: CanDriver, rig: FakeRig) -> None:
    rig.error_frame(0x004, 0x20)
    rig.error_frame(0x040)
    rig.error_frame(0x004, 0x01)  # RX overflow
    driver.read(1 * MS)
    stats = driver.stats
    assert (stats.error_passive_events, stats.bus_off_events, stats.controller_overflows) == (1, 1, 1)
    assert stats.bus_state is BusState.BUS_OFF


class RefusingBus(VirtualBus):
    """A virtual bus whose send fails the way SocketCAN does."""

    error: can.CanError = can.CanOperationError(
        "Failed to transmit: No buffer space available", errno.ENOBUFS
    )

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        raise self.error


@pytest.mark.parametrize(
    ("error", "counter"),
    [
        (can.CanOperationError("Failed to transmit: No buffer space available", errno.ENOBUFS), "enobufs"),
        (can.CanOperationError("Transmit buffer full"), "tx_full"),
        (can.CanTimeoutError("timed out"), "tx_full"),
        (can.CanOperationError("Failed to transmit: Network is down", errno.ENETDOWN), "tx_errors"),
        (OSError(errno.ENOBUFS, "No buffer space available"), "enobufs"),
    ],
)
def test_send_errors_are_counted_not_raised(channel: str, error: Exception, counter: str) -> None:
    class Bus(RefusingBus):
        pass

    Bus.error = error  # type: ignore[assignment]
    drv = CanDriver(CanConfig(channel=channel), PROTOCOL, bus_factory=lambda **kw: Bus(channel=kw["channel"]))
    with drv:
        assert drv.write(1.0, True, now_ns=0) is False
        assert drv.heartbeat(2, 0, 10.0, now_ns=0) is False
        assert getattr(drv.stats, counter) == 2
        assert drv.stats.tx_frames == {}
    assert getattr(drv.stats, counter) == 3  # the safe command on close was refused too


def test_a_full_receiver_queue_refuses_the_send(channel: str) -> None:
    amp = FakeRig(channel, rx_queue_size=16)
    with CanDriver(CanConfig(channel=channel), PROTOCOL) as drv:
        results = [drv.write(0.1, True, now_ns=i * MS) for i in range(20)]
        assert results == [True] * 16 + [False] * 4
        assert drv.stats.tx_full == 4 and drv.stats.tx_frames == {0x100: 16}
    amp.bus.shutdown()


def test_out_of_range_command_raises_encode_error(driver: CanDriver) -> None:
    with pytest.raises(EncodeError, match=r"VALVE_Command.*above the maximum 10 V"):
        driver.write(10.5, True, now_ns=0)
    with pytest.raises(EncodeError, match="not finite"):
        driver.write(float("nan"), True, now_ns=0)
    assert driver.stats.tx_frames == {}


def test_heartbeat_at_its_cycle_without_catching_up(driver: CanDriver, rig: FakeRig) -> None:
    calls = [0, 1, 9, 10, 15, 20, 75, 76, 85, 86]
    for t in calls:
        assert driver.heartbeat(2, 7, 33.4, now_ns=t * MS)
    sent = rig.received()
    decoded = [PROTOCOL.database.decode_message(m.arbitration_id, m.data, decode_choices=False) for m in sent]
    assert len(sent) == 5  # at 0, 10, 20, 75 (late: one frame, not five), 85
    assert [d["HB_Counter"] for d in decoded] == [0, 1, 2, 3, 4]
    assert decoded[0] == {
        "HB_Fault": 7,
        "HB_BusLoad": 33,
        "HB_State": 2,
        "HB_Counter": 0,
        "HB_CRC": sent[0].data[-1],
    }


def test_a_change_of_state_or_fault_is_sent_at_once_and_restarts_the_cycle(driver: CanDriver, rig: FakeRig) -> None:
    """A trip, or the STOPPED of the way out, is told when it happens, not up to a heartbeat cycle later."""
    calls = [(0, 2, 0), (3, 4, 0), (10, 4, 0), (13, 4, 0), (14, 4, 9), (20, 4, 9), (24, 4, 9), (25, 1, 9)]
    for t, state, fault in calls:
        assert driver.heartbeat(state, fault, 0.0, now_ns=t * MS)
    decoded = [PROTOCOL.database.decode_message(m.arbitration_id, m.data, decode_choices=False) for m in rig.received()]
    assert [(d["HB_State"], d["HB_Fault"]) for d in decoded] == [(2, 0), (4, 0), (4, 0), (4, 9), (4, 9), (1, 9)]
    assert [d["HB_Counter"] for d in decoded] == [0, 1, 2, 3, 4, 5]  # at 0, 3, 13, 14, 24, 25


@pytest.mark.parametrize(
    ("load", "sent"), [(-3.0, 0), (100.4, 100), (250.0, 100), (float("nan"), 100), (math.inf, 100), (-math.inf, 0)]
)
def test_heartbeat_bus_load_saturates(driver: CanDriver, rig: FakeRig, load: float, sent: int) -> None:
    driver.heartbeat(1, 0, load, now_ns=0)
    (msg,) = rig.received()
    assert PROTOCOL.database.decode_message(0x130, msg.data)["HB_BusLoad"] == sent


def test_read_is_bounded_per_call(channel: str, rig: FakeRig) -> None:
    with CanDriver(CanConfig(channel=channel, max_frames_per_read=10), PROTOCOL) as drv:
        for i in range(25):
            rig.send("SENSOR_POSITION", i * 1e-3, 0)
        first = drv.read(1 * MS)
        assert first.frames == 10 and first.truncated and first.position.y == pytest.approx(9e-3)
        assert (drv.read(2 * MS).frames, drv.read(3 * MS).frames) == (10, 5)
        assert drv.stats.truncated_reads == 2
        assert drv.read(4 * MS).position.y == pytest.approx(24e-3)


def test_bus_load_counts_bits_of_frames_sent_and_received(driver: CanDriver, rig: FakeRig) -> None:
    driver.read(0)  # starts the window
    for cycle in range(10):
        send_all(rig)
        driver.read(cycle * MS)
        driver.write(0.0, False, now_ns=cycle * MS)
    load = driver.bus_load(10 * MS)  # 10 ms window
    per_cycle = 87 + 95 + 87 + 79  # position, pressure, status (DLC 5, 6, 5) in, command (DLC 4) out
    assert load.bits_per_s == pytest.approx(10 * per_cycle / 0.010)
    assert load.nominal == pytest.approx(10 * per_cycle / 0.010 / 1e6)
    assert driver.bus_load(20 * MS).bits_per_s == 0.0


def test_close_is_idempotent_and_sends_the_safe_command(channel: str, rig: FakeRig) -> None:
    drv = CanDriver(CanConfig(channel=channel), PROTOCOL)
    drv.open()
    drv.write(3.0, True, now_ns=0)
    drv.close()
    drv.close()
    sent = [PROTOCOL.database.decode_message(m.arbitration_id, m.data) for m in rig.received()]
    assert len(sent) == 2
    assert sent[-1]["VALVE_Command"] == 0.0 and sent[-1]["VALVE_Enable"] == "DISABLE"
    with pytest.raises(DriverOperationError, match="closed"):
        drv.read(0)
    with pytest.raises(DriverOperationError, match="closed"):
        drv.write(0.0, False, now_ns=0)
    with pytest.raises(DriverOperationError, match="closed"):
        drv.open()


def test_context_manager_opens_and_closes(channel: str, rig: FakeRig) -> None:
    with CanDriver(CanConfig(channel=channel), PROTOCOL) as drv:
        assert drv.is_open
    assert not drv.is_open
    (msg,) = rig.received()
    assert PROTOCOL.database.decode_message(0x100, msg.data)["VALVE_Enable"] == "DISABLE"


def test_not_open_driver_refuses_io(channel: str) -> None:
    drv = CanDriver(CanConfig(channel=channel), PROTOCOL)
    with pytest.raises(DriverOperationError, match="not open"):
        drv.read(0)
    drv.close()  # closing a never-opened driver is fine


def test_unknown_interface_is_an_init_error(channel: str) -> None:
    drv = CanDriver(CanConfig(interface="no-such-interface", channel=channel), PROTOCOL)
    with pytest.raises(DriverInitError, match="no-such-interface") as info:
        drv.open()
    assert isinstance(info.value.__cause__, NotImplementedError)  # python-can: unknown interface


def test_socketcan_gets_kernel_filters_for_exactly_the_receive_ids(channel: str) -> None:
    seen: dict[str, Any] = {}

    def factory(**kwargs: Any) -> can.BusABC:
        seen.update(kwargs)
        return VirtualBus(channel=channel)

    with CanDriver(CanConfig(interface="socketcan", channel="can0"), PROTOCOL, bus_factory=factory):
        pass
    assert seen["ignore_config"] is True and seen["interface"] == "socketcan" and seen["channel"] == "can0"
    assert seen["can_filters"] == [
        {"can_id": i, "can_mask": 0x7FF, "extended": False} for i in (0x110, 0x111, 0x112, 0x120, 0x128, 0x148)
    ]
    assert "rx_queue_size" not in seen and "ignore_rx_error_frames" not in seen


def test_virtual_gets_a_bounded_queue_and_no_filters(channel: str) -> None:
    kwargs = CanDriver(CanConfig(channel=channel, rx_queue_size=64), PROTOCOL).bus_kwargs()
    assert kwargs["rx_queue_size"] == 64 and kwargs["ignore_config"] is True
    assert "can_filters" not in kwargs


@pytest.mark.parametrize(
    ("table", "match"),
    [
        ({"bitrate": 123_456}, "bitrate = 123456"),
        ({"rx_queue_size": 0}, "rx_queue_size"),
        ({"max_frames_per_read": 1}, "max_frames_per_read"),
        ({"max_lost_frames": 15}, "max_lost_frames"),
        ({"interface": ""}, "interface"),
        ({"bus_options": {"can_filters": []}}, "can_filters"),
        ({"bitrat": 500_000}, r"unknown key.*bitrat"),
    ],
)
def test_bad_config_is_refused_with_key_and_value(table: dict[str, Any], match: str) -> None:
    with pytest.raises(DriverConfigError, match=match):
        CanConfig.from_mapping(table)


def test_dbc_without_the_signals_the_driver_maps_is_refused(tmp_path: Any) -> None:
    path = tmp_path / "renamed.dbc"
    path.write_text(DBC_PATH.read_text().replace("POS_Status", "POS_Health"))
    with pytest.raises(DriverConfigError, match="SENSOR_POSITION"):
        CanDriver(CanConfig(channel=new_channel()), Protocol.load(path))


frames_strategy = st.lists(
    st.tuples(
        st.sampled_from([0x100, 0x110, 0x111, 0x120, 0x130, 0x000, 0x7FF]),
        st.binary(max_size=8),
        st.booleans(),  # keep a correct CRC on it
    ),
    max_size=40,
)


@settings(max_examples=60, deadline=None)
@given(frames_strategy)
def test_any_frame_sequence_never_raises_and_valid_means_ok(frames: list[tuple[int, bytes, bool]]) -> None:
    channel = new_channel()
    rig = FakeRig(channel)
    try:
        with CanDriver(CanConfig(channel=channel), PROTOCOL) as drv:
            for frame_id, data, fix_crc in frames:
                if fix_crc and data:
                    data = data[:-1] + bytes([crc.e2e_crc(frame_id, data[:-1])])
                rig.raw(frame_id, data)
            m = drv.read(1 * MS)
            assert m.frames == len(frames)
            assert sum(drv.stats.rx_frames.values()) == len(frames)
            for valid, status in (
                (m.position.valid, m.position.status),
                (m.pressure.valid, m.pressure.status),
                (m.amp.valid, m.amp.status),
            ):
                assert not valid or status is FrameStatus.OK
            accepted = m.position.bad + m.pressure.bad + m.amp.bad + m.overwritten
            assert accepted <= len(frames)
    finally:
        rig.bus.shutdown()


def test_config_names_the_dbc(channel: str, rig: FakeRig) -> None:
    config = CanConfig.from_mapping({"channel": channel, "dbc": str(DBC_PATH), "max_lost_frames": 0})
    with CanDriver(config) as drv:
        rig.send("SENSOR_POSITION", 0.1, 0, counter=1)
        rig.send("SENSOR_POSITION", 0.1, 0, counter=3)  # one lost: a jump with max_lost_frames = 0
        assert drv.read(0).position.status is FrameStatus.COUNTER_JUMP
    with pytest.raises(DriverConfigError, match="dbc"):
        CanConfig(dbc=3)  # type: ignore[arg-type]


def test_default_dbc_is_found_through_the_config_dir(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("HILD_CONFIG_DIR", str(DBC_PATH.parent))
    from hild.paths import shipped_dbc

    assert set(Protocol.load(shipped_dbc())) == set(PROTOCOL)


def test_driver_without_a_protocol_or_dbc_is_refused() -> None:
    with pytest.raises(ProtocolError, match="needs a protocol"):
        CanDriver(CanConfig(channel=new_channel()))


def test_heartbeat_sends_the_measured_bus_load_when_none_is_given(driver: CanDriver, rig: FakeRig) -> None:
    """HB_BusLoad carries what this node sent and received since the previous heartbeat (it was always 0)."""
    driver.read(0)
    assert driver.heartbeat(2, 0, None, now_ns=0)  # the first one at once: an empty window, 0 %
    for cycle in range(1, 11):
        send_all(rig)
        driver.read(cycle * MS)
        driver.write(0.0, False, now_ns=cycle * MS)
    assert driver.heartbeat(2, 0, None, now_ns=10 * MS)
    hb = [m for m in rig.received() if m.arbitration_id == 0x130]
    first, second = (PROTOCOL.database.decode_message(0x130, m.data)["HB_BusLoad"] for m in hb)
    hb_bits = frame_bits(PROTOCOL["HILD_HEARTBEAT"].dlc)
    per_cycle = 87 + 95 + 87 + 79  # position, pressure, status in, command out
    assert first == 0
    assert second == round((10 * per_cycle + hb_bits) / 0.010 / 1e6 * 100) == 36  # 35.6 %


class ListDriver(IODriver):
    """A driver that only does IO, as the base class asks: frames from a list, reported to ``_arrived``."""

    def __init__(self) -> None:
        super().__init__()
        self.pending: list[tuple[str, FrameStatus, int, float]] = []

    def _open(self) -> None:
        pass  # no interface to acquire

    def _close(self) -> None:
        pass  # nothing to release

    def _read_frames(self, now_ns: int) -> tuple[int, bool]:
        m = self.measurement
        for which, status, lost, value in self.pending:
            sample = m.position if which == "pos" else m.pressure
            if status is FrameStatus.OK:
                if which == "pos":
                    m.position.y = value
                else:
                    m.pressure.p1 = m.pressure.p2 = value
            self._arrived(sample, status, lost, now_ns)
        n = len(self.pending)
        self.pending = []
        return n, False

    def write(self, command_v: float, enable: bool, rearm: bool = False, *, now_ns: int) -> bool:
        return True

    def heartbeat(self, state: int, fault: int, bus_load: float, now_ns: int) -> bool:
        return True

    def bus_load(self, now_ns: int) -> BusLoad:
        return BusLoad(0.0, 0.0, 500e3)


def test_the_base_class_owns_ages_validity_and_counts_for_any_driver() -> None:
    drv = ListDriver()
    m = drv.read(0)
    assert m.position.age_ns == NO_SAMPLE_AGE_NS and not m.position.valid and m.frames == 0
    ok, crc_bad = FrameStatus.OK, FrameStatus.BAD_CRC
    drv.pending = [("pos", ok, 0, 0.1), ("pos", ok, 2, 0.2), ("pres", crc_bad, 0, 9.0)]
    assert drv.read(5 * MS) is m  # one Measurement, updated in place
    assert (m.position.y, m.position.valid, m.position.age_ns, m.position.lost) == (0.2, True, 0, 2)
    assert m.position.overwritten == 1 == m.overwritten and m.frames == 3
    assert (m.pressure.status, m.pressure.valid, m.pressure.bad, m.bad) == (crc_bad, False, 1, 1)
    assert math.isnan(m.pressure.p1)  # a bad frame's values never land
    assert drv.stats.rx_bad[crc_bad] == 1 and drv.stats.lost_frames == 2 and drv.stats.overwritten == 1
    m = drv.read(8 * MS)
    assert (m.position.age_ns, m.position.valid, m.position.lost, m.position.overwritten) == (3 * MS, True, 0, 0)
    assert m.bad == 0
    drv.measurement.position.sensor = 1  # a sensor reporting its own fault is not valid, whatever the frame
    assert not drv.read(9 * MS).position.valid


def test_a_read_allocates_nothing_that_stays(channel: str, rig: FakeRig) -> None:
    import gc
    import sys

    with CanDriver(CanConfig(channel=channel), PROTOCOL) as drv:
        m = drv.measurement
        samples = (m.position, m.pressure, m.amp)
        frames = [rig.frame("SENSOR_POSITION", k * 1e-6, 0) for k in range(16)]  # preallocated, one per counter
        pos_id = PROTOCOL["SENSOR_POSITION"].frame_id
        for k in range(100):
            rig.raw(pos_id, frames[k & 15])
            drv.read(k * MS)
        held = hold_other_threads()  # the count is the process's: no other thread's blocks in it
        gc.disable()
        try:
            grown = []
            for start in (100, 20_100):  # the first window includes python-can's one-time growth (~2000 blocks)
                before = sys.getallocatedblocks()
                for k in range(start, start + 20_000):
                    rig.raw(pos_id, frames[k & 15])
                    drv.read(k * MS)
                grown.append(sys.getallocatedblocks() - before)
        finally:
            release_other_threads(held)
            gc.enable()
        assert grown[1] < 50, f"{grown[1]} blocks more after another 20000 reads"
        assert m.position.valid and m.position.lost == 0 and drv.stats.rx_frames[pos_id] == 40_100
        assert drv.read(0) is m and (m.position, m.pressure, m.amp) == samples


# -- freshness from the frame, plausibility (issue 10: 2, 3) ---------------------------------------------------


def test_a_frame_that_waited_in_the_queue_is_as_old_as_its_receive_timestamp(driver: CanDriver, rig: FakeRig) -> None:
    rig.stamp = 100.000  # received at 100 s on the receive clock
    send_all(rig)
    rig.rx_now = 100.006  # read 6 ms later: it sat behind a flood
    m = driver.read(50 * MS)
    assert m.position.age_ns == m.pressure.age_ns == m.amp.age_ns == 6 * MS
    assert m.position.valid  # stale is the supervisor's call, on the age
    rig.stamp = rig.rx_now = 100.010
    send_all(rig)
    assert driver.read(54 * MS).position.age_ns == 0
    # A lag within rx_lag_floor (2 ms: the receive path's own latency) keeps the read's resolution.
    rig.stamp, rig.rx_now = 100.020, 100.0215
    send_all(rig)
    assert driver.read(64 * MS).position.age_ns == 0


def test_a_receive_timestamp_that_is_not_a_number_reads_as_stale(driver: CanDriver, rig: FakeRig) -> None:
    rig.stamp = math.nan
    send_all(rig)
    assert driver.read(10 * MS).position.age_ns >= 1000 * 10**9


def test_rx_lag_floor_is_checked() -> None:
    with pytest.raises(DriverConfigError, match="rx_lag_floor"):
        CanDriver(CanConfig(channel=new_channel()), PROTOCOL, rx_lag_floor=-1.0)


def test_an_implausible_position_is_held_counted_and_a_confirmed_step_accepted(driver: CanDriver, rig: FakeRig) -> None:
    # 1 m/s: 2 mm over the two periods credited
    driver.set_rates({"max_velocity": 1.0, "max_pressure_rate": 1e10}, 1e-3)
    t = 0
    for _ in range(3):
        t += MS
        send_all(rig, position=0.0)
        assert driver.read(t).implausible == 0
    t += MS
    send_all(rig, position=0.0399)  # a forged sample, inside every limit
    m = driver.read(t)
    assert (m.implausible, m.position.implausible, driver.stats.implausible) == (1, 1, 1)
    assert m.position.y == 0.0 and m.position.y_rejected == pytest.approx(0.0399) and m.position.age_ns == MS
    t += MS
    send_all(rig, position=0.0001)  # back where it was: plausible from the last accepted one
    m = driver.read(t)
    assert m.implausible == 0 and m.position.y == pytest.approx(0.0001) and m.position.age_ns == 0
    t += MS
    send_all(rig, position=0.0051)  # a real step: held once, accepted when the next sample confirms it
    assert driver.read(t).implausible == 1
    t += MS
    send_all(rig, position=0.0052)
    m = driver.read(t)
    assert m.implausible == 0 and m.position.y == pytest.approx(0.0052)


def test_a_pressure_jump_faster_than_the_oil_allows_is_held(driver: CanDriver, rig: FakeRig) -> None:
    driver.set_rates({"max_velocity": 1.0, "max_pressure_rate": 1e9}, 1e-3)  # 1 GPa/s: 2 MPa over two periods
    send_all(rig, p1=5e6, p2=5e6)
    driver.read(1 * MS)
    send_all(rig, p1=5.5e6, p2=4.5e6)
    assert driver.read(2 * MS).implausible == 0
    send_all(rig, p1=9.5e6, p2=4.5e6)
    m = driver.read(3 * MS)
    assert m.pressure.implausible == 1 and m.pressure.p1 == pytest.approx(5.5e6)
    assert m.pressure.p1_rejected == pytest.approx(9.5e6)


class _BareDriver(IODriver):
    """A driver whose bus is nothing: it opens, closes, writes and beats without a frame (what the read does
    with the values its subclass hands up is the test)."""

    def _open(self) -> None: ...
    def _close(self) -> None: ...

    def write(self, command_v: float, enable: bool, rearm: bool = False, *, now_ns: int) -> bool:
        return True

    def heartbeat(self, state: int, fault: int, bus_load: float | None, now_ns: int) -> bool:
        return True

    def bus_load(self, now_ns: int) -> BusLoad:
        return BusLoad(0.0, 0.0, 1.0)


class _NanDriver(_BareDriver):
    """Any driver that hands up a non-finite value: the base class's read rejects it."""

    def __init__(self) -> None:
        super().__init__()
        self.values = [(0.001, 5e6), (math.nan, 5e6), (0.001, math.nan), (0.001, math.inf)]

    def _read_frames(self, now_ns: int) -> tuple[int, bool]:
        y, p = self.values.pop(0)
        m = self.measurement
        m.position.y, m.pressure.p1, m.pressure.p2 = y, p, 5e6
        self._arrived(m.position, FrameStatus.OK, 0, now_ns)
        self._arrived(m.pressure, FrameStatus.OK, 0, now_ns)
        return 2, False


def test_non_finite_values_from_any_driver_are_rejected_without_bounds() -> None:
    drv = _NanDriver()  # no set_rates: no rate bound, but NaN and inf never pass
    assert drv.read(1 * MS).implausible == 0
    m = drv.read(2 * MS)
    assert m.position.implausible == 1 and m.position.y == 0.001 and math.isnan(m.position.y_rejected)
    m = drv.read(3 * MS)
    assert m.pressure.implausible == 1 and m.pressure.p1 == 5e6 and math.isnan(m.pressure.p1_rejected)
    m = drv.read(4 * MS)
    assert m.pressure.implausible == 1 and m.pressure.p1 == 5e6
    assert drv.stats.implausible == 3


class _TriDriver(_BareDriver):
    """A driver of one input with three rate-checked fields (the plausibility check's loop past its unrolled
    one- and two-field cases)."""

    TRI = Input("tri", "SENSOR_TRI", (Signal("a", "TRI_A", "r"), Signal("b", "TRI_B", "r"), Signal("c", "TRI_C", "r")))

    def __init__(self) -> None:
        super().__init__((self.TRI,))
        self.values: list[tuple[float, float, float]] = []

    def _read_frames(self, now_ns: int) -> tuple[int, bool]:
        s = self.measurement.tri
        s.a, s.b, s.c = self.values.pop(0)
        self._arrived(s, FrameStatus.OK, 0, now_ns)
        return 1, False


def test_an_input_of_three_rate_checked_fields_is_held_when_any_one_of_them_jumps() -> None:
    drv = _TriDriver()
    drv.set_rates({"r": 1000.0}, 1e-3)  # 1000 /s: 2 over the two periods credited
    drv.values = [(0.0, 0.0, 0.0), (1.0, 1.0, 1.0), (1.5, 1.5, 9.0), (2.0, 2.0, 2.0), (2.5, math.nan, 2.5)]
    for k, held in enumerate((False, False, True, False, True)):
        m = drv.read((k + 1) * MS)
        assert m.implausible == int(held), k
    tri = drv.measurement.tri
    assert (tri.a, tri.b, tri.c) == (2.0, 2.0, 2.0) and (tri.a_rejected, tri.c_rejected) == (2.5, 2.5)
    assert math.isnan(tri.b_rejected) and drv.stats.implausible == 2


def test_set_rates_checks_its_bounds() -> None:
    with pytest.raises(DriverOperationError, match="max_velocity"):
        _NanDriver().set_rates({"max_velocity": math.nan}, 1e-3)
    with pytest.raises(DriverOperationError, match="min_interval_s"):
        _NanDriver().set_rates({"max_velocity": 1.0}, 0.0)
