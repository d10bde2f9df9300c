"""A CAN peer process for two-process bus tests, and the client side of its protocol.

The peer opens a python-can bus, writes ``ready`` to stdout and answers command frames (11-bit IDs)
until it is told to stop:

========  ==========================================================================================
ID        meaning
========  ==========================================================================================
0x7F0     ping: answered on 0x7F1 with every data byte inverted
0x7F2     burst: data[0:2] = rounds (big-endian); each round sends every ID of ``PROBE_IDS`` once as a
          standard and once as an extended frame, then 0x7F3 carries the rounds back
0x7F4     error frames: sends ``ERROR_FRAMES`` (error-passive, then bus-off), then 0x7F5
0x7F6     stop: the peer shuts its bus down and exits 0
========  ==========================================================================================

Replies use IDs of their own, so a client on a bus that hands it back its own frames (as a netns's
udp_multicast does) tells requests and replies apart. Command line (the udp_multicast one inside a netns only)::

    python tests/can_peer.py serve --interface socketcan --channel vcan0
    ip netns exec NS python tests/can_peer.py ping --interface udp_multicast --channel 239.74.163.2 --count 100

``ping`` prints one JSON object: the requests, the replies and the IDs of frames it skipped.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import select
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import can

log = logging.getLogger(__name__)

PING_ID = 0x7F0
PONG_ID = 0x7F1
BURST_ID = 0x7F2
BURST_DONE_ID = 0x7F3
ERRORS_ID = 0x7F4
ERRORS_DONE_ID = 0x7F5
STOP_ID = 0x7F6

#: IDs sent by a burst, each as a standard and as an extended frame.
PROBE_IDS = tuple(range(0x100, 0x108))

# Linux <linux/can/error.h>: error class bits (in the ID) and the controller state in data[1].
CAN_ERR_CRTL = 0x004
CAN_ERR_BUSOFF = 0x040
CAN_ERR_CRTL_RX_PASSIVE = 0x10
CAN_ERR_CRTL_TX_PASSIVE = 0x20

#: Error frames a controller would report on its way to bus-off: (ID class bits, 8 data bytes).
ERROR_FRAMES = (
    (CAN_ERR_CRTL, bytes([0, CAN_ERR_CRTL_RX_PASSIVE | CAN_ERR_CRTL_TX_PASSIVE, 0, 0, 0, 0, 128, 128])),
    (CAN_ERR_BUSOFF, bytes(8)),
)

#: Seconds a serving peer waits for any command before it gives up (exit code 3).
IDLE_LIMIT_S = 120.0


def in_named_network_namespace() -> bool:
    """True when this process runs in a named network namespace (``ip netns add``, as tests/netns.py does).

    The namespace's bind mount under /run/netns has the same device and inode as /proc/self/ns/net.
    """
    try:
        own = os.stat("/proc/self/ns/net")
        return any(
            (named := os.stat(entry.path)).st_ino == own.st_ino and named.st_dev == own.st_dev
            for entry in os.scandir("/run/netns")
        )
    except OSError:  # no /proc or no /run/netns: not in a namespace made that way
        return False


def open_bus(interface: str, channel: str, **kwargs: Any) -> can.BusABC:
    """Open a python-can bus, ignoring any python-can configuration file of the machine.

    Raises
    ------
    RuntimeError
        For ``udp_multicast`` outside a netns (network namespace): it would send to the real network.
    """
    if interface == "udp_multicast" and not in_named_network_namespace():  # udp_multicast: netns only
        raise RuntimeError(
            f"udp_multicast on {channel} outside a netns would reach the host's network: "
            "use it only inside a network namespace made by the test (tests/netns.py)"
        )
    return can.Bus(interface=interface, channel=channel, ignore_config=True, **kwargs)


def invert(data: bytes | bytearray) -> bytes:
    """Every byte inverted: what the peer answers to a ping."""
    return bytes(b ^ 0xFF for b in data)


def ping_payload(index: int) -> bytes:
    """Eight bytes unique to ping number ``index`` (< 65536): the index, then a pattern."""
    return index.to_bytes(2, "big") + bytes((index * 37 + k * 11) & 0xFF for k in range(6))


def _send(bus: can.BusABC, arbitration_id: int, data: bytes, *, extended: bool = False) -> None:
    bus.send(can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=extended))


def serve(bus: can.BusABC, idle_limit_s: float = IDLE_LIMIT_S) -> int:
    """Answer commands on ``bus`` until a stop frame (returns 0) or ``idle_limit_s`` of silence (3)."""
    last_command = time.monotonic()
    while time.monotonic() - last_command < idle_limit_s:
        msg = bus.recv(timeout=1.0)
        if msg is None or msg.is_extended_id or msg.is_error_frame:
            continue
        if msg.arbitration_id == PING_ID:
            _send(bus, PONG_ID, invert(msg.data))
        elif msg.arbitration_id == BURST_ID:
            rounds = int.from_bytes(msg.data[:2], "big")
            for _ in range(rounds):
                for probe in PROBE_IDS:
                    _send(bus, probe, probe.to_bytes(2, "big"))
                    _send(bus, probe, probe.to_bytes(2, "big"), extended=True)
            _send(bus, BURST_DONE_ID, rounds.to_bytes(2, "big"))
        elif msg.arbitration_id == ERRORS_ID:
            for error_class, data in ERROR_FRAMES:
                bus.send(
                    can.Message(
                        arbitration_id=error_class, data=data, is_error_frame=True, is_extended_id=False
                    )
                )
            _send(bus, ERRORS_DONE_ID, b"")
        elif msg.arbitration_id == STOP_ID:
            return 0
        else:
            continue  # not a command (our own replies come back on udp_multicast in the netns)
        last_command = time.monotonic()
    log.error("no command for %.0f s, giving up", idle_limit_s)
    return 3


@dataclass
class PingResult:
    """Requests and replies of a ping run, plus every other frame seen meanwhile."""

    requests: list[can.Message] = field(default_factory=list)
    replies: list[can.Message] = field(default_factory=list)
    skipped: list[can.Message] = field(default_factory=list)


def ping(bus: can.BusABC, count: int, timeout_s: float) -> PingResult:
    """Send ``count`` pings one at a time, each waiting up to ``timeout_s`` s for its reply.

    Raises
    ------
    TimeoutError
        When a reply does not come within ``timeout_s``; the message names the ping number.
    """
    result = PingResult()
    for index in range(count):
        request = can.Message(arbitration_id=PING_ID, data=ping_payload(index), is_extended_id=False)
        bus.send(request)
        result.requests.append(request)
        try:
            others, reply = collect_until(bus, PONG_ID, timeout_s)
        except TimeoutError as err:
            raise TimeoutError(f"ping {index} of {count}: {err}") from err
        result.skipped.extend(others)
        result.replies.append(reply)
    return result


def collect_until(bus: can.BusABC, end_id: int, timeout_s: float) -> tuple[list[can.Message], can.Message]:
    """Receive until a standard data frame with ``end_id``: return the frames before it, and it.

    Raises
    ------
    TimeoutError
        When no such frame comes within ``timeout_s`` seconds.
    """
    seen: list[can.Message] = []
    deadline = time.monotonic() + timeout_s
    while (remaining := deadline - time.monotonic()) > 0:
        msg = bus.recv(timeout=remaining)
        if msg is None:
            break
        if msg.arbitration_id == end_id and not msg.is_extended_id and not msg.is_error_frame:
            return seen, msg
        seen.append(msg)
    raise TimeoutError(f"no frame 0x{end_id:03X} within {timeout_s} s ({len(seen)} other frames seen)")


def wait_ready(proc: subprocess.Popen[bytes], timeout_s: float) -> None:
    """Wait until the peer ``proc`` writes its ``ready`` line on stdout (a pipe).

    Raises
    ------
    RuntimeError
        When the peer exits or writes something else first, or is not ready within ``timeout_s``.
    """
    assert proc.stdout is not None, "the peer's stdout must be a pipe"
    fd = proc.stdout.fileno()
    buffer = b""
    deadline = time.monotonic() + timeout_s
    while b"\n" not in buffer:
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            raise RuntimeError(f"peer not ready within {timeout_s} s (stdout so far: {buffer!r})")
        readable, _, _ = select.select([fd], [], [], remaining)
        if readable:
            chunk = os.read(fd, 4096)
            if not chunk:
                raise RuntimeError(f"peer exited with {proc.wait()} before it was ready")
            buffer += chunk
    if buffer.split(b"\n", 1)[0] != b"ready":
        raise RuntimeError(f"peer said {buffer!r} instead of ready")


def _frame_json(msg: can.Message) -> list[Any]:
    return [msg.arbitration_id, msg.is_extended_id, bytes(msg.data).hex()]


def main(argv: Sequence[str] | None = None) -> int:
    """Command line: ``serve`` answers commands, ``ping`` runs the client side and prints JSON."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    parser.add_argument("mode", choices=("serve", "ping"))
    parser.add_argument("--interface", required=True, help="python-can interface, e.g. socketcan")
    parser.add_argument("--channel", required=True, help="e.g. vcan0 or a multicast group")
    parser.add_argument("--count", type=int, default=100, help="pings to send (ping mode)")
    parser.add_argument("--timeout", type=float, default=10.0, help="seconds to wait for each reply")
    parser.add_argument("--stop", action="store_true", help="send the stop command when done (ping mode)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="can_peer %(levelname)s: %(message)s")

    with open_bus(args.interface, args.channel) as bus:
        if args.mode == "serve":
            sys.stdout.write("ready\n")
            sys.stdout.flush()
            return serve(bus)
        result = ping(bus, args.count, args.timeout)
        if args.stop:
            _send(bus, STOP_ID, b"")
    json.dump(
        {
            "requests": [_frame_json(m) for m in result.requests],
            "replies": [_frame_json(m) for m in result.replies],
            "skipped": [_frame_json(m) for m in result.skipped],
        },
        sys.stdout,
    )
    sys.stdout.write("\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
