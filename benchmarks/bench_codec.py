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

import sys
from collections.abc import Callable
from functools import partial
from pathlib import Path
from typing import Any

from benchmarks.harness import add_ratios, cost_stats, interleave, parser, time_calls, timer_overhead_ns, write_json
from drivers.codec import MessageCodec, Protocol
from drivers.e2e import E2EReceiver, E2ESender

DBC = Path(__file__).resolve().parents[1] / "configs" / "hild.dbc"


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
    alive = E2ESender()

    def receive() -> Any:
        return rx.receive(frames[alive.next()])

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
        samples = interleave({name: partial(time_calls, fn, calls) for name, fn in fns.items()}, rounds)
        stats = {name: cost_stats(raw, overhead) for name, raw in samples.items()}
        for op in ("encode", "decode"):
            of_op = {name: s for name, s in stats.items() if name.startswith(op + "/")}
            add_ratios(of_op, f"{op}/cantools", "median_us", "cantools_over_this", invert=True)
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
    p = parser(__doc__)
    p.add_argument("--rounds", type=int, default=100, help="interleaved rounds (default 100)")
    p.add_argument("--calls", type=int, default=250, help="timed calls per variant and round")
    args = p.parse_args(argv)
    results = run(args.rounds, args.calls)
    print_table(results)
    if args.json:
        write_json(args.json, results)
    return 0


if __name__ == "__main__":
    sys.exit(main())
