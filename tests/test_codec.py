"""The fast path: round trips, agreement with cantools, bad frames, strict encoding."""

from __future__ import annotations

import math
from typing import Any

import cantools
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers import crc
from drivers.codec import FrameStatus, MessageCodec, Protocol
from drivers.errors import DriverError, EncodeError
from drivers.layout import SignalLayout
from tests.conftest import DBC_PATH

PROTOCOL = Protocol.load(DBC_PATH)
NAMES = list(PROTOCOL)

#: Messages of 1 and 5 payload signals (the shipped ones have 2 and 3, which get unrolled functions): the fast
#: path's general loop, held to cantools by the same tests. Offsets, a 20-bit signed field, a full-range field.
OTHER_ARITIES = """VERSION ""
BU_: HILD RIG
BO_ 400 ONE_SIGNAL: 3 RIG
 SG_ ONE_Value : 0|12@1- (0.5,-3) [-1000|1000] "u" HILD
 SG_ ONE_Counter : 12|4@1+ (1,0) [0|15] "" HILD
 SG_ ONE_CRC : 16|8@1+ (1,0) [0|255] "" HILD
BO_ 401 FIVE_SIGNALS: 8 RIG
 SG_ F_A : 0|1@1+ (1,0) [0|1] "" HILD
 SG_ F_B : 1|7@1- (1,0) [-50|50] "" HILD
 SG_ F_C : 8|16@1+ (0.01,100) [100|700] "bar" HILD
 SG_ F_D : 24|20@1- (1E-005,0) [-5|5] "m" HILD
 SG_ F_E : 44|8@1+ (1,0) [0|255] "" HILD
 SG_ F_Counter : 52|4@1+ (1,0) [0|15] "" HILD
 SG_ F_CRC : 56|8@1+ (1,0) [0|255] "" HILD
BA_DEF_ BO_ "GenMsgCycleTime" INT 0 65535;
BA_DEF_ BO_ "E2EMaxLostFrames" INT 0 14;
BA_DEF_ SG_ "E2ESignal" ENUM "None","Counter","CRC";
BA_DEF_DEF_ "GenMsgCycleTime" 0;
BA_DEF_DEF_ "E2EMaxLostFrames" 2;
BA_DEF_DEF_ "E2ESignal" "None";
BA_ "GenMsgCycleTime" BO_ 400 10;
BA_ "GenMsgCycleTime" BO_ 401 10;
BA_ "E2ESignal" SG_ 400 ONE_Counter 1;
BA_ "E2ESignal" SG_ 400 ONE_CRC 2;
BA_ "E2ESignal" SG_ 401 F_Counter 1;
BA_ "E2ESignal" SG_ 401 F_CRC 2;
"""
OTHER = Protocol(cantools.database.load_string(OTHER_ARITIES, database_format="dbc", strict=True))
CODECS = [*PROTOCOL.values(), *OTHER.values()]
DATABASE = {id(codec): proto.database for proto in (PROTOCOL, OTHER) for codec in proto.values()}


def physical(sig: SignalLayout) -> st.SearchStrategy[float | int]:
    """Any value the signal's range allows (integers for identity signals)."""
    if sig.identity:
        return st.integers(int(sig.minimum), int(sig.maximum))
    return st.floats(sig.minimum, sig.maximum, allow_nan=False)


def values_of(codec: MessageCodec) -> st.SearchStrategy[tuple[Any, ...]]:
    return st.tuples(*(physical(sig) for sig in codec.layout.signals))


@st.composite
def message_and_values(draw: st.DrawFn) -> tuple[MessageCodec, int, tuple[Any, ...]]:
    codec = draw(st.sampled_from(CODECS))
    return codec, draw(st.integers(0, 15)), draw(values_of(codec))


@st.composite
def authentic_frame(draw: st.DrawFn) -> tuple[MessageCodec, bytes]:
    """Any payload bits with the right CRC: what a correct sender could put on the bus, in range or not."""
    codec = draw(st.sampled_from(CODECS))
    payload = draw(st.binary(min_size=codec.dlc - 1, max_size=codec.dlc - 1))
    return codec, payload + bytes([crc.e2e_crc(codec.frame_id, payload)])


def cantools_encode(codec: MessageCodec, counter: int, values: tuple[Any, ...], crc_value: int) -> bytes:
    message = DATABASE[id(codec)].get_message_by_name(codec.name)
    data = dict(zip(codec.signal_names, values, strict=True))
    data[codec.layout.counter_name] = counter
    data[codec.layout.crc_name] = crc_value
    return bytes(message.encode(data, strict=True))


@settings(max_examples=400)
@given(message_and_values())
def test_round_trip_within_half_a_step(case: tuple[MessageCodec, int, tuple[Any, ...]]) -> None:
    codec, counter, values = case
    frame = codec.pack(counter, *values)
    assert len(frame) == codec.dlc
    status, got_counter, decoded = codec.unpack(frame)
    assert status is FrameStatus.OK
    assert got_counter == counter
    for sig, sent, got in zip(codec.layout.signals, values, decoded, strict=True):
        assert abs(got - sent) <= sig.factor / 2 * (1 + 1e-9), sig.name
        assert type(got) is (int if sig.identity else float), sig.name


@settings(max_examples=400)
@given(message_and_values())
def test_pack_agrees_with_cantools_strict_encode(case: tuple[MessageCodec, int, tuple[Any, ...]]) -> None:
    codec, counter, values = case
    frame = codec.pack(counter, *values)
    reference = cantools_encode(codec, counter, values, crc_value=0)
    assert frame[:-1] == reference[:-1]
    assert frame[-1] == crc.e2e_crc(codec.frame_id, reference[:-1])
    assert frame == cantools_encode(codec, counter, values, crc_value=frame[-1])


@settings(max_examples=600)
@given(authentic_frame())
def test_decode_agrees_with_cantools_decode(case: tuple[MessageCodec, bytes]) -> None:
    codec, frame = case
    reference = DATABASE[id(codec)].decode_message(codec.frame_id, frame, decode_choices=False)
    status, counter, values = codec.unpack(frame)
    assert counter == reference[codec.layout.counter_name]
    in_range = all(sig.encode_min <= reference[sig.name] <= sig.encode_max for sig in codec.layout.signals)
    if in_range:
        assert status is FrameStatus.OK
        assert values == tuple(reference[name] for name in codec.signal_names)
    else:
        assert status is FrameStatus.OUT_OF_RANGE
        assert values == ()


@pytest.mark.parametrize("name", NAMES)
def test_range_limits_encode_and_decode_ok(name: str) -> None:
    codec = PROTOCOL[name]
    for pick in (lambda s: s.minimum, lambda s: s.maximum):
        values = tuple(pick(sig) for sig in codec.layout.signals)
        status, _, decoded = codec.unpack(codec.pack(15, *values))
        assert status is FrameStatus.OK
        assert decoded == pytest.approx(values, abs=1e-12)


@given(authentic_frame(), st.data())
def test_wrong_dlc_is_reported(case: tuple[MessageCodec, bytes], data: st.DataObject) -> None:
    codec, frame = case
    length = data.draw(st.integers(0, 8).filter(lambda n: n != codec.dlc))
    wrong = (frame + bytes(8))[:length]
    buf = codec.new_buffer()
    assert codec.decode_into(wrong, buf) is FrameStatus.WRONG_DLC
    assert buf[-1] == -1 and all(math.isnan(x) for x in buf[:-1])  # nothing written


@given(authentic_frame(), st.integers(0, 63))
def test_any_single_bit_flip_is_a_bad_crc(case: tuple[MessageCodec, bytes], bit: int) -> None:
    codec, frame = case
    bit %= 8 * codec.dlc
    flipped = bytearray(frame)
    flipped[bit // 8] ^= 1 << (bit % 8)
    buf = codec.new_buffer()
    assert codec.decode_into(flipped, buf) is FrameStatus.BAD_CRC
    assert buf[-1] == -1  # nothing written


def frame_from_raw(codec: MessageCodec, raw: dict[str, int]) -> bytes:
    """A frame with the given raw field values (missing ones 0) and a correct CRC."""
    x = 0
    for sig in codec.layout.signals:
        x |= (raw.get(sig.name, 0) & ((1 << sig.length) - 1)) << sig.start
    x |= raw.get(codec.layout.counter_name, 0) << codec.layout.counter_start
    payload = x.to_bytes(codec.dlc - 1, "little")
    return payload + bytes([crc.e2e_crc(codec.frame_id, payload)])


OUT_OF_RANGE_RAW = [
    ("VALVE_COMMAND", "VALVE_Command", 10001),
    ("VALVE_COMMAND", "VALVE_Command", -10001),
    ("SENSOR_POSITION", "POS_Position", 5_000_001),
    ("SENSOR_POSITION", "POS_Position", -5_000_001),
    ("SENSOR_POSITION", "POS_Status", 2),
    ("SENSOR_PRESSURE", "PRES_P1", 40001),
    ("SENSOR_PRESSURE", "PRES_P2", 65535),
    ("SENSOR_PRESSURE", "PRES_Status", 15),
    ("SENSOR_FORCE", "FORCE_Force", 1_500_001),
    ("SENSOR_FORCE", "FORCE_Force", -1_500_001),
    ("SENSOR_FORCE", "FORCE_Force", -(1 << 23)),
    ("SENSOR_FORCE", "FORCE_Status", 2),
    ("VALVE_STATUS", "AMP_Applied", -32768),
    ("VALVE_STATUS", "AMP_State", 4),
    ("HILD_HEARTBEAT", "HB_BusLoad", 101),
    ("HILD_HEARTBEAT", "HB_State", 5),
    ("RIG_IO", "IO_Status", 2),
    ("RIG_IO", "IO_Status", 15),
    ("HPU_REQUEST", "HPUREQ_Level", 3),
    ("HPU_REQUEST", "HPUREQ_Level", 15),
    ("HPU_STATUS", "HPU_Supply", 40001),
    ("HPU_STATUS", "HPU_State", 6),
]


@pytest.mark.parametrize(("name", "signal", "raw"), OUT_OF_RANGE_RAW)
def test_out_of_range_raw_value_is_reported(name: str, signal: str, raw: int) -> None:
    codec = PROTOCOL[name]
    frame = frame_from_raw(codec, {signal: raw, codec.layout.counter_name: 9})
    buf = codec.new_buffer()
    assert codec.decode_into(frame, buf) is FrameStatus.OUT_OF_RANGE
    assert buf[-1] == 9  # the counter of an authentic frame is still read
    assert all(math.isnan(x) for x in buf[:-1])  # but no value is taken


def test_unknown_identifier_is_reported() -> None:
    assert PROTOCOL.unpack(0x7FF, bytes(8)) == (FrameStatus.UNKNOWN_ID, -1, ())
    assert PROTOCOL.by_id(0x101) is None
    assert PROTOCOL.by_id(0x110) is PROTOCOL["SENSOR_POSITION"]


@pytest.mark.parametrize("name", NAMES)
def test_strict_encoding_names_message_signal_value_and_limit(name: str) -> None:
    codec = PROTOCOL[name]
    message = PROTOCOL.database.get_message_by_name(name)
    good = [sig.minimum for sig in codec.layout.signals]
    for i, sig in enumerate(codec.layout.signals):
        for bad, limit_word, limit in (
            (sig.minimum - 2 * sig.factor, "minimum", sig.minimum),
            (sig.maximum + 2 * sig.factor, "maximum", sig.maximum),
        ):
            values = [*good]
            values[i] = bad
            with pytest.raises(EncodeError) as info:
                codec.pack(0, *values)
            text = str(info.value)
            assert name in text and sig.name in text and repr(bad) in text
            assert f"{limit_word} {limit:g}" in text
            data = dict(zip(codec.signal_names, values, strict=True))
            data |= {codec.layout.counter_name: 0, codec.layout.crc_name: 0}
            with pytest.raises(Exception, match=sig.name):  # cantools refuses it too
                message.encode(data, strict=True)
        for bad in (math.nan, math.inf, -math.inf):
            values = [*good]
            values[i] = bad
            with pytest.raises(EncodeError, match=f"{sig.name}.*not finite"):
                codec.pack(0, *values)


@pytest.mark.parametrize("counter", [-1, 16, 255])
def test_counter_outside_four_bits_is_refused(counter: int) -> None:
    codec = PROTOCOL["VALVE_COMMAND"]
    with pytest.raises(EncodeError, match="VALVE_Counter"):
        codec.pack(counter, 0.0, 0, 0)


def test_encode_error_is_a_driver_error_and_a_value_error() -> None:
    with pytest.raises(DriverError):
        PROTOCOL["VALVE_COMMAND"].pack(0, 11.0, 0, 0)
    with pytest.raises(ValueError):
        PROTOCOL["VALVE_COMMAND"].pack(0, 11.0, 0, 0)


def test_worked_example_frame() -> None:
    assert PROTOCOL["VALVE_COMMAND"].pack(5, 1.234, 1, 0) == bytes.fromhex("D20451D8")


def test_other_arities_have_their_signals_and_a_worked_frame() -> None:
    one, five = OTHER["ONE_SIGNAL"], OTHER["FIVE_SIGNALS"]
    assert len(one.signal_names) == 1 and len(five.signal_names) == 5
    frame = five.pack(7, 1, -50, 700.0, -5.0, 255)
    assert frame == bytes(
        DATABASE[id(five)]
        .get_message_by_name("FIVE_SIGNALS")
        .encode(
            {"F_A": 1, "F_B": -50, "F_C": 700.0, "F_D": -5.0, "F_E": 255, "F_Counter": 7, "F_CRC": frame[-1]},
            strict=True,
        )
    )
    assert five.unpack(frame) == (FrameStatus.OK, 7, (1, -50, 700.0, -5.0, 255))
    with pytest.raises(EncodeError, match="F_D"):
        five.pack(0, 0, 0, 100.0, 5.1, 0)
    with pytest.raises(TypeError, match="5 values"):
        five.pack(0, 0, 0, 100.0)
    with pytest.raises(EncodeError, match="ONE_Counter"):
        one.pack(16, 0.0)


def test_fast_path_is_built_from_the_layout() -> None:
    codec = PROTOCOL["SENSOR_POSITION"]
    position = codec.fast_path.fields[0]
    assert position.factor == 1e-07 and position.raw_min == -5000000 and position.raw_max == 5000000
    assert position.sign == 1 << 23 and position.mask == (1 << 24) - 1 and position.checked
    status = codec.fast_path.fields[1]
    assert status.factor == 1 and type(status.factor) is int and status.sign == 0  # identity: decodes to int
    assert codec.fast_path.crc_start_register == crc.data_id_register(0x110)
    assert codec.signal_names == ("POS_Position", "POS_Status")
    assert codec.cycle_time_ms == 1 and codec.max_lost_frames == 2
