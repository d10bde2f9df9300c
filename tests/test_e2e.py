"""E2E receiver and sender state: counter steps mod 16, tallies, resynchronisation, no allocation growth."""

from __future__ import annotations

import sys
import tracemalloc

import pytest
from hypothesis import given
from hypothesis import strategies as st

from drivers import crc
from drivers.codec import FrameStatus, MessageCodec, Protocol
from drivers.e2e import E2EReceiver, E2ESender
from drivers.errors import DriverConfigError
from tests.conftest import DBC_PATH
from tests.worker_support import hold_other_threads, release_other_threads

PROTOCOL = Protocol.load(DBC_PATH)
POS: MessageCodec = PROTOCOL["SENSOR_POSITION"]


def pos_frame(counter: int, position: float = 0.01) -> bytes:
    return POS.pack(counter, position, 0)


def test_sender_counts_from_zero_and_wraps() -> None:
    sender = E2ESender()
    assert [sender.next() for _ in range(18)] == [*range(16), 0, 1]


def test_consecutive_counters_are_ok_across_the_wrap() -> None:
    rx = E2EReceiver(POS)
    statuses = [rx.receive(pos_frame(c % 16, c * 1e-4)) for c in range(10, 40)]
    assert set(statuses) == {FrameStatus.OK}
    assert rx.ok == rx.received == 30 and rx.lost == 0 and rx.bad == 0
    assert rx.values[0] == pytest.approx(39 * 1e-4, abs=1e-7)
    assert rx.values[-1] == 39 % 16


def test_first_frame_synchronises_on_any_counter() -> None:
    rx = E2EReceiver(POS)
    assert rx.receive(pos_frame(11)) is FrameStatus.OK
    assert rx.receive(pos_frame(12)) is FrameStatus.OK


def test_repeated_counter_is_a_frozen_sender() -> None:
    rx = E2EReceiver(POS)
    rx.receive(pos_frame(3))
    assert rx.receive(pos_frame(3)) is FrameStatus.REPEATED_COUNTER
    assert rx.receive(pos_frame(3)) is FrameStatus.REPEATED_COUNTER
    assert rx.repeated == 2 and rx.ok == 1
    assert rx.receive(pos_frame(4)) is FrameStatus.OK


@given(st.integers(0, 15), st.integers(0, 14), st.integers(1, 15))
def test_counter_step_verdict(start: int, max_lost: int, delta: int) -> None:
    rx = E2EReceiver(POS, max_lost=max_lost)
    rx.receive(pos_frame(start))
    status = rx.receive(pos_frame((start + delta) % 16))
    if delta - 1 <= max_lost:
        assert status is FrameStatus.OK
        assert rx.lost == delta - 1
    else:
        assert status is FrameStatus.COUNTER_JUMP
        assert rx.jumps == 1 and rx.lost == 0
        # resynchronised: the next step from the jumped-to counter is OK
        assert rx.receive(pos_frame((start + delta + 1) % 16)) is FrameStatus.OK


def test_default_lost_frame_bound_comes_from_the_dbc() -> None:
    rx = E2EReceiver(POS)
    rx.receive(pos_frame(0))
    assert rx.receive(pos_frame(3)) is FrameStatus.OK  # 2 lost: within E2EMaxLostFrames = 2
    assert rx.receive(pos_frame(7)) is FrameStatus.COUNTER_JUMP  # 3 lost
    assert rx.lost == 2 and rx.jumps == 1


def test_bad_crc_and_wrong_dlc_leave_the_counter_state_alone() -> None:
    rx = E2EReceiver(POS)
    rx.receive(pos_frame(5))
    corrupted = bytearray(pos_frame(6))
    corrupted[0] ^= 0x10
    assert rx.receive(corrupted) is FrameStatus.BAD_CRC
    assert rx.receive(pos_frame(6)[:4]) is FrameStatus.WRONG_DLC
    assert rx.receive(pos_frame(6)) is FrameStatus.OK
    assert (rx.bad_crc, rx.wrong_dlc, rx.lost, rx.ok) == (1, 1, 0, 2)


def test_out_of_range_frame_advances_the_counter_but_is_not_ok() -> None:
    rx = E2EReceiver(POS)
    rx.receive(pos_frame(1, 0.2))
    bad_status = bytearray(pos_frame(2))
    # POS_Status = 2 is outside [0, 1]: rebuild the frame with a good CRC
    bad_status[3] = (2 << 4) | 2
    bad_status[4] = crc.e2e_crc(POS.frame_id, bytes(bad_status[:4]))
    assert rx.receive(bytes(bad_status)) is FrameStatus.OUT_OF_RANGE
    assert rx.values[0] == pytest.approx(0.2)  # the last OK sample is untouched
    assert rx.receive(pos_frame(3)) is FrameStatus.OK
    assert rx.out_of_range == 1 and rx.lost == 0


def test_reset_forgets_the_counter_and_tallies() -> None:
    rx = E2EReceiver(POS)
    rx.receive(pos_frame(1))
    rx.receive(pos_frame(1))
    rx.reset()
    assert rx.received == rx.repeated == 0
    assert rx.receive(pos_frame(1)) is FrameStatus.OK


@pytest.mark.parametrize("bad", [-1, 15, 2.0, True, "2"])
def test_max_lost_must_be_an_integer_in_range(bad: object) -> None:
    with pytest.raises(DriverConfigError, match="max_lost"):
        E2EReceiver(POS, max_lost=bad)  # type: ignore[arg-type]


def test_receive_and_pack_do_not_accumulate_memory() -> None:
    """Measured: 20 000 frames through pack + receive leave nothing behind; the transient peak is a few
    hundred bytes (the floats, ints and the one bytes object of the frame in flight)."""
    rx = E2EReceiver(POS)
    sender = E2ESender()
    frames = [pos_frame(c, c * 1e-3) for c in range(16)]

    def run(n: int) -> None:
        for i in range(n):
            rx.receive(frames[i & 15])
            POS.pack(sender.next(), 0.1, 0)

    held = hold_other_threads()  # the counts are the process's: no other thread's allocations in them
    tracemalloc.start()
    try:
        run(64)  # warm up freelists and tracemalloc's own tables
        blocks = sys.getallocatedblocks()
        before, _ = tracemalloc.get_traced_memory()
        run(20_000)
        after, peak = tracemalloc.get_traced_memory()
        grown_blocks = sys.getallocatedblocks() - blocks
    finally:
        tracemalloc.stop()
        release_other_threads(held)
    assert after - before <= 64
    assert peak - before <= 1024
    assert grown_blocks <= 16
    assert rx.ok == 20_000 + 64
