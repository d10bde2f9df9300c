"""A Zenoh client of one rig's telemetry, run as a process of its own by the daemon tests.

    python -m tests.telemetry_probe --rig R --out RESULT.json (--listen EP | --connect EP) [--mode client]
        [--query-after N] [--put-after N]

Prints ``READY`` once its subscribers are declared and ``ROWS`` at the first batch. Keeps every row's sequence
number and cycle, every event and status (JSON), one query reply (after ``--query-after`` rows) and, after
``--put-after`` rows, puts on the rig's own keys from outside (garbage batches, a forged event, a forged status,
commands on keys the daemon does not use). Ends on SIGTERM, or by itself one second after the STOPPED event
with nothing more arriving, writing ``--out`` (cycles as a list) and printing ``DONE``.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import time
from pathlib import Path
from typing import Any

#: Keys (below hild/<rig>/) the probe puts on from outside, and what; none of them may reach the loop.
FOREIGN_PUTS: tuple[tuple[str, bytes], ...] = (
    ("telemetry", b"HILT\x01\x00garbage"),
    ("events", json.dumps({"kind": "state", "reason": "forged", "state": "STOPPED", "forged": True}).encode()),
    ("status", json.dumps({"state": "FAULT", "forged": True}).encode()),
    ("command", b'{"stop": true}'),
    ("control/u", b"10.0"),
    ("reset", b"1"),
)


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--rig", required=True)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--listen", action="append", default=[])
    ap.add_argument("--connect", action="append", default=[])
    ap.add_argument("--mode", default="peer")
    ap.add_argument("--query-after", type=int, default=0, help="rows after which to query once (0: never)")
    ap.add_argument("--put-after", type=int, default=0, help="rows after which to put from outside (0: never)")
    a = ap.parse_args()

    import zenoh

    from hild.telemetry.config import zenoh_config
    from hild.telemetry.errors import SchemaError
    from hild.telemetry.schema import decode_batch

    stop: list[int] = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    zenoh.init_log_from_env_or("error")
    session = zenoh.open(zenoh_config(a.mode, a.listen, a.connect))
    base = f"hild/{a.rig}"
    fifo = zenoh.handlers.FifoChannel
    leaves = ("telemetry", "events", "status")
    subs = {leaf: session.declare_subscriber(f"{base}/{leaf}", fifo(100_000)) for leaf in leaves}
    print("READY", flush=True)
    seqs: list[list[int]] = []  # [first_seq, count] per batch
    cycles: list[int] = []
    events: list[dict[str, Any]] = []
    statuses: list[dict[str, Any]] = []
    rejected = 0
    reply: Any = None
    puts = 0
    stopped_at = None
    last_sample = time.monotonic()
    while not stop:
        got = False
        for leaf, sub in subs.items():
            while (sample := sub.try_recv()) is not None:
                got = True
                payload = sample.payload.to_bytes()
                if leaf == "telemetry":
                    try:
                        header, rows = decode_batch(payload)
                    except SchemaError:
                        rejected += 1
                        continue
                    if not seqs:
                        print("ROWS", flush=True)
                    seqs.append([header.first_seq, header.count])
                    cycles.extend(int(c) for c in rows["cycle"])
                elif leaf == "events":
                    events.append(json.loads(payload))
                    if events[-1].get("state") == "STOPPED" and not events[-1].get("forged"):
                        stopped_at = time.monotonic()
                else:
                    statuses.append(json.loads(payload))
        now = time.monotonic()
        if got:
            last_sample = now
        if a.query_after and reply is None and len(cycles) >= a.query_after:
            replies = list(session.get(f"{base}/query", timeout=5.0))
            reply = [json.loads(r.ok.payload.to_bytes()) if r.ok is not None else {"error": str(r.err)}
                     for r in replies]  # fmt: skip
        if a.put_after and not puts and len(cycles) >= a.put_after:
            for leaf, data in FOREIGN_PUTS:
                session.put(f"{base}/{leaf}", data)
                puts += 1
        if stopped_at is not None and now - max(stopped_at, last_sample) > 1.0:
            break
        if not got:
            time.sleep(0.002)
    result = {"seqs": seqs, "cycles": cycles, "events": events, "statuses": statuses, "rejected": rejected,
              "reply": reply, "puts": puts}  # fmt: skip
    a.out.write_text(json.dumps(result))
    print("DONE", flush=True)
    session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
