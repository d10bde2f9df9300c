"""Cost of one cycle's limit-detector check, against a bare function call, in one run.

    python -m benchmarks.bench_detectors [--rounds 40] [--calls 20000] [--json PATH]

Times ``DetectorBank.check`` (hild.daemon.detectors) with 0, 4 and 16 detectors, all inside their bounds (the
quiet path every cycle takes), and with 16 detectors one of which is tripped and unlatched (every detector is
walked: the cost of a cycle with something beyond a bound). The reference is a plain function with the same
eight arguments that returns a constant: the call the loop would make anyway. Each variant is a batch of
``--calls`` calls timed as one, per-call cost = batch / calls; rounds are interleaved in rotated order
(benchmarks.harness.interleave) so the machine's drift falls on all alike. Reported: median ns per call and its
ratio to the reference's median.
"""

from __future__ import annotations

import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks.harness import interleave, parser, write_json
from hild.daemon.config import DetectorConfig
from hild.daemon.detectors import Action, DetectorBank

#: The cycle's values (m, Pa, Pa, Pa, m, m/s, V): inside every detector below.
VALUES = (0.001, 1.0e6, 5.5e6, 4.5e6, 2e-4, 0.01, 1.5)

_KINDS: tuple[dict[str, Any], ...] = (
    {"signal": "position", "lower": -0.045, "upper": 0.045, "action": "stop"},
    {"signal": "velocity", "lower": -0.5, "upper": 0.5, "action": "interlock", "persistence": 3},
    {"signal": "load_pressure", "lower": -8e6, "upper": 8e6, "action": "hold", "persistence": 5},
    {"signal": "following_error", "lower": -0.003, "upper": 0.003, "action": "indicate", "persistence": 10},
    {"signal": "p1", "lower": 0.5e6, "upper": 9e6, "action": "hydraulics_off", "persistence": 2},
    {"signal": "p2", "lower": 0.5e6, "upper": 9e6, "action": "hydraulics_off", "persistence": 2},
    {"signal": "command", "lower": -9.5, "upper": 9.5, "action": "indicate", "persistence": 50},
)


def detectors(n: int) -> list[DetectorConfig]:
    """``n`` detectors on the signals in turn, each a little wider than the one before on its signal."""
    out = []
    for i in range(n):
        kind = dict(_KINDS[i % len(_KINDS)])
        widen = 1.0 + 0.01 * (i // len(_KINDS))
        kind["lower"] = kind["lower"] * widen if kind["lower"] < 0 else kind["lower"] / widen
        kind["upper"] = kind["upper"] * widen
        out.append(DetectorConfig(name=f"d{i}", **kind))
    return out


def reference(
    cycle: int, position: float, load_pressure: float, p1: float, p2: float, e: float, v: float, u: float
) -> Action:
    return Action.NONE


def batch(fn: Callable[..., Action], calls: int) -> Callable[[list[int]], None]:
    y, pl, p1, p2, e, v, u = VALUES
    clock = time.perf_counter_ns

    def run(out: list[int]) -> None:
        t0 = clock()
        for n in range(calls):
            fn(n, y, pl, p1, p2, e, v, u)
        out.append((clock() - t0) // calls)

    return run


def main(argv: list[str] | None = None) -> int:
    ap = parser(__doc__)
    ap.add_argument("--rounds", type=int, default=40)
    ap.add_argument("--calls", type=int, default=20_000)
    a = ap.parse_args(argv)
    banks = {f"{n} detectors": DetectorBank(detectors(n)) for n in (0, 4, 16)}
    busy = DetectorBank(
        [*detectors(15), DetectorConfig(name="on", signal="position", upper=0.0, action="indicate", latched=False)]
    )
    busy.check(0, *VALUES)  # trips "on" (position 1 mm above 0): every later check walks all 16
    assert busy.check(1, *VALUES) is Action.INDICATE
    variants = {"reference": batch(reference, a.calls)}
    variants |= {name: batch(bank.check, a.calls) for name, bank in banks.items()}
    variants["16 detectors, one tripped"] = batch(busy.check, a.calls)
    samples = interleave(variants, a.rounds)
    med = {name: statistics.median(s) for name, s in samples.items()}
    ref = med["reference"]
    results = {name: {"median_ns": m, "ratio": m / ref if ref else float("nan")} for name, m in med.items()}
    print(f"DetectorBank.check, {a.rounds} rounds x {a.calls} calls, median ns per call and ratio to a bare call:")
    for name, r in results.items():
        print(f"  {name:28s} {r['median_ns']:7.0f} ns  x{r['ratio']:.2f}")
    if a.json:
        write_json(a.json, {"rounds": a.rounds, "calls": a.calls, "results": results})
    return 0


if __name__ == "__main__":
    sys.exit(main())
