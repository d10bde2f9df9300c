"""What making a run's acquisition tables costs a 1 kHz thread beside it, against the same thread idle, in one run.

    python -m benchmarks.bench_acquisition [--rows 300000] [--rounds 2]

A thread wakes every millisecond on a deadline (as the loop does, in Python) and records how late each wake is,
while, in turn: nothing else runs (the reference), the four tables of one run (peak/valley, two level crossings,
decimate 10, a capture around each of 150 segment changes) are computed in this process on another thread, and
they are made the way the run recorder makes them (hild.app.runrecord._acquire: a process of its own that reads
the run's rows file). Reported per variant: p99 and max lateness [us], and the p99 as a ratio to the idle one.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from hild.app import acquisition
from hild.app.runrecord import _acquire
from hild.daemon.operation import ProgramRun
from hild.model.reference import follow
from hild.model.segments import Acquisition, Captures
from hild.model.trajectories import Sine
from hild.telemetry.schema import DTYPE


def _ticker(stop: threading.Event, late: list[float]) -> None:
    nxt = time.perf_counter()
    while not stop.is_set():
        nxt += 0.001
        wait = nxt - time.perf_counter()
        if wait > 0:
            time.sleep(wait)
        now = time.perf_counter()
        late.append(now - nxt)
        nxt = max(nxt, now)  # no catch-up: each wake measured on its own


def _lateness(work: Callable[[], object]) -> tuple[float, float]:
    stop, late = threading.Event(), []  # type: ignore[var-annotated]
    th = threading.Thread(target=_ticker, args=(stop, late))
    th.start()
    time.sleep(0.05)
    late.clear()
    w = threading.Thread(target=work)
    w.start()
    w.join()
    stop.set()
    th.join()
    a = np.asarray(late) * 1e6
    return float(np.percentile(a, 99)), float(a.max())


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rows", type=int, default=300_000)
    ap.add_argument("--rounds", type=int, default=2)
    args = ap.parse_args()
    import pyarrow as pa
    import pyarrow.parquet as pq

    n = args.rows
    rows = np.zeros(n, DTYPE)
    rows["cycle"] = np.arange(n)
    rows["t"] = rows["cycle"] / 1000.0
    rows["yd"] = 0.002 * np.sin(2 * np.pi * 10 * rows["t"])
    rows["y"] = rows["yd"]
    rows["segment"] = 1 + np.arange(n) // 2000
    rows["cycle_count"] = np.arange(n) // 100
    acq = Acquisition(peak_valley=True, level_crossings=[0.0, 0.001], decimate=10, captures=Captures(on="event"))
    ref = follow(Sine(0.001, 1.0), name="p", home=0.0, stop_velocity=0.01, acceleration=0.5)
    prog = ProgramRun("p", ref, acquisition=acq)
    with tempfile.TemporaryDirectory() as tmp:
        base = Path(tmp) / "run"
        pq.write_table(pa.table({k: rows[k] for k in DTYPE.names or ()}), f"{base}.rows.parquet")
        variants: dict[str, Callable[[], object]] = {
            "idle": lambda: time.sleep(1.0),
            "in this process": lambda: acquisition.tables(rows, acq),
            "the recorder's way": lambda: _acquire(base, prog),
        }
        for k in range(args.rounds):
            idle = 0.0
            for name, work in variants.items():
                p99, mx = _lateness(work)
                idle = p99 if name == "idle" else idle
                print(f"round {k + 1}: {name:20s} p99 {p99:7.0f} us  max {mx:7.0f} us  p99/idle {p99 / idle:5.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
