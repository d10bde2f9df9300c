"""Child processes of the telemetry benchmarks: the synthetic loop and a counting subscriber.

    python benchmarks/_children.py loop --mode off|inloop --port P             (then commands on stdin)
    python benchmarks/_children.py sub --port P [--key 'hild/*/telemetry']    (SIGTERM ends it)

The loop is paced on the daemon's Ticker (:func:`benchmarks.harness.paced`).

The loop child prints ``READY`` once set up, then obeys ``RUN <seconds>`` (one timed slice, answered by one
JSON line) and ``END`` (answered by a JSON line with every slice's samples pooled). The others print one JSON
line when they end. Every child is started and ended by its parent's handle.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import signal
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks.harness import BatchTally, paced, quantiles_us
from hild.host.gcpolicy import LoopGc
from hild.host.rt import default_syscalls, set_timer_slack
from hild.telemetry.config import TelemetryConfig, zenoh_config
from hild.telemetry.publisher import TelemetryPublisher
from hild.telemetry.ring import TelemetryRing
from hild.telemetry.synthetic import spin_work, synthetic_row

_STOP = False
_DRAIN = True


def _on_term(_sig: int, _frm: Any) -> None:
    global _STOP
    _STOP = True


def _on_usr(sig: int, _frm: Any) -> None:
    global _DRAIN
    _DRAIN = sig == signal.SIGUSR2


def wait_matching(pub: TelemetryPublisher, timeout_s: float = 20.0) -> bool:
    """Wait until a subscriber matches the telemetry key (set-up only, never in the loop)."""
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if pub.has_subscribers():
            return True
        time.sleep(0.05)
    return False


def _cfg(a: argparse.Namespace) -> TelemetryConfig:
    return TelemetryConfig(
        rig=a.rig,
        listen=(f"tcp/127.0.0.1:{a.port}",),
        batch_cycles=a.batch,
        congestion=a.congestion,
        close_timeout_s=3.0,
    )


def loop_main(a: argparse.Namespace) -> int:
    cfg = _cfg(a)
    n_work = a.n_work
    tail = synthetic_row(0, 0.0)[2:]
    pub = ring = None
    if a.mode == "inloop":
        ring = TelemetryRing(cfg.ring_cycles)
        pub = TelemetryPublisher(cfg, ring)
        wait_matching(pub)
        write, service = ring.write_values, pub.service

        def body(cycle: int, t: float, late: float) -> None:
            spin_work(n_work)
            write(cycle, t, *tail)
            service()

    else:

        def body(cycle: int, t: float, late: float) -> None:
            spin_work(n_work)

    return _serve_commands(body, ring, pub, n_work)


def _serve_commands(body: Any, ring: Any, pub: Any, n_work: int) -> int:
    set_timer_slack(1, default_syscalls())
    late_all: list[int] = []
    comp_all: list[int] = []
    cycles = overruns = 0
    cpu = wall = 0.0
    with LoopGc("freeze+disable"):
        print("READY", flush=True)
        for line in sys.stdin:
            cmd = line.split()
            if not cmd:
                continue
            if cmd[0] == "RUN":
                st = paced(float(cmd[1]), body)
                if pub is not None:
                    pub.flush()
                late_all += st.lateness_ns
                comp_all += st.compute_ns
                cycles += st.cycles
                overruns += st.overruns
                cpu += st.cpu_s
                wall += st.wall_s
                print(json.dumps(st.figures()), flush=True)
            elif cmd[0] == "END":
                break
    result: dict[str, Any] = {
        "cycles": cycles,
        "overruns": overruns,
        "cpu_s": cpu,
        "wall_s": wall,
        "n_work": n_work,
        "lateness": quantiles_us(late_all),
        "compute": quantiles_us(comp_all),
        "rows_written": ring.written if ring is not None else 0,
    }
    if pub is not None:
        t0 = time.perf_counter()
        result["closed"] = pub.close()
        result.update(pub=pub.stats(), close_s=time.perf_counter() - t0)
    print(json.dumps(result), flush=True)
    return 0


def sub_main(a: argparse.Namespace) -> int:
    import zenoh

    signal.signal(signal.SIGTERM, _on_term)
    signal.signal(signal.SIGUSR1, _on_usr)  # stop draining: the channel fills, Zenoh stops reading the socket
    signal.signal(signal.SIGUSR2, _on_usr)  # drain again
    zenoh.init_log_from_env_or("error")
    session = zenoh.open(zenoh_config("peer", [], [f"tcp/127.0.0.1:{a.port}"]))
    sub = session.declare_subscriber(a.key, zenoh.handlers.FifoChannel(64))
    tally = BatchTally()
    cpu0 = time.process_time()
    while not _STOP:
        sample = sub.try_recv() if _DRAIN else None
        if sample is None:
            time.sleep(0.002)
            continue
        tally.add(sample.payload.to_bytes())
    result = {**tally.totals(), "cpu_s": time.process_time() - cpu0}
    with contextlib.suppress(zenoh.ZError):  # a stalled session's close times out inside Zenoh
        session.close()
    print(json.dumps(result), flush=True)
    return 0


def main() -> int:
    p = argparse.ArgumentParser()
    sp = p.add_subparsers(dest="role", required=True)
    lp = sp.add_parser("loop")
    lp.add_argument("--mode", choices=("off", "inloop"), required=True)
    lp.add_argument("--n-work", type=int, required=True, help="iterations of spin_work per cycle")
    lp.add_argument("--port", type=int, required=True)
    lp.add_argument("--batch", type=int, default=50)
    lp.add_argument("--congestion", choices=("drop", "block"), default="drop")
    lp.add_argument("--rig", default="bench")
    sb = sp.add_parser("sub")
    sb.add_argument("--port", type=int, required=True)
    sb.add_argument("--key", default="hild/*/telemetry")
    a = p.parse_args()
    return int({"loop": loop_main, "sub": sub_main}[a.role](a))


if __name__ == "__main__":
    raise SystemExit(main())
