"""The DBC itself: completeness, the rules the codec enforces at load time, and the bus-load figures."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from drivers.busload import cyclic_load, cyclic_rates, frame_bits, load_of
from drivers.codec import Protocol
from drivers.errors import ProtocolError
from drivers.signals import dbc_tables
from drivers.states import AmpState, HildState, SensorStatus
from tests.conftest import DBC_PATH

EXPECTED = {
    "VALVE_COMMAND": (0x100, 4, "HILD", 1),
    "SENSOR_POSITION": (0x110, 5, "RIG", 1),
    "SENSOR_PRESSURE": (0x111, 6, "RIG", 1),
    "SENSOR_FORCE": (0x112, 5, "RIG", 1),
    "VALVE_STATUS": (0x120, 5, "VALVE_AMP", 10),
    "HILD_HEARTBEAT": (0x130, 4, "HILD", 10),
    "RIG_IO": (0x128, 3, "RIG_IO", 10),
    "HPU_REQUEST": (0x140, 2, "HILD", 10),
    "HPU_STATUS": (0x148, 5, "HPU", 10),
}
#: The enumerated signals and their tables, from the code's one definition of each (drivers.states).
ENUMS = {sig: {int(m): m.name for m in enum} for enum, sigs in dbc_tables().items() for sig in sigs}


def test_messages_ids_lengths_senders_and_cycle_times(protocol: Protocol) -> None:
    db = protocol.database
    assert {m.name for m in db.messages} == set(EXPECTED)
    for message in db.messages:
        frame_id, dlc, sender, cycle = EXPECTED[message.name]
        assert (message.frame_id, message.length, message.senders, message.cycle_time) == (
            frame_id,
            dlc,
            [sender],
            cycle,
        )
        assert not message.is_extended_frame and not message.is_fd
    assert {node.name for node in db.nodes} == {"HILD", "RIG", "VALVE_AMP", "HPU", "RIG_IO"}


def test_every_message_and_signal_is_documented_with_unit_and_range(protocol: Protocol) -> None:
    for message in protocol.database.messages:
        assert message.comment, message.name
        for sig in message.signals:
            assert sig.comment, sig.name
            assert sig.unit, sig.name
            assert sig.minimum is not None and sig.maximum is not None, sig.name
            assert sig.byte_order == "little_endian", sig.name
    for node in protocol.database.nodes:
        assert node.comment, node.name


def test_enums_have_value_tables(protocol: Protocol) -> None:
    for message in protocol.database.messages:
        for sig in message.signals:
            if sig.name in ENUMS:
                assert {int(k): str(v) for k, v in sig.choices.items()} == ENUMS[sig.name]


def test_each_enum_is_the_dbc_value_table_of_its_signals(protocol: Protocol) -> None:
    by_name = {s.name: s for m in protocol.database.messages for s in m.signals}
    assert ENUMS["AMP_State"] == {0: "DISABLED", 1: "ENABLED", 2: "WATCHDOG_LATCHED", 3: "FAULT"}
    assert ENUMS["HB_State"] == {0: "INIT", 1: "READY", 2: "ACTIVE", 3: "FAULT", 4: "STOPPED"}
    assert ENUMS["POS_Status"] == ENUMS["PRES_Status"] == {0: "OK", 1: "SENSOR_FAULT"}
    for enum, sigs in dbc_tables().items():
        for name in sigs:
            choices = {int(k): str(v) for k, v in by_name[name].choices.items()}
            assert choices == {int(m): m.name for m in enum}, (enum.__name__, name)
            # The signal's range is exactly the table's: no value the code could not name.
            assert (by_name[name].minimum, by_name[name].maximum) == (min(enum), max(enum)), name
    # Every enumerated state/status signal of the DBC has its enum (the flags are plain 0/1).
    enumerated = {s for s, sig in by_name.items() if sig.choices and not s.endswith(("_Enable", "_Rearm"))}
    assert enumerated == set(ENUMS)
    assert (AmpState.FAULT, HildState.STOPPED, SensorStatus.SENSOR_FAULT) == (3, 4, 1)


def test_resolutions_are_those_of_the_specification(protocol: Protocol) -> None:
    sig = {s.name: s for m in protocol.values() for s in m.layout.signals}
    assert (sig["VALVE_Command"].factor, sig["VALVE_Command"].length, sig["VALVE_Command"].signed) == (
        0.001,
        16,
        True,
    )
    assert (sig["POS_Position"].factor, sig["POS_Position"].length, sig["POS_Position"].signed) == (
        1e-7,
        24,
        True,
    )
    assert (sig["PRES_P1"].factor, sig["PRES_P1"].length, sig["PRES_P1"].signed) == (1000.0, 16, False)
    assert (sig["AMP_Applied"].factor, sig["AMP_RxErrors"].length) == (0.001, 8)
    assert (sig["HB_Fault"].length, sig["HB_BusLoad"].unit) == (8, "%")
    for codec in protocol.values():
        assert codec.layout.crc_name.endswith("_CRC")
        assert codec.layout.counter_name.endswith("_Counter")


def test_cantools_dump_works() -> None:
    result = subprocess.run(
        [sys.executable, "-m", "cantools", "dump", str(DBC_PATH)],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert result.returncode == 0, result.stderr
    for name in EXPECTED:
        assert name in result.stdout


def _mutated(tmp_path: Path, old: str, new: str) -> Path:
    text = DBC_PATH.read_text()
    assert old in text
    path = tmp_path / "mutated.dbc"
    path.write_text(text.replace(old, new))
    return path


@pytest.mark.parametrize(
    ("old", "new", "expected"),
    [
        ('BA_ "E2ESignal" SG_ 256 VALVE_CRC 2;', "", "'VALVE_COMMAND'.*E2ESignal"),
        ("SG_ VALVE_Command : 0|16@1-", "SG_ VALVE_Command : 7|16@0-", "'VALVE_Command'.*big-endian"),
        ('[-10|10] "V" VALVE_AMP', '[-40|40] "V" VALVE_AMP', "'VALVE_Command'.*16 bits"),
        ('BA_ "GenMsgCycleTime" BO_ 288 10;', "", "'VALVE_STATUS'.*GenMsgCycleTime"),
        (
            'BA_ "E2ESignal" SG_ 272 POS_Counter 1;',
            'BA_ "E2ESignal" SG_ 272 POS_Counter 1;\nBA_ "E2ESignal" SG_ 272 POS_Status 1;',
            "'SENSOR_POSITION'.*second alive counter",
        ),
        ('BA_DEF_DEF_  "E2EMaxLostFrames" 2;', 'BA_DEF_DEF_  "E2EMaxLostFrames" 15;', "E2EMaxLostFrames"),
        ("SG_ PRES_P1 : 0|16@1+ (1000,0)", "SG_ PRES_P1 : 0|16@1+ (-1000,0)", "'PRES_P1'.*factor"),
        # an E2E role outside the attribute's value table: refused, not an IndexError nor read from its end
        (
            'BA_ "E2ESignal" SG_ 256 VALVE_Counter 1;',
            'BA_ "E2ESignal" SG_ 256 VALVE_Counter 7;',
            r"'VALVE_COMMAND', signal 'VALVE_Counter'.*E2ESignal = 7 is outside its value table \(0\.\.2\)",
        ),
        (
            'BA_ "E2ESignal" SG_ 256 VALVE_CRC 2;',
            'BA_ "E2ESignal" SG_ 256 VALVE_CRC -1;',
            "'VALVE_CRC'.*E2ESignal = -1",
        ),
    ],
)
def test_dbc_breaking_a_rule_is_refused_with_the_name(
    tmp_path: Path, old: str, new: str, expected: str
) -> None:
    path = _mutated(tmp_path, old, new)
    with pytest.raises(ProtocolError, match=expected):
        Protocol.load(path)


@pytest.mark.parametrize(
    ("kind", "value", "expected"),
    [
        ("FLOAT 0 1e999", "0.5", "= 0.5 is not a whole number"),  # was read as 0 ms: the check for none bypassed
        ("FLOAT 0 1e999", "10.5", "= 10.5 is not a whole number"),  # was read as 10 ms
        ("FLOAT 0 1e999", "1e400", "= inf is not a whole number"),  # was an OverflowError
        ("STRING", '"1"', "is not a whole number"),  # was a TypeError
    ],
)
def test_a_cycle_time_that_is_not_a_whole_number_of_ms_is_refused(
    tmp_path: Path, kind: str, value: str, expected: str
) -> None:
    text = DBC_PATH.read_text().replace('"GenMsgCycleTime" INT 0 65535;', f'"GenMsgCycleTime" {kind};')
    path = tmp_path / "cycle.dbc"
    path.write_text(text.replace('BA_ "GenMsgCycleTime" BO_ 256 1;', f'BA_ "GenMsgCycleTime" BO_ 256 {value};'))
    with pytest.raises(ProtocolError, match=f"'VALVE_COMMAND': GenMsgCycleTime {expected} of ms >= 1"):
        Protocol.load(path)
    if kind.startswith("FLOAT"):
        path.write_text(text.replace('BA_ "GenMsgCycleTime" BO_ 256 1;', 'BA_ "GenMsgCycleTime" BO_ 256 10.0;'))
        assert Protocol.load(path)["VALVE_COMMAND"].cycle_time_ms == 10  # a whole number written as a float


def test_missing_or_broken_dbc_is_a_protocol_error(tmp_path: Path) -> None:
    with pytest.raises(ProtocolError, match="cannot be loaded"):
        Protocol.load(tmp_path / "absent.dbc")
    broken = tmp_path / "broken.dbc"
    broken.write_text("BO_ this is not a DBC")
    with pytest.raises(ProtocolError, match=r"broken\.dbc"):
        Protocol.load(broken)


def test_frame_bits() -> None:
    # Base format: 47 + 8n nominal, plus floor((34 + 8n - 1) / 4) stuff bits at worst.
    assert [frame_bits(n) for n in (0, 4, 5, 6, 8)] == [47, 79, 87, 95, 111]
    assert [frame_bits(n, worst_case=True) for n in (0, 4, 5, 6, 8)] == [55, 95, 105, 115, 135]
    assert (frame_bits(8, extended=True), frame_bits(8, worst_case=True, extended=True)) == (131, 160)
    with pytest.raises(ValueError, match="DLC 9"):
        frame_bits(9)


@pytest.mark.parametrize(
    ("loop_hz", "bitrate", "nominal", "worst"),
    [
        (None, 1e6, 0.3867, 0.4665),
        (1000, 500e3, 0.7734, 0.933),
        (2000, 1e6, 0.7347, 0.8865),
        (2000, 500e3, 1.4694, 1.773),
    ],
)
def test_cyclic_load_matches_the_protocol_page(
    protocol: Protocol, loop_hz: float | None, bitrate: float, nominal: float, worst: float
) -> None:
    load = cyclic_load(protocol, bitrate, loop_hz)
    assert load.nominal == pytest.approx(nominal, abs=1e-9)
    assert load.worst == pytest.approx(worst, abs=1e-9)


def test_rates_follow_the_loop_only_for_the_fastest_messages(protocol: Protocol) -> None:
    rates = cyclic_rates(protocol, loop_hz=2000)
    assert rates == {
        "VALVE_COMMAND": 2000.0,
        "SENSOR_POSITION": 2000.0,
        "SENSOR_PRESSURE": 2000.0,
        "SENSOR_FORCE": 2000.0,
        "VALVE_STATUS": 100.0,
        "HILD_HEARTBEAT": 100.0,
        "RIG_IO": 100.0,
        "HPU_REQUEST": 100.0,
        "HPU_STATUS": 100.0,
    }
    # the documented budget: at most 50 % of 1 Mbit/s at a 1 kHz loop, worst-case stuffing included
    assert cyclic_load(protocol, 1e6, 1000).worst <= 0.5
    only_command = cyclic_load(protocol, 1e6, rates={"VALVE_COMMAND": 1000.0})
    assert only_command.bits_per_s == 79_000
    with pytest.raises(KeyError, match="NOPE"):
        cyclic_load(protocol, 1e6, rates={"NOPE": 1.0})
    with pytest.raises(ValueError, match="bitrate"):
        load_of([(8, 1.0)], 0)


def test_require_names_the_message_or_the_signals_that_differ(protocol) -> None:
    import pytest

    from drivers.errors import ProtocolError

    cmd = protocol.require("VALVE_COMMAND", ("VALVE_Command", "VALVE_Enable", "VALVE_Rearm"), "the CAN driver")
    assert cmd.frame_id == 0x100
    with pytest.raises(ProtocolError, match="the DBC has no message 'NOPE', which the emulator needs"):
        protocol.require("NOPE", (), "the emulator")
    with pytest.raises(ProtocolError, match=r"message 'VALVE_COMMAND' has signals .*; a recording maps \('x',\)"):
        protocol.require("VALVE_COMMAND", ("x",), "a recording")
