"""What the publisher waits for and how it cuts rows into batches, over loopback Zenoh."""

from __future__ import annotations

import time
from collections.abc import Callable

import zenoh

from hild.telemetry.config import TelemetryConfig, zenoh_config
from hild.telemetry.publisher import TelemetryPublisher
from hild.telemetry.ring import TelemetryRing
from hild.telemetry.schema import FIELDS, MAX_BATCH_ROWS, decode_batch
from tests.telemetry_support import free_port


def _wait(cond: Callable[[], bool], timeout_s: float = 10.0, poll: Callable[[], None] | None = None) -> bool:
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if poll is not None:
            poll()
        if cond():
            return True
        time.sleep(0.005)
    return False


def _values(cycle: int) -> list[float | int]:
    """A row's values: ``cycle``, ``t`` = cycle ms, zeros for the rest."""
    return [cycle, cycle * 1e-3, *(0.0 if code in "fd" else 0 for _, code, _, _ in FIELDS[2:])]


def test_subscribers_ready_needs_the_events_subscriber_as_well_as_the_telemetry_one() -> None:
    """What --wait-subscriber waits for: a viewer whose events subscriber has not matched yet would lose the
    first state changes (INIT -> READY -> ACTIVE) though every row reached it."""
    port = free_port()
    pub = TelemetryPublisher(TelemetryConfig(rig="t1", listen=(f"tcp/127.0.0.1:{port}",)), TelemetryRing(256))
    peer = zenoh.open(zenoh_config("peer", [], [f"tcp/127.0.0.1:{port}"]))
    try:
        assert not pub.subscribers_ready()
        tel = peer.declare_subscriber("hild/t1/telemetry", zenoh.handlers.RingChannel(4))
        assert _wait(pub.has_subscribers)
        assert not pub.subscribers_ready()
        events = peer.declare_subscriber("hild/t1/events", zenoh.handlers.RingChannel(4))
        assert _wait(pub.subscribers_ready)
        events.undeclare()
        tel.undeclare()
    finally:
        pub.close()
        peer.close()


def test_a_backlog_goes_in_batches_of_at_most_max_batch_rows() -> None:
    port = free_port()
    # BLOCK: what is asserted is how the backlog is cut into batches, not DROP's behaviour on a loaded host
    cfg = TelemetryConfig(rig="big", listen=(f"tcp/127.0.0.1:{port}",), congestion="block", ring_cycles=20_000)
    ring = TelemetryRing(MAX_BATCH_ROWS + 200)
    pub = TelemetryPublisher(cfg, ring)
    peer = zenoh.open(zenoh_config("peer", [], [f"tcp/127.0.0.1:{port}"]))
    try:
        sub = peer.declare_subscriber("hild/big/telemetry", zenoh.handlers.FifoChannel(16))
        assert _wait(pub.has_subscribers)
        for c in range(MAX_BATCH_ROWS + 100):  # a publisher that fell this far behind (a stall)
            ring.write_values(*_values(c))
        pub.flush()
        got: list[tuple[int, int, int]] = []

        def drain() -> None:
            while (s := sub.try_recv()) is not None:
                h, rows = decode_batch(s.payload.to_bytes())
                got.append((h.first_seq, h.count, int(rows["cycle"][-1])))

        assert _wait(lambda: len(got) == 2, timeout_s=60.0, poll=drain)
        assert got == [(0, MAX_BATCH_ROWS, MAX_BATCH_ROWS - 1), (MAX_BATCH_ROWS, 100, MAX_BATCH_ROWS + 99)]
        assert pub.stats()["rows_lost"] == 0
    finally:
        pub.close()
        peer.close()
