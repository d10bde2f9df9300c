"""What publishing telemetry from the loop costs the loop: telemetry off against in the loop.

A synthetic 1 kHz loop (the daemon's Ticker: sleep to deadline - 200 us, then spin on perf_counter_ns; ~30 us
of float work; one row per cycle) runs in one child process per mode; all children live for the whole run and
take turns, one timed slice at a time, in an order rotated every round, so the machine's stolen time falls on
all modes:

``off``           no telemetry at all (the reference)
``inloop``        row into the ring, ``TelemetryPublisher.service()`` every cycle (a batch every 50 cycles)
``inloop-block``  the same with congestion control BLOCK (with ``--stall``)

Each publishing mode has a subscriber process (loopback TCP, multicast scouting off) counting every row.
Reported per mode: wake-up lateness p50/p90/p99/p99.9 over all slices pooled, deadlines skipped (overruns),
the cycle's own time, CPU of the loop process, rows received / rows produced, payload and
loopback bytes per second, and the ratio of the p99 to the ``off`` p99: pooled, and the median over rounds
of the ratio within a round.

    python benchmarks/bench_telemetry.py --rounds 20 --slice 3
    python benchmarks/bench_telemetry.py --stall nodrain --rounds 6 --slice 3   # stall after round 1
    python benchmarks/bench_telemetry.py --stall sigstop --rounds 6 --slice 3   # frozen after round 1
    python benchmarks/bench_telemetry.py --modes off,inloop --rounds 1 --slice 60   # delivery over 60 s
"""

from __future__ import annotations

import argparse
import json
import signal
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks.harness import parser, rotated, write_json
from hild.telemetry.synthetic import calibrate_work

CHILD = str(Path(__file__).resolve().parent / "_children.py")


def lo_bytes() -> int:
    """Bytes received on the loopback interface so far (Linux /proc/net/dev), or -1."""
    try:
        for line in Path("/proc/net/dev").read_text().splitlines():
            name, _, rest = line.partition(":")
            if name.strip() == "lo":
                return int(rest.split()[0])
    except OSError:
        pass
    return -1


class Mode:
    """One loop child (and its subscriber, when it publishes), alive for the whole run."""

    def __init__(self, name: str, port: int, args: argparse.Namespace) -> None:
        base, _, cc = name.partition("-")
        self.name, self.base = name, base
        cmd = [
            sys.executable,
            CHILD,
            "loop",
            "--mode",
            base,
            "--port",
            str(port),
            "--congestion",
            cc or "drop",
            "--n-work",
            str(args.n_work),
            "--batch",
            str(args.batch),
        ]
        self.loop = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        self.sub = None
        if base != "off":
            self.sub = subprocess.Popen(
                [sys.executable, CHILD, "sub", "--port", str(port)], stdout=subprocess.PIPE, text=True
            )
        self.slices: list[dict[str, Any]] = []
        self.lo_bytes = 0
        self.lo_time = 0.0
        self.final: dict[str, Any] = {}

    def ready(self) -> None:
        assert self.loop.stdout is not None
        line = self.loop.stdout.readline().strip()
        if line != "READY":
            raise RuntimeError(f"{self.name}: loop child said {line!r}")

    def run_slice(self, seconds: float) -> dict[str, Any]:
        assert self.loop.stdin is not None and self.loop.stdout is not None
        lo0, t0 = lo_bytes(), time.monotonic()
        self.loop.stdin.write(f"RUN {seconds}\n")
        self.loop.stdin.flush()
        r = json.loads(self.loop.stdout.readline())  # one slice's figures
        self.lo_bytes += lo_bytes() - lo0
        self.lo_time += time.monotonic() - t0
        self.slices.append(r)
        return r

    def end(self) -> None:
        assert self.loop.stdin is not None
        if self.sub is not None:
            self.sub.send_signal(signal.SIGCONT)
            self.sub.send_signal(signal.SIGUSR2)
            time.sleep(1.0)
        self.loop.stdin.write("END\n")
        self.loop.stdin.flush()
        out, _ = self.loop.communicate(timeout=60)
        self.final = json.loads(out.strip().splitlines()[-1])
        if self.sub is not None:
            time.sleep(1.0)
            self.sub.send_signal(signal.SIGTERM)
            sub_out, _ = self.sub.communicate(timeout=30)
            self.final["sub"] = json.loads(sub_out.strip().splitlines()[-1])

    def kill(self) -> None:
        for p in (self.loop, self.sub):
            if p is not None and p.poll() is None:
                p.send_signal(signal.SIGCONT)
                p.kill()
                p.wait()


def table(modes: list[Mode], rounds: int) -> str:
    """Markdown table of the pooled figures, with p99 ratios against the first mode."""
    ref = modes[0]
    head = (
        f"| mode | lateness p50 | p90 | p99 | p99.9 (us) | overruns | cycle p50 / p99 (us) | loop CPU | "
        f"rows recv / produced | payload B/s | loopback B/s | p99 / {ref.name} p99 pooled | "
        f"per-round median (min-max) |"
    )
    lines = [head, "|" + "---|" * 13]
    for m in modes:
        f, lat = m.final, m.final["lateness"]
        ratios = [
            s["lateness"]["p99"] / max(r["lateness"]["p99"], 1e-3) for s, r in zip(m.slices, ref.slices, strict=True)
        ]
        sub = f.get("sub")
        delivery = f"{sub['rows'] / max(f['rows_written'], 1):.4f} ({sub['rows']}/{f['rows_written']})" if sub else "-"
        payload = f"{sub['bytes'] / f['wall_s']:.0f}" if sub else "-"
        lines.append(
            f"| {m.name} | {lat['p50']:.1f} | {lat['p90']:.1f} | {lat['p99']:.0f} | {lat['p999']:.0f} "
            f"| {f['overruns']} | {f['compute']['p50']:.1f} / {f['compute']['p99']:.0f} "
            f"| {f['cpu_s'] / f['wall_s']:.1%} | {delivery} "
            f"| {payload} | {m.lo_bytes / max(m.lo_time, 1e-9):.0f} "
            f"| {lat['p99'] / max(ref.final['lateness']['p99'], 1e-3):.2f} "
            f"| {statistics.median(ratios):.2f} ({min(ratios):.2f}-{max(ratios):.2f}) |"
        )
    return "\n".join(lines)


def plot(modes: list[Mode], path: Path) -> None:
    """Grouped bars of the pooled lateness quantiles per mode (log scale), with overruns in the labels."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    qs = ["p50", "p90", "p99", "p999"]
    fig, ax = plt.subplots(figsize=(8, 4.5))
    width = 0.8 / len(modes)
    for i, m in enumerate(modes):
        vals = [max(m.final["lateness"][q], 0.01) for q in qs]
        ax.bar(
            [k + i * width for k in range(len(qs))],
            vals,
            width,
            label=f"{m.name} ({m.final['overruns']} overruns)",
        )
    ax.set_xticks([k + 0.4 - width / 2 for k in range(len(qs))], qs)
    ax.set_yscale("log")
    ax.set_ylabel("wake-up lateness [us]")
    ax.set_title("1 kHz loop: telemetry off / in the loop (pooled slices)")
    ax.legend()
    ax.grid(True, axis="y", which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=100)


def main(argv: list[str] | None = None) -> int:
    p = parser(__doc__, json_help="also write every slice's raw result here")
    p.add_argument("--rounds", type=int, default=20)
    p.add_argument("--slice", type=float, default=3.0, help="seconds per timed slice (default 3)")
    p.add_argument("--modes", default=None, help="comma list of off,inloop,inloop-block (default off,inloop)")
    p.add_argument(
        "--stall",
        choices=("sigstop", "nodrain"),
        help="after round 1, SIGSTOP every subscriber (beyond Zenoh's 10 s lease the link is "
        "dropped) or make it stop draining its channel (the link stays up, the queue fills)",
    )
    p.add_argument("--work-us", type=float, default=30.0)
    p.add_argument("--batch", type=int, default=50, help="rows per message (default 50)")
    p.add_argument("--port", type=int, default=17600, help="first loopback port (one per mode)")
    p.add_argument("--plot", type=Path, help="also draw the pooled quantiles to this PNG")
    args = p.parse_args(argv)
    names = (
        args.modes.split(",")
        if args.modes
        else (["off", "inloop", "inloop-block"] if args.stall else ["off", "inloop"])
    )
    args.n_work = statistics.median(calibrate_work(args.work_us) for _ in range(15))
    modes = [Mode(n, args.port + i, args) for i, n in enumerate(names)]
    try:
        for m in modes:
            m.ready()
        for rnd in range(args.rounds):
            if args.stall and rnd == 1:
                for m in modes:
                    if m.sub is not None:
                        m.sub.send_signal(signal.SIGSTOP if args.stall == "sigstop" else signal.SIGUSR1)
            for m in rotated(modes, rnd):
                r = m.run_slice(args.slice)
                print(
                    f"round {rnd} {m.name}: p99 {r['lateness']['p99']:.0f} us, overruns {r['overruns']}",
                    file=sys.stderr,
                    flush=True,
                )
        for m in modes:
            m.end()
    finally:
        for m in modes:
            m.kill()
    print(
        f"\n{args.rounds} rounds x {args.slice:g} s per mode, stall={args.stall}, batch={args.batch}, "
        f"work {args.work_us:g} us = {args.n_work} iterations\n"
    )
    print(table(modes, args.rounds))
    if args.plot:
        plot(modes, args.plot)
    if args.json:
        write_json(args.json, {m.name: {"slices": m.slices, "final": m.final} for m in modes})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
