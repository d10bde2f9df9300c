"""The load-cell channel: SENSOR_FORCE in the DBC (a 100 kN class cell, 0.1 N steps, E2E counter and CRC, the
conditioner's status), declared once in the protocol map as input ``force`` and read generically (``m.force.f``);
its codec round trip, hostile frames refused with their reason, its rate check, and the candump reader taking it
through the same map."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.can_config import CanConfig
from drivers.can_driver import CanDriver
from drivers.codec import FrameStatus
from drivers.e2e import E2ESender
from drivers.errors import DriverOperationError
from drivers.errors import EncodeError
from drivers.signals import INPUTS
from hild.commission.candump import input_frames
from tests.conftest import DBC_PATH
from tests.test_driver import MS, PROTOCOL, FakeRig, channel, driver, new_channel, rig  # noqa: F401
from tests.test_driver_station import HOSTILE, _with_crc

CODEC = PROTOCOL["SENSOR_FORCE"]


def test_the_message_is_a_100_kN_class_load_cell_sent_by_the_rig_every_millisecond() -> None:
    layout = CODEC.layout
    force = layout.signals[0]
    assert (CODEC.frame_id, CODEC.dlc, CODEC.cycle_time_ms, layout.senders) == (0x112, 5, 1, ("RIG",))
    assert (force.name, force.minimum, force.maximum, force.factor) == ("FORCE_Force", -150_000, 150_000, 0.1)
    assert force.factor <= 5.0 and force.maximum >= 100_000  # finer than 5 N over at least +-100 kN
    by_name = {i.name: i for i in INPUTS}
    assert by_name["force"].message == "SENSOR_FORCE"
    assert [(s.field, s.rate) for s in by_name["force"].signals] == [("f", "max_force_rate"), ("sensor", None)]


@settings(max_examples=400)
@given(st.integers(0, 15), st.floats(-150_000.0, 150_000.0), st.integers(0, 1))
def test_codec_round_trip_within_half_a_step_and_agrees_with_cantools(counter: int, f: float, status: int) -> None:
    frame = CODEC.pack(counter, f, status)
    got_status, got_counter, got = CODEC.unpack(frame)
    assert (got_status, got_counter, len(frame)) == (FrameStatus.OK, counter, 5)
    assert abs(got[0] - f) <= 0.05 + 1e-9 * abs(f) and got[1] == status
    decoded = PROTOCOL.database.get_message_by_name("SENSOR_FORCE").decode(frame, scaling=True, decode_choices=False)
    assert decoded["FORCE_Force"] == pytest.approx(got[0])


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf, 150_000.1, -1e12, 1e300])
def test_encoding_refuses_non_finite_and_out_of_range_forces_naming_the_signal(bad: float) -> None:
    with pytest.raises(EncodeError, match="message 'SENSOR_FORCE', signal 'FORCE_Force'"):
        CODEC.pack(0, bad, 0)


def test_the_driver_reads_the_force_generically(driver: CanDriver, rig: FakeRig) -> None:
    m = driver.read(MS)
    assert math.isnan(m.force.f) and not m.force.valid and m.force.age_ns > 10**15  # before the first frame
    rig.send("SENSOR_FORCE", 31_415.9, 0)
    m = driver.read(2 * MS)
    assert (m.force.f, m.force.valid, m.force.age_ns, m.force.status) == (31_415.9, True, 0, FrameStatus.OK)
    rig.send("SENSOR_FORCE", -2.5, 1)  # the conditioner's own fault: not valid
    m = driver.read(3 * MS)
    assert m.force.sensor == 1 and not m.force.valid and m.sensor_fault
    assert driver.stats.rx_frames[0x112] == 2 and 0x112 in driver.receive_ids


def test_the_force_rate_bound_holds_off_a_jump(driver: CanDriver, rig: FakeRig) -> None:
    # 1 MN/s: 2 kN over the two periods credited
    driver.set_rates({"max_velocity": 1.0, "max_pressure_rate": 1e12, "max_force_rate": 1e6}, 1e-3)
    rig.send("SENSOR_FORCE", 1000.0, 0)
    driver.read(MS)
    rig.send("SENSOR_FORCE", 1500.0, 0)
    assert driver.read(2 * MS).force.f == 1500.0
    rig.send("SENSOR_FORCE", 9000.0, 0)  # 7.5 kN in 1 ms
    m = driver.read(3 * MS)
    assert (m.implausible, m.force.implausible, m.force.f, m.force.f_rejected) == (1, 1, 1500.0, 9000.0)


@pytest.mark.parametrize(("label", "mangle", "status"), HOSTILE, ids=[h[0] for h in HOSTILE])
def test_hostile_frames_are_refused_with_their_reason_and_keep_the_last_good_sample(
    driver: CanDriver, rig: FakeRig, label: str, mangle: Any, status: FrameStatus
) -> None:
    rig.send("SENSOR_FORCE", 12_000.0, 0)
    assert driver.read(MS).force.f == 12_000.0
    rig.raw(0x112, mangle(CODEC, rig.frame("SENSOR_FORCE", 50_000.0, 0)))
    m = driver.read(2 * MS)
    assert (m.force.status, m.force.valid, m.force.bad, m.force.f) == (status, False, 1, 12_000.0), label


@pytest.mark.parametrize(
    "payload",
    [
        (1_500_001).to_bytes(3, "little", signed=True) + bytes((0x50,)),  # 150 000.1 N
        (-1_500_001).to_bytes(3, "little", signed=True) + bytes((0x50,)),
        (-(1 << 23)).to_bytes(3, "little", signed=True) + bytes((0x50,)),  # the raw minimum
        bytes((0, 0, 0, 0x52)),  # status 2
        bytes((0, 0, 0, 0x5F)),  # status 15
    ],
)
def test_out_of_range_values_with_a_good_crc_are_refused(driver: CanDriver, rig: FakeRig, payload: bytes) -> None:
    rig.raw(0x112, _with_crc(CODEC, payload))
    m = driver.read(MS)
    assert (m.force.status, m.force.valid, m.force.has_sample) == (FrameStatus.OUT_OF_RANGE, False, False)
    assert math.isnan(m.force.f)


def test_a_frozen_or_jumping_counter_is_refused(driver: CanDriver, rig: FakeRig) -> None:
    rig.send("SENSOR_FORCE", 100.0, 0, counter=4)
    driver.read(MS)
    rig.send("SENSOR_FORCE", 200.0, 0, counter=4)  # repeated
    m = driver.read(2 * MS)
    assert (m.force.status, m.force.valid, m.force.f) == (FrameStatus.REPEATED_COUNTER, False, 100.0)
    rig.send("SENSOR_FORCE", 300.0, 0, counter=12)  # 7 lost: more than E2EMaxLostFrames
    m = driver.read(3 * MS)
    assert (m.force.status, m.force.valid) == (FrameStatus.COUNTER_JUMP, False)


@settings(max_examples=300)
@given(st.binary(min_size=0, max_size=8), st.booleans())
def test_any_bytes_never_raise_and_only_in_range_forces_are_taken(payload: bytes, with_crc: bool) -> None:
    ch = new_channel()
    node = FakeRig(ch)
    drv = CanDriver(CanConfig(channel=ch), PROTOCOL, rx_clock=lambda: 0.0)
    drv.open()
    try:
        data = _with_crc(CODEC, payload[:4].ljust(4, b"\0")) if with_crc else payload
        node.raw(0x112, data)
        m = drv.read(MS)
        if m.force.status is FrameStatus.OK:
            assert math.isfinite(m.force.f) and -150_000 <= m.force.f <= 150_000
        else:
            assert not m.force.has_sample and math.isnan(m.force.f)
    finally:
        drv.close()
        node.bus.shutdown()


def test_the_candump_reader_takes_the_force_through_the_map(tmp_path: Path) -> None:
    log = tmp_path / "force.log"
    writer = can.CanutilsLogWriter(str(log))
    sender = E2ESender()
    for k, (f, status) in enumerate(((10.0, 0), (-20.5, 0), (30.0, 1), (99_999.9, 0))):
        data = CODEC.pack(sender.next(), f, status)
        writer.on_message_received(
            can.Message(timestamp=100.0 + k * 1e-3, arbitration_id=0x112, is_extended_id=False, data=data)
        )
    writer.on_message_received(  # a bad CRC: dropped
        can.Message(timestamp=100.01, arbitration_id=0x112, is_extended_id=False, data=b"\0\0\0\x50\0")
    )
    writer.stop()
    frames = [(t, name, list(v)) for t, name, v in input_frames(log, DBC_PATH)]
    forces = [(name, v[0]) for _, name, v in frames if name in ("force", "sensor_fault")]
    assert [n for n, _ in forces] == ["force", "force", "sensor_fault", "force"]
    assert [f for _, f in forces] == pytest.approx([10.0, -20.5, 30.0, 99_999.9], abs=1e-6)
    dropped = frames[-1][2][0]
    assert dropped["force"]["bad_crc"] == 1


def test_the_config_bounds_every_rate_checked_signal_and_the_loop_applies_them() -> None:
    from types import SimpleNamespace

    from drivers.signals import INPUTS
    from hild.daemon.config import load_config
    from hild.daemon.loop import Daemon

    cfg = load_config(str(DBC_PATH.parent / "sim.toml"))
    bounds = cfg.rate_bounds()
    assert set(bounds) == {s.rate for i in INPUTS for s in i.signals if s.rate is not None}
    assert bounds["max_force_rate"] == pytest.approx(float(cfg.model.nominal.A) * bounds["max_pressure_rate"])
    assert 1e6 < bounds["max_force_rate"] < 1e9  # N/s: a few kN per millisecond on the shipped model
    applied: list[tuple[dict[str, float], float]] = []
    m = SimpleNamespace(force=None, position=None, pressure=None, rig_io=None, hpu=None)
    driver = SimpleNamespace(set_rates=lambda b, dt: applied.append((b, dt)), measurement=m)
    Daemon(cfg, driver, install_signals=False)  # type: ignore[arg-type]
    assert applied == [(bounds, pytest.approx(1.0 / cfg.loop.rate))]


def test_a_bound_no_signal_declares_is_refused(driver: CanDriver) -> None:
    with pytest.raises(DriverOperationError, match="max_forse_rate"):
        driver.set_rates({"max_forse_rate": 1e6}, 1e-3)
