"""What the garbage-collector policy does to the loop's tail, side by side in one run.

The process first imports what the daemon carries (numpy, scipy, python-can, cantools, zenoh, rerun where
installed, and hild itself), so the heap is the daemon's. The loop then runs ``sleep+spin`` with a 200 µs
margin at ``--rate`` under three policies (:class:`hild.host.gcpolicy.GcPolicy`): ``default`` (collector on, heap
not frozen), ``freeze`` (start-up heap frozen, collector on) and ``freeze+disable``; each under the normal
policy and SCHED_FIFO where permitted, interleaved in chunks. Each cycle does ``--work-us`` of float
arithmetic and allocates a little, as any Python loop does: a telemetry-like tuple appended to a batch that is
handed on every 100 cycles and dropped 20 batches later (objects that survive a young collection), short-lived
dicts, and ``--garbage`` small reference cycles (freed only by the collector; 0 for a loop that makes none).

Reported: wake-up lateness and compute-time percentiles, overruns, collections per generation and the longest
pause of each generation seen in the loop, and the reference cost of one full collection of this heap.

Run::

    PYTHONPATH=. python benchmarks/bench_gc.py --repeat 3 --json out/gc.json
    PYTHONPATH=. python benchmarks/bench_gc.py --repeat 3 --garbage 0 --json out/gc0.json

What it showed on a 2-vCPU VM (loaded by other processes), 1 kHz, median of 3 runs of 10 s: one full
collection of the daemon's heap (110k tracked objects) takes 27-65 ms unfrozen and 8 µs with the start-up
heap frozen. In the loop, a young collection runs only when tracked objects accumulate: with one reference
cycle per cycle, ~1 per second with pauses up to 240-350 µs; with none, never, collector on or not (CPython
counts net allocations). Under SCHED_FIFO the three policies' tails are alike within the run-to-run noise
(p99 5-17 µs, 1-4 overruns per 10k), because no full collection fell into a 10 s window. What freeze buys
is the removal of the 27-65 ms full collection; what disable adds is no young-collection pause, at the price
that any reference cycle the loop makes is never freed (1 per cycle: 10k objects per 10 s).
"""

from __future__ import annotations

import gc
import importlib
import logging
import statistics
import sys
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import Any

from benchmarks._loopbench import LoopSpec, burn, calibrate, environment, fmt, run_repeated
from benchmarks.harness import parser, write_json
from hild.host.gcpolicy import GcPolicy
from hild.host.rt import RtRequest, apply_realtime, default_syscalls, set_sched_fifo, set_sched_other
from hild.host.timing import Tick, WaitStrategy

HEAVY = ("numpy", "scipy.signal", "scipy.linalg", "can", "cantools", "zenoh", "rerun", "hild.model.controllers")


def import_heavy() -> list[str]:
    """Import the daemon's dependencies that are installed; return the names imported."""
    done = []
    for name in HEAVY:
        try:
            importlib.import_module(name)
        except ImportError:
            continue
        done.append(name)
    return done


def full_collection_ms(make_live: Callable[[], object], repeats: int = 5) -> tuple[float, float]:
    """Median time of one full ``gc.collect()`` [ms]: unfrozen, and with the start-up heap frozen.

    The second is what a full collection costs the loop under :attr:`GcPolicy.FREEZE`: it scans only what
    was made after the freeze, here the loop's steady live set built by ``make_live``.
    """

    def median_collect() -> float:
        samples = []
        for _ in range(repeats):
            t0 = time.perf_counter_ns()
            gc.collect()
            samples.append((time.perf_counter_ns() - t0) / 1e6)
        return statistics.median(samples)

    gc.collect()
    gc.freeze()
    try:
        make_live()
        frozen = median_collect()
    finally:
        gc.unfreeze()
    return median_collect(), frozen


class AllocatingWork:
    """The per-cycle work: float arithmetic plus the small allocations of a real loop."""

    def __init__(self, iterations: int, garbage_cycles: int) -> None:
        self.iterations = iterations
        self.garbage_cycles = garbage_cycles
        self.batch: list[tuple[int, float, float, float]] = []
        self.handed_on: deque[list[tuple[int, float, float, float]]] = deque(maxlen=20)

    def __call__(self, tick: Tick) -> None:
        x = burn(self.iterations)
        self.batch.append((tick.index, x, x * 2.0, tick.lateness_ns * 1e-9))
        if len(self.batch) >= 100:
            self.handed_on.append(self.batch)
            self.batch = []
        status: dict[str, float] = {"index": tick.index, "late": tick.lateness_ns}  # freed at return
        status["x"] = x
        for _ in range(self.garbage_cycles):
            node: dict[str, Any] = {"value": x}
            node["self"] = node


def specs(fifo: bool) -> list[LoopSpec]:
    out = []
    for rt in (False, True) if fifo else (False,):
        for policy in GcPolicy:
            out.append(
                LoopSpec(
                    f"{policy.value}{' FIFO' if rt else ''}",
                    WaitStrategy.SLEEP_SPIN,
                    margin_ns=200_000,
                    fifo=rt,
                    gc=policy,
                )
            )
    return out


def main(argv: list[str] | None = None) -> int:
    ap = parser(__doc__, json_help="write every figure to this JSON file")
    ap.add_argument("--rate", type=float, default=1000.0, help="loop rate [Hz] (default 1000)")
    ap.add_argument("--seconds", type=float, default=10.0, help="run time per configuration [s] (default 10)")
    ap.add_argument("--chunk", type=float, default=2.0, help="interleaving chunk [s] (default 2)")
    ap.add_argument("--repeat", type=int, default=1, help="whole runs; the table shows medians (default 1)")
    ap.add_argument("--work-us", type=float, default=20.0, help="float work per cycle [µs] (default 20)")
    ap.add_argument("--garbage", type=int, default=1, help="reference cycles made per cycle (default 1)")
    ap.add_argument("--no-heavy", action="store_true", help="do not import the daemon's dependencies")
    ap.add_argument("--no-fifo", action="store_true", help="skip the SCHED_FIFO configurations")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    logging.getLogger("hild").setLevel(logging.ERROR)  # every figure is in the table
    if min(args.seconds, args.chunk, args.rate, args.repeat) <= 0 or args.garbage < 0:
        ap.error("--seconds, --chunk, --rate and --repeat must be > 0 and --garbage >= 0")

    imported = [] if args.no_heavy else import_heavy()
    gc.collect()
    objects = len(gc.get_objects())
    calls = default_syscalls()
    setup = apply_realtime(RtRequest(fifo_priority=None), calls)
    fifo = not args.no_fifo
    if fifo:
        fifo = set_sched_fifo(50, calls).applied
        set_sched_other(calls)
    iterations, work_ns = calibrate(round(args.work_us * 1000))
    work = AllocatingWork(iterations, args.garbage)
    warm = Tick()

    def make_live() -> None:  # the loop's steady live set: 20 batches of 100 rows
        for _ in range(3000):
            work(warm)

    full_ms, frozen_ms = full_collection_ms(make_live)
    period_ns = round(1e9 / args.rate)

    rows, runs = run_repeated(specs(fifo), period_ns, args.seconds, args.chunk, work, calls, args.repeat, work_ns)
    bests = [run[0]["best_of_run"] for run in runs]
    print(f"imported: {', '.join(imported) or 'nothing'}; heap {objects} GC-tracked objects")
    print(
        f"one full gc.collect() of this heap: {full_ms:.2f} ms; with the start-up heap frozen: "
        f"{frozen_ms * 1e3:.0f} µs (the loop's live objects only; medians of 5)"
    )
    runs_text = f"median of {args.repeat} runs" if args.repeat > 1 else "one run"
    print(f"{runs_text}; p99/best against the best p99 of the same run (floored at 1 µs): {', '.join(bests)}")
    print(
        f"{args.rate:g} Hz sleep+spin 200 µs, {work_ns / 1e3:.1f} µs work + allocations, "
        f"{args.garbage} reference cycle(s) per cycle"
    )
    print(
        f"{'gc policy':<22}{'p50':>7}{'p99':>8}{'p99.9':>8}{'max':>8}{'comp99':>8}{'comp max':>9}"
        f"{'ovr/10k':>8}{'gen0/1/2':>14}{'max pause gen0/1/2 µs':>24}{'left':>7}{'p99/best':>9}"
    )
    for r in rows:
        if r["refused"]:
            print(f"{r['name']:<22}refused: {r['refused']}")
            continue
        lat, comp = r["lateness_us"], r["compute_us"]
        gens = "/".join(f"{c:g}" for c in r["gc_collections"])
        pauses = "/".join(f"{p:.0f}" for p in r["gc_pause_max_us"])
        print(
            f"{r['name']:<22}{fmt(lat['p50'], 7)}{fmt(lat['p99'])}{fmt(lat['p999'])}{fmt(lat['max'])}"
            f"{fmt(comp['p99'])}{fmt(comp['max'], 9)}{fmt(r['overruns_per_10k'])}{gens:>14}{pauses:>24}"
            f"{r['garbage_left_by_loop']:>7g}{fmt(r['p99_vs_best'], 9, 2)}"
        )
    if args.json:
        payload = {
            "args": {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()},
            "environment": environment(setup.format()),
            "imported": imported,
            "heap_objects": objects,
            "full_collection_ms": full_ms,
            "full_collection_frozen_ms": frozen_ms,
            "period_ns": period_ns,
            "work_ns": work_ns,
            "best_per_run": bests,
            "rows": rows,
            "runs": runs,
        }
        write_json(args.json, payload)
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
