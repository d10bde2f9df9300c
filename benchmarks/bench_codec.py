"""Cost of the codec's fast path against cantools, per message, measured side by side in one run.

For every message: encode (fast ``pack`` with CRC vs cantools ``Message.encode(..., strict=True)`` with the
counter and CRC given as signals) and decode (fast ``decode_into`` with DLC, CRC and range checks, and the
E2E ``receive`` that adds the counter check, vs cantools ``Message.decode(..., decode_choices=False)``).

Each call is timed on its own with ``time.perf_counter_ns``; the median cost of an empty timed call (the
timer itself) is subtracted. Variants are interleaved round by round so that drift of the machine hits all
of them alike; the ratio ``cantools / fast`` is what to compare across machines, not the absolute times.

With ``--baseline TREE`` (a checkout of another revision, e.g. made with ``git archive REV drivers configs``)
the ``drivers`` package of that tree is imported beside this one and its fast path is timed in the same
rounds (``encode/baseline``, ``decode/baseline``, ``decode/baseline+e2e``); ``baseline_over_this`` is then the
before/after ratio measured in one run (above 1: this tree is faster).

Usage::

    python -m benchmarks.bench_codec [--rounds 100] [--calls 250] [--baseline TREE] [--json PATH]
"""

from __future__ import annotations

import argparse
import importlib
import json
import statistics
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from benchmarks.harness import time_calls, timer_overhead_ns
from drivers.codec import MessageCodec, Protocol
from drivers.e2e import E2EReceiver, E2ESender

DBC = Path(__file__).resolve().parents[1] / "configs" / "hild.dbc"


def import_baseline(tree: Path) -> tuple[Any, Any]:
    """The ``drivers.codec`` and ``drivers.e2e`` modules of another checkout, imported beside this tree's.

    This tree's ``drivers`` modules are set aside in ``sys.modules`` while the other tree's are imported, then
    put back; the other tree's modules keep working through their own references to each other."""
    ours = {k: v for k, v in sys.modules.items() if k == "drivers" or k.startswith("drivers.")}
    for k in ours:
        del sys.modules[k]
    sys.path.insert(0, str(tree))
    try:
        codec, e2e = importlib.import_module("drivers.codec"), importlib.import_module("drivers.e2e")
    finally:
        sys.path.remove(str(tree))
        for k in [k for k in sys.modules if k == "drivers" or k.startswith("drivers.")]:
            del sys.modules[k]
        sys.modules.update(ours)
    if codec.__file__ is None or Path(codec.__file__).resolve().parents[1] != tree.resolve():
        raise RuntimeError(f"--baseline {tree}: imported {codec.__file__} instead")
    return codec, e2e


def mid_values(codec: MessageCodec) -> tuple[float | int, ...]:
    """Values a little off the middle of each range, so that every field has set bits."""
    values: list[float | int] = []
    for sig in codec.layout.signals:
        v = sig.minimum + 0.37 * (sig.maximum - sig.minimum)
        values.append(round(v) if sig.identity else v)
    return tuple(values)


def fast_variants(codec: Any, receiver: Any, values: tuple[float | int, ...], tag: str) -> dict[str, Any]:
    """The fast path of ``codec`` (of this tree or of the baseline's): encode, decode, decode with E2E."""
    pack = codec.pack
    frames = [pack(c, *values) for c in range(16)]
    frame = frames[3]
    buf = codec.new_buffer()
    decode_into = codec.decode_into
    rx = receiver(codec)
    alive = E2ESender()

    def receive() -> Any:
        return rx.receive(frames[alive.next()])

    return {
        f"encode/{tag}": lambda: pack(3, *values),
        f"decode/{tag}": lambda: decode_into(frame, buf),
        f"decode/{tag}+e2e": receive,
    }


def variants(proto: Protocol, codec: MessageCodec, baseline: Any = None) -> dict[str, Callable[[], Any]]:
    message = proto.database.get_message_by_name(codec.name)
    values = mid_values(codec)
    fns = fast_variants(codec, E2EReceiver, values, "fast")
    frame = codec.pack(3, *values)
    if baseline is not None:
        other = baseline_proto(baseline)[codec.name]
        if other.pack(3, *values) != frame:
            raise RuntimeError(f"{codec.name}: the baseline packs {other.pack(3, *values).hex()}, not {frame.hex()}")
        fns |= fast_variants(other, baseline[1].E2EReceiver, values, "baseline")

    signals = dict(zip(codec.signal_names, values, strict=True))
    signals[codec.layout.counter_name] = 3
    signals[codec.layout.crc_name] = frame[-1]
    encode = message.encode
    decode = message.decode
    return fns | {
        "encode/cantools": lambda: encode(signals, strict=True),
        "decode/cantools": lambda: decode(frame, decode_choices=False),
    }


_BASELINE_PROTOS: dict[int, Any] = {}


def baseline_proto(baseline: tuple[Any, Any]) -> Any:
    """The shipped DBC loaded by the baseline's codec (once)."""
    key = id(baseline[0])
    if key not in _BASELINE_PROTOS:
        _BASELINE_PROTOS[key] = baseline[0].Protocol.load(DBC)
    return _BASELINE_PROTOS[key]


def run(rounds: int, calls: int, baseline_tree: Path | None = None) -> dict[str, Any]:
    proto = Protocol.load(DBC)
    baseline = import_baseline(baseline_tree) if baseline_tree is not None else None
    overhead = timer_overhead_ns()
    results: dict[str, Any] = {"timer_overhead_ns": overhead, "rounds": rounds, "calls": calls}
    results["messages"] = {}
    for codec in proto.values():
        fns = variants(proto, codec, baseline)
        samples: dict[str, list[int]] = {name: [] for name in fns}
        names = list(fns)
        for name in names:  # warm up, untimed
            time_calls(fns[name], calls, [])
        for r in range(rounds):
            order = names[r % len(names) :] + names[: r % len(names)]
            for name in order:
                time_calls(fns[name], calls, samples[name])
        stats = {}
        for name, raw in samples.items():
            costs = sorted(max(0.0, s - overhead) / 1000.0 for s in raw)
            stats[name] = {
                "median_us": statistics.median(costs),
                "p99_us": costs[int(0.99 * (len(costs) - 1))],
                "samples": len(costs),
            }
        for op in ("encode", "decode"):
            ref = stats[f"{op}/cantools"]["median_us"]
            for name in stats:
                if name.startswith(op + "/"):
                    stats[name]["cantools_over_this"] = ref / stats[name]["median_us"]
        if baseline is not None:
            for kind in ("encode", "decode", "decode+e2e"):
                op, _, suffix = kind.partition("+")
                tail = f"+{suffix}" if suffix else ""
                base = stats[f"{op}/baseline{tail}"]["median_us"]
                stats[f"{op}/fast{tail}"]["baseline_over_this"] = base / stats[f"{op}/fast{tail}"]["median_us"]
        results["messages"][codec.name] = stats
    return results


def print_table(results: dict[str, Any]) -> None:
    print(f"timer overhead subtracted: {results['timer_overhead_ns']:.0f} ns per call")
    print(
        f"{'message':<16} {'operation':<20} {'median µs':>10} {'p99 µs':>8} {'cantools/this':>14} {'baseline/this':>14}"
    )
    for message, stats in results["messages"].items():
        for name, s in stats.items():
            vs_base = f"{s['baseline_over_this']:>13.2f}x" if "baseline_over_this" in s else ""
            print(
                f"{message:<16} {name:<20} {s['median_us']:>10.2f} {s['p99_us']:>8.2f} "
                f"{s['cantools_over_this']:>13.1f}x {vs_base}"
            )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rounds", type=int, default=100, help="interleaved rounds (default 100)")
    parser.add_argument("--calls", type=int, default=250, help="timed calls per variant and round")
    parser.add_argument("--baseline", type=Path, help="another checkout whose drivers/ to time alongside")
    parser.add_argument("--json", type=Path, help="also write the results as JSON to this path")
    args = parser.parse_args(argv)
    results = run(args.rounds, args.calls, args.baseline)
    print_table(results)
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
