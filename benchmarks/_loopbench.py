"""Shared harness of the loop-timing benchmarks: configurations run side by side, in interleaved chunks.

The machine's noise drifts over minutes, so configurations are not run one after the other: every round runs
each configuration for one chunk (rotating the order), until each has had its total time. Per configuration
the chunks' samples are pooled. Every figure is also given as a ratio against a reference measured in the same
run, because absolute times move with the host.
"""

from __future__ import annotations

import gc
import math
import platform
import statistics
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

from benchmarks.harness import rotated
from hild.host.gcpolicy import GcPolicy, LoopGc
from hild.host.hostcheck import probe_host
from hild.host.loopstats import CycleRecorder, count_above, percentiles
from hild.host.rt import Syscalls, set_sched_fifo, set_sched_other, set_timer_slack
from hild.host.timing import Tick, Ticker, WaitStrategy

LATE_NS = 100_000
#: Wake-up lateness thresholds [µs] whose exceedance fractions every row reports (for choosing a margin).
BEYOND_US = (50, 100, 150, 200, 300, 500)


@dataclass(frozen=True)
class LoopSpec:
    """One configuration of the loop under test."""

    name: str
    strategy: WaitStrategy
    margin_ns: int = 0
    fifo: bool = False
    gc: GcPolicy = GcPolicy.FREEZE_DISABLE
    timer_slack_ns: int = 1


@dataclass
class Pooled:
    """Samples and counters of one configuration, pooled over its chunks."""

    spec: LoopSpec
    lateness: list[int] = field(default_factory=list)
    compute: list[int] = field(default_factory=list)
    cycles: int = 0
    overruns: int = 0
    skipped: int = 0
    max_streak: int = 0
    cpu_ns: int = 0
    wall_ns: int = 0
    gc_collections: list[int] = field(default_factory=lambda: [0, 0, 0])
    gc_pause_max_ns: list[int] = field(default_factory=lambda: [0, 0, 0])
    garbage_left: int = 0
    refused: str = ""

    def row(self, work_ns: int) -> dict[str, Any]:
        late = percentiles(self.lateness)
        comp = percentiles(self.compute)
        deadlines = self.cycles + self.skipped
        return {
            "name": self.spec.name,
            "strategy": self.spec.strategy.value,
            "margin_us": self.spec.margin_ns / 1e3,
            "sched": "FIFO" if self.spec.fifo else "OTHER",
            "gc": self.spec.gc.value,
            "timer_slack_ns": self.spec.timer_slack_ns,
            "refused": self.refused,
            "cycles": self.cycles,
            "lateness_us": late.scaled(1e-3),
            "compute_us": comp.scaled(1e-3),
            "compute_p50_vs_back_to_back": (comp.p50 / work_ns) if work_ns else math.nan,
            "late_over_100us_per_10k": 1e4 * count_above(self.lateness, LATE_NS) / self.cycles if self.cycles else 0,
            "overruns": self.overruns,
            "overruns_per_10k": 1e4 * self.overruns / deadlines if deadlines else 0.0,
            "skipped": self.skipped,
            "max_overrun_streak": self.max_streak,
            "cpu_share": self.cpu_ns / self.wall_ns if self.wall_ns else 0.0,
            "beyond_us": {
                str(m): count_above(self.lateness, m * 1000) / len(self.lateness) if self.lateness else 0.0
                for m in BEYOND_US
            },
            "gc_collections": list(self.gc_collections),
            "gc_pause_max_us": [v / 1e3 for v in self.gc_pause_max_ns],
            "garbage_left_by_loop": self.garbage_left,
        }


def burn(iterations: int) -> float:
    """Plain float arithmetic standing in for the control law (no allocation beyond floats)."""
    x = 0.5
    for _ in range(iterations):
        x = x * 0.999 + 0.25 * (1.0 - x) * x
    return x


def calibrate(target_ns: int, trials: int = 200) -> tuple[int, int]:
    """Iterations of :func:`burn` whose back-to-back median is ``target_ns``: (iterations, median [ns])."""
    if target_ns <= 0:
        return 0, 0
    n = 1000
    t0 = time.perf_counter_ns()
    burn(n)
    per = max(1.0, (time.perf_counter_ns() - t0) / n)
    for _ in range(3):
        n = max(1, round(target_ns / per))
        samples = []
        for _ in range(trials):
            t0 = time.perf_counter_ns()
            burn(n)
            samples.append(time.perf_counter_ns() - t0)
        per = statistics.median(samples) / n
    return n, round(statistics.median(samples))


def _gc_counts() -> list[int]:
    return [s["collections"] for s in gc.get_stats()]


class GcWatch:
    """Longest collection pause per generation while attached.

    A ``gc.callbacks`` entry: it runs only when a collection does, never in a cycle that does not collect.
    """

    def __init__(self) -> None:
        self.max_ns = [0, 0, 0]
        self._t0 = 0

    def __call__(self, phase: str, info: dict[str, int]) -> None:
        if phase == "start":
            self._t0 = time.perf_counter_ns()
            return
        gen = info["generation"]
        self.max_ns[gen] = max(self.max_ns[gen], time.perf_counter_ns() - self._t0)

    def __enter__(self) -> GcWatch:
        gc.callbacks.append(self)
        return self

    def __exit__(self, *exc: object) -> None:
        gc.callbacks.remove(self)


def run_chunk(
    pooled: Pooled,
    period_ns: int,
    seconds: float,
    work: Callable[[Tick], object],
    calls: Syscalls | None,
) -> None:
    """Run ``pooled.spec`` for ``seconds`` and add its samples and counters to ``pooled``."""
    spec = pooled.spec
    if pooled.refused:
        return
    cycles = math.ceil(seconds * 1e9 / period_ns) + 16
    rec = CycleRecorder(cycles)
    ticker = Ticker(period_ns, strategy=spec.strategy, margin_ns=spec.margin_ns, recorder=rec)
    set_timer_slack(spec.timer_slack_ns, calls)
    if spec.fifo:
        step = set_sched_fifo(50, calls)
        if not step.applied:
            pooled.refused = step.detail
            return
    try:
        with LoopGc(spec.gc) as policy, GcWatch() as watch:
            gc_before = _gc_counts()
            end = time.perf_counter_ns() + round(seconds * 1e9)
            cpu0, wall0 = time.thread_time_ns(), time.perf_counter_ns()
            ticker.start()
            for _ in range(cycles - 16):
                tick = ticker.wait()
                if tick.woke_ns >= end:
                    break
                work(tick)
            # no ticker.stop(): the last cycle did no work, its compute time would be a false sample
            cpu1, wall1 = time.thread_time_ns(), time.perf_counter_ns()
            gc_after = _gc_counts()
    finally:
        if spec.fifo:
            set_sched_other(calls)
        set_timer_slack(1, calls)
    pooled.gc_collections = [a + b - c for a, b, c in zip(pooled.gc_collections, gc_after, gc_before, strict=True)]
    pooled.gc_pause_max_ns = [max(a, b) for a, b in zip(pooled.gc_pause_max_ns, watch.max_ns, strict=True)]
    pooled.garbage_left += policy.garbage_found or 0
    pooled.lateness += rec.lateness()
    pooled.compute += rec.compute()
    pooled.cycles += ticker.cycles
    pooled.overruns += ticker.overruns
    pooled.skipped += ticker.skipped
    pooled.max_streak = max(pooled.max_streak, ticker.max_overrun_streak)
    pooled.cpu_ns += cpu1 - cpu0
    pooled.wall_ns += wall1 - wall0


def run_interleaved(
    specs: Sequence[LoopSpec],
    period_ns: int,
    seconds: float,
    chunk_s: float,
    work: Callable[[Tick], object],
    calls: Syscalls | None,
    between: Callable[[], object] = lambda: None,
) -> list[Pooled]:
    """Each spec for ``seconds`` in total, in rounds of ``chunk_s`` chunks, order rotated every round."""
    pooled = [Pooled(s) for s in specs]
    rounds = max(1, math.ceil(seconds / chunk_s))
    chunk = seconds / rounds
    for r in range(rounds):
        for p in rotated(pooled, r):
            between()
            run_chunk(p, period_ns, chunk, work, calls)
    return pooled


def add_ratios(rows: list[dict[str, Any]], key: str = "p99", floor_us: float = 1.0) -> str:
    """Add ``<key>_vs_best`` (lateness ``key`` over the best one in ``rows``); return the best row's name.

    The reference is floored at ``floor_us`` so a sub-µs best does not turn every ratio into noise.
    """
    valid = [r for r in rows if not r["refused"] and r["cycles"]]
    if not valid:
        return ""
    best = min(valid, key=lambda r: r["lateness_us"][key])
    ref = max(best["lateness_us"][key], floor_us)
    ok = {id(r) for r in valid}
    for r in rows:
        r[f"{key}_vs_best"] = r["lateness_us"][key] / ref if id(r) in ok else math.nan
    return str(best["name"])


def run_repeated(
    specs: Sequence[LoopSpec],
    period_ns: int,
    seconds: float,
    chunk_s: float,
    work: Callable[[Tick], object],
    calls: Syscalls | None,
    repeats: int,
    work_ns: int,
) -> tuple[list[dict[str, Any]], list[list[dict[str, Any]]]]:
    """:func:`run_interleaved` ``repeats`` times; rows with ratios per run, and their per-field medians.

    Ratios are formed inside each run (same-run reference) before the median is taken.
    """
    runs = []
    for _ in range(repeats):
        rows = [p.row(work_ns) for p in run_interleaved(specs, period_ns, seconds, chunk_s, work, calls)]
        best = add_ratios(rows)
        for r in rows:
            r["best_of_run"] = best
        runs.append(rows)
    return [_median_of(list(same)) for same in zip(*runs, strict=True)], runs


def _median_of(values: list[Any]) -> Any:
    """Field-wise median of equally shaped rows (dicts, lists, numbers); other leaves from the first."""
    first = values[0]
    if isinstance(first, dict):
        return {k: _median_of([v[k] for v in values]) for k in first}
    if isinstance(first, list):
        return [_median_of(list(col)) for col in zip(*values, strict=True)]
    if isinstance(first, bool) or not isinstance(first, int | float):
        return first
    finite = [v for v in values if not math.isnan(v)]
    return statistics.median(finite) if finite else math.nan


def environment(setup_text: str) -> dict[str, Any]:
    """What the run ran on: Python, kernel, host report and the set-up steps, for the JSON."""
    host = probe_host()
    return {
        "python": sys.version.split()[0],
        "platform": platform.platform(),
        "host": asdict(host),
        "setup": setup_text,
        "time": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }


def fmt(value: float, width: int = 8, digits: int = 1) -> str:
    """A number right-aligned; large values without decimals."""
    if isinstance(value, float) and math.isnan(value):
        return f"{'-':>{width}}"
    if abs(value) >= 1000:
        return f"{value:>{width}.0f}"
    return f"{value:>{width}.{digits}f}"
