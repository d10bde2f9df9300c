"""Two processes on a real kernel vcan0 through python-can's socketcan interface.

Needs a kernel with vcan0 up and HILD_TEST_VCAN=1: tests/vcan/run-in-qemu.sh gives both inside a VM,
on a rig PC see docs/testing.md. One peer process serves the whole module (starting Python with
python-can inside the VM takes seconds).
"""

from __future__ import annotations

import socket
import struct
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import can
import pytest
from can.interfaces.socketcan import SocketcanBus

from tests.can_peer import (
    BURST_DONE_ID,
    BURST_ID,
    ERROR_FRAMES,
    ERRORS_DONE_ID,
    ERRORS_ID,
    PONG_ID,
    PROBE_IDS,
    STOP_ID,
    collect_until,
    invert,
    open_bus,
    ping,
    ping_payload,
    wait_ready,
)
from tests.vcan_support import VCAN_MARKS

pytestmark = VCAN_MARKS

CHANNEL = "vcan0"
PEER = str(Path(__file__).with_name("can_peer.py"))
CAN_EFF_FLAG = 0x80000000
CAN_ERR_MASK = 0x1FFFFFFF
CAN_RAW_ERR_FILTER = 2  # <linux/can/raw.h>; Python's socket module does not export it
#: Generous: the VM runs Python about 15 times slower than the host.
REPLY_TIMEOUT_S = 30.0


@pytest.fixture(scope="module")
def peer() -> Iterator[subprocess.Popen[bytes]]:
    """The serving peer process on vcan0, stopped by its stop command (or killed) at the end."""
    proc = subprocess.Popen(
        [sys.executable, PEER, "serve", "--interface", "socketcan", "--channel", CHANNEL],
        stdout=subprocess.PIPE,
    )
    try:
        wait_ready(proc, timeout_s=120.0)
        yield proc
        with open_bus("socketcan", CHANNEL) as bus:
            bus.send(can.Message(arbitration_id=STOP_ID, data=b"", is_extended_id=False))
        assert proc.wait(timeout=60) == 0, "the peer did not obey the stop command"
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        assert proc.stdout is not None
        proc.stdout.close()


@pytest.fixture
def bus() -> Iterator[can.BusABC]:
    """This process's own socketcan bus on vcan0, error frames enabled (python-can's default)."""
    with open_bus("socketcan", CHANNEL) as opened:
        yield opened


def _raw_socket(bus: can.BusABC) -> socket.socket:
    """The kernel socket under a socketcan bus, for the socket options python-can does not expose."""
    assert isinstance(bus, SocketcanBus), f"expected a socketcan bus, got {type(bus).__name__}"
    return bus.socket


def _command(arbitration_id: int, data: bytes = b"") -> can.Message:
    return can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False)


def test_round_trip_100_frames_between_two_processes(peer: subprocess.Popen[bytes], bus: can.BusABC) -> None:
    result = ping(bus, 100, timeout_s=REPLY_TIMEOUT_S)

    assert [bytes(m.data) for m in result.replies] == [invert(ping_payload(i)) for i in range(100)]
    assert {(m.arbitration_id, m.is_extended_id, m.is_error_frame) for m in result.replies} == {
        (PONG_ID, False, False)
    }
    # SocketCAN does not hand a socket its own frames back (receive_own_messages is off).
    assert result.skipped == []


def test_kernel_filters_let_through_only_the_wanted_ids(
    peer: subprocess.Popen[bytes], bus: can.BusABC
) -> None:
    wanted = [
        {"can_id": 0x105, "can_mask": 0x7FF, "extended": False},
        {"can_id": BURST_DONE_ID, "can_mask": 0x7FF, "extended": False},
    ]
    rounds = 5
    with open_bus("socketcan", CHANNEL, can_filters=wanted) as filtered:
        # The filters sit in the kernel (CAN_RAW_FILTER), not in python-can's user-space fallback.
        installed = _raw_socket(filtered).getsockopt(socket.SOL_CAN_RAW, socket.CAN_RAW_FILTER, 64)
        assert installed == struct.pack(
            "=4I", 0x105, 0x7FF | CAN_EFF_FLAG, BURST_DONE_ID, 0x7FF | CAN_EFF_FLAG
        )
        filtered.send(_command(BURST_ID, rounds.to_bytes(2, "big")))
        passed, done = collect_until(filtered, BURST_DONE_ID, REPLY_TIMEOUT_S)

    assert [(m.arbitration_id, m.is_extended_id) for m in passed] == [(0x105, False)] * rounds
    assert int.from_bytes(done.data[:2], "big") == rounds
    # The unfiltered socket saw the command and every probe: the others were on the bus.
    everything, _ = collect_until(bus, BURST_DONE_ID, REPLY_TIMEOUT_S)
    assert (everything[0].arbitration_id, bytes(everything[0].data)) == (BURST_ID, rounds.to_bytes(2, "big"))
    assert [(m.arbitration_id, m.is_extended_id) for m in everything[1:]] == [
        (probe, extended) for _ in range(rounds) for probe in PROBE_IDS for extended in (False, True)
    ]


def test_error_frames_are_received_when_enabled_and_only_then(
    peer: subprocess.Popen[bytes], bus: can.BusABC
) -> None:
    err_filter = _raw_socket(bus).getsockopt(socket.SOL_CAN_RAW, CAN_RAW_ERR_FILTER)
    assert err_filter == CAN_ERR_MASK, f"error frames not enabled: mask 0x{err_filter:X}"
    with open_bus("socketcan", CHANNEL, ignore_rx_error_frames=True) as deaf:
        assert _raw_socket(deaf).getsockopt(socket.SOL_CAN_RAW, CAN_RAW_ERR_FILTER) == 0
        bus.send(_command(ERRORS_ID))
        errors, _ = collect_until(bus, ERRORS_DONE_ID, REPLY_TIMEOUT_S)
        deaf_seen, _ = collect_until(deaf, ERRORS_DONE_ID, REPLY_TIMEOUT_S)

    assert [(m.is_error_frame, m.arbitration_id, bytes(m.data)) for m in errors] == [
        (True, error_class, data) for error_class, data in ERROR_FRAMES
    ]
    assert [(m.arbitration_id, m.is_error_frame) for m in deaf_seen] == [(ERRORS_ID, False)]
