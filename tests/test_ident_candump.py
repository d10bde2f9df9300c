"""Candump logs as recordings: decoded by the project's codec with its E2E checks, one sample per enabled
command, on the loop's grid even when frames leave late."""

from __future__ import annotations

from pathlib import Path

import can
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.codec import Protocol
from drivers.e2e import E2ESender
from hild.commission.candump import cycles_of
from hild.commission.grid import MAX_FILL
from hild.commission.recording import Recording, read_recording
from hild.errors import RecordingError
from hild.model.scenario import Scenario
from tests.conftest import DBC_PATH

PROTOCOL = Protocol.load(DBC_PATH)
MESSAGES = ("SENSOR_POSITION", "SENSOR_PRESSURE", "VALVE_COMMAND", "SENSOR_FORCE")
POS, PRES, CMD, FORCE = (PROTOCOL[n] for n in MESSAGES)
T0 = 1.7e9


@pytest.fixture(scope="module")
def rec(realistic_recording: tuple[Scenario, Recording]) -> Recording:
    return realistic_recording[1].slice(0, 3000)


def _corrupt(data: bytes) -> bytes:
    return data[:-1] + bytes([data[-1] ^ 0x5A])  # the CRC byte


def write_log(
    rec: Recording,
    path: Path,
    *,
    drop: tuple[int, ...] = (),
    bad_crc: tuple[int, ...] = (),
    repeat: tuple[int, ...] = (),
    late: dict[int, float] | None = None,
    jitter: float = 3e-4,
    idle: int = 20,
    enable: bool = True,
    force: np.ndarray | None = None,
    force_from: int = 0,
    force_bad_crc: tuple[int, ...] = (),
) -> None:
    """The frames a loop at 1 kHz puts on the bus for ``rec``: per cycle position, pressure, command (alive
    counters and CRCs as the DBC says). ``idle`` cycles with enable off before and after, the safe stop's
    burst of null commands at the end; cycles in ``drop`` send no command, ``bad_crc`` gets a position frame
    with a broken CRC, ``repeat`` a position frame sent twice (a frozen counter), ``late`` delays a cycle's
    command by that many periods. ``force`` (per sample of ``rec``): a load cell's frame each cycle from
    cycle ``force_from`` of the enabled part on (``force_bad_crc``: those with a broken CRC)."""
    rng = np.random.default_rng(2)
    late = late or {}
    writer = can.CanutilsLogWriter(str(path))
    alive = {c.frame_id: E2ESender() for c in (POS, PRES, CMD, FORCE)}

    def send(t: float, codec: object, *values: float, data: bytes | None = None) -> None:
        fid = codec.frame_id  # type: ignore[attr-defined]
        if data is None:
            data = codec.pack(alive[fid].next(), *values)  # type: ignore[attr-defined]
        writer.on_message_received(can.Message(timestamp=t, arbitration_id=fid, data=data, is_extended_id=False))

    n = rec.n + 2 * idle
    for c in range(n):
        k = min(max(c - idle, 0), rec.n - 1)
        enabled = enable and idle <= c < idle + rec.n
        t = T0 + c * 1e-3 + rng.uniform(0.0, jitter)
        y = rec.y[k] + (0.003 if c - idle in bad_crc else 0.0)  # a broken frame carries a wrong value
        pos_counter = alive[POS.frame_id].next()
        pos = POS.pack(pos_counter, y, 0)
        send(t, POS, data=_corrupt(pos) if c - idle in bad_crc else pos)
        if c - idle in repeat:
            send(t + 1e-5, POS, data=POS.pack(pos_counter, y + 0.003, 0))
        send(t + 2e-5, PRES, rec.p1[k], rec.p2[k], 0)
        if force is not None and c - idle >= force_from:
            broken = c - idle in force_bad_crc
            frame = FORCE.pack(alive[FORCE.frame_id].next(), force[k] + (50.0 if broken else 0.0), 0)
            send(t + 3e-5, FORCE, data=_corrupt(frame) if broken else frame)
        if enabled and c - idle in drop:
            continue
        send(t + 5e-5 + late.get(c - idle, 0.0) * 1e-3, CMD, rec.u[k] if enabled else 0.0, int(enabled), 0)
    for _ in range(4):  # the way out: null commands, enable off, back to back
        send(T0 + n * 1e-3, CMD, 0.0, 0, 0)
    writer.stop()


def test_the_enabled_commands_give_the_recording_within_quantisation(rec: Recording, tmp_path: Path) -> None:
    path = tmp_path / "run.log"
    write_log(rec, path, drop=(1000, 1001))
    back = read_recording(path)
    assert back.n == rec.n and back.rate == pytest.approx(1000.0, rel=1e-4)
    assert back.meta["cycles_filled"] == "2" and back.meta["candump_frames"] == str(rec.n - 2)
    keep = np.ones(rec.n, dtype=bool)
    keep[[1000, 1001]] = False
    assert np.max(np.abs(back.y - rec.y)[keep]) <= 0.5e-7 + 1e-12  # 0.1 um resolution
    assert np.max(np.abs(back.p1 - rec.p1)[keep]) <= 500.0 + 1e-6  # 1 kPa resolution
    assert np.max(np.abs(back.u - rec.u)[keep]) <= 5e-4 + 1e-9  # 1 mV resolution
    assert back.u[1000] == back.u[999] and back.u[1001] == back.u[999]  # dropped cycles: the command held


def test_bad_crc_and_repeated_counter_frames_are_dropped_and_counted(rec: Recording, tmp_path: Path) -> None:
    path = tmp_path / "run.log"
    write_log(rec, path, bad_crc=(500, 1500), repeat=(700, 701, 702))
    back = read_recording(path)
    assert "bad_crc 2" in back.meta["candump_dropped"] and "repeated 3" in back.meta["candump_dropped"]
    # A dropped position frame leaves the previous sample, as the daemon's driver does; the repeated frames'
    # wrong values (+3 mm) never show.
    assert back.y[500] == pytest.approx(rec.y[499], abs=1e-7)
    assert back.y[1500] == pytest.approx(rec.y[1499], abs=1e-7)
    assert np.max(np.abs(back.y - rec.y)) < 0.1e-3


def test_late_commands_stay_in_their_cycle(rec: Recording, tmp_path: Path) -> None:
    """A command sent 0.8 or 1.7 periods late (the host stalled between the wake and the send) is placed by
    the frames around it, not in the next cycle."""
    path = tmp_path / "run.log"
    write_log(rec, path, late={300: 0.8, 1200: 1.7, 1201: 0.9}, drop=(2000,))
    back = read_recording(path)
    assert back.n == rec.n
    keep = np.ones(rec.n, dtype=bool)
    keep[2000] = False
    assert np.max(np.abs(back.u - rec.u)[keep]) <= 5e-4 + 1e-9


@settings(max_examples=80, deadline=None)
@given(
    gaps=st.dictionaries(st.integers(1, 1999), st.integers(2, 6), max_size=40),
    seed=st.integers(0, 2**32 - 1),
    spread=st.floats(0.0, 0.5),
    stall=st.integers(5, 1990),
    stall_by=st.floats(0.6, 3.5),
)
def test_cycles_of_recovers_the_loop_cycles(
    gaps: dict[int, int], seed: int, spread: float, stall: int, stall_by: float
) -> None:
    """2000 frames one per cycle run, up to 2% of them after skipped cycles, each late by a random fraction
    of a period up to ``spread`` (0.5), one late by up to 3.5 periods while the next cycles run without a skip
    (their frames queue behind it): every frame gets its cycle back."""
    skips = [gaps.get(i, 1) for i in range(2000)]
    skips[stall + 1 : stall + 5] = [1, 1, 1, 1]
    k = np.cumsum(skips) - skips[0]
    late = np.random.default_rng(seed).uniform(0.0, spread, k.size)
    late[stall] = stall_by
    behind = stall_by - np.arange(1, 5) + 0.05 * np.arange(1, 5)  # queued behind the stalled frame
    late[stall + 1 : stall + 5] = np.maximum(late[stall + 1 : stall + 5], behind)
    t = 5.0 + k * 1e-3 + late * 1e-3
    got, period = cycles_of(t)
    assert period == pytest.approx(1e-3, rel=1e-4)
    np.testing.assert_array_equal(got, k)


def test_unit_and_dbc_errors(rec: Recording, tmp_path: Path) -> None:
    path = tmp_path / "run.log"
    write_log(rec.slice(0, 100), path)
    amps = tmp_path / "amps.dbc"
    volts = 'SG_ VALVE_Command : 0|16@1- (0.001,0) [-10|10] "V"'
    amps.write_text(DBC_PATH.read_text().replace(volts, volts.replace('"V"', '"A"')))
    with pytest.raises(RecordingError, match=r"VALVE_COMMAND.VALVE_Command is in 'A'; u needs one of V, mV"):
        read_recording(path, dbc=amps)
    (tmp_path / "bad.dbc").write_text("garbage")
    with pytest.raises(RecordingError, match="a candump log needs the project's DBC"):
        read_recording(path, dbc=tmp_path / "bad.dbc")


def test_a_log_without_enabled_commands_is_named(rec: Recording, tmp_path: Path) -> None:
    path = tmp_path / "idle.log"
    write_log(rec.slice(0, 100), path, enable=False)
    with pytest.raises(RecordingError, match=r"0 accepted valve-command frame\(s\) with VALVE_Enable = 1"):
        read_recording(path)


def test_long_holes_stay_holes(rec: Recording, tmp_path: Path) -> None:
    path = tmp_path / "run.log"
    write_log(rec, path, drop=tuple(range(1000, 1001 + MAX_FILL)))
    back = read_recording(path)
    assert np.isnan(back.u[1000 : 1001 + MAX_FILL]).all() and back.meta["cycles_filled"] == "0"
    with pytest.raises(RecordingError, match="NaN or infinite sample"):
        from hild.commission.checks import check_recording

        check_recording(back)


def test_the_load_cell_s_force_is_in_the_recording_where_the_log_has_its_frames(rec: Recording, tmp_path: Path) -> None:
    """A log with SENSOR_FORCE frames gives the recording's ``f`` (0.1 N resolution), from the first enabled
    command after the first force frame; a broken force frame is dropped (the previous force held) and counted;
    a log without them gives no ``f`` (a rig without a load cell)."""
    force = 1.0e6 * rec.y + 250.0  # a 1000 N/mm specimen, preloaded
    path = tmp_path / "loaded.log"
    write_log(rec, path, force=force, force_from=100, force_bad_crc=(500,))
    back = read_recording(path)
    assert back.f is not None and back.n == rec.n - 100
    got, want = back.f, force[100:]
    ok = np.ones(back.n, dtype=bool)
    ok[400] = False
    assert np.max(np.abs(got - want)[ok]) <= 0.05 + 1e-9
    assert got[400] == pytest.approx(want[399], abs=0.05)  # the broken frame: the previous force held
    assert np.max(np.abs(back.y - rec.y[100:])) <= 0.5e-7 + 1e-12  # the other signals from the same cycle
    assert "bad_crc 1" in back.meta["candump_dropped"]
    bare = tmp_path / "bare.log"
    write_log(rec, bare)
    assert read_recording(bare).f is None
