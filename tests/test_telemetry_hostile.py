"""A hostile-input corpus for everything the viewer ingests: batches, events, status documents, query replies.

Anyone on the Zenoh network can put on a rig's keys. Each malformed message of the corpus goes through the
viewer's ingest path: none raises, each is counted under its cause, the next valid message is taken, the
rejection state stays one counter per cause, and memory stays under a stated bound (tracemalloc peak). A few go
over a loopback Zenoh session to a live ``hild view`` ingest.
"""

from __future__ import annotations

import json
import logging
import math
import struct
import time
import tracemalloc
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import rerun as rr
from hypothesis import given, settings
from hypothesis import strategies as st

from hild.telemetry import guard
from hild.telemetry.config import TelemetryConfig
from hild.telemetry.errors import MessageError
from hild.telemetry.guard import MAX_JSON_BYTES, MAX_JSON_DEPTH, Cause, json_depth, parse_json
from hild.telemetry.ingest import Ingest
from hild.telemetry.schema import FIELDS, HEADER_SIZE, MAX_BATCH_ROWS, ROW, describe, encode_batch

#: Bound on the Python heap the whole corpus may take at its peak (tracemalloc), payloads built beforehand.
MEMORY_BOUND = 4 * 1024 * 1024
#: Longest any one message may take through the ingest path (a hang or a super-linear scan would show here).
HANG_S = 5.0
RIG = "h1"


def row(cycle: int = 0, t: float = 0.0) -> bytes:
    """One row: ``cycle``, ``t`` and zeros (floats for the float fields, 0 for the integer ones)."""
    rest = [0.0 if code in "fd" else 0 for _, code, _, _ in FIELDS[2:]]
    return ROW.pack(cycle, t, *rest)


def batch(rig: str = RIG, seq: int = 0, rows: bytes | None = None) -> bytes:
    return encode_batch(rig, seq, row() if rows is None else rows)


def patched(buf: bytes, fmt: str, offset: int, *values: Any) -> bytes:
    out = bytearray(buf)
    struct.pack_into(fmt, out, offset, *values)
    return bytes(out)


def row_with_cycle(cycle: int) -> bytes:
    """A row whose cycle is any uint64 (the packer refuses nothing in range; the viewer must)."""
    return struct.pack("<Q", cycle) + row()[8:]


def nested(depth: int, leaf: str = "1") -> bytes:
    return ("[" * depth + leaf + "]" * depth).encode()


def event(**over: Any) -> bytes:
    doc = {"rig": RIG, "kind": "state", "reason": "ok", "state": "READY", "previous": "INIT", "fault": "NONE",
           "mono_ns": 123, "cycle": 5, "t": 0.005} | over  # fmt: skip
    return json.dumps(doc).encode()


def status(**over: Any) -> bytes:
    doc = {"rig": RIG, "mono_ns": 1, "state": "ACTIVE", "fault": "NONE", "reason": "", "cycles": 10,
           "overruns": 0, "bus": {"rx_frames": {"0x101": 3}}, "telemetry": {"rows_sent": 3}} | over  # fmt: skip
    return json.dumps(doc).encode()


def raw_json(template: bytes, token: bytes) -> bytes:
    """``template`` with ``@`` replaced by ``token``: JSON Python's json.dumps would never write (NaN, 1e400)."""
    return template.replace(b"@", token)


EVENT_T = b'{"rig": "h1", "kind": "state", "reason": "x", "t": @}'
STATUS_X = b'{"rig": "h1", "state": "ACTIVE", "cycles": @}'

# (name, kind, payload, cause); kind is the key the message comes on. Rig names are the key's (RIG) unless said.
CORPUS: list[tuple[str, str, bytes, Cause]] = [
    # --- batches
    ("cycle 2^64-1", "telemetry", batch(rows=row_with_cycle(2**64 - 1)), Cause.CYCLE_RANGE),
    ("cycle 2^63", "telemetry", batch(rows=row() + row_with_cycle(2**63)), Cause.CYCLE_RANGE),
    ("first_seq 2^64-1", "telemetry", patched(batch(), "<Q", 12, 2**64 - 1), Cause.CYCLE_RANGE),
    ("first_cycle 2^63", "telemetry", patched(batch(), "<Q", 20, 2**63), Cause.CYCLE_RANGE),
    ("t NaN", "telemetry", batch(rows=row(0, math.nan)), Cause.TIME_RANGE),
    ("t inf", "telemetry", batch(rows=row(0, math.inf)), Cause.TIME_RANGE),
    ("t -inf", "telemetry", batch(rows=row(0, -math.inf)), Cause.TIME_RANGE),
    ("t 1e300", "telemetry", batch(rows=row(0, 1e300)), Cause.TIME_RANGE),
    ("t negative", "telemetry", batch(rows=row(0, -1.0)), Cause.TIME_RANGE),
    ("empty", "telemetry", b"", Cause.MALFORMED_BATCH),
    ("shorter than the header", "telemetry", batch()[:10], Cause.MALFORMED_BATCH),
    ("truncated by a byte", "telemetry", batch()[:-1], Cause.MALFORMED_BATCH),
    ("a byte too many", "telemetry", batch() + b"\0", Cause.MALFORMED_BATCH),
    ("count says 2 rows, 1 there", "telemetry", patched(batch(), "<I", 28, 2), Cause.MALFORMED_BATCH),
    ("bad magic", "telemetry", b"XXXX" + batch()[4:], Cause.MALFORMED_BATCH),
    ("JSON on the telemetry key", "telemetry", b'{"cycle": 1}' + b" " * 40, Cause.MALFORMED_BATCH),
    ("schema version 1 (before force, segment, cycle_count)", "telemetry", patched(batch(), "<H", 4, 1),
     Cause.OTHER_SCHEMA),
    ("schema version 3", "telemetry", patched(batch(), "<H", 4, 3), Cause.OTHER_SCHEMA),
    ("unknown schema id", "telemetry", patched(batch(), "<I", 8, 0xDEADBEEF), Cause.OTHER_SCHEMA),
    ("wrong row size", "telemetry", patched(batch(), "<H", 6, ROW.size - 1), Cause.OTHER_SCHEMA),
    ("count 2^32-1", "telemetry", patched(batch(), "<I", 28, 2**32 - 1), Cause.BATCH_TOO_LARGE),
    ("count one beyond the bound", "telemetry", patched(batch(), "<I", 28, MAX_BATCH_ROWS + 1), Cause.BATCH_TOO_LARGE),
    ("10 MB", "telemetry", batch()[: HEADER_SIZE + 2] + b"\0" * 10_000_000, Cause.BATCH_TOO_LARGE),
    ("rig name not UTF-8", "telemetry", patched(batch("hh"), "2s", HEADER_SIZE, b"\xff\xfe"), Cause.BAD_RIG),
    ("rig name with a slash", "telemetry", patched(batch("hh"), "2s", HEADER_SIZE, b"a/"), Cause.BAD_RIG),
    ("rig name empty", "telemetry", patched(batch(), "<B", 36, 0)[:HEADER_SIZE] + row(), Cause.BAD_RIG),
    ("another rig than the key's", "telemetry", batch("other"), Cause.BAD_RIG),
    # --- events
    ("t 1e400", "events", raw_json(EVENT_T, b"1e400"), Cause.JSON_NUMBER),
    ("t -1e400", "events", raw_json(EVENT_T, b"-1e400"), Cause.JSON_NUMBER),
    ("t NaN", "events", raw_json(EVENT_T, b"NaN"), Cause.JSON_NUMBER),
    ("t Infinity", "events", raw_json(EVENT_T, b"Infinity"), Cause.JSON_NUMBER),
    ("t 1e300", "events", event(t=1e300), Cause.TIME_RANGE),
    ("t negative", "events", event(t=-0.5), Cause.TIME_RANGE),
    ("t a string", "events", event(t="soon"), Cause.BAD_FIELD),
    ("t true", "events", event(t=True), Cause.BAD_FIELD),
    ("t null", "events", event(t=None), Cause.BAD_FIELD),
    ("cycle 2^64-1", "events", event(cycle=2**64 - 1), Cause.JSON_NUMBER),
    ("cycle -1", "events", event(cycle=-1), Cause.CYCLE_RANGE),
    ("an integer of 5000 digits", "events", raw_json(EVENT_T, b"9" * 5000), Cause.JSON_NUMBER),
    ("nested 10^4 deep", "events", b'{"x": ' + nested(10_000) + b"}", Cause.JSON_TOO_DEEP),
    ("nested 10^5 deep", "events", b'{"x": ' + nested(100_000) + b"}", Cause.JSON_TOO_LARGE),
    ("nested one beyond the bound", "events", b'{"x": ' + nested(MAX_JSON_DEPTH) + b"}", Cause.JSON_TOO_DEEP),
    ("10 MB", "events", event(reason="x" * 10_000_000), Cause.JSON_TOO_LARGE),
    ("one byte beyond the size bound", "events", b" " * (MAX_JSON_BYTES + 1 - 2) + b"{}", Cause.JSON_TOO_LARGE),
    ("not UTF-8", "events", b'{"reason": "\xff"}', Cause.JSON_SYNTAX),
    ("not JSON", "events", b"HILT\x01\x00garbage", Cause.JSON_SYNTAX),
    ("truncated JSON", "events", event()[:-3], Cause.JSON_SYNTAX),
    ("a JSON list", "events", b"[1, 2]", Cause.JSON_SYNTAX),
    ("a JSON string", "events", b'"READY"', Cause.JSON_SYNTAX),
    ("empty", "events", b"", Cause.JSON_SYNTAX),
    ("a string too long", "events", event(reason="r" * 5000), Cause.BAD_FIELD),
    ("a key too long", "events", json.dumps({"k" * 5000: 1}).encode(), Cause.BAD_FIELD),
    ("a deep string too long", "events", event(extra=[{"a": "s" * 5000}]), Cause.BAD_FIELD),
    ("kind a number", "events", event(kind=5), Cause.BAD_FIELD),
    ("state a list", "events", event(state=["READY"]), Cause.BAD_FIELD),
    ("another rig inside", "events", event(rig="other"), Cause.BAD_RIG),
    # --- status
    ("nested 10^4 deep", "status", b'{"bus": ' + nested(10_000, "{}") + b"}", Cause.JSON_TOO_DEEP),
    ("objects nested 10^4 deep", "status", b'{"a":' * 10_000 + b"1" + b"}" * 10_000, Cause.JSON_TOO_DEEP),
    ("cycles NaN", "status", raw_json(STATUS_X, b"NaN"), Cause.JSON_NUMBER),
    ("cycles 1e400", "status", raw_json(STATUS_X, b"1e400"), Cause.JSON_NUMBER),
    ("cycles 2^64", "status", status(cycles=2**64), Cause.JSON_NUMBER),
    ("cycles a float", "status", status(cycles=1.5), Cause.BAD_FIELD),
    ("state a list", "status", status(state=[]), Cause.BAD_FIELD),
    ("telemetry a string", "status", status(telemetry="lots"), Cause.BAD_FIELD),
    ("another rig inside", "status", status(rig="other"), Cause.BAD_RIG),
    ("not JSON", "status", b"\x00\x01\x02", Cause.JSON_SYNTAX),
]

#: Messages on the key of a rig whose name a viewer must refuse (Zenoh allows far more in a key chunk).
BAD_KEY_RIGS = ["", "two words", "x" * 65, "ü", "a.b"]


def valid(kind: str, seq: int) -> bytes:
    return {"telemetry": lambda: batch(seq=seq, rows=row(seq, seq * 1e-3)), "events": event,
            "status": status}[kind]()  # fmt: skip


@pytest.fixture
def ingest(tmp_path: Path) -> Iterator[Ingest]:
    rec = rr.RecordingStream("hild-hostile", make_default=False)
    rec.save(str(tmp_path / "hostile.rrd"))
    yield Ingest(rec, send_blueprint=False)
    rec.disconnect()


def feed(ing: Ingest, kind: str, payload: bytes, rig: str = RIG) -> bool:
    if kind == "telemetry":
        return ing.feed_batch(payload, rig) > 0
    return (ing.feed_event if kind == "events" else ing.feed_status)(payload, rig)


def test_the_corpus_is_counted_by_cause_and_a_valid_message_is_taken_after_each(ingest: Ingest) -> None:
    assert all(feed(ingest, k, valid(k, 0)) for k in ("telemetry", "events", "status"))  # the valid ones pass
    outcome: dict[str, str] = {}
    slowest = 0.0
    tracemalloc.start()
    try:
        for i, (name, kind, payload, cause) in enumerate(CORPUS, start=1):
            before = dict(ingest.rejects.counts)
            t0 = time.perf_counter()
            taken = feed(ingest, kind, payload)  # raises nothing: a raise fails the test here
            slowest = max(slowest, time.perf_counter() - t0)
            after = ingest.rejects.counts
            outcome[f"{kind}: {name}"] = next((c.value for c in Cause if after[c] != before[c]), "taken")
            assert not taken and after[cause] == before[cause] + 1, (kind, name, outcome[f"{kind}: {name}"])
            assert sum(after.values()) == sum(before.values()) + 1
            assert feed(ingest, kind, valid(kind, i)), (kind, name)  # the viewer still takes the next good one
        for rig in BAD_KEY_RIGS:
            for kind in ("telemetry", "events", "status"):
                assert not feed(ingest, kind, valid(kind, 0), rig=rig)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < MEMORY_BOUND, peak
    assert slowest < HANG_S
    assert set(ingest.rigs) == {RIG}
    assert ingest.rejects.counts[Cause.BAD_RIG] == 6 + 3 * len(BAD_KEY_RIGS)
    assert ingest.rejected == len(CORPUS) + 3 * len(BAD_KEY_RIGS)
    assert list(ingest.rejects.counts) == list(Cause)  # one counter per cause, whatever arrived
    assert set(ingest.stats()["rejected_by_cause"]) == {c.value for c in Cause} - {Cause.TOO_MANY_RIGS.value}
    ingest.flush()
    s = ingest.stats()["rigs"][RIG]
    assert s["rows"] == s["logged"] == sum(k == "telemetry" for _, k, _, _ in CORPUS) + 1


def test_a_thousand_distinct_rejections_log_one_line_per_cause_then_a_summary(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    now = [0.0]
    rec = rr.RecordingStream("hild-hostile", make_default=False)
    rec.save(str(tmp_path / "summary.rrd"))
    ing = Ingest(rec, clock=lambda: now[0], send_blueprint=False, summary_s=10.0)
    tracemalloc.start()
    try:
        with caplog.at_level(logging.WARNING):
            for i in range(1000):  # every payload a distinct byte pattern
                ing.feed_batch(patched(batch(), "<I", 8, i), RIG)  # another schema id each time
                ing.feed_event(raw_json(EVENT_T, f"{i + 1}e400".encode()), RIG)
                ing.feed_status(f'{{"x": {"[" * (20 + i % 50)}]}}'.encode(), RIG)
            ing.tick()  # no summary before summary_s has passed
            n_first = len(caplog.records)
            now[0] = 10.0
            ing.tick()
            now[0] = 20.0
            ing.tick()  # nothing new: no line
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
        rec.disconnect()
    firsts = [r.getMessage() for r in caplog.records[:n_first]]
    assert n_first == 3 and "another schema" in firsts[0] and "0xdeadbeef" not in firsts[0]
    assert "batch schema id 0x00000000" in firsts[0]  # the example is the first one's
    summaries = [r.getMessage() for r in caplog.records[n_first:]]
    assert summaries == [
        "3000 messages rejected in the last 10 s (another schema: 1000, JSON too deep: 1000, "
        "JSON number non-finite or out of range: 1000)"
    ]
    assert peak < MEMORY_BOUND and ing.rejected == 3000


def test_rigs_beyond_the_bound_are_refused(ingest: Ingest) -> None:
    ingest.max_rigs = 3
    for i in range(3):
        assert ingest.feed_event(event(rig=f"r{i}"), f"r{i}")
    assert not ingest.feed_event(event(rig="r3"), "r3")
    assert ingest.feed_batch(batch("r4"), "r4") == 0
    assert ingest.rejects.counts[Cause.TOO_MANY_RIGS] == 2 and set(ingest.rigs) == {"r0", "r1", "r2"}
    assert ingest.feed_batch(batch("r1"), "r1") == 1  # the known ones go on


def query_reply(**over: Any) -> dict[str, Any]:
    st = json.loads(status())
    return {"rig": RIG, "status": st, "config": TelemetryConfig(rig=RIG).summary(), "info": {"rate_hz": 1000.0},
            "schema": describe()} | over  # fmt: skip


def _schema_with(**over: Any) -> dict[str, Any]:
    return describe() | over


NO_OFFSET = {"name": "x", "code": "Q", "unit": "", "doc": ""}
QUERY_CORPUS: list[tuple[str, bytes, Cause]] = [
    ("no schema", json.dumps({k: v for k, v in query_reply().items() if k != "schema"}).encode(), Cause.BAD_FIELD),
    ("schema a list", json.dumps(query_reply(schema=[])).encode(), Cause.BAD_FIELD),
    ("schema without fields", json.dumps(query_reply(schema={"version": 1})).encode(), Cause.BAD_FIELD),
    ("fields not objects", json.dumps(query_reply(schema=_schema_with(fields=[1]))).encode(), Cause.BAD_FIELD),
    (
        "a field without offset",
        json.dumps(query_reply(schema=_schema_with(fields=[NO_OFFSET]))).encode(),
        Cause.BAD_FIELD,
    ),
    (
        "a state not a number",
        json.dumps(query_reply(schema=_schema_with(states={"INIT": "0"}))).encode(),
        Cause.BAD_FIELD,
    ),
    ("schema_id 2^64", json.dumps(query_reply(schema=_schema_with(schema_id=2**64))).encode(), Cause.JSON_NUMBER),
    ("rig of another key", json.dumps(query_reply(rig="other")).encode(), Cause.BAD_RIG),
    ("status cycles -1", json.dumps(query_reply(status={"cycles": -1})).encode(), Cause.CYCLE_RANGE),
    ("nested 10^5 deep", b'{"info": ' + nested(100_000) + b"}", Cause.JSON_TOO_LARGE),
    ("nested 10^4 deep", b'{"info": ' + nested(10_000) + b"}", Cause.JSON_TOO_DEEP),
    ("NaN in info", json.dumps(query_reply(info={"x": math.nan})).encode(), Cause.JSON_NUMBER),
    ("not JSON", b"\xff\xff", Cause.JSON_SYNTAX),
]


@pytest.mark.parametrize(("name", "payload", "cause"), QUERY_CORPUS, ids=[q[0] for q in QUERY_CORPUS])
def test_query_replies_are_checked_before_use(name: str, payload: bytes, cause: Cause) -> None:
    with pytest.raises(MessageError) as err:
        guard.check_query_reply(payload, RIG)
    assert err.value.cause == cause, (name, str(err.value))


def test_a_real_query_reply_passes_its_check() -> None:
    doc = guard.check_query_reply(json.dumps(query_reply(), default=str).encode(), RIG)
    assert doc["schema"] == describe() and set(doc) == set(guard.QUERY_KEYS)
    assert set(describe()) == set(guard.SCHEMA_KEYS)  # the check knows every key the producer sends
    assert all(set(f) == set(guard.FIELD_KEYS) for f in describe()["fields"])


def _depth(v: Any) -> int:
    return (
        1 + max((_depth(x) for x in (v.values() if isinstance(v, dict) else v)), default=0)
        if isinstance(v, dict | list)
        else 0
    )


_text = st.text(alphabet=st.sampled_from('ab[]{}"\\\n é'), max_size=8)
_scalars = (
    st.none()
    | st.booleans()
    | st.integers(-(2**63), 2**63 - 1)
    | st.floats(allow_nan=False, allow_infinity=False)
    | _text
)
_json_values = st.recursive(
    _scalars,
    lambda kids: st.lists(kids, max_size=4) | st.dictionaries(_text, kids, max_size=4),
    max_leaves=30,
)


@settings(max_examples=300, deadline=None)
@given(_json_values)
def test_json_depth_is_the_nesting_of_any_json_document(value: Any) -> None:
    text = json.dumps(value, ensure_ascii=False)
    assert json_depth(text.encode()) == _depth(value)
    if isinstance(value, dict) and _depth(value) <= MAX_JSON_DEPTH and len(text.encode()) <= MAX_JSON_BYTES:
        assert parse_json(text.encode()) == value


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=200))
def test_any_bytes_are_taken_or_rejected_with_a_cause(payload: bytes) -> None:
    for check in (lambda p: guard.check_event(parse_json(p), RIG), lambda p: guard.check_status(parse_json(p), RIG)):
        try:
            check(payload)
        except MessageError as err:
            assert err.cause in set(Cause)


# ----- over a loopback Zenoh session, to a live viewer ingest ---------------------------------------------------
def test_a_live_viewer_survives_hostile_puts_and_takes_the_good_ones(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    import threading

    import zenoh

    from hild.telemetry.config import zenoh_config
    from tests.telemetry_support import free_port, live_view

    port = free_port()
    made, serve = live_view(monkeypatch, tmp_path)
    hostile = [(k, p, c) for n, k, p, c in CORPUS if n in ("cycle 2^64-1", "t 1e400", "nested 10^5 deep",
               "nested 10^4 deep", "t NaN", "10 MB", "unknown schema id", "truncated by a byte")]  # fmt: skip
    good = [("telemetry", valid("telemetry", 0)), ("events", event()), ("status", status())]
    result: dict[str, Any] = {}
    done = threading.Event()

    def stop() -> bool:
        if not made:
            return False
        s = made[0].stats()
        finished = made[0].rejected >= len(hostile) and s["rigs"].get(RIG, {}).get("rows", 0) >= 1
        return finished or done.is_set()

    viewer = threading.Thread(target=lambda: result.update(serve("--zenoh-listen", f"tcp/127.0.0.1:{port}",
                                                                 "--rig", RIG, stop=stop)))  # fmt: skip
    viewer.start()
    session = zenoh.open(zenoh_config("peer", [], [f"tcp/127.0.0.1:{port}"]))
    try:
        block = zenoh.CongestionControl.BLOCK  # every message must arrive, the 10 MB ones too, on a loaded host
        pubs = {k: session.declare_publisher(f"hild/{RIG}/{k}", congestion_control=block)
                for k in ("telemetry", "events", "status")}  # fmt: skip
        t_end = time.monotonic() + 30
        while not all(p.matching_status.matching for p in pubs.values()) and time.monotonic() < t_end:  # type: ignore[attr-defined]
            time.sleep(0.02)
        for kind, payload, _ in hostile:
            pubs[kind].put(payload)
        for kind, payload in good:
            pubs[kind].put(payload)
        viewer.join(timeout=60)
    finally:
        done.set()
        viewer.join(timeout=30)
        session.close()
    assert not viewer.is_alive() and result, "the viewer did not end"
    want: dict[str, int] = {}
    for _, _, cause in hostile:
        want[cause.value] = want.get(cause.value, 0) + 1
    assert result["rejected_by_cause"] == want
    assert result["rigs"][RIG]["rows"] == 1 and result["rigs"][RIG]["logged"] == 1
