"""The power unit's and the rig I/O node's messages on the daemon's side: the driver's inputs ``hpu`` and
``rig_io`` read from the inputs table, the power-unit request sent on its cycle, and hostile frames of the new
messages refused with their reason while the sample keeps its last good values."""

from __future__ import annotations

import math
from typing import Any

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers import crc
from drivers.can_config import CanConfig
from drivers.can_driver import CanDriver
from drivers.codec import FrameStatus, MessageCodec
from drivers.errors import DriverOperationError, EncodeError
from drivers.signals import INPUTS
from drivers.states import ContactState, HpuFault, HpuLevel, HpuState
from tests.test_driver import MS, PROTOCOL, FakeRig, ListDriver, channel, driver, new_channel, rig  # noqa: F401

NEW = ("RIG_IO", "HPU_REQUEST", "HPU_STATUS")
CODECS = [PROTOCOL[name] for name in NEW]


def test_the_inputs_table_declares_the_station_inputs() -> None:
    by_name = {i.name: i for i in INPUTS}
    assert by_name["rig_io"].message == "RIG_IO" and by_name["hpu"].message == "HPU_STATUS"
    fields = ["estop_closed", "guard_closed", "hpu_ready", "spare", "sensor"]
    assert [s.field for s in by_name["rig_io"].signals] == fields
    assert [s.field for s in by_name["hpu"].signals] == ["supply", "state", "ready", "fault"]
    # before any frame: every contact open, no state, no pressure
    assert [s.initial for s in by_name["rig_io"].signals] == [0, 0, 0, 0, 0]
    assert [s.initial for s in by_name["hpu"].signals] == [0.0, -1, 0, 0]


def test_before_any_frame_the_chain_reads_open_and_stale(driver: CanDriver) -> None:
    m = driver.read(5 * MS)
    assert (m.rig_io.estop_closed, m.rig_io.guard_closed, m.rig_io.valid) == (ContactState.OPEN, 0, False)
    assert m.rig_io.age_ns > 10**15 and (m.hpu.state, m.hpu.supply, m.hpu.valid) == (-1, 0.0, False)


def test_the_driver_decodes_rig_io_and_hpu_status(driver: CanDriver, rig: FakeRig) -> None:
    rig.send("RIG_IO", 1, 1, 1, 0b1010, 0)
    rig.send("HPU_STATUS", 21.0e6, int(HpuState.HIGH), 1, 0)
    m = driver.read(5 * MS)
    assert (m.rig_io.estop_closed, m.rig_io.guard_closed, m.rig_io.hpu_ready, m.rig_io.spare) == (1, 1, 1, 10)
    assert m.rig_io.valid and m.rig_io.status is FrameStatus.OK and m.rig_io.age_ns == 0
    assert (m.hpu.supply, m.hpu.state, m.hpu.ready, m.hpu.fault) == (21.0e6, HpuState.HIGH, 1, 0) and m.hpu.valid
    rig.send("RIG_IO", 0, 1, 0, 0, 0)
    rig.send("HPU_STATUS", 0.0, int(HpuState.FAULT), 0, int(HpuFault.WATCHDOG | HpuFault.EXTERNAL))
    m = driver.read(15 * MS)
    assert (m.rig_io.estop_closed, m.rig_io.hpu_ready) == (0, 0) and m.rig_io.valid  # open is a valid reading
    assert (m.hpu.state, m.hpu.fault) == (HpuState.FAULT, 3)
    rig.send("RIG_IO", 1, 1, 1, 0, 1)  # the node's own self-check failed
    m = driver.read(25 * MS)
    assert m.rig_io.sensor == 1 and not m.rig_io.valid
    m = driver.read(60 * MS)
    assert m.rig_io.age_ns == 35 * MS and m.hpu.age_ns == 45 * MS  # staleness is the caller's limit on age_ns


HOSTILE: list[tuple[str, Any, FrameStatus]] = [
    ("short", lambda c, good: good[:-1], FrameStatus.WRONG_DLC),
    ("long", lambda c, good: good + b"\x00", FrameStatus.WRONG_DLC),
    ("empty", lambda c, good: b"", FrameStatus.WRONG_DLC),
    ("eight bytes", lambda c, good: bytes(8), FrameStatus.WRONG_DLC),
    ("bad CRC", lambda c, good: good[:-1] + bytes((good[-1] ^ 0x80,)), FrameStatus.BAD_CRC),
    ("a payload bit flipped", lambda c, good: bytes((good[0] ^ 1,)) + good[1:], FrameStatus.BAD_CRC),
]


def _with_crc(codec: MessageCodec, payload: bytes) -> bytes:
    return payload + bytes((crc.e2e_crc(codec.frame_id, payload),))


OUT_OF_RANGE: list[tuple[str, bytes]] = [
    # HPU_State 6 and 15, HPU_Supply 40.001 MPa and 65.535 MPa (raw), IO_Status 2 and 15; each with counter 5
    ("HPU_STATUS", bytes((0, 0, 6, 0x50))),
    ("HPU_STATUS", bytes((0, 0, 15, 0x50))),
    ("HPU_STATUS", (40001).to_bytes(2, "little") + bytes((3, 0x50))),
    ("HPU_STATUS", b"\xff\xff" + bytes((3, 0x50))),
    ("RIG_IO", bytes((7, 0x52))),
    ("RIG_IO", bytes((7, 0x5F))),
]


@pytest.mark.parametrize("name", ["RIG_IO", "HPU_STATUS"])
@pytest.mark.parametrize(("label", "mangle", "status"), HOSTILE, ids=[h[0] for h in HOSTILE])
def test_hostile_frames_are_refused_with_their_reason_and_keep_the_last_good_sample(
    driver: CanDriver, rig: FakeRig, name: str, label: str, mangle: Any, status: FrameStatus
) -> None:
    good_values = (1, 1, 1, 3, 0) if name == "RIG_IO" else (12.0e6, int(HpuState.HIGH), 1, 0)
    rig.send(name, *good_values)
    sample = driver.read(MS).rig_io if name == "RIG_IO" else driver.read(MS).hpu
    kept = tuple(getattr(sample, s.field) for s in sample.spec.signals)
    bad = mangle(PROTOCOL[name], rig.frame(name, *good_values))
    rig.raw(PROTOCOL[name].frame_id, bad)
    m = driver.read(2 * MS)
    sample = m.rig_io if name == "RIG_IO" else m.hpu
    assert (sample.status, sample.valid, sample.bad, m.bad) == (status, False, 1, 1), label
    assert tuple(getattr(sample, s.field) for s in sample.spec.signals) == kept
    assert driver.stats.rx_bad[status] == 1


@pytest.mark.parametrize(("name", "payload"), OUT_OF_RANGE)
def test_out_of_range_values_with_a_good_crc_are_refused(
    driver: CanDriver, rig: FakeRig, name: str, payload: bytes
) -> None:
    rig.raw(PROTOCOL[name].frame_id, _with_crc(PROTOCOL[name], payload))
    m = driver.read(MS)
    sample = m.rig_io if name == "RIG_IO" else m.hpu
    assert (sample.status, sample.valid, sample.has_sample) == (FrameStatus.OUT_OF_RANGE, False, False)
    assert sample.state == -1 if name == "HPU_STATUS" else sample.estop_closed == 0  # nothing taken


@pytest.mark.parametrize("name", ["RIG_IO", "HPU_STATUS"])
def test_a_frozen_or_jumping_counter_is_refused(driver: CanDriver, rig: FakeRig, name: str) -> None:
    values = (1, 1, 1, 0, 0) if name == "RIG_IO" else (3.0e6, int(HpuState.LOW), 1, 0)
    rig.send(name, *values, counter=4)
    driver.read(MS)
    rig.send(name, *values, counter=4)  # a stale (repeated) frame
    m = driver.read(11 * MS)
    sample = m.rig_io if name == "RIG_IO" else m.hpu
    assert (sample.status, sample.valid, sample.age_ns) == (FrameStatus.REPEATED_COUNTER, False, 10 * MS)
    rig.send(name, *values, counter=12)  # 7 frames lost: more than E2EMaxLostFrames
    m = driver.read(21 * MS)
    assert (sample.status, sample.valid) == (FrameStatus.COUNTER_JUMP, False)


@pytest.mark.parametrize("name", ["RIG_IO", "HPU_STATUS"])
def test_extended_and_remote_frames_on_the_new_ids_are_not_inputs(driver: CanDriver, rig: FakeRig, name: str) -> None:
    data = rig.frame(name, *((1, 1, 1, 0, 0) if name == "RIG_IO" else (3.0e6, 2, 1, 0)))
    fid = PROTOCOL[name].frame_id
    rig.raw(fid, data, is_extended_id=True)
    rig.raw(fid, b"", is_remote_frame=True, dlc=len(data))
    m = driver.read(MS)
    sample = m.rig_io if name == "RIG_IO" else m.hpu
    assert not sample.has_sample and driver.stats.rx_bad[FrameStatus.UNKNOWN_ID] == 2


@settings(max_examples=300)
@given(st.sampled_from(["RIG_IO", "HPU_STATUS"]), st.binary(min_size=0, max_size=8), st.booleans())
def test_any_bytes_on_the_new_ids_never_raise_and_only_in_range_values_are_taken(
    name: str, payload: bytes, with_crc: bool
) -> None:
    ch = new_channel()
    node = FakeRig(ch)
    drv = CanDriver(CanConfig(channel=ch), PROTOCOL, rx_clock=lambda: 0.0)
    drv.open()
    try:
        codec = PROTOCOL[name]
        data = _with_crc(codec, payload[: codec.dlc - 1].ljust(codec.dlc - 1, b"\0")) if with_crc else payload
        node.raw(codec.frame_id, data)
        m = drv.read(MS)
        sample = m.rig_io if name == "RIG_IO" else m.hpu
        if sample.status is FrameStatus.OK:
            for sig, s in zip(codec.layout.signals, sample.spec.signals, strict=True):
                value = getattr(sample, s.field)
                assert math.isfinite(value) and sig.minimum <= value <= sig.maximum
        else:
            assert not sample.has_sample
    finally:
        drv.close()
        node.bus.shutdown()


# -- codecs of the new messages ----------------------------------------------------------------------------


def _values(codec: MessageCodec) -> st.SearchStrategy[tuple[Any, ...]]:
    return st.tuples(
        *(
            st.integers(int(s.minimum), int(s.maximum)) if s.identity else st.floats(s.minimum, s.maximum)
            for s in codec.layout.signals
        )
    )


@st.composite
def _case(draw: st.DrawFn) -> tuple[MessageCodec, int, tuple[Any, ...]]:
    codec = draw(st.sampled_from(CODECS))
    return codec, draw(st.integers(0, 15)), draw(_values(codec))


@settings(max_examples=400)
@given(_case())
def test_new_messages_round_trip_within_half_a_step_and_agree_with_cantools(
    case: tuple[MessageCodec, int, tuple[Any, ...]],
) -> None:
    codec, counter, values = case
    frame = codec.pack(counter, *values)
    status, got_counter, got = codec.unpack(frame)
    assert (status, got_counter, len(frame)) == (FrameStatus.OK, counter, codec.dlc)
    for sig, v, g in zip(codec.layout.signals, values, got, strict=True):
        assert abs(g - v) <= sig.factor / 2 + 1e-9 * abs(v)
    message = PROTOCOL.database.get_message_by_name(codec.name)
    decoded = message.decode(frame, scaling=True, decode_choices=False)
    for sig_name, g in zip(codec.signal_names, got, strict=True):
        assert decoded[sig_name] == pytest.approx(g)


@given(st.sampled_from(CODECS), st.integers(0, 15), st.sampled_from([math.nan, math.inf, -math.inf, -1.0, 1e12]))
def test_new_messages_refuse_non_finite_and_out_of_range_values_naming_the_signal(
    codec: MessageCodec, counter: int, bad: float
) -> None:
    good = [s.minimum for s in codec.layout.signals]
    for i, sig in enumerate(codec.layout.signals):
        values = list(good)
        values[i] = bad
        if sig.minimum <= bad <= sig.maximum:
            continue
        with pytest.raises(EncodeError, match=f"message '{codec.name}', signal '{sig.name}'"):
            codec.pack(counter, *values)


# -- the power-unit request -------------------------------------------------------------------------------


def _requests(rig: FakeRig) -> list[int]:
    out = []
    for msg in rig.received():
        if msg.arbitration_id == PROTOCOL["HPU_REQUEST"].frame_id:
            status, _, values = PROTOCOL["HPU_REQUEST"].unpack(bytes(msg.data))
            assert status is FrameStatus.OK
            out.append(values[0])
    return out


def test_the_request_goes_on_its_cycle_and_at_once_on_a_change(driver: CanDriver, rig: FakeRig) -> None:
    assert driver.hydraulics_level is None
    sent = []
    for k in range(40):  # 1 kHz, the loop calling every cycle
        level = HpuLevel.LOW if k < 25 else HpuLevel.HIGH
        assert driver.request_hydraulics(level, k * MS)
        sent.append(_requests(rig))
    got = [(k, v) for k, frames in enumerate(sent) for v in frames]
    assert got == [(0, 1), (10, 1), (20, 1), (25, 2), (35, 2)]
    assert driver.hydraulics_level == HpuLevel.HIGH
    assert driver.stats.tx_frames[PROTOCOL["HPU_REQUEST"].frame_id] == 5


@pytest.mark.parametrize("level", [3, -1, 255, True, False, 1.5, math.nan, math.inf, None, "1"])
def test_a_bad_level_is_refused_naming_the_signal_and_nothing_is_sent(
    driver: CanDriver, rig: FakeRig, level: Any
) -> None:
    with pytest.raises(EncodeError, match=r"HPUREQ_Level.*is not 0 \(OFF\), 1 \(LOW\) or 2 \(HIGH\)"):
        driver.request_hydraulics(level, 0)
    assert _requests(rig) == [] and driver.hydraulics_level is None


def test_close_sends_off_after_a_request_for_pressure(channel: str, rig: FakeRig) -> None:
    drv = CanDriver(CanConfig(channel=channel), PROTOCOL)
    drv.open()
    drv.request_hydraulics(HpuLevel.HIGH, 0)
    drv.close()
    assert _requests(rig) == [HpuLevel.HIGH, HpuLevel.OFF]


def test_close_sends_no_request_if_none_asked_for_pressure(channel: str, rig: FakeRig) -> None:
    for requests in ([], [HpuLevel.OFF]):
        drv = CanDriver(CanConfig(channel=channel), PROTOCOL)
        drv.open()
        for level in requests:
            drv.request_hydraulics(level, 0)
        drv.close()
        assert _requests(rig) == requests  # the valve's safe command only: the traffic of a rig without a unit


def test_close_sends_off_again_after_an_off_request_the_bus_refused(channel: str, rig: FakeRig) -> None:
    """The unit last heard HIGH: an OFF the bus refused is not an OFF it heard, so close sends OFF once more."""
    refusing = [False]

    def bus_factory(**kwargs: Any) -> can.BusABC:
        bus = can.Bus(**kwargs)
        send = bus.send

        def maybe(msg: can.Message, timeout: float | None = None) -> None:
            if refusing[0] and msg.arbitration_id == PROTOCOL["HPU_REQUEST"].frame_id:
                raise can.CanOperationError("transmit buffer full")
            send(msg, timeout)

        bus.send = maybe  # type: ignore[method-assign]
        return bus

    drv = CanDriver(CanConfig(channel=channel), PROTOCOL, bus_factory=bus_factory)
    drv.open()
    assert drv.request_hydraulics(HpuLevel.HIGH, 0)
    refusing[0] = True
    assert drv.request_hydraulics(HpuLevel.OFF, MS) is False  # counted, not queued
    refusing[0] = False
    drv.close()
    assert _requests(rig) == [HpuLevel.HIGH, HpuLevel.OFF]


def test_a_send_refusal_is_counted_not_raised(channel: str) -> None:
    class Refusing(can.BusABC):
        def __init__(self, **kwargs: Any) -> None:
            super().__init__(channel=kwargs.get("channel"))

        def send(self, msg: can.Message, timeout: float | None = None) -> None:
            raise can.CanOperationError("transmit buffer full")

        def _recv_internal(self, timeout: float | None) -> tuple[None, bool]:
            return None, False

    drv = CanDriver(CanConfig(channel=channel), PROTOCOL, bus_factory=Refusing)
    drv.open()
    assert drv.request_hydraulics(HpuLevel.LOW, 0) is False
    assert drv.request_hydraulics(HpuLevel.LOW, MS) is True  # not due: nothing to send
    assert drv.stats.tx_full == 1
    drv.close()


def test_a_driver_without_a_power_unit_says_so() -> None:
    with pytest.raises(DriverOperationError, match="ListDriver has no power unit"):
        ListDriver().request_hydraulics(HpuLevel.OFF, 0)
