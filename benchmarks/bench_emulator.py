"""The plant emulator in real time on python-can's virtual bus, and the cost of one lock-step ``step()``.

Three measurements, each against a reference measured in the same run (this machine steals 10-19 % of wall
time: ratios and medians are what to compare, tails are mostly the hypervisor's):

1. **lock-step step()** — the daemon's use: each cycle the loop's driver reads and writes (untimed), then
   ``emulator.step(now + 1 ms)`` is timed: drain one command, two RK4 steps at 2 kHz, two or three frames packed
   and sent to one receiver. References: the same python-can traffic alone (the command received, an empty
   ``recv``, the frames sent from prepared messages to one receiver), and two RK4 steps of ``hild.model.plant.Plant``;
   and ``step()`` of a second emulator on a bus that neither receives nor sends (its own logic alone).
2. **thread** — :class:`~sim_target.runner.EmulatorThread` at the integration rate (2 kHz), with a daemon-like
   1 kHz loop in the main thread (sleep + spin, ``CanDriver.read`` and ``write`` each cycle); and the same with
   the emulator thread only sleeping (``wait="sleep"``: it then holds the GIL only while it works). Reference:
   the same two loops with a thread that only paces (no emulator).
3. **process** — the emulator loop as ``hild-sim`` runs it (main thread of its own process, same ticker), sending
   to a receiver bus in that process, stepped at 2 kHz (the integration rate, the default) and at 1 kHz
   (``hild-sim --rate 1000``). Reference: a process pacing the same loop at the same rate with no work.

For 2 and 3: position frames sent per second, the period between successive position sends (p1 / p50 / p99,
from ``perf_counter_ns`` taken in ``send``), CPU share of the emulator's thread or process, and, for 2, the
main loop's wake lateness (what the GIL contention of the thread costs the control loop).

Usage::

    python -m benchmarks.bench_emulator [--seconds 10] [--cycles 20000] [--json PATH]   # from the repository root
"""

from __future__ import annotations

import gc
import itertools
import multiprocessing as mp
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import can
from can.interfaces.virtual import VirtualBus

from benchmarks.harness import interleave, parser, quantile, timer_overhead_ns, write_json
from drivers.can_config import CanConfig
from drivers.can_driver import CanDriver
from drivers.codec import Protocol
from hild.model.plant import Plant
from hild.model.scenario import Scenario, load_scenario
from sim_target.emulator import Emulator
from sim_target.runner import EmulatorThread, make_ticker, run_paced, set_timer_slack

DBC = Path(__file__).resolve().parents[1] / "configs" / "hild.dbc"
MS = 1_000_000
POSITION_ID = 0x110
PACED = (
    "thread/reference",
    "thread/emulator",
    "thread/emulator sleep",
    "process/reference",
    "process/emulator",
    "process/reference 1 kHz",
    "process/emulator 1 kHz",
)


class NullBus:
    """Receives nothing, sends nowhere: what ``step()`` costs without python-can."""

    def recv(self, timeout: float | None = None) -> None:
        return None

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        return None


class RecordingBus:
    """A bus that notes ``perf_counter_ns`` after each send of one frame ID (preallocated, no growth)."""

    def __init__(self, bus: can.BusABC, frame_id: int, capacity: int) -> None:
        self.bus = bus
        self.recv = bus.recv
        self.frame_id = frame_id
        self.times = [0] * capacity
        self.n = 0

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.bus.send(msg, timeout)
        if msg.arbitration_id == self.frame_id and self.n < len(self.times):
            self.times[self.n] = time.perf_counter_ns()
            self.n += 1

    def record(self) -> None:
        """For the reference loops: note a pseudo-send now."""
        if self.n < len(self.times):
            self.times[self.n] = time.perf_counter_ns()
            self.n += 1


def percentiles(values: list[float], *ps: float) -> list[float]:
    """The nearest-rank ``p``-th percentiles of ``values`` (NaN when there are none)."""
    s = sorted(values)
    return [quantile(s, p / 100.0) for p in ps] if s else [float("nan")] * len(ps)


def period_stats(times: list[int], n: int, wall_s: float) -> dict[str, float]:
    periods = [(b - a) / 1000.0 for a, b in itertools.pairwise(times[:n])]
    p1, p50, p99 = percentiles(periods, 1, 50, 99)
    within = sum(1 for p in periods if abs(p - 1000.0) <= 100.0) / max(len(periods), 1)
    return {
        "rate_hz": n / wall_s,
        "period_p1_us": p1,
        "period_p50_us": p50,
        "period_p99_us": p99,
        "within_100us": within,
    }


# -- 1. lock-step ------------------------------------------------------------------------------------------------
def lockstep(scenario: Scenario, proto: Protocol, cycles: int) -> dict[str, Any]:
    overhead = timer_overhead_ns()
    clock = time.perf_counter_ns
    emu_bus = VirtualBus(channel="bench-emu-lockstep", rx_queue_size=4096)
    emu = Emulator(scenario, emu_bus, proto, start_latched=False)
    drv = CanDriver(CanConfig(channel="bench-emu-lockstep", rx_queue_size=4096), proto)
    drv.open()
    raw_rx = VirtualBus(channel="bench-emu-raw", rx_queue_size=4096)  # the python-can reference
    raw_peer = VirtualBus(channel="bench-emu-raw", rx_queue_size=4096)
    cmd = can.Message(arbitration_id=0x100, is_extended_id=False, data=proto["VALVE_COMMAND"].pack(0, 0.5, 1, 0))
    frames = [
        can.Message(arbitration_id=proto[n].frame_id, is_extended_id=False, data=proto[n].pack(0, *v))
        for n, v in (("SENSOR_POSITION", (0.01, 0)), ("SENSOR_PRESSURE", (5e6, 5e6, 0)), ("VALVE_STATUS", (0.5, 0, 1)))
    ]
    plant = Plant(scenario.truth)
    plant._kq = float(plant._kq)  # as the emulator runs it (sim_target.plant_node._float_plant)
    plant.derivatives = plant._make_derivatives()
    null_emu = Emulator(scenario, NullBus(), proto, start_latched=False)  # type: ignore[arg-type]
    state = {"now": 0, "k": 0, "null_now": 0}

    def emulator_cycle() -> int:
        now = state["now"]
        drv.read(now)
        drv.write(0.5 + 0.001 * (state["k"] % 100), True, now_ns=now)
        state["now"] = now = now + MS
        state["k"] += 1
        t0 = clock()
        emu.step(now)
        return clock() - t0

    def null_cycle() -> int:
        state["null_now"] = now = state["null_now"] + MS
        t0 = clock()
        null_emu.step(now)
        return clock() - t0

    def traffic_cycle() -> int:
        raw_peer.send(cmd)
        k = state["k"]
        state["k"] = k + 1
        t0 = clock()
        while raw_rx.recv(0.0) is not None:
            pass
        raw_rx.send(frames[0], 0.0)
        raw_rx.send(frames[1], 0.0)
        if k % 10 == 0:
            raw_rx.send(frames[2], 0.0)
        t1 = clock()
        while raw_peer.recv(0.0) is not None:
            pass
        return t1 - t0

    def plant_cycle() -> int:
        t0 = clock()
        plant.step(0.5, 10.0, 0.0005, 1)
        plant.step(0.5, 10.0, 0.0005, 1)
        return clock() - t0

    variants = {
        "step()": emulator_cycle,
        "step() on a null bus": null_cycle,
        "python-can traffic": traffic_cycle,
        "2 RK4 steps": plant_cycle,
    }
    chunk = 200

    def chunk_of(fn: Callable[[], int]) -> Callable[[list[int]], None]:
        return lambda out: out.extend(fn() for _ in range(chunk))

    samples = interleave({name: chunk_of(fn) for name, fn in variants.items()}, max(1, cycles // chunk))
    drv.close()
    for bus in (emu_bus, raw_rx, raw_peer):
        bus.shutdown()
    stats = {}
    for name, raw in samples.items():
        p50, p90, p99 = percentiles([max(0.0, s - overhead) / 1000.0 for s in raw], 50, 90, 99)
        stats[name] = {"median_us": p50, "p90_us": p90, "p99_us": p99, "samples": len(raw)}
    ref = stats["python-can traffic"]["median_us"] + stats["2 RK4 steps"]["median_us"]
    stats["step()"]["over_traffic_plus_rk4"] = stats["step()"]["median_us"] / ref
    return {"timer_overhead_ns": overhead, "stats": stats, "bad_frames": sum(drv.stats.rx_bad.values())}


# -- 2. thread ---------------------------------------------------------------------------------------------------
def threaded(
    scenario: Scenario, proto: Protocol, seconds: float, with_emulator: bool, wait: str = "sleep+spin"
) -> dict[str, Any]:
    channel = f"bench-emu-thread-{int(with_emulator)}-{wait}"
    emu_bus = VirtualBus(channel=channel, rx_queue_size=0)  # unbounded: the reference never drains it
    rec = RecordingBus(emu_bus, POSITION_ID, int(seconds * 1500) + 100)
    drv = CanDriver(CanConfig(channel=channel, rx_queue_size=8192, max_frames_per_read=256), proto)
    drv.open()
    stop = threading.Event()
    cpu = {"s": 0.0}
    if with_emulator:
        emu = Emulator(scenario, rec, proto, start_latched=False)  # type: ignore[arg-type]
        runner: Any = EmulatorThread(emu, wait=wait)
    else:

        def pace_only() -> None:
            set_timer_slack(1)
            c0 = time.thread_time()
            ticker = make_ticker(2000.0, time.monotonic_ns, time.sleep, wait)
            ticker.start()
            k = 0
            while not stop.is_set():
                ticker.wait()
                k += 1
                if k % 2 == 0:
                    rec.record()
            cpu["s"] = time.thread_time() - c0

        runner = threading.Thread(target=pace_only, daemon=True)
    set_timer_slack(1)
    lateness: list[int] = [0] * int(seconds * 1000 + 100)
    n_late = frames = 0
    loop = make_ticker(1000.0, time.monotonic_ns, time.sleep, "sleep+spin")
    runner.start()
    t0 = time.monotonic_ns()
    loop.start(t0 + MS)
    c0 = time.thread_time()
    end = t0 + round(seconds * 1e9)
    while True:
        tick = loop.wait()
        now = tick.woke_ns
        if n_late < len(lateness):
            lateness[n_late] = tick.lateness_ns
            n_late += 1
        frames += drv.read(now).frames
        drv.write(0.5, True, now_ns=now)
        if now >= end:
            break
    main_cpu = time.thread_time() - c0
    wall = (time.monotonic_ns() - t0) * 1e-9
    if with_emulator:
        runner.stop()
        cpu["s"] = runner.cpu_s
    else:
        stop.set()
        runner.join(2.0)
    drv.close()
    emu_bus.shutdown()
    late50, late99 = percentiles([x / 1000.0 for x in lateness[:n_late]], 50, 99)
    out = period_stats(rec.times, rec.n, wall)
    out.update(
        received_hz=frames / wall,
        emulator_cpu_share=cpu["s"] / wall,
        loop_cpu_share=main_cpu / wall,
        loop_late_p50_us=late50,
        loop_late_p99_us=late99,
        loop_cycles_late_over_100us=sum(1 for x in lateness[:n_late] if x > 100_000),
    )
    return out


# -- 3. process --------------------------------------------------------------------------------------------------
def _child(conn: Any, seconds: float, with_emulator: bool, rate: float) -> None:
    proto = Protocol.load(DBC)
    scenario = load_scenario("realistic")
    bus = VirtualBus(channel="bench-emu-process", rx_queue_size=0)
    sink = VirtualBus(channel="bench-emu-process", rx_queue_size=0)  # one receiver, as on a real bus
    rec = RecordingBus(bus, POSITION_ID, int(seconds * 1500) + 100)
    gc.collect()
    gc.freeze()
    set_timer_slack(1)
    ticker = make_ticker(rate, time.monotonic_ns, time.sleep, "sleep+spin")
    ticks_per_ms = max(1, round(rate / 1000.0))
    t0 = time.monotonic_ns()
    c0 = time.process_time()
    ticker.start(t0)
    end = t0 + round(seconds * 1e9)
    if with_emulator:
        emu = Emulator(scenario, rec, proto, start_latched=False)  # type: ignore[arg-type]
        run_paced(emu, ticker, lambda: False, end)
    else:
        k = 0
        while ticker.wait().woke_ns < end:
            k += 1
            if k % ticks_per_ms == 0:
                rec.record()
    cpu = time.process_time() - c0
    wall = (time.monotonic_ns() - t0) * 1e-9
    out = period_stats(rec.times, rec.n, wall)
    out.update(emulator_cpu_share=cpu / wall, skipped_deadlines=ticker.skipped)
    bus.shutdown()
    sink.shutdown()
    conn.send(out)
    conn.close()


def in_process(seconds: float, with_emulator: bool, rate: float = 2000.0) -> dict[str, Any]:
    ctx = mp.get_context("spawn")
    parent, child = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_child, args=(child, seconds, with_emulator, rate))
    proc.start()
    try:
        deadline = time.monotonic() + seconds + 60.0
        while not parent.poll(0.5):
            if not proc.is_alive() or time.monotonic() > deadline:
                raise RuntimeError(f"the benchmark child process did not report (exit code {proc.exitcode})")
        result: dict[str, Any] = parent.recv()
    finally:
        proc.join(10.0)
        if proc.is_alive():
            proc.kill()
            proc.join()
    return result


def print_tables(results: dict[str, Any]) -> None:
    ls = results["lockstep"]
    print(f"lock-step step() (timer overhead {ls['timer_overhead_ns']:.0f} ns subtracted)")
    print(f"{'':<22} {'median µs':>10} {'p90 µs':>8} {'p99 µs':>8}")
    for name, s in ls["stats"].items():
        print(f"{name:<22} {s['median_us']:>10.1f} {s['p90_us']:>8.1f} {s['p99_us']:>8.1f}")
    print(f"bad frames seen by the driver: {ls['bad_frames']}")
    print(f"step() / (traffic + RK4): {ls['stats']['step()']['over_traffic_plus_rk4']:.2f}x\n")
    cols = ("rate_hz", "period_p1_us", "period_p50_us", "period_p99_us", "within_100us", "emulator_cpu_share")
    print(f"{'real time, ' + str(results['seconds']) + ' s':<24} " + " ".join(f"{c:>18}" for c in cols))
    for name in PACED:
        r = results[name]
        print(f"{name:<24} " + " ".join(f"{r[c]:>18.3f}" for c in cols))
    print("\nmain 1 kHz loop beside the thread: wake late p50 / p99 µs, cycles > 100 µs late, loop CPU share")
    for name in PACED[:3]:
        r = results[name]
        print(
            f"{name:<22} {r['loop_late_p50_us']:>8.1f} {r['loop_late_p99_us']:>8.1f} "
            f"{r['loop_cycles_late_over_100us']:>8d} {r['loop_cpu_share']:>8.3f}   received {r['received_hz']:.0f}/s"
        )


def main(argv: list[str] | None = None) -> int:
    ap = parser(__doc__)
    ap.add_argument("--seconds", type=float, default=10.0, help="length of each real-time run (default 10)")
    ap.add_argument("--cycles", type=int, default=20_000, help="timed lock-step cycles per variant")
    args = ap.parse_args(argv)
    proto = Protocol.load(DBC)
    scenario = load_scenario("realistic")
    gc.collect()
    gc.freeze()
    results: dict[str, Any] = {"seconds": args.seconds, "lockstep": lockstep(scenario, proto, args.cycles)}
    results["thread/reference"] = threaded(scenario, proto, args.seconds, with_emulator=False)
    results["thread/emulator"] = threaded(scenario, proto, args.seconds, with_emulator=True)
    results["thread/emulator sleep"] = threaded(scenario, proto, args.seconds, with_emulator=True, wait="sleep")
    results["process/reference"] = in_process(args.seconds, with_emulator=False)
    results["process/emulator"] = in_process(args.seconds, with_emulator=True)
    results["process/reference 1 kHz"] = in_process(args.seconds, with_emulator=False, rate=1000.0)
    results["process/emulator 1 kHz"] = in_process(args.seconds, with_emulator=True, rate=1000.0)
    print_tables(results)
    if args.json:
        write_json(args.json, results)
    return 0


if __name__ == "__main__":
    sys.exit(main())
