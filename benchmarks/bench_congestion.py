"""What one telemetry ``put`` costs the loop when the subscriber has stalled: DROP against BLOCK.

A subscriber process connects over loopback and never drains its channel (Zenoh then stops reading the
socket); the publisher puts a telemetry-sized message (a 50-row batch, 5.4 kB) every ~1 ms, 50 times the
real rate so that the kernel's socket buffers and Zenoh's queue fill within seconds, timing each put.
The loop's stake is the worst put: with DROP it is bounded by ``drop_wait_us`` (Zenoh's
``wait_before_drop``), with BLOCK by Zenoh's ``wait_before_close`` (5 s), after which the link is closed.
A reference row puts with a draining subscriber.

    python benchmarks/bench_congestion.py --seconds 8
"""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks.harness import parser, quantiles_us, write_json
from hild.telemetry.config import zenoh_config

CHILD = str(Path(__file__).resolve().parent / "_children.py")


def run(cc: str, drop_wait_us: int, stalled: bool, seconds: float, port: int) -> dict[str, float]:
    import zenoh

    session = zenoh.open(zenoh_config("peer", [f"tcp/127.0.0.1:{port}"], [], drop_wait_us=drop_wait_us))
    sub = subprocess.Popen([sys.executable, CHILD, "sub", "--port", str(port)], stdout=subprocess.PIPE, text=True)
    try:
        ccv = zenoh.CongestionControl.DROP if cc == "drop" else zenoh.CongestionControl.BLOCK
        pub = session.declare_publisher("hild/bench/telemetry", congestion_control=ccv)
        t_end = time.monotonic() + 20
        while not getattr(pub.matching_status, "matching", False) and time.monotonic() < t_end:
            time.sleep(0.05)
        if stalled:
            sub.send_signal(signal.SIGUSR1)
            time.sleep(0.2)
        payload = bytes(5437)
        durations: list[int] = []
        t0 = time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            a = time.perf_counter_ns()
            pub.put(payload)
            durations.append(time.perf_counter_ns() - a)
            time.sleep(0.001)
        q = quantiles_us(durations)
        return {
            "puts": len(durations),
            "max_us": q["max"],
            "over_1ms": sum(d > 1_000_000 for d in durations),
            "MB": len(durations) * len(payload) / 1e6,
            **q,
        }
    finally:
        sub.send_signal(signal.SIGTERM)
        try:
            sub.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            sub.kill()
            sub.wait()
        t = time.perf_counter()
        session.close()
        print(f"  ({cc}: session closed in {time.perf_counter() - t:.2f} s)", file=sys.stderr)


def main(argv: list[str] | None = None) -> int:
    p = parser(__doc__)
    p.add_argument("--seconds", type=float, default=8.0, help="putting time per case (default 8)")
    p.add_argument("--port", type=int, default=17800)
    a = p.parse_args(argv)
    cases = [("drop", 100, False), ("drop", 100, True), ("drop", 1000, True), ("block", 100, True)]
    print(f"{a.seconds:g} s of puts per case\n")
    print(
        "| congestion | wait_before_drop (us) | subscriber | puts | MB put | put p50 | p99 | p99.9 "
        "| max (us) | puts > 1 ms |\n|---|---|---|---|---|---|---|---|---|---|"
    )
    results = []
    for i, (cc, wait, stalled) in enumerate(cases):
        r = run(cc, wait, stalled, a.seconds, a.port + i)
        results.append({"congestion": cc, "wait_before_drop_us": wait, "stalled": stalled, **r})
        print(
            f"| {cc.upper()} | {wait} | {'stalled' if stalled else 'draining'} | {r['puts']} "
            f"| {r['MB']:.1f} | {r['p50']:.1f} | {r['p99']:.1f} | {r['p999']:.0f} | {r['max_us']:.0f} "
            f"| {r['over_1ms']} |",
            flush=True,
        )
    if a.json:
        write_json(a.json, results)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
