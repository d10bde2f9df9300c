"""The benchmarks' one harness: options, timed calls, interleaved rounds, quantiles, ratios, paced runs, JSON.

Every benchmark measures its subject against a reference measured in the same run (the machine is noisy) and
reports the ratio; absolute times are printed beside it only for context. The pieces:

* :func:`parser`: an ``argparse`` parser described by the benchmark's docstring, with ``--json PATH``;
* :func:`timer_overhead_ns`, :func:`time_calls`, :func:`time_with_setup`: per-call ``perf_counter_ns`` timing
  with the median cost of an empty timed call to subtract;
* :func:`rotated` and :func:`interleave`: variants run round by round in an order rotated every round, so
  drift of the machine falls on all of them alike;
* :func:`cost_stats`, :func:`quantiles_us`, :func:`quantile`: quantiles, all nearest rank through
  :mod:`hild.host.loopstats` (the daemon's own definition);
* :func:`add_ratios`: each variant's figure over the reference's;
* :func:`paced`: a body run at absolute deadlines on the daemon's :class:`~hild.host.timing.Ticker` with a
  :class:`~hild.host.loopstats.CycleRecorder`;
* :class:`BatchTally`: what a subscriber received of telemetry batches;
* :func:`timed` (median wall time of whole runs), :func:`quiet_cli` (``hild ...`` in-process, silenced),
  :func:`view_rigs` (``hild view`` on live rigs), :func:`write_json` and :func:`free_port`.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import socket
import statistics
import subprocess
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

from hild.host.loopstats import CycleRecorder, count_above, percentiles, quantile
from hild.host.timing import Ticker

__all__ = [
    "BatchTally",
    "PacedSlice",
    "add_ratios",
    "cost_stats",
    "count_above",
    "free_port",
    "interleave",
    "paced",
    "parser",
    "percentiles",
    "quantile",
    "quantiles_us",
    "quiet_cli",
    "rotated",
    "time_calls",
    "time_with_setup",
    "timed",
    "timer_overhead_ns",
    "view_rigs",
    "write_json",
]

T = TypeVar("T")


def parser(
    doc: str | None, *, json_help: str = "also write the results as JSON to this path"
) -> argparse.ArgumentParser:
    """A parser whose description is the benchmark's docstring (layout kept), with ``--json PATH``."""
    p = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--json", type=Path, help=json_help)
    return p


def timer_overhead_ns(samples: int = 20_000) -> float:
    """Median cost of an empty ``perf_counter_ns`` pair [ns]: what to subtract from each timed call."""
    clock = time.perf_counter_ns
    costs = []
    for _ in range(samples):
        t0 = clock()
        t1 = clock()
        costs.append(t1 - t0)
    return statistics.median(costs)


def time_calls(fn: Callable[[], Any], calls: int, out: list[int]) -> None:
    """Append the cost of each of ``calls`` calls of ``fn`` [ns] to ``out``."""
    clock = time.perf_counter_ns
    for _ in range(calls):
        t0 = clock()
        fn()
        t1 = clock()
        out.append(t1 - t0)


def time_with_setup(setup: Callable[[], Any], fn: Callable[[], Any], calls: int, out: list[int]) -> None:
    """Like :func:`time_calls`, with an untimed ``setup()`` before each call."""
    clock = time.perf_counter_ns
    for _ in range(calls):
        setup()
        t0 = clock()
        fn()
        t1 = clock()
        out.append(t1 - t0)


def rotated(items: Sequence[T], r: int) -> list[T]:
    """``items`` in the order of round ``r``: rotated by ``r`` places."""
    k = r % len(items) if items else 0
    return [*items[k:], *items[:k]]


def interleave(
    variants: dict[str, Callable[[list[int]], None]], rounds: int, *, warm_up: bool = True
) -> dict[str, list[int]]:
    """Run every ``variants[name](samples)`` once per round in rotated order; return the samples by name."""
    names = list(variants)
    if warm_up:
        for name in names:
            variants[name]([])
    samples: dict[str, list[int]] = {name: [] for name in names}
    for r in range(rounds):
        for name in rotated(names, r):
            variants[name](samples[name])
    return samples


def cost_stats(raw_ns: Iterable[float], overhead_ns: float = 0.0) -> dict[str, float]:
    """Median and p99 [µs] of per-call costs, ``overhead_ns`` subtracted (floored at 0), and the count."""
    costs = sorted(max(0.0, s - overhead_ns) / 1000.0 for s in raw_ns)
    if not costs:
        return {"median_us": float("nan"), "p99_us": float("nan"), "samples": 0}
    return {"median_us": statistics.median(costs), "p99_us": quantile(costs, 0.99), "samples": len(costs)}


def quantiles_us(ns: Sequence[int]) -> dict[str, float]:
    """p50, p90, p99, p99.9, max and mean [µs] of integer ns samples (nearest rank), and their count."""
    return percentiles(list(ns)).scaled(1e-3)


def add_ratios(stats: dict[str, dict[str, Any]], reference: str, key: str, name: str, *, invert: bool = False) -> None:
    """Set ``stats[v][name] = stats[v][key] / stats[reference][key]`` (or its inverse) for every variant ``v``."""
    ref = stats[reference][key]
    for s in stats.values():
        s[name] = (ref / s[key] if invert else s[key] / ref) if ref and s[key] else float("nan")


@dataclass
class PacedSlice:
    """One paced run: cycles run, deadlines skipped, each cycle's lateness and compute time [ns], CPU and wall."""

    cycles: int
    overruns: int
    lateness_ns: list[int]
    compute_ns: list[int]
    cpu_s: float
    wall_s: float

    def figures(self) -> dict[str, Any]:
        """The slice as JSON: counts, times and the lateness and compute quantiles [µs]."""
        return {
            "cycles": self.cycles,
            "overruns": self.overruns,
            "cpu_s": self.cpu_s,
            "wall_s": self.wall_s,
            "lateness": quantiles_us(self.lateness_ns),
            "compute": quantiles_us(self.compute_ns),
        }


def paced(seconds: float, body: Callable[[int, float, float], object], period_ns: int = 1_000_000) -> PacedSlice:
    """Call ``body(cycle, t_s, lateness_us)`` at absolute deadlines for ``seconds`` on the daemon's Ticker.

    ``cycle`` is the ticker's index (skipped deadlines advance it, as after an overrun), ``t_s`` its scheduled
    time from the first deadline. Lateness and compute (wake-up to the next wait) come from a
    :class:`~hild.host.loopstats.CycleRecorder`; the last wait, which only finds the run over, is left out.
    """
    deadlines = int(seconds * 1e9 / period_ns)
    rec = CycleRecorder(deadlines + 1)
    ticker = Ticker(period_ns, recorder=rec)
    cpu0, w0 = time.process_time(), time.perf_counter()
    ticker.start()
    while (tick := ticker.wait()).index < deadlines:
        body(tick.index, tick.index * period_ns * 1e-9, tick.lateness_ns * 1e-3)
    cpu, wall = time.process_time() - cpu0, time.perf_counter() - w0
    return PacedSlice(ticker.cycles - 1, ticker.skipped, rec.lateness()[:-1], rec.compute(), cpu, wall)


def timed(fn: Callable[[], T], repeat: int) -> tuple[float, T]:
    """Median wall time [s] of ``repeat`` calls of ``fn`` (at least one), and the last call's result."""
    times = []
    out = None
    for _ in range(max(1, repeat)):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), out  # type: ignore[return-value]


def quiet_cli(args: list[str]) -> None:
    """``hild ARGS`` in this process, its output swallowed (figures come from its files); raise if it fails."""
    from hild.cli import main as hild

    err = io.StringIO()
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(err):
        code = hild(args)
    if code != 0:
        raise SystemExit(f"hild {' '.join(args)} failed with {code}:\n{err.getvalue()}")


def view_rigs(procs: Sequence[subprocess.Popen[str]], ports: Sequence[int], save: Path, duration_s: float) -> Any:
    """Run ``hild view --save SAVE`` on the rigs at ``ports`` until a second after every process in ``procs``
    has ended; return the viewer's statistics. The processes stay the caller's to end."""
    from hild.telemetry import view

    cli = argparse.ArgumentParser()
    view.add_parser(cli.add_subparsers(dest="command"))
    argv = ["view", "--save", str(save), "--duration", str(duration_s)]
    args = cli.parse_args(argv + [f"--zenoh-connect=tcp/127.0.0.1:{p}" for p in ports])
    ended: list[float] = []

    def stop() -> bool:
        if not ended and all(p.poll() is not None for p in procs):
            ended.append(time.monotonic())
        return bool(ended) and time.monotonic() - ended[0] > 1.0

    return view.serve(args, stop)


class BatchTally:
    """What a subscriber received of telemetry batches, per rig: rows, batches, bytes, sequence gaps."""

    def __init__(self) -> None:
        self.rigs: dict[str, dict[str, int]] = {}
        self.errors = 0  # payloads that were not a hild batch

    def add(self, buf: bytes) -> None:
        """Count one received payload."""
        from hild.telemetry.errors import SchemaError
        from hild.telemetry.schema import decode_header

        try:
            h = decode_header(buf)
        except SchemaError:
            self.errors += 1
            return
        r = self.rigs.setdefault(
            h.rig, {"rows": 0, "batches": 0, "bytes": 0, "gaps": 0, "first_seq": h.first_seq, "next_seq": h.first_seq}
        )
        if h.first_seq != r["next_seq"]:
            r["gaps"] += 1
        r["next_seq"] = h.first_seq + h.count
        r["rows"] += h.count
        r["batches"] += 1
        r["bytes"] += len(buf)

    def totals(self) -> dict[str, int]:
        """Rows, batches, bytes and gaps over every rig, and the undecodable payloads."""
        keys = ("rows", "batches", "bytes", "gaps")
        return {k: sum(r[k] for r in self.rigs.values()) for k in keys} | {"errors": self.errors}


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def write_json(path: Path, payload: Any) -> None:
    """Write ``payload`` as indented JSON (non-JSON values as strings), making the folder if needed."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(payload, indent=2, default=str) + "\n")
