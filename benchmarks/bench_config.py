"""Cost of loading a daemon config, against parsing its TOML files alone.

``load_config`` of a shipped config parses the config, its gains and its two scenario files (the same one
twice for ``model`` and ``reference``) and validates them. The reference, measured in the same run and
interleaved round by round, is ``tomllib`` parsing those same files, so the ratio ``load / parse`` is what
validation and building the typed objects add.

Usage::

    python -m benchmarks.bench_config [--config sim] [--rounds 30] [--calls 20]   # from the repository root
"""

from __future__ import annotations

import argparse
import statistics
import time
import tomllib

from hild import paths
from hild.daemon.config import load_config


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="sim")
    ap.add_argument("--rounds", type=int, default=30)
    ap.add_argument("--calls", type=int, default=20)
    a = ap.parse_args()
    cfg_path = paths.resolve(a.config, "", what="config")
    cfg = load_config(cfg_path)
    files = [cfg_path, paths.resolve(cfg.control.gains, "gains"), paths.resolve(cfg.control.model, "scenarios"),
             paths.resolve(cfg.reference.scenario, "scenarios")]  # fmt: skip
    blobs = [p.read_bytes() for p in files]

    def parse() -> None:
        for b in blobs:
            tomllib.loads(b.decode())

    def load() -> None:
        load_config(cfg_path)

    per: dict[str, list[float]] = {"parse": [], "load": []}
    for _ in range(a.rounds):
        for name, fn in (("parse", parse), ("load", load)):
            t0 = time.perf_counter_ns()
            for _ in range(a.calls):
                fn()
            per[name].append((time.perf_counter_ns() - t0) / a.calls)
    med = {k: statistics.median(v) for k, v in per.items()}
    print(f"config {a.config}: load_config {med['load'] / 1e3:.0f} us, TOML parse of its {len(files)} files "
          f"{med['parse'] / 1e3:.0f} us, ratio load/parse {med['load'] / med['parse']:.2f}")  # fmt: skip


if __name__ == "__main__":
    main()
