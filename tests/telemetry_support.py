"""Support code of the telemetry tests: free loopback ports, a Rerun CLI with a HOME of its own, .rrd contents."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from tests.worker_support import free_port as free_port  # the port allocator the telemetry tests import

_CHUNK = re.compile(r"^Chunk\(\S+\) with (\d+) rows .* - (/\S+) - data columns: \[(.*)\]$")


def rerun_cli(home: Path) -> tuple[list[str], dict[str, str]]:
    """The ``rerun`` command beside this Python and an environment whose HOME is ``home``, analytics off."""
    exe = str(Path(sys.executable).with_name("rerun"))
    env = {**os.environ, "HOME": str(home)}
    home.mkdir(parents=True, exist_ok=True)
    subprocess.run([exe, "analytics", "disable"], env=env, capture_output=True, timeout=60, check=True)
    return [exe], env


def rrd_scalar_rows(path: Path, home: Path) -> dict[str, int]:
    """Rows of ``Scalars`` per entity path in an .rrd, read back by ``rerun rrd print``."""
    cmd, env = rerun_cli(home)
    out = subprocess.run([*cmd, "rrd", "print", str(path)], env=env, capture_output=True, text=True,
                         timeout=120, check=True).stdout  # fmt: skip
    rows: dict[str, int] = {}
    for line in out.splitlines():
        m = _CHUNK.match(line.strip())
        if m and "Scalars:scalars" in m.group(3):
            rows[m.group(2)] = rows.get(m.group(2), 0) + int(m.group(1))
    return rows


def rrd_index(path: Path, entity: str, timeline: str) -> np.ndarray:
    """The values of ``timeline`` of every ``Scalars`` row of ``entity`` in an .rrd (Rerun's own reader)."""
    from rerun.chunk import RrdReader

    parts = []
    for ch in RrdReader(path).stream():
        if ch.entity_path == entity and timeline in ch.timeline_names:
            batch = ch.to_record_batch()
            if "Scalars:scalars" in batch.schema.names:
                parts.append(batch.column(timeline).cast("int64").to_numpy())
    return np.concatenate(parts) if parts else np.zeros(0, dtype=np.int64)


def live_view(monkeypatch: Any, home: Path) -> tuple[list[Any], Callable[..., dict[str, Any]]]:
    """``hild view``'s ``serve()`` saving to ``home/live.rrd``, and a list that receives its Ingest once made
    (the class is wrapped to keep the instance, and every event it takes, in ``events``)."""
    import argparse

    import hild.telemetry.ingest as ingest_mod
    from hild.telemetry import view

    home.mkdir(parents=True, exist_ok=True)
    monkeypatch.setenv("HOME", str(home))
    made: list[Any] = []

    class Kept(ingest_mod.Ingest):
        def __init__(self, *a: Any, **kw: Any) -> None:
            super().__init__(*a, **kw)
            self.events: list[dict[str, Any]] = []
            made.append(self)

        def feed_event(self, payload: bytes, rig: str) -> bool:
            taken = super().feed_event(payload, rig)
            if taken:
                self.events.append(json.loads(payload))
            return taken

    monkeypatch.setattr(ingest_mod, "Ingest", Kept)

    def serve(*argv: str, stop: Callable[[], bool]) -> dict[str, Any]:
        parser = argparse.ArgumentParser()
        view.add_parser(parser.add_subparsers(dest="command"))
        args = parser.parse_args(["view", "--save", str(home / "live.rrd"), "--duration", "120", *argv])
        return dict(view.serve(args, stop))

    return made, serve


def _subscriber(port: int, key: str, mode: str = "peer") -> int:
    """Count rows until SIGTERM (SIGSTOP/SIGCONT stall it), then print one JSON line."""
    import signal
    import time

    import zenoh

    from hild.telemetry.config import zenoh_config
    from hild.telemetry.schema import decode_header

    stop = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    session = zenoh.open(zenoh_config(mode, [], [f"tcp/127.0.0.1:{port}"]))
    sub = session.declare_subscriber(key, zenoh.handlers.FifoChannel(4096))
    print("READY", flush=True)
    rows = missing = 0
    nxt = None
    cycles_in_order = True
    last_cycle = -1
    while not stop:
        sample = sub.try_recv()
        if sample is None:
            time.sleep(0.002)
            continue
        h = decode_header(sample.payload.to_bytes())
        if nxt is not None and h.first_seq > nxt:
            missing += h.first_seq - nxt
        nxt = h.first_seq + h.count
        if h.count:
            cycles_in_order &= h.first_cycle > last_cycle
            last_cycle = h.first_cycle
        rows += h.count
    print(json.dumps({"rows": rows, "missing": missing, "in_order": cycles_in_order}), flush=True)
    return 0


def _router(port: int) -> int:
    """A Zenoh router on 127.0.0.1:port (no scouting) until killed; clients route through it."""
    import time

    import zenoh

    from hild.telemetry.config import zenoh_config

    session = zenoh.open(zenoh_config("router", [f"tcp/127.0.0.1:{port}"], []))
    print("READY", flush=True)
    while not session.is_closed():
        time.sleep(0.5)
    return 0


if __name__ == "__main__":
    role, port = sys.argv[1], int(sys.argv[2])
    raise SystemExit(_subscriber(port, *sys.argv[3:]) if role == "sub" else _router(port))
