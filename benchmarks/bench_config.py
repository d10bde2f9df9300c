"""Cost of loading a daemon config, against parsing its TOML files alone.

``load_config`` of a shipped config parses the config, its gains and its two scenario files (the same one
twice for ``model`` and ``reference``) and validates them. The reference, measured in the same run and
interleaved round by round, is ``tomllib`` parsing those same files, so the ratio ``load / parse`` is what
validation and building the typed objects add.

``--reads`` measures instead what a hot path pays to read a config value: ten field reads of the ``[safety]``
model (pydantic) against the same ten reads of its :meth:`~hild.configcore.Section.plain` copy (a slotted
dataclass), interleaved in the same run; the ratio is why the supervisor and PID read the copy.

Usage::

    python -m benchmarks.bench_config [--config sim] [--rounds 30] [--calls 20] [--reads]   # from the repository root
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
    ap.add_argument("--reads", action="store_true", help="time field reads of a model against its plain copy")
    a = ap.parse_args()
    if a.reads:
        reads(a.rounds)
        return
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


def reads(rounds: int) -> None:
    from hild.daemon.config import SafetyConfig

    model = SafetyConfig()
    per: dict[str, list[float]] = {"model": [], "plain": []}
    n = 20_000
    for _ in range(rounds):
        for name, obj in (("model", model), ("plain", model.plain())):
            t0 = time.perf_counter_ns()
            for _ in range(n):
                _ = (
                    obj.position_min,
                    obj.position_max,
                    obj.pressure_max,
                    obj.command_limit,
                    obj.command_rate_limit,
                    obj.following_error,
                    obj.saturation_cycles,
                    obj.e2e_errors,
                    obj.ready_cycles,
                    obj.stale_cycles,
                )
            per[name].append((time.perf_counter_ns() - t0) / n)
    med = {k: statistics.median(v) for k, v in per.items()}
    print(f"10 field reads: pydantic model {med['model']:.0f} ns, plain copy {med['plain']:.0f} ns, "
          f"ratio model/plain {med['model'] / med['plain']:.2f}")  # fmt: skip


if __name__ == "__main__":
    main()
