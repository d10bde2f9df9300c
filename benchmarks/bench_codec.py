"""Cost of the codec's fast path against cantools, per message, measured side by side in one run.

For every message: encode (fast ``pack`` with CRC vs cantools ``Message.encode(..., strict=True)`` with the
counter and CRC given as signals) and decode (fast ``decode_into`` with DLC, CRC and range checks, and the
E2E ``receive`` that adds the counter check, vs cantools ``Message.decode(..., decode_choices=False)``).

Each call is timed on its own with ``time.perf_counter_ns``; the median cost of an empty timed call (the
timer itself) is subtracted. Variants are interleaved round by round so that drift of the machine hits all
of them alike; the ratio ``cantools / fast`` is what to compare across machines, not the absolute times.

Usage::

    python -m benchmarks.bench_codec [--rounds 100] [--calls 250] [--json PATH]   # from the repository root
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from drivers.codec import MessageCodec, Protocol
from drivers.e2e import E2EReceiver

DBC = Path(__file__).resolve().parents[1] / "configs" / "hild.dbc"


def timer_overhead_ns(samples: int = 20_000) -> float:
    clock = time.perf_counter_ns
    costs = []
    for _ in range(samples):
        t0 = clock()
        t1 = clock()
        costs.append(t1 - t0)
    return statistics.median(costs)


def time_calls(fn: Callable[[], Any], calls: int, out: list[int]) -> None:
    clock = time.perf_counter_ns
    for _ in range(calls):
        t0 = clock()
        fn()
        t1 = clock()
        out.append(t1 - t0)


def mid_values(codec: MessageCodec) -> tuple[float | int, ...]:
    """Values a little off the middle of each range, so that every field has set bits."""
    values: list[float | int] = []
    for sig in codec.layout.signals:
        v = sig.minimum + 0.37 * (sig.maximum - sig.minimum)
        values.append(round(v) if sig.identity else v)
    return tuple(values)


def variants(proto: Protocol, codec: MessageCodec) -> dict[str, Callable[[], Any]]:
    message = proto.database.get_message_by_name(codec.name)
    values = mid_values(codec)
    pack = codec.pack
    frames = [pack(c, *values) for c in range(16)]
    frame = frames[3]
    buf = codec.new_buffer()
    decode_into = codec.decode_into
    rx = E2EReceiver(codec)
    state = [0]

    def receive() -> Any:
        state[0] = i = (state[0] + 1) & 15
        return rx.receive(frames[i])

    signals = dict(zip(codec.signal_names, values, strict=True))
    signals[codec.layout.counter_name] = 3
    signals[codec.layout.crc_name] = frame[-1]
    encode = message.encode
    decode = message.decode
    return {
        "encode/fast": lambda: pack(3, *values),
        "encode/cantools": lambda: encode(signals, strict=True),
        "decode/fast": lambda: decode_into(frame, buf),
        "decode/fast+e2e": receive,
        "decode/cantools": lambda: decode(frame, decode_choices=False),
    }


def run(rounds: int, calls: int) -> dict[str, Any]:
    proto = Protocol.load(DBC)
    overhead = timer_overhead_ns()
    results: dict[str, Any] = {"timer_overhead_ns": overhead, "rounds": rounds, "calls": calls}
    results["messages"] = {}
    for codec in proto.values():
        fns = variants(proto, codec)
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
        results["messages"][codec.name] = stats
    return results


def print_table(results: dict[str, Any]) -> None:
    print(f"timer overhead subtracted: {results['timer_overhead_ns']:.0f} ns per call")
    print(f"{'message':<16} {'operation':<16} {'median µs':>10} {'p99 µs':>8} {'cantools/this':>14}")
    for message, stats in results["messages"].items():
        for name, s in stats.items():
            print(
                f"{message:<16} {name:<16} {s['median_us']:>10.2f} {s['p99_us']:>8.2f} "
                f"{s['cantools_over_this']:>13.1f}x"
            )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rounds", type=int, default=100, help="interleaved rounds (default 100)")
    parser.add_argument("--calls", type=int, default=250, help="timed calls per variant and round")
    parser.add_argument("--json", type=Path, help="also write the results as JSON to this path")
    args = parser.parse_args(argv)
    results = run(args.rounds, args.calls)
    print_table(results)
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
