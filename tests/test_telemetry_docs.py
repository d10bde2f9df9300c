"""docs/telemetry.md against the code, so that an independent client can rely on it: the fault codes, the schema
id's canonical text, and every key of the events, status documents and query replies the daemon really sends."""

from __future__ import annotations

import json
import math
import re
import zlib
from pathlib import Path
from typing import Any

import pytest

from hild.daemon.loop import Daemon
from hild.daemon.supervisor import Fault
from hild.telemetry import guard
from hild.telemetry.publisher import TelemetryPublisher
from hild.telemetry.schema import FIELD_NAMES, MAX_BATCH_ROWS, ROW_FORMAT, SCHEMA_ID, SCHEMA_VERSION, describe
from tests.daemon_support import run_sim, sim_config
from tests.fakeclock import FakeClock
from tests.telemetry_support import free_port

DOC = (Path(__file__).resolve().parents[1] / "docs" / "telemetry.md").read_text()


def section(title: str) -> str:
    """The text under the heading ``title`` (any level) up to the next heading."""
    m = re.search(rf"^#+ {re.escape(title)}\n(.*?)(?=^#+ )", DOC, re.S | re.M)
    assert m, f"no section {title!r} in docs/telemetry.md"
    return m.group(1)


def code_names(text: str) -> set[str]:
    return set(re.findall(r"`([A-Za-z_][A-Za-z0-9_]*)`", text))


def table_rows(text: str) -> list[list[str]]:
    rows = [
        [c.strip() for c in line.strip().strip("|").split("|")] for line in text.splitlines() if line.startswith("|")
    ]
    return [r for r in rows[2:]] if rows else []


def test_every_fault_code_is_documented_with_its_number() -> None:
    rows = table_rows(section("Fault codes"))
    documented = {(int(r[0]), r[1].strip("`")) for r in rows}
    assert {(int(f), f.name) for f in Fault} <= documented
    assert len({code for code, _ in documented}) == len(documented)  # one name per code
    assert all(Fault[name] == code for code, name in documented if name in Fault.__members__)


def test_the_schema_id_is_the_crc_of_the_documented_text() -> None:
    text = section("The row, schema version 2")
    canonical = re.search(r"```\n(v\d+;[^\n]+)\n```", text)
    assert canonical, "the canonical schema text is not in the doc"
    line = canonical.group(1)
    assert line == f"v{SCHEMA_VERSION};{ROW_FORMAT};{','.join(FIELD_NAMES)}"
    assert zlib.crc32(line.encode()) == SCHEMA_ID and f"`{SCHEMA_ID:#010x}`" in text


def test_the_query_reply_keys_and_schema_keys_are_documented() -> None:
    text = section("The query reply (`hild/<rig>/query`)")
    names = code_names(text)
    assert {r[0].strip("`") for r in table_rows(text)} == set(guard.QUERY_KEYS)
    assert set(describe()) <= names and set(guard.FIELD_KEYS) <= set(re.findall(r"\w+", text))
    assert f"at most {MAX_BATCH_ROWS} rows" in section("What a receiver accepts")


def test_the_receiver_bounds_and_causes_are_the_code_s() -> None:
    text = section("What a receiver accepts")
    causes = {r[0].strip("`") for r in table_rows(text.split("Rejections are counted")[1])}
    assert causes == {c.value for c in guard.Cause}
    for figure in (f"at most {guard.MAX_JSON_BYTES} bytes", f"at most {guard.MAX_JSON_DEPTH} deep",
                   f"at most {guard.MAX_STRING_CHARS} characters", f"[0, 1e{math.log10(guard.MAX_TIME_S):.0f}] s",
                   f"at most {guard.MAX_RIGS} rigs"):  # fmt: skip
        assert figure in text, figure


class _Recorder:
    """Stands for a Zenoh publisher: keeps every document put."""

    def __init__(self) -> None:
        self.docs: list[dict[str, Any]] = []

    def put(self, payload: str) -> None:
        self.docs.append(json.loads(payload))


@pytest.fixture(scope="module")
def sent() -> dict[str, Any]:
    """The events, last status and a query reply of a short daemon run on a fake clock (as they are put)."""
    port = free_port()
    cfg = sim_config(loop={"duration": 0.2}, telemetry={"enabled": True, "listen": [f"tcp/127.0.0.1:{port}"]})
    made: list[TelemetryPublisher] = []

    def publisher(daemon: Daemon, clock: FakeClock) -> TelemetryPublisher:
        pub = TelemetryPublisher(cfg.telemetry, ring=daemon.ring, clock_ns=clock)
        pub._event_pub, pub._status_pub = _Recorder(), _Recorder()  # type: ignore[assignment]
        made.append(pub)
        return pub

    run_sim(cfg, telemetry=publisher)
    pub = made[0]
    pub.flush()
    reply = json.loads(json.dumps(pub.query_doc(), default=str))
    out = {"events": pub._event_pub.docs, "status": pub._status_pub.docs[-1], "reply": reply}  # type: ignore[attr-defined]
    pub.close()
    return out


def test_every_event_key_is_documented(sent: dict[str, Any]) -> None:
    documented = {r[0].strip("`") for r in table_rows(section("Events (`hild/<rig>/events`)"))}
    state_events = [e for e in sent["events"] if e["kind"] in ("state", "fault")]
    assert [e["state"] for e in state_events] == ["READY", "ACTIVE", "STOPPED"]
    operator_only = {"command", "who", "accepted", "segment", "segments", "segment_name", "cycles_done", "cycles"}
    operator_only |= {"seconds_left", "held", "done"}
    operator_only |= {"detector", "signal", "unit", "value", "bound", "action", "tripped"}  # detector events
    operator_only |= {"channel", "calibration"}  # zero events
    operator_only |= {"total_cycles", "programmed_cycles", "segment_cycles", "segment_programmed", "block_play",
                      "block_plays", "block_cycles", "piece"}  # the test's counters, in program events  # fmt: skip
    assert all(set(e) == documented - operator_only for e in state_events)
    assert all(set(e) <= documented for e in sent["events"])  # every key any event carries
    for e in sent["events"]:  # and what the daemon sends passes the viewer's own checks
        guard.check_event(guard.parse_json(json.dumps(e).encode()), e["rig"])


def test_every_status_key_is_documented(sent: dict[str, Any]) -> None:
    text = section("Status (`hild/<rig>/status`)")
    st = sent["status"]
    assert set(st) <= {r[0].strip("`") for r in table_rows(text)}  # every key the daemon sends is documented
    names = code_names(text)
    assert set(st["telemetry"]) <= names and set(st["bus"]) <= names and set(st["bus"]["rx_bad"]) <= names
    guard.check_status(guard.parse_json(json.dumps(st).encode()), st["rig"])
    assert len(json.dumps(st)) * 16 < guard.MAX_JSON_BYTES  # the bound leaves room for a rig with many frame ids


def test_the_query_reply_the_daemon_sends_passes_its_documented_check(sent: dict[str, Any]) -> None:
    reply = sent["reply"]
    assert set(reply["config"]) <= code_names(section("The query reply (`hild/<rig>/query`)"))
    assert guard.check_query_reply(json.dumps(reply).encode(), reply["rig"])["schema"] == describe()
