"""The protocol map (drivers.signals): one declaration of the inputs, joined with the DBC's messages, senders and
receivers, serves the driver, the emulator and the candump reader; a new sensor signal needs no code elsewhere."""

from __future__ import annotations

import itertools
import math
from pathlib import Path

import can
import pytest

from drivers.can_config import CanConfig
from drivers.can_driver import CanDriver
from drivers.codec import Protocol
from drivers.e2e import E2ESender
from drivers.errors import DriverConfigError, ProtocolError
from drivers.signals import INPUTS, Input, ProtocolMap, Signal
from hild.commission.candump import input_frames
from tests.conftest import DBC_PATH

MS = 1_000_000
_channels = itertools.count()

#: A second load cell on the rig's sensor node (a hypothetical one beside SENSOR_FORCE): one DBC message, nothing
#: else but its declaration below.
LOAD_CELL_DBC = """
BO_ 275 SENSOR_LOAD: 4 RIG
 SG_ LC_Force : 0|16@1- (1,0) [-30000|30000] "N" HILD
 SG_ LC_Status : 16|4@1+ (1,0) [0|1] "-" HILD
 SG_ LC_Counter : 20|4@1+ (1,0) [0|15] "count" HILD
 SG_ LC_CRC : 24|8@1+ (1,0) [0|255] "-" HILD
"""
LOAD_CELL_ATTRS = """BA_ "GenMsgCycleTime" BO_ 275 1;
BA_ "E2ESignal" SG_ 275 LC_Counter 1;
BA_ "E2ESignal" SG_ 275 LC_CRC 2;
"""
LOAD = Input(
    "load", "SENSOR_LOAD", (Signal("force", "LC_Force", "max_force_rate"), Signal("sensor", "LC_Status", initial=0))
)
WITH_LOAD = (*INPUTS, LOAD)


def _load_cell_dbc(tmp_path: Path) -> Path:
    text = DBC_PATH.read_text()
    text = text.replace("\nBO_ 288 VALVE_STATUS", LOAD_CELL_DBC + "\nBO_ 288 VALVE_STATUS", 1)
    first_e2e = 'BA_ "E2ESignal" SG_ 256 VALVE_Counter 1;'
    text = text.replace(first_e2e, LOAD_CELL_ATTRS + first_e2e)
    path = tmp_path / "load_cell.dbc"
    path.write_text(text)
    return path


def test_a_new_sensor_signal_is_a_dbc_entry_and_a_declaration(tmp_path: Path) -> None:
    proto = Protocol.load(_load_cell_dbc(tmp_path))
    codec = proto["SENSOR_LOAD"]
    channel = f"test-signals-{next(_channels)}"
    rig = can.Bus(interface="virtual", channel=channel, ignore_config=True)
    alive = E2ESender()

    def send(force: float, status: int = 0) -> None:
        data = codec.pack(alive.next(), force, status)
        rig.send(can.Message(arbitration_id=codec.frame_id, is_extended_id=False, data=data))

    try:
        with CanDriver(CanConfig(channel=channel), proto, inputs=WITH_LOAD) as drv:
            assert codec.frame_id in drv.receive_ids
            m = drv.measurement
            assert math.isnan(m.load.force) and not m.load.valid  # preallocated before the first frame
            drv.set_rates({"max_force_rate": 1e6}, 1e-3)  # 1 MN/s: 2 kN over the two periods credited
            send(1200.0)
            m = drv.read(1 * MS)
            assert (m.load.force, m.load.valid, m.load.age_ns) == (1200, True, 0)
            send(1500.0)
            assert drv.read(2 * MS).load.force == 1500
            send(9000.0)  # a jump of 7.5 kN in 1 ms: held, counted, its value kept beside
            m = drv.read(3 * MS)
            assert (m.implausible, m.load.implausible, m.load.force, m.load.force_rejected) == (1, 1, 1500, 9000)
            send(1500.0, status=1)  # the sensor's own fault: the sample is not valid
            assert not drv.read(4 * MS).load.valid and drv.measurement.sensor_fault
    finally:
        rig.shutdown()
    # The candump reader decodes it with the same map.
    log = tmp_path / "load.log"
    writer = can.CanutilsLogWriter(str(log))
    sender = E2ESender()
    for k, force in enumerate((10.0, -20.0, 30.0)):
        data = codec.pack(sender.next(), force, 0)
        writer.on_message_received(
            can.Message(timestamp=100.0 + k * 1e-3, arbitration_id=codec.frame_id, is_extended_id=False, data=data)
        )
    writer.stop()
    frames = input_frames(log, _load_cell_dbc(tmp_path), WITH_LOAD)
    assert [list(v[:2]) for _, name, v in frames if name == "load"] == [[10, 0], [-20, 0], [30, 0]]


def test_the_shipped_driver_refuses_an_undeclared_change_of_an_input_message(tmp_path: Path) -> None:
    text = DBC_PATH.read_text()
    start, end = text.index("BO_ 272 SENSOR_POSITION"), text.index("BO_ 273 SENSOR_PRESSURE")
    path = tmp_path / "no_receiver.dbc"
    path.write_text(text[:start] + text[start:end].replace('" HILD', '" RIG') + text[end:])  # nobody receives it
    with pytest.raises(DriverConfigError, match=r"message 'SENSOR_POSITION' is sent by RIG to RIG; HILD receives it"):
        CanDriver(CanConfig(channel="test-signals-x"), Protocol.load(path))
    path.write_text(DBC_PATH.read_text().replace("BO_ 256 VALVE_COMMAND: 4 HILD", "BO_ 256 VALVE_COMMAND: 4 RIG"))
    with pytest.raises(DriverConfigError, match=r"message 'VALVE_COMMAND' is sent by RIG, not HILD alone"):
        CanDriver(CanConfig(channel="test-signals-y"), Protocol.load(path))


def test_a_dbc_is_parsed_once_while_its_content_is_the_same(tmp_path: Path) -> None:
    path = tmp_path / "hild.dbc"
    path.write_text(DBC_PATH.read_text())
    first = Protocol.load(path)
    assert Protocol.load(path) is first and ProtocolMap(first).protocol is first
    path.write_text(DBC_PATH.read_text().replace("[-10|10]", "[-9|9]", 1))  # same file, new content
    second = Protocol.load(path)
    assert second is not first and second["VALVE_COMMAND"].layout.signals[0].maximum == 9


@pytest.mark.parametrize("command", ["sim", "check-config"])
def test_a_dbc_with_the_wrong_sender_is_a_bad_config(
    tmp_path: Path, command: str, capsys: pytest.CaptureFixture[str]
) -> None:
    from hild.cli import main

    dbc = tmp_path / "rig_sends_the_command.dbc"
    dbc.write_text(DBC_PATH.read_text().replace("BO_ 256 VALVE_COMMAND: 4 HILD", "BO_ 256 VALVE_COMMAND: 4 RIG"))
    sim = (DBC_PATH.parent / "sim.toml").read_text()
    cfg = tmp_path / "sim.toml"
    cfg.write_text(sim.replace("[can]\n", f"[can]\ndbc = {str(dbc)!r}\n", 1))
    args = [command, "--config", str(cfg), "--duration", "0.01"] if command == "sim" else [command, str(cfg)]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "message 'VALVE_COMMAND' is sent by RIG, not HILD alone" in err


@pytest.mark.parametrize("node", ["RIG", "HILD", "VALVE_AMP"])
def test_hostile_node_names_are_data_in_the_map_and_never_echoed(tmp_path: Path, node: str) -> None:
    from tests.hostile import hostile_cases, write

    marker = tmp_path / "code-ran"
    for case in hostile_cases(marker):
        if case.field != "node name":
            continue
        text = case.text.replace('BU_ RIG "', f'BU_ {node} "')  # the long name of this node is the payload
        try:
            proto = Protocol.load(write(tmp_path / "hostile.dbc", text))
        except ProtocolError:
            continue  # refused at load: test_hostile_dbc's business
        try:
            ProtocolMap(proto)
        except ProtocolError as err:
            assert node == "HILD" and "not an identifier" in str(err), case.id
            pieces = [p.strip() for p in case.payload.splitlines() if len(p.strip()) >= 4]
            assert not any(p in str(err) for p in pieces), case.id
        else:
            assert node != "HILD", case.id  # HILD under another name sends nothing and receives nothing
        assert not marker.exists()
