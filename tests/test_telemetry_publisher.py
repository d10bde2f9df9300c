"""The publisher over loopback Zenoh: every row delivered in order, queries, events, failures counted."""

from __future__ import annotations

import itertools
import json
import math
import threading
import time
from collections.abc import Iterator
from typing import Any

import pytest
import zenoh

from benchmarks.harness import paced
from hild.telemetry import guard
from hild.telemetry.config import TelemetryConfig, zenoh_config
from hild.telemetry.publisher import TelemetryPublisher
from hild.telemetry.ring import TelemetryRing
from hild.telemetry.schema import SCHEMA_VERSION, decode_batch
from hild.telemetry.synthetic import synthetic_row
from tests.telemetry_support import free_port


def _wait(cond: Any, timeout_s: float = 10.0, poll: Any = None) -> bool:
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if poll is not None:
            poll()
        if cond():
            return True
        time.sleep(0.005)
    return False


@pytest.fixture
def link() -> Iterator[tuple[TelemetryPublisher, Any]]:
    """A publisher listening on a free loopback port and a peer session connected to it."""
    port = free_port()
    cfg = TelemetryConfig(rig="t1", listen=(f"tcp/127.0.0.1:{port}",), batch_cycles=50, close_timeout_s=2.0)
    pub = TelemetryPublisher(cfg, TelemetryRing(8192))
    peer = zenoh.open(zenoh_config("peer", [], [f"tcp/127.0.0.1:{port}"]))
    yield pub, peer
    pub.close()
    peer.close()


#: the paced run: 2000 rows at 1 kHz, some 40 batches at the publisher's pace, each row counted
PACED_S = 2.0


def test_every_row_of_a_paced_1khz_run_arrives_in_order(link: tuple[TelemetryPublisher, Any]) -> None:
    pub, peer = link
    sub = peer.declare_subscriber("hild/*/telemetry", zenoh.handlers.FifoChannel(1024))
    assert _wait(pub.has_subscribers)
    assert pub.ring is not None
    write, service = pub.ring.write_values, pub.service
    written: list[int] = []

    def body(cycle: int, t: float, late: float) -> None:
        write(*synthetic_row(cycle, t, late))
        written.append(cycle)
        service(0)

    stats = paced(PACED_S, body)
    pub.flush()
    got: list[int] = []
    seqs: list[tuple[int, int]] = []

    def drain() -> None:
        while (sample := sub.try_recv()) is not None:
            h, rows = decode_batch(sample.payload.to_bytes())
            assert str(sample.key_expr) == "hild/t1/telemetry" and h.rig == "t1"
            seqs.append((h.first_seq, h.count))
            got.extend(rows["cycle"].tolist())

    assert _wait(lambda: len(got) >= len(written), poll=drain)
    # every deadline of the run was run or skipped (a stalled host skips some; the cycle numbers skip with them)
    assert stats.cycles == len(written) > 0 and stats.cycles + stats.overruns >= PACED_S * 1000
    assert got == written  # every row, in cycle order, none twice
    assert all(a + n == b for (a, n), (b, _) in itertools.pairwise(seqs))  # contiguous sequence numbers
    assert pub.stats()["rows_sent"] == len(written) and pub.stats()["rows_lost"] == 0


def test_a_query_gets_status_config_and_schema(link: tuple[TelemetryPublisher, Any]) -> None:
    pub, peer = link
    pub.status({"state": "ACTIVE", "fault": "NONE", "cycles": 12})
    pub.set_info({"controller": "eso-bsmc", "rate_hz": 1000.0})
    doc: dict[str, Any] = {}
    for _attempt in range(3):  # the queryable's declaration may still be on its way to the peer
        replies = peer.get("hild/t1/query", timeout=2.0)

        def poll(replies: Any = replies) -> None:
            pub.service()
            reply = replies.try_recv()
            if reply is not None and reply.ok is not None:
                doc.update(json.loads(reply.ok.payload.to_bytes()))

        if _wait(lambda: bool(doc), timeout_s=2.5, poll=poll):
            break
    assert doc, "no reply to the query"
    assert doc["rig"] == "t1" and doc["status"]["state"] == "ACTIVE" and doc["status"]["cycles"] == 12
    assert doc["config"]["listen"] == list(pub.cfg.listen) and doc["info"]["controller"] == "eso-bsmc"
    assert doc["schema"]["version"] == SCHEMA_VERSION and len(doc["schema"]["fields"]) == 31
    assert pub.queries_answered == 1


def test_events_and_status_are_published_as_json(link: tuple[TelemetryPublisher, Any]) -> None:
    pub, peer = link
    events = peer.declare_subscriber("hild/t1/events", zenoh.handlers.FifoChannel(64))
    status = peer.declare_subscriber("hild/t1/status", zenoh.handlers.FifoChannel(64))
    assert _wait(lambda: pub._event_pub.matching_status.matching and pub._status_pub.matching_status.matching)
    assert pub.ring is not None
    pub.ring.write_values(*synthetic_row(41, 0.041))
    pub.event("fault", "position 0.21 m beyond the limit 0.2 m", state="FAULT", previous="ACTIVE")
    pub.event("state", "operator stop", state="STOPPED", previous="FAULT")
    pub.status({"state": "STOPPED", "fault": "POSITION_LIMIT"})
    got_e: list[dict[str, Any]] = []
    got_s: list[dict[str, Any]] = []

    def poll() -> None:
        pub.service()
        while (e := events.try_recv()) is not None:
            got_e.append(json.loads(e.payload.to_bytes()))
        while (s := status.try_recv()) is not None:
            got_s.append(json.loads(s.payload.to_bytes()))

    assert _wait(lambda: len(got_e) == 2 and len(got_s) == 1, poll=poll)
    assert [e["kind"] for e in got_e] == ["fault", "state"]
    assert got_e[0]["reason"].startswith("position 0.21 m") and got_e[0]["rig"] == "t1"
    assert got_e[0]["cycle"] == 41 and got_e[0]["t"] == pytest.approx(0.041)
    assert got_s[0]["fault"] == "POSITION_LIMIT" and got_s[0]["telemetry"]["events_sent"] == 2
    assert got_s[0]["telemetry"]["subscribers"] is False  # nobody subscribes to hild/t1/telemetry here


def test_messages_sent_to_its_keys_change_nothing(link: tuple[TelemetryPublisher, Any]) -> None:
    pub, peer = link
    before = pub.query_doc()
    for leaf in ("telemetry", "status", "events", "query", "control"):
        peer.put(f"hild/t1/{leaf}", b'{"state": "ACTIVE", "u": 10}')
    time.sleep(0.2)
    for _ in range(50):
        pub.service()
    after = pub.query_doc()
    before["status"].pop("mono_ns"), after["status"].pop("mono_ns")
    assert after == before


def test_a_failed_put_is_counted_never_raised() -> None:
    cfg = TelemetryConfig(rig="t2", listen=(f"tcp/127.0.0.1:{free_port()}",), batch_cycles=5)
    pub = TelemetryPublisher(cfg)
    assert pub.ring is not None
    pub._session.close()  # the session is gone under the publisher
    for c in range(20):
        pub.ring.write_values(*synthetic_row(c, c * 1e-3))
        pub.service()
    pub.event("fault", "x")
    pub.flush()
    assert pub.put_errors >= 4 and pub.rows_sent == 0 and pub.rows_failed == 20 and pub.last_error
    assert pub.close() is True


def test_a_producer_that_lost_more_rows_than_the_header_holds_still_publishes() -> None:
    """The header's ``lost`` is a u32; the reader's count is not bounded. Past 2^32 - 1 rows lost (weeks of a
    long test whose cycles left no time to publish) the count saturates in the header instead of raising
    ``struct.error`` out of service() into the loop."""
    cfg = TelemetryConfig(rig="t5", listen=(f"tcp/127.0.0.1:{free_port()}",), batch_cycles=5)
    pub = TelemetryPublisher(cfg, TelemetryRing(8))
    sent: list[bytes] = []

    class Recording:
        def put(self, payload: bytes) -> None:
            sent.append(payload)

    real = pub._pub
    pub._pub = Recording()  # type: ignore[assignment]
    try:
        pub._reader.lost = 2**32 - 1  # as after a run that lost that many rows
        for c in range(20):  # the reader is lapped once more: 12 rows more lost
            pub.ring.write_values(*synthetic_row(c, c * 1e-3))
        pub.service()
        h, rows = decode_batch(sent[0])
        assert (h.first_seq, h.count, h.lost) == (12, 8, 2**32 - 1) and rows["cycle"].tolist() == list(range(12, 20))
        assert pub.stats()["rows_lost"] == 2**32 - 1 + 12 and pub.rows_sent == 8
    finally:
        pub._pub = real
        pub.close()


def test_a_status_or_event_with_nan_is_sent_as_json_the_viewer_takes() -> None:
    """A daemon whose position transducer has not sent a frame yet has ``position`` NaN in its status (a
    detector's value may be inf): what goes out must be JSON (null), not the ``NaN`` that every viewer's check
    (and any strict parser) refuses as a hostile message, losing each status while the sensor is silent."""
    cfg = TelemetryConfig(rig="t6", listen=(f"tcp/127.0.0.1:{free_port()}",), batch_cycles=5)
    pub = TelemetryPublisher(cfg, TelemetryRing(16))
    sent: dict[str, list[bytes]] = {"status": [], "events": []}

    class Recording:
        def __init__(self, leaf: str) -> None:
            self.leaf = leaf

        def put(self, payload: str) -> None:
            sent[self.leaf].append(payload.encode())

    real = pub._status_pub, pub._event_pub
    pub._status_pub, pub._event_pub = Recording("status"), Recording("events")  # type: ignore[assignment]
    try:
        pub.status({"state": "INIT", "fault": "NONE", "position": math.nan, "program": {"left_s": math.inf}})
        pub.event("detector", "p1 beyond its bound", value=-math.inf, bound=2e7, state="RUNNING")
        pub.service()
        pub.service()
        status = guard.check_status(guard.parse_json(sent["status"][0], "status"), "t6")
        event = guard.check_event(guard.parse_json(sent["events"][0], "event"), "t6")
        assert status["position"] is None and status["program"] == {"left_s": None} and status["state"] == "INIT"
        assert event["value"] is None and event["bound"] == 2e7
    finally:
        pub._status_pub, pub._event_pub = real
        pub.close()


def test_service_does_nothing_when_the_cycle_has_no_time_left() -> None:
    now = [1_000_000_000]
    cfg = TelemetryConfig(rig="t3", listen=(f"tcp/127.0.0.1:{free_port()}",), batch_cycles=5)
    pub = TelemetryPublisher(cfg, clock_ns=lambda: now[0])
    assert pub.ring is not None
    try:
        for c in range(10):
            pub.ring.write_values(*synthetic_row(c, c * 1e-3))
        pub.service(until_ns=now[0] + 100_000)  # 100 us left: below the budget
        assert pub.batches_sent == 0
        pub.service(until_ns=now[0] + 900_000)
        assert pub.batches_sent == 1 and pub.rows_sent == 10
    finally:
        pub.close()


def test_close_waits_a_bounded_time_for_a_session_that_hangs() -> None:
    cfg = TelemetryConfig(rig="t4", listen=(f"tcp/127.0.0.1:{free_port()}",))
    pub = TelemetryPublisher(cfg)
    real = pub._session
    release = threading.Event()

    class Hanging:
        def close(self) -> None:
            release.wait(30)

    pub._session = Hanging()  # type: ignore[assignment]
    t0 = time.monotonic()
    try:
        assert pub.close(timeout_s=0.3) is False
        assert time.monotonic() - t0 < 2.0
        assert pub.close() is True  # idempotent
    finally:
        release.set()
        real.close()
