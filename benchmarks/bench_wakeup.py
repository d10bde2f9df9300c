"""Wake-up lateness of the loop's wait strategies, side by side in one run.

For each rate: ``sleep``; ``sleep+spin`` with margins 100/200/300/500 µs; pure ``spin``; each under the normal
policy and under SCHED_FIFO 50 where the kernel permits it. Each configuration runs ``--seconds`` in total,
in interleaved chunks of ``--chunk`` seconds (so slow drifts of the host hit all alike), with ``--work-us`` of
float arithmetic per cycle standing in for the control law, the GC frozen and disabled, memory locked and
timer slack 1 ns, as the daemon runs. Reported per configuration: wake-up lateness p50/p90/p99/p99.9/max,
cycles more than 100 µs late per 10k, overruns (cycles that ended after the next deadline) per 10k
deadlines, the loop thread's CPU share, the work's in-loop compute time against its back-to-back time, and
p99 as a ratio to the best configuration's p99 of the same run (floored at 1 µs). A last table gives, for
the sleep-only configurations, the share of wake-ups later than each candidate margin: the share of cycles a
sleep+spin margin of that size would not cover.

Run from a checkout (or anywhere once ``hild`` is installed)::

    PYTHONPATH=. python benchmarks/bench_wakeup.py --rate 1000 2000 --default-slack --repeat 3 --json w.json

On a rig PC with PREEMPT_RT the same command gives that host's tails; ``--cpu N`` pins the loop to an isolated
CPU, ``--default-slack`` adds the two sleeping strategies with the kernel's default 50 µs timer slack.

How the default margin (200 µs, :data:`hild.host.timing.DEFAULT_MARGIN_NS`) was chosen, on a 2-vCPU VM (not
PREEMPT_RT, other processes keeping the load at 2.4-2.8), 1 kHz, SCHED_FIFO, median of 3 runs of 10 s: the
sleep's own wake-up is later than 100 µs in 8.6 % of cycles, than 200 µs in 0.76 %, than 300 µs in 0.16 %.
With a 100 µs margin p99 is 88 µs and 77 cycles per 10k are > 100 µs late (12 % CPU); with 200 µs, 19.5 µs
and 24 per 10k (21 % CPU); 300 and 500 µs are not distinguishable from 200 µs in the noise (p99 23 / 20 µs,
21 / 17 per 10k) and cost 32 / 52 % CPU. At 2 kHz the sleep is tighter (0.62 % later than 100 µs) and
100 µs already gives 16 per 10k at 24 % CPU against 13 per 10k at 44 % for 200 µs. Under the normal policy
on the loaded VM every extra µs of spin makes overruns more frequent (1 kHz: sleep 46, 200 µs margin 228,
pure spin 382 per 10k): a spinning thread spends its fair share and is preempted, so sleep+spin pays only
with SCHED_FIFO.
"""

from __future__ import annotations

import logging
import sys
from pathlib import Path
from typing import Any

from benchmarks._loopbench import BEYOND_US, LoopSpec, burn, calibrate, environment, fmt, run_repeated
from benchmarks.harness import parser, write_json
from hild.host.rt import RtRequest, apply_realtime, default_syscalls, set_sched_fifo, set_sched_other
from hild.host.timing import Tick, WaitStrategy


def specs(margins_us: list[int], fifo: bool, default_slack: bool) -> list[LoopSpec]:
    out = []
    for rt in (False, True) if fifo else (False,):
        tag = " FIFO" if rt else ""
        out.append(LoopSpec(f"sleep{tag}", WaitStrategy.SLEEP, fifo=rt))
        out += [
            LoopSpec(f"sleep+spin {m}{tag}", WaitStrategy.SLEEP_SPIN, margin_ns=m * 1000, fifo=rt) for m in margins_us
        ]
        out.append(LoopSpec(f"spin{tag}", WaitStrategy.SPIN, fifo=rt))
    if default_slack:
        out.append(LoopSpec("sleep slack50", WaitStrategy.SLEEP, timer_slack_ns=50_000))
        out.append(LoopSpec("sleep+spin 200 slack50", WaitStrategy.SLEEP_SPIN, 200_000, timer_slack_ns=50_000))
    return out


def print_table(rate: float, rows: list[dict[str, Any]], bests: list[str], work_us: float) -> None:
    runs = f"median of {len(bests)} runs" if len(bests) > 1 else "one run"
    print(f"\n{rate:g} Hz, {work_us:.1f} µs of work per cycle (back to back), {runs}")
    print(f"p99/best: p99 over the best p99 of the same run (floored at 1 µs); best: {', '.join(bests)}")
    head = (
        f"{'configuration':<24}{'p50':>8}{'p90':>8}{'p99':>8}{'p99.9':>8}{'max':>8}"
        f"{'>100µs':>8}{'ovr':>7}{'CPU%':>6}{'comp50':>8}{'xwork':>6}{'p99/best':>9}"
    )
    print(head)
    print(f"{'':<24}{'wake-up lateness [µs]':^40}{'/10k':>8}{'/10k':>7}{'':>6}{'µs':>8}")
    for r in rows:
        if r["refused"]:
            print(f"{r['name']:<24}refused: {r['refused']}")
            continue
        lat = r["lateness_us"]
        print(
            f"{r['name']:<24}{fmt(lat['p50'])}{fmt(lat['p90'])}{fmt(lat['p99'])}{fmt(lat['p999'])}"
            f"{fmt(lat['max'])}{fmt(r['late_over_100us_per_10k'])}{fmt(r['overruns_per_10k'], 7)}"
            f"{fmt(100 * r['cpu_share'], 6, 0)}{fmt(r['compute_us']['p50'])}"
            f"{fmt(r['compute_p50_vs_back_to_back'], 6)}{fmt(r['p99_vs_best'], 9, 2)}"
        )
    sleeps = [r for r in rows if r["strategy"] == "sleep" and not r["refused"]]
    if sleeps:
        print("sleep-only wake-ups later than a margin (the share a sleep+spin margin would not cover):")
        print(f"{'':<24}" + "".join(f"{f'>{m} µs':>9}" for m in BEYOND_US))
        for r in sleeps:
            print(f"{r['name']:<24}" + "".join(f"{100 * r['beyond_us'][str(m)]:>8.2f}%" for m in BEYOND_US))


def main(argv: list[str] | None = None) -> int:
    ap = parser(__doc__, json_help="write every figure to this JSON file")
    ap.add_argument("--rate", type=float, nargs="+", default=[1000.0], help="loop rates [Hz] (default 1000)")
    ap.add_argument("--seconds", type=float, default=10.0, help="run time per configuration [s] (default 10)")
    ap.add_argument("--chunk", type=float, default=2.0, help="interleaving chunk [s] (default 2)")
    ap.add_argument("--repeat", type=int, default=1, help="whole runs; the table shows medians (default 1)")
    ap.add_argument("--work-us", type=float, default=20.0, help="work per cycle, back to back [µs] (default 20)")
    ap.add_argument("--margins", type=int, nargs="+", default=[100, 200, 300, 500], help="sleep+spin margins [µs]")
    ap.add_argument("--no-fifo", action="store_true", help="skip the SCHED_FIFO configurations")
    ap.add_argument("--default-slack", action="store_true", help="also run sleeps with 50 µs timer slack")
    ap.add_argument("--cpu", type=int, nargs="+", help="pin the loop thread to these CPUs")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    logging.getLogger("hild").setLevel(logging.ERROR)  # every figure is in the table
    for name in ("seconds", "chunk", "repeat"):
        if getattr(args, name) <= 0:
            ap.error(f"--{name} must be > 0, got {getattr(args, name)}")
    if any(r <= 0 for r in args.rate):
        ap.error(f"--rate must be > 0, got {args.rate}")

    calls = default_syscalls()
    setup = apply_realtime(RtRequest(fifo_priority=None, cpus=tuple(args.cpu) if args.cpu else None), calls)
    fifo = not args.no_fifo
    if fifo:
        probe = set_sched_fifo(50, calls)
        set_sched_other(calls)
        if not probe.applied:
            print(f"SCHED_FIFO refused, FIFO configurations skipped: {probe.detail}", file=sys.stderr)
            fifo = False
    print(setup.format())
    iterations, work_ns = calibrate(round(args.work_us * 1000))

    def work(tick: Tick) -> object:
        return burn(iterations)

    results: dict[str, Any] = {
        "args": {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()},
        "environment": environment(setup.format()),
        "rates": {},
    }
    for rate in args.rate:
        period_ns = round(1e9 / rate)
        margins = [m for m in args.margins if m * 1000 < period_ns]
        todo = specs(margins, fifo, args.default_slack)
        rows, runs = run_repeated(todo, period_ns, args.seconds, args.chunk, work, calls, args.repeat, work_ns)
        bests = [run[0]["best_of_run"] for run in runs]
        print_table(rate, rows, bests, work_ns / 1e3)
        results["rates"][f"{rate:g}"] = {
            "period_ns": period_ns,
            "work_ns": work_ns,
            "best_per_run": bests,
            "rows": rows,
            "runs": runs,
        }
    if args.json:
        write_json(args.json, results)
        print(f"\nwrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
