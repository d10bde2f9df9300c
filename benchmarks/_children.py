"""Child processes of the telemetry benchmarks: the synthetic loop, the relay and a counting subscriber.

    python benchmarks/_children.py loop --mode off|inloop|process --port P     (then commands on stdin)
    python benchmarks/_children.py sub --port P [--key 'hild/*/telemetry']    (SIGTERM ends it)
    python benchmarks/_children.py relay --ring NAME --port P                 (SIGTERM ends it)

The loop child prints ``READY`` once set up, then obeys ``RUN <seconds>`` (one timed slice, answered by one
JSON line) and ``END`` (answered by a JSON line with every slice's samples pooled). The others print one JSON
line when they end. Every child is started and ended by its parent's handle.
"""

from __future__ import annotations

import argparse
import contextlib
import gc
import json
import signal
import subprocess
import sys
import time
from array import array
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from hild.telemetry.config import TelemetryConfig, zenoh_config
from hild.telemetry.pacing import paced_loop, quantiles_us, set_timer_slack_ns, spin_work
from hild.telemetry.publisher import TelemetryPublisher
from hild.telemetry.ring import TelemetryRing
from hild.telemetry.schema import decode_header
from hild.telemetry.synthetic import synthetic_row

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
    relay = pub = ring = None
    if a.mode == "inloop":
        ring = TelemetryRing(cfg.ring_cycles)
        pub = TelemetryPublisher(cfg, ring)
        wait_matching(pub)
        write, service = ring.write_values, pub.service

        def body(cycle: int, t: float, late: float) -> None:
            spin_work(n_work)
            write(cycle, t, *tail)
            service()

    elif a.mode == "process":
        ring = TelemetryRing.create_shared(cfg.ring_cycles)
        relay = subprocess.Popen(
            [
                sys.executable,
                __file__,
                "relay",
                "--ring",
                str(ring.name),
                "--port",
                str(a.port),
                "--batch",
                str(a.batch),
                "--congestion",
                a.congestion,
                "--rig",
                a.rig,
            ],
            stdout=subprocess.PIPE,
            text=True,
        )
        assert relay.stdout is not None
        if relay.stdout.readline().strip() != "READY":
            raise RuntimeError("relay did not become ready")
        write = ring.write_values

        def body(cycle: int, t: float, late: float) -> None:
            spin_work(n_work)
            write(cycle, t, *tail)

    else:

        def body(cycle: int, t: float, late: float) -> None:
            spin_work(n_work)

    try:
        return _serve_commands(a, body, ring, pub, relay, n_work)
    finally:
        if relay is not None and relay.poll() is None:
            relay.kill()
            relay.wait()
        if ring is not None and ring.name is not None:
            ring.close()
            ring.unlink()


def _serve_commands(a: argparse.Namespace, body: Any, ring: Any, pub: Any, relay: Any, n_work: int) -> int:
    set_timer_slack_ns(1)
    gc.collect()
    gc.freeze()
    gc.disable()
    late_all, comp_all = array("d"), array("d")
    cycles = overruns = 0
    cpu = wall = 0.0
    print("READY", flush=True)
    for line in sys.stdin:
        cmd = line.split()
        if not cmd:
            continue
        if cmd[0] == "RUN":
            st = paced_loop(float(cmd[1]), body)
            if pub is not None:
                pub.flush()
            late_all.extend(st.lateness_us)
            comp_all.extend(st.compute_us)
            cycles += st.cycles
            overruns += st.overruns
            cpu += st.cpu_s
            wall += st.wall_s
            print(
                json.dumps(
                    {
                        "cycles": st.cycles,
                        "overruns": st.overruns,
                        "cpu_s": st.cpu_s,
                        "wall_s": st.wall_s,
                        "lateness": quantiles_us(st.lateness_us),
                        "compute": quantiles_us(st.compute_us),
                    }
                ),
                flush=True,
            )
        elif cmd[0] == "END":
            break
    gc.enable()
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
    if relay is not None:
        time.sleep(0.2)
        relay.send_signal(signal.SIGTERM)
        out, _ = relay.communicate(timeout=30)
        rel = json.loads(out.strip().splitlines()[-1])
        result.update(pub=rel["pub"], relay_cpu_s=rel["cpu_s"])
    print(json.dumps(result), flush=True)
    return 0


def relay_main(a: argparse.Namespace) -> int:
    signal.signal(signal.SIGTERM, _on_term)
    reader = TelemetryRing.attach(a.ring)
    pub = TelemetryPublisher(_cfg(a), reader=reader)
    wait_matching(pub)
    cpu0 = time.process_time()
    print("READY", flush=True)
    period = a.batch / 1000.0
    while not _STOP:
        time.sleep(period)
        pub.flush()
    pub.flush()
    cpu = time.process_time() - cpu0
    pub.close()
    stats = pub.stats()
    reader.close()
    print(json.dumps({"pub": stats, "cpu_s": cpu}), flush=True)
    return 0


def sub_main(a: argparse.Namespace) -> int:
    import zenoh

    signal.signal(signal.SIGTERM, _on_term)
    signal.signal(signal.SIGUSR1, _on_usr)  # stop draining: the channel fills, Zenoh stops reading the socket
    signal.signal(signal.SIGUSR2, _on_usr)  # drain again
    zenoh.init_log_from_env_or("error")
    session = zenoh.open(zenoh_config("peer", [], [f"tcp/127.0.0.1:{a.port}"]))
    sub = session.declare_subscriber(a.key, zenoh.handlers.FifoChannel(64))
    rows = batches = nbytes = gaps = errors = 0
    next_seq: dict[str, int] = {}
    cpu0 = time.process_time()
    while not _STOP:
        sample = sub.try_recv() if _DRAIN else None
        if sample is None:
            time.sleep(0.002)
            continue
        buf = sample.payload.to_bytes()
        try:
            h = decode_header(buf)
        except ValueError:
            errors += 1
            continue
        if h.rig in next_seq and h.first_seq != next_seq[h.rig]:
            gaps += 1
        next_seq[h.rig] = h.first_seq + h.count
        rows += h.count
        batches += 1
        nbytes += len(buf)
    result = {
        "rows": rows,
        "batches": batches,
        "bytes": nbytes,
        "gaps": gaps,
        "errors": errors,
        "cpu_s": time.process_time() - cpu0,
    }
    with contextlib.suppress(zenoh.ZError):  # a stalled session's close times out inside Zenoh
        session.close()
    print(json.dumps(result), flush=True)
    return 0


def main() -> int:
    p = argparse.ArgumentParser()
    sp = p.add_subparsers(dest="role", required=True)
    lp = sp.add_parser("loop")
    lp.add_argument("--mode", choices=("off", "inloop", "process"), required=True)
    lp.add_argument("--n-work", type=int, required=True, help="iterations of spin_work per cycle")
    rp = sp.add_parser("relay")
    rp.add_argument("--ring", required=True)
    for q in (lp, rp):
        q.add_argument("--port", type=int, required=True)
        q.add_argument("--batch", type=int, default=50)
        q.add_argument("--congestion", choices=("drop", "block"), default="drop")
        q.add_argument("--rig", default="bench")
    sb = sp.add_parser("sub")
    sb.add_argument("--port", type=int, required=True)
    sb.add_argument("--key", default="hild/*/telemetry")
    a = p.parse_args()
    return int({"loop": loop_main, "relay": relay_main, "sub": sub_main}[a.role](a))


if __name__ == "__main__":
    raise SystemExit(main())
