"""Nothing received over Zenoh changes the loop: the daemon on a fake clock, publishing on loopback while another
session puts on every key of the rig (and beside it) and queries it, runs exactly as it does without telemetry."""

from __future__ import annotations

import json
from typing import Any

import numpy as np
import zenoh

from hild.daemon.loop import Daemon
from hild.model.scenario import FaultSpec
from hild.telemetry.config import zenoh_config
from hild.telemetry.publisher import TelemetryPublisher
from hild.telemetry.schema import FIELD_NAMES
from tests.daemon_support import SimRun, run_sim, sim_config
from tests.fakeclock import FakeClock
from tests.telemetry_probe import FOREIGN_PUTS
from tests.telemetry_support import free_port

#: Row fields that are wall-clock measurements of the loop itself; every other field is the loop's behaviour.
TIMING_FIELDS = ("lateness_us", "compute_us")
FAULT = FaultSpec("silent", "position", at=1.0)


def _run(port: int | None, outside: Any = None) -> tuple[SimRun, TelemetryPublisher | None]:
    tel = {"enabled": port is not None, "listen": [f"tcp/127.0.0.1:{port}"] if port else []}
    cfg = sim_config(loop={"duration": 1.5}, telemetry=tel)
    made: list[TelemetryPublisher] = []

    def publisher(daemon: Daemon, clock: FakeClock) -> TelemetryPublisher:
        made.append(TelemetryPublisher(cfg.telemetry, ring=daemon.ring, clock_ns=clock))
        return made[0]

    def meddle(daemon: Daemon, now_ns: int) -> None:
        n = daemon.ticker.cycles
        if outside is not None and n % 25 == 0:
            for leaf, data in FOREIGN_PUTS:
                outside.put(f"hild/sim/{leaf}", data)
            outside.put("hild/sim/**", b"\x00" * 64)
            outside.queries.append(outside.get("hild/sim/query"))

    run = run_sim(cfg, faults=(FAULT,), telemetry=publisher if port else None, on_cycle=meddle, spy=True)
    return run, (made[0] if made else None)


class Outside:
    """A Zenoh session of another party: puts, queries, and listens to the rig's events. It connects at its first
    put: the daemon's publisher listens only once the run has set it up."""

    def __init__(self, port: int) -> None:
        self.port = port
        self.session: Any = None
        self.events: Any = None
        self.queries: list[Any] = []

    def put(self, key: str, data: bytes) -> None:
        if self.session is None:
            self.session = zenoh.open(zenoh_config("peer", [], [f"tcp/127.0.0.1:{self.port}"]))
            self.events = self.session.declare_subscriber("hild/sim/events", zenoh.handlers.FifoChannel(10_000))
        self.session.put(key, data)

    def get(self, key: str) -> Any:
        return self.session.get(key, zenoh.handlers.FifoChannel(4), timeout=5.0)

    def close(self) -> None:
        if self.session is not None:
            self.session.close()


def test_puts_and_queries_from_outside_change_nothing_in_the_loop() -> None:
    quiet, _ = _run(None)
    outside = Outside(free_port())
    try:
        meddled, pub = _run(outside.port, outside)
        assert pub is not None and len(outside.queries) >= 50
        replies = []
        for handler in outside.queries:
            replies += [json.loads(r.ok.payload.to_bytes()) for r in handler if r.ok is not None]
        events = []
        while (s := outside.events.try_recv()) is not None:
            doc = _json(s.payload.to_bytes())
            if doc is not None and doc.get("rig") == "sim":  # the rig's own, not the puts from outside
                events.append(doc)
    finally:
        outside.close()
    # The loop ran exactly the same: every row field but the loop's own timing, every state change, every command.
    assert len(meddled.rows) == len(quiet.rows) > 1400
    for name in FIELD_NAMES:
        if name not in TIMING_FIELDS:
            assert np.array_equal(meddled.rows[name], quiet.rows[name], equal_nan=True), name
    assert meddled.report.events == quiet.report.events and meddled.report.fault == "POSITION_STALE"
    assert meddled.commands == quiet.commands
    # ...while it did publish and answer: the fault arrived with its reason, the queries were answered.
    stats = pub.stats()
    assert stats["queries_answered"] >= 10 and stats["put_errors"] == 0 and replies
    assert all(r["rig"] == "sim" and r["config"]["rig"] == "sim" for r in replies)
    faults = [e for e in events if e.get("kind") == "fault"]
    assert faults and faults[0]["fault"] == "POSITION_STALE" and faults[0]["reason"]
    assert faults[0]["reason"] == next(e["reason"] for e in quiet.report.events if e["to"] == "FAULT")


def _json(payload: bytes) -> dict[str, Any] | None:
    try:
        doc = json.loads(payload)
    except (ValueError, UnicodeDecodeError):
        return None
    return doc if isinstance(doc, dict) else None
