"""How long the ``hild`` command takes to start: ``hild --help`` and a subcommand's ``--help``, against a bare
``python -c pass`` measured in the same run, interleaved (the machine is noisy; the ratio is the figure).

Each command runs ``--repeat`` times as a fresh process (same interpreter, ``PYTHONPATH`` as given); reported:
the median and the minimum wall time of each, and each median as a ratio of the bare interpreter's.

Run::

    PYTHONPATH=. python -m benchmarks.bench_cli --repeat 15

What it showed on a 2-vCPU VM under heavy load from other work (load average 13; 15 runs each): ``hild --help``
x2.0 of ``python -c pass`` (median 606 ms against 300 ms; on a quiet machine the bare interpreter takes ~20 ms),
``hild check-config --help`` x11.5 and ``hild simulate --help`` x10.7 (they import numpy and scipy). Before the
lazy registry every command imported every subcommand: ``hild --help`` was x47 of the bare interpreter in one
interleaved run of 12 against the previous tree. ``hild --help`` imports argparse, logging, signal and hild's
error tree, no numpy.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

COMMANDS: dict[str, list[str]] = {
    "python -c pass": ["-c", "pass"],
    "hild --help": ["-m", "hild", "--help"],
    "hild check-config --help": ["-m", "hild", "check-config", "--help"],
    "hild simulate --help": ["-m", "hild", "simulate", "--help"],
}


def _once(args: list[str]) -> float:
    t0 = time.perf_counter()
    subprocess.run([sys.executable, *args], check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return time.perf_counter() - t0


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeat", type=int, default=15, choices=range(3, 1001), metavar="N", help="runs of each (3-1000)")
    p.add_argument("--json", type=Path, default=None, metavar="PATH", help="write the figures as JSON")
    args = p.parse_args()
    times: dict[str, list[float]] = {name: [] for name in COMMANDS}
    for _ in range(args.repeat):  # interleaved: a noisy second hits every command alike
        for name, cmd in COMMANDS.items():
            times[name].append(_once(cmd))
    ref = statistics.median(times["python -c pass"])
    out = {}
    for name, ts in times.items():
        med = statistics.median(ts)
        out[name] = {"median_s": med, "min_s": min(ts), "ratio": med / ref, "runs": len(ts)}
        print(f"{name:<28} median {med * 1e3:7.1f} ms  min {min(ts) * 1e3:7.1f} ms  x{med / ref:5.2f} of the bare")
    if args.json is not None:
        args.json.write_text(json.dumps(out, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
