"""The valve amplifier: state machine, latching command watchdog, bad-frame count, what it ignores."""

from __future__ import annotations

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers import crc
from drivers.codec import FrameStatus
from drivers.e2e import E2ESender
from drivers.errorframes import CAN_ERR_RESTARTED
from hild.model.scenario import Noise, Scenario
from sim_target.amplifier import AmpState, ValveAmplifier
from tests.emu_support import MS, PROTOCOL, LockStep, sent_bus, variant

CMD = PROTOCOL["VALVE_COMMAND"]
DIS, ENA, LAT = AmpState.DISABLED, AmpState.ENABLED, AmpState.WATCHDOG_LATCHED


class Controller:
    """Feeds a ValveAmplifier frames with successive counters."""

    def __init__(self, amp: ValveAmplifier) -> None:
        self.amp = amp
        self.alive = E2ESender()

    def send(self, u: float, enable: int, rearm: int = 0, t: int = 0) -> FrameStatus:
        return self.amp.receive(CMD.pack(self.alive.next(), u, enable, rearm), t)


def test_state_machine_table() -> None:
    amp = ValveAmplifier(CMD, 0.005, 10.0)
    c = Controller(amp)
    assert amp.state == LAT  # powers up latched
    c.send(2.0, 1)
    assert (amp.state, amp.output) == (LAT, 0.0)  # enabling does not clear the latch
    c.send(2.0, 1, rearm=1)
    assert amp.state == LAT  # nor does a re-arm together with enable
    c.send(0.0, 0)
    assert amp.state == LAT  # nor a plain disable
    c.send(0.0, 0, rearm=1)
    assert (amp.state, amp.rearms) == (DIS, 1)
    c.send(2.0, 1)
    assert (amp.state, amp.output) == (ENA, 2.0)
    c.send(3.0, 0)
    assert (amp.state, amp.output) == (DIS, 0.0)  # Enable = 0: null, disabled
    c.send(-1.5, 1)
    assert (amp.state, amp.output) == (ENA, -1.5)
    c.send(0.0, 0, rearm=1)
    assert amp.state == DIS  # a re-arm frame disables when not latched


def test_start_disabled_and_output_limit() -> None:
    amp = ValveAmplifier(CMD, 0.005, u_max=5.0, start_latched=False)
    c = Controller(amp)
    assert amp.state == DIS
    c.send(7.5, 1)
    assert amp.output == 5.0
    c.send(-9.0, 1)
    assert amp.output == -5.0


@settings(max_examples=60, deadline=None)
@given(last=st.integers(min_value=0, max_value=10**6), late=st.integers(min_value=0, max_value=10**7))
def test_watchdog_trips_exactly_at_its_timeout(last: int, late: int) -> None:
    amp = ValveAmplifier(CMD, 0.005, 10.0, start_latched=False)
    Controller(amp).send(1.0, 1, t=last)
    amp.tick(last + late)
    tripped = late >= 5 * MS
    assert amp.state == (LAT if tripped else ENA)
    assert amp.output == (0.0 if tripped else 1.0)
    assert amp.trips == int(tripped)
    assert amp.trip_ns == (last + late if tripped else -1)


def test_bad_frames_are_counted_saturating_and_not_applied() -> None:
    amp = ValveAmplifier(CMD, 0.005, 10.0, start_latched=False)
    c = Controller(amp)
    c.send(1.0, 1)
    good = CMD.pack(5, 3.0, 1, 0)
    bad_crc = good[:-1] + bytes((good[-1] ^ 1,))
    assert amp.receive(bad_crc, 0) is FrameStatus.BAD_CRC
    assert amp.receive(good[:-1], 0) is FrameStatus.WRONG_DLC
    assert amp.output == 1.0 and amp.rx_errors == 2
    for _ in range(300):
        amp.receive(bad_crc, 0)
    assert amp.rx_errors == 255 and amp.bad == 302


def test_watchdog_sequence_over_the_bus(realistic: Scenario) -> None:
    scenario = variant(realistic, noise=Noise(), watchdog=0.005, integration_rate=2000.0, status_rate=1000.0)
    with LockStep(scenario) as rig:
        emu = rig.emulator
        for _ in range(5):
            m = rig.cycle(1.0)  # enable without re-arm
        assert m.amp.state == LAT and m.amp.applied == 0.0 and emu.truth.u_amp == 0.0
        rig.rearm()
        m = rig.cycle()
        assert m.amp.state == DIS
        for _ in range(20):
            m = rig.cycle(1.5)
        assert m.amp.state == ENA and m.amp.applied == 1.5 and emu.truth.u_amp == 1.5
        assert emu.truth.u_valve == pytest.approx(1.5, rel=1e-3)  # the spool followed through its 2 ms lag
        last_command_ns = rig.now - MS  # the last cycle's command, which takes effect at its cycle's instant
        while emu.amplifier.state == ENA:
            m = rig.cycle()  # the commands stop
        # the valve is at null from the watchdog time after the last command (on the 0.5 ms integration grid,
        # so within the watchdog plus one integration step)
        assert emu.amplifier.trip_ns - last_command_ns == 5 * MS
        assert emu.truth.u_amp == 0.0 and emu.amplifier.trips == 1
        assert m.amp.state == LAT  # the status frame of this cycle already says so
        for _ in range(3):
            m = rig.cycle()
        assert m.amp.state == LAT and m.amp.applied == 0.0
        for _ in range(10):
            m = rig.cycle(1.5)  # commands resume with enable: still latched
        assert m.amp.state == LAT and emu.truth.u_amp == 0.0
        y_latched = emu.truth.y
        rig.rearm()
        m = rig.cycle()
        assert m.amp.state == DIS
        for _ in range(30):
            m = rig.cycle(2.0)
        assert m.amp.state == ENA and m.amp.applied == 2.0 and emu.truth.u_amp == 2.0
        assert emu.truth.y > y_latched  # and they move the plant again
        assert emu.summary()["amplifier"] == {"state": "ENABLED", "watchdog_trips": 1, "rearms": 2, "rx_errors": 0}


def test_disable_frames_null_the_valve(realistic: Scenario) -> None:
    with LockStep(variant(realistic, noise=Noise()), start_latched=False) as rig:
        for _ in range(10):
            rig.cycle(2.0)
        for _ in range(20):
            m = rig.cycle(2.0, enable=False)
        assert m.amp.state == DIS and rig.emulator.truth.u_amp == 0.0
        assert abs(rig.emulator.truth.u_valve) < 2.0 * 0.01  # the spool decayed through its lag
        assert rig.emulator.amplifier.trips == 0  # disabled: no watchdog


def test_bad_command_frames_show_in_the_status_frame(realistic: Scenario) -> None:
    with LockStep(variant(realistic, status_rate=1000.0), start_latched=False) as rig:
        raw = sent_bus(rig.channel)
        good = CMD.pack(0, 1.0, 1, 0)
        for data in (good[:-1] + bytes((good[-1] ^ 0x10,)), good[:3], CMD.pack(0, 1.0, 1, 0)):
            raw.send(can.Message(arbitration_id=0x100, is_extended_id=False, data=data))
        rig.cycle()
        m = rig.cycle()
        raw.shutdown()
        assert m.amp.rx_errors == 2
        assert m.amp.state == ENA  # the good frame was applied


def test_frames_not_addressed_to_the_rig_are_ignored(realistic: Scenario) -> None:
    with LockStep(realistic, start_latched=False) as rig:
        raw = sent_bus(rig.channel)
        data = CMD.pack(0, 1.0, 1, 0)
        raw.send(can.Message(arbitration_id=0x100, is_extended_id=True, data=data))
        raw.send(can.Message(arbitration_id=0x100, is_remote_frame=True, is_extended_id=False, dlc=4))
        error = can.Message(arbitration_id=CAN_ERR_RESTARTED, is_error_frame=True, is_extended_id=False, data=bytes(8))
        raw.send(error)
        raw.send(can.Message(arbitration_id=0x130, is_extended_id=False, data=bytes(4)))
        raw.send(can.Message(arbitration_id=0x7FF, is_extended_id=False, data=b"\x01"))
        rig.cycle()
        raw.shutdown()
        emu = rig.emulator
        assert emu.stats.ignored == 5 and emu.amplifier.valid == 0 and emu.amplifier.rx_errors == 0
        assert emu.amplifier.state == DIS


def test_rx_errors_of_the_protocol_are_checked_against_the_crc() -> None:
    # the worked example of the protocol page reaches the amplifier intact
    amp = ValveAmplifier(CMD, 0.005, 10.0, start_latched=False)
    frame = bytes.fromhex("D20451D8")
    assert frame[-1] == crc.e2e_crc(0x100, frame[:-1])
    assert amp.receive(frame, 0) is FrameStatus.OK and amp.output == pytest.approx(1.234)
