"""Cost per control cycle of CanDriver on python-can's ``virtual`` bus, against bare python-can.

Per cycle the loop calls ``read`` with three frames waiting (position, pressure, valve status; successive
alive counters) and ``write`` once. The reference, measured in the same run, is what python-can alone costs
for the same traffic: draining three frames with ``recv(timeout=0)`` until None, and one ``send`` of a
prepared message. The ratio ``driver / python-can`` is the driver's own overhead (decode, E2E, bookkeeping;
encode, CRC). A fifth variant shows why ``write`` reuses one ``can.Message`` (with ``bytes`` data, which the
virtual bus's deep copy shares instead of copying): send with a new ``can.Message`` per call.
With ``--with-force`` the rig also sends the load cell's SENSOR_FORCE every cycle (four frames per read).
With ``--calibrated`` a second driver, with a calibration (scale and offset: :meth:`CanDriver.calibrate`) on every
measured value (position, both pressures, and the force with ``--with-force``), reads the same traffic from its
own rig, interleaved with the others; ``over_uncalibrated`` is its read's cost over the plain driver's.

The rig's frames are queued before each timed call (untimed); each call is timed on its own with
``time.perf_counter_ns``, minus the median cost of an empty timed call; variants interleave round by round.

Usage::

    python -m benchmarks.bench_driver [--rounds 60] [--calls 200] [--with-force] [--calibrated] [--json PATH]
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from functools import partial
from pathlib import Path
from typing import Any

import can
from can.interfaces.virtual import VirtualBus

from benchmarks.harness import (
    add_ratios,
    cost_stats,
    interleave,
    parser,
    time_with_setup,
    timer_overhead_ns,
    write_json,
)
from drivers.can_config import CanConfig
from drivers.can_driver import CanDriver
from drivers.codec import Protocol
from drivers.e2e import E2ESender

DBC = Path(__file__).resolve().parents[1] / "configs" / "hild.dbc"
MS = 1_000_000
_CLOSE: list[Callable[[], Any]] = []  # what a variant opened, closed at the end of the run


class Rig:
    """Sends the three cyclic input frames with successive counters; drains what the driver sends."""

    def __init__(self, proto: Protocol, channel: str, force: bool = False) -> None:
        self.bus = VirtualBus(channel=channel)
        self.alive = E2ESender()
        self.frames = [
            [
                can.Message(arbitration_id=proto[name].frame_id, is_extended_id=False, data=data)
                for data in (proto[name].pack(c, *values) for c in range(16))
            ]
            for name, values in (
                ("SENSOR_POSITION", (0.0123, 0)),
                ("SENSOR_PRESSURE", (12.5e6, 3.2e6, 0)),
                ("VALVE_STATUS", (1.25, 0, 1)),
                *((("SENSOR_FORCE", (1234.5, 0)),) if force else ()),
            )
        ]

    def send_cycle(self) -> None:
        i = self.alive.next()
        for per_message in self.frames:
            self.bus.send(per_message[i])

    def drain(self) -> None:
        while self.bus.recv(0) is not None:
            pass


def run(rounds: int, calls: int, force: bool = False, calibrated: bool = False) -> dict[str, Any]:
    proto = Protocol.load(DBC)
    overhead = timer_overhead_ns()
    drv = CanDriver(CanConfig(channel="bench-driver", rx_queue_size=4096), proto)
    drv.open()
    rig = Rig(proto, "bench-driver", force)
    raw_rx = VirtualBus(channel="bench-raw", rx_queue_size=4096)
    raw_rig = Rig(proto, "bench-raw", force)
    command = proto["VALVE_COMMAND"].pack(0, 1.0, 1, 0)
    prepared = can.Message(arbitration_id=0x100, is_extended_id=False, data=command)
    prepared.data = command  # type: ignore[assignment]  # bytes, as the driver sets it
    now = [0]

    def driver_read() -> None:
        now[0] += MS
        drv.read(now[0])

    def raw_read() -> None:
        recv = raw_rx.recv
        while recv(0.0) is not None:
            pass

    def driver_write() -> None:
        drv.write(1.0, True, now_ns=now[0])

    def raw_send() -> None:
        raw_rx.send(prepared, 0.0)

    def new_message_send() -> None:
        raw_rx.send(can.Message(arbitration_id=0x100, is_extended_id=False, data=command), 0.0)

    variants: dict[str, tuple[Callable[[], Any], Callable[[], Any]]] = {
        "read/driver": (rig.send_cycle, driver_read),
        **(_calibrated(proto, force) if calibrated else {}),
        "read/python-can": (raw_rig.send_cycle, raw_read),
        "write/driver": (rig.drain, driver_write),
        "write/python-can": (raw_rig.drain, raw_send),
        "write/python-can new Message": (raw_rig.drain, new_message_send),
    }
    samples = interleave({name: partial(time_with_setup, *fns, calls) for name, fns in variants.items()}, rounds)
    bad = sum(drv.stats.rx_bad.values())
    drv.close()
    while _CLOSE:
        _CLOSE.pop()()
    for bus in (rig.bus, raw_rx, raw_rig.bus):
        bus.shutdown()
    stats = {name: cost_stats(raw, overhead) for name, raw in samples.items()}
    for op in ("read", "write"):
        of_op = {name: s for name, s in stats.items() if name.startswith(op + "/")}
        add_ratios(of_op, f"{op}/python-can", "median_us", "over_python_can")
    if calibrated:
        reads = {name: s for name, s in stats.items() if name.startswith("read/driver")}
        add_ratios(reads, "read/driver", "median_us", "over_uncalibrated")
        for name in ("read/driver", "read/driver calibrated"):
            costs = [max(0.0, t - overhead) for t in samples[name]]
            stats[name]["mean_us"] = sum(costs) / len(costs) / 1e3
        s = stats["read/driver calibrated"]
        s["mean_over_uncalibrated"] = s["mean_us"] / stats["read/driver"]["mean_us"]
    results: dict[str, Any] = {
        "timer_overhead_ns": overhead, "rounds": rounds, "calls": calls, "force": force, "calibrated": calibrated,
    }  # fmt: skip
    results.update(bad_frames=bad, stats=stats)
    return results


def _calibrated(proto: Protocol, force: bool) -> dict[str, tuple[Callable[[], Any], Callable[[], Any]]]:
    """The calibrated driver's read on a rig of its own (the same traffic)."""
    drv = CanDriver(CanConfig(channel="bench-driver-cal", rx_queue_size=4096), proto)
    drv.open()
    fields = (("position", "y"), ("pressure", "p1"), ("pressure", "p2"), *((("force", "f"),) if force else ()))
    for inp, field in fields:
        drv.calibrate(inp, field, 1.0002, -1e-6)
    rig = Rig(proto, "bench-driver-cal", force)
    _CLOSE.extend((drv.close, rig.bus.shutdown))
    own = [0]

    def read() -> None:
        own[0] += MS
        drv.read(own[0])

    return {"read/driver calibrated": (rig.send_cycle, read)}


def print_table(results: dict[str, Any]) -> None:
    print(f"timer overhead subtracted: {results['timer_overhead_ns']:.0f} ns per call")
    print(f"bad frames seen by the driver during the run: {results['bad_frames']}")
    print(f"{'operation':<30} {'median µs':>10} {'p99 µs':>8} {'/ python-can':>13}")
    for name, s in results["stats"].items():
        print(f"{name:<30} {s['median_us']:>10.2f} {s['p99_us']:>8.2f} {s['over_python_can']:>12.2f}x")
    if results.get("calibrated"):
        s = results["stats"]["read/driver calibrated"]
        print(f"calibrated read / uncalibrated read, same run: median {s['over_uncalibrated']:.3f}x, "
              f"mean {s['mean_over_uncalibrated']:.3f}x")


def main(argv: list[str] | None = None) -> int:
    p = parser(__doc__)
    p.add_argument("--rounds", type=int, default=60, help="interleaved rounds (default 60)")
    p.add_argument("--calls", type=int, default=200, help="timed calls per variant and round")
    p.add_argument("--with-force", action="store_true", help="a SENSOR_FORCE frame too (a rig with a load cell)")
    p.add_argument("--calibrated", action="store_true", help="a driver calibrating every measured value, beside")
    args = p.parse_args(argv)
    results = run(args.rounds, args.calls, args.with_force, args.calibrated)
    print_table(results)
    if args.json:
        write_json(args.json, results)
    return 0


if __name__ == "__main__":
    sys.exit(main())
