"""``hild-sim``: the plant emulator as a process of its own, on the bus a daemon config names.

::

    hild-sim --config configs/vcan.toml [--scenario NAME|PATH] [--interface I] [--channel C]
             [--fault KIND[:TARGET][:KEY=VALUE]...]... [--duration S] [--rate HZ] [--wait sleep+spin|sleep]
             [--seed N] [--start-disabled] [--log-level LEVEL]

The config's ``[can]`` section (interface, channel, bitrate, dbc, rx_queue_size) says where the bus is and its
``[sim]`` section which scenario to emulate; the other sections are the daemon's and are not read here. The
emulator runs in the main thread (no other Python thread competes for the GIL), stepping at ``--rate`` (default
the scenario's ``[emulator] integration_rate``) on the absolute deadlines of a :class:`hild.host.timing.Ticker`
(sleep, then spin the last 200 us; ``--wait sleep`` only sleeps). The spin is most of its CPU: a lower rate
halves it, and commands then take effect up to one step period early (:mod:`sim_target.emulator`). SIGTERM and
SIGINT stop it cleanly: the bus is shut down and a summary is printed (frames sent per message, commands
received, watchdog trips, faults injected, the loop's wake lateness and step time, CPU time). Exit status:
0 done, 1 the bus could not be opened, 2 a bad argument, config, scenario or fault (the message names it).
"""

from __future__ import annotations

import argparse
import gc
import logging
import signal
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from types import FrameType
from typing import Any

import can

from drivers.can_config import CanConfig
from drivers.codec import Protocol
from drivers.errors import ProtocolError
from hild import paths
from hild.app.rig import with_amp_watchdog
from hild.cli.common import bounded_float, model_bounds, seed
from hild.configcore import Section
from hild.daemon.config import LoopConfig, SimConfig, paths_beside
from hild.errors import ConfigError
from hild.host.logsetup import configure_logging
from hild.host.loopstats import CycleRecorder
from hild.host.timing import Ticker
from hild.model.scenario import FaultSpec, load_scenario
from hild.tables import check, load_toml
from sim_target.emulator import Emulator, emulator_receive_ids
from sim_target.errors import SimBusError, SimConfigError
from sim_target.faults import parse_fault
from sim_target.runner import WAITS, make_ticker, run_paced, set_timer_slack

log = logging.getLogger(__name__)

LOG_LEVELS = ("debug", "info", "warning", "error")
SPIN_MARGIN_S = 200e-6
#: Step rates the emulator runs at [Hz] (``--rate``, or the scenario's integration rate).
MIN_RATE = 10.0
MAX_RATE = 100_000.0


def fault_argument(text: str) -> FaultSpec:
    """argparse type of ``--fault``."""
    try:
        return parse_fault(text)
    except SimConfigError as err:
        raise argparse.ArgumentTypeError(str(err)) from err


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="hild-sim", description="The hild plant emulator (sensor node and valve amplifier) on a CAN bus"
    )
    parser.add_argument("--config", default="vcan", help="daemon config: path or shipped name (default: vcan)")
    parser.add_argument("--scenario", help="scenario to emulate: name or path (default: the config's [sim] scenario)")
    parser.add_argument("--interface", help="python-can interface (default: the config's [can] interface)")
    parser.add_argument("--channel", help="CAN channel (default: the config's [can] channel)")
    parser.add_argument(
        "--fault",
        action="append",
        type=fault_argument,
        default=[],
        metavar="SPEC",
        help="inject a fault, KIND[:TARGET][:KEY=VALUE]..., e.g. drop:position:at=2:duration=0.1:probability=0.5",
    )
    # --duration bounded as the key it stands for, [loop] duration (a year at most: finite)
    duration_max = model_bounds(LoopConfig, "duration")[1]
    rate_lo, rate_hi = MIN_RATE, MAX_RATE
    parser.add_argument(
        "--duration",
        type=bounded_float(0.0, duration_max, "s"),
        help=f"run for S seconds, at most {duration_max:g} (default: until SIGTERM/SIGINT)",
    )
    parser.add_argument(
        "--rate",
        type=bounded_float(rate_lo, rate_hi, "Hz", lo_open=False),
        help=f"steps per second, {rate_lo:g}-{rate_hi:g} Hz (default: the scenario's integration rate)",
    )
    parser.add_argument(
        "--wait", default="sleep+spin", choices=WAITS, help="how each deadline is awaited (default: sleep+spin)"
    )
    parser.add_argument(
        "--seed", type=seed, help="noise and fault seed, 0 to 2**32-1 (default: the scenario's first seed)"
    )
    parser.add_argument(
        "--start-disabled", action="store_true", help="amplifier powers up DISABLED instead of WATCHDOG_LATCHED"
    )
    parser.add_argument("--log-level", default="warning", choices=LOG_LEVELS, help="log level (default: warning)")
    return parser


class _EmulatorSections(Section):
    """The two sections of a daemon config the emulator reads, with the daemon's own models."""

    can: CanConfig = CanConfig()
    sim: SimConfig = SimConfig()


def read_config(name_or_path: str) -> tuple[CanConfig, SimConfig, str]:
    """The ``[can]`` and ``[sim]`` sections of a daemon config, validated with the daemon's own models."""
    p = Path(name_or_path) if Path(name_or_path).is_file() else paths.resolve(name_or_path, "", what="config")
    raw = load_toml(p)
    paths_beside(raw, p.absolute().parent)  # a relative sim.scenario or can.dbc beside the config, as hild run reads it
    sections = check(_EmulatorSections, {key: raw.get(key, {}) for key in ("can", "sim")}, str(p))
    return sections.can, sections.sim, str(p)


def open_bus(
    interface: str, channel: str, bitrate: int, rx_queue_size: int, receive_ids: int | tuple[int, ...]
) -> can.BusABC:
    """The emulator's bus: bounded receive queue on ``virtual``, a kernel filter on SocketCAN passing only the IDs
    the emulator receives (the valve command; with a power unit also the heartbeat and the power-unit request)."""
    ids = (receive_ids,) if isinstance(receive_ids, int) else receive_ids
    kwargs: dict[str, Any] = {"interface": interface, "channel": channel, "bitrate": bitrate, "ignore_config": True}
    if interface == "virtual":
        kwargs["rx_queue_size"] = rx_queue_size
    elif interface == "socketcan":
        kwargs["can_filters"] = [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in ids]
    try:
        return can.Bus(**kwargs)
    except (can.CanError, OSError, ValueError, TypeError, ImportError, NotImplementedError) as err:
        raise SimBusError(f"cannot open python-can interface {interface!r} channel {channel!r}: {err}") from err


class _StopFlag:
    """Set by SIGTERM/SIGINT (handlers installed only when running in the main thread)."""

    def __init__(self) -> None:
        self.stopped = False
        self.signal = ""
        self._previous: dict[int, Any] = {}

    def __call__(self) -> bool:
        return self.stopped

    def _handle(self, signum: int, frame: FrameType | None) -> None:
        self.stopped = True
        self.signal = signal.Signals(signum).name

    def install(self) -> None:
        if threading.current_thread() is not threading.main_thread():
            return
        for sig in (signal.SIGTERM, signal.SIGINT):
            self._previous[sig] = signal.signal(sig, self._handle)

    def restore(self) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        self._previous.clear()


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exit_:  # argparse has printed the message naming the argument
        return int(exit_.code or 0)
    configure_logging(args.log_level.upper())
    stop = _StopFlag()
    stop.install()  # from here on SIGTERM/SIGINT end the run through the summary, even during start-up
    try:
        return _main(args, stop)
    finally:
        stop.restore()


def _main(args: argparse.Namespace, stop: _StopFlag) -> int:
    try:
        can_cfg, sim_cfg, source = read_config(args.config)
        scenario = with_amp_watchdog(load_scenario(args.scenario or sim_cfg.scenario), sim_cfg.amp_watchdog)
        protocol = Protocol.load(can_cfg.dbc or paths.shipped_dbc())
    except (ConfigError, ProtocolError) as err:
        print(f"hild-sim: error: {err}", file=sys.stderr)
        return 2
    interface = args.interface or can_cfg.interface
    channel = args.channel or can_cfg.channel
    try:
        receive_ids = emulator_receive_ids(protocol, scenario)
        bus = open_bus(interface, channel, can_cfg.bitrate, can_cfg.rx_queue_size, receive_ids)
    except SimBusError as err:
        print(f"hild-sim: error: {err}", file=sys.stderr)
        return 1
    try:
        emulator = Emulator(
            scenario,
            bus,
            protocol,
            seed=args.seed,
            faults=(*scenario.faults, *args.fault),
            start_latched=not args.start_disabled,
        )
    except SimConfigError as err:
        bus.shutdown()
        print(f"hild-sim: error: {scenario.source}: {err}", file=sys.stderr)
        return 2
    log.info("emulating %s on %s:%s (config %s), seed %d", scenario.name, interface, channel, source, emulator.seed)
    rate = args.rate or emulator.spec.integration_rate
    try:
        if not MIN_RATE <= rate <= MAX_RATE:
            raise SimConfigError(f"argument --rate: {rate:g} Hz is outside [{MIN_RATE:g}, {MAX_RATE:g}] Hz")
        recorder = CycleRecorder(capacity=1 << 16)
        ticker = make_ticker(rate, time.monotonic_ns, time.sleep, args.wait, SPIN_MARGIN_S, recorder)
    except SimConfigError as err:
        bus.shutdown()
        print(f"hild-sim: error: {err}", file=sys.stderr)
        return 2
    result = _run(emulator, bus, args.duration, ticker, stop)
    result.update(rate=rate, wait=args.wait, recorder=recorder)
    print(format_summary(emulator, result, f"{interface}:{channel}"))
    return 0


def _run(
    emulator: Emulator, bus: can.BusABC, duration: float | None, ticker: Ticker, stop: _StopFlag
) -> dict[str, Any]:
    gc.collect()
    gc.freeze()  # start-up objects leave the collector's generations: collections stay short
    set_timer_slack(1)
    t0 = time.monotonic_ns()
    cpu0 = time.process_time()
    ticker.start(t0)
    try:
        run_paced(emulator, ticker, stop, None if duration is None else t0 + round(duration * 1e9))
    finally:
        wall = (time.monotonic_ns() - t0) * 1e-9
        cpu = time.process_time() - cpu0
        gc.unfreeze()
        bus.shutdown()
    return {"wall_s": wall, "cpu_s": cpu, "ticker": ticker, "signal": stop.signal}


def format_summary(emulator: Emulator, result: dict[str, Any], where: str) -> str:
    """The end-of-run summary as text."""
    s = emulator.summary()
    ticker: Ticker = result["ticker"]
    loop = result["recorder"].summary()
    wall, cpu = result["wall_s"], result["cpu_s"]
    lines = [
        f"hild-sim: scenario {emulator.scenario.name!r} on {where}, seed {emulator.seed}, "
        f"{wall:.3f} s" + (f" (stopped by {result['signal']})" if result["signal"] else ""),
        "frames sent:",
    ]
    for name, c in s["frames"].items():
        lines.append(
            f"  {name:<16} {c['id']}  {c['sent']:>8}   failed {c['failed']}, dropped {c['dropped']}, "
            f"suppressed {c['suppressed']}, frozen {c['frozen']}, missed {c['missed']}"
        )
    st = s["stats"]
    lines.append(f"  {'error frames':<16} {'':5}  {st['error_frames_sent']:>8}   failed {st['error_frames_failed']}")
    cmd, amp = s["commands"], s["amplifier"]
    lines.append(
        f"commands received: {cmd['valid']} valid, {cmd['bad']} bad (crc {cmd['bad_crc']}, dlc {cmd['wrong_dlc']}, "
        f"repeated {cmd['repeated_counter']}, jump {cmd['counter_jump']}, range {cmd['out_of_range']}), "
        f"{st['ignored']} other frames ignored, {st['commands_in_bus_off']} dropped while bus-off"
    )
    lines.append(
        f"amplifier: {amp['state']}, watchdog {emulator.spec.watchdog * 1e3:g} ms, trips {amp['watchdog_trips']}, "
        f"re-arms {amp['rearms']}, AMP_RxErrors {amp['rx_errors']}"
    )
    lines.append("faults injected:" + ("" if s["faults"] else " none"))
    for f in s["faults"]:
        lines.append(f"  {f['fault']:<48} frames {f['frames']}, error frames {f['error_frames']}")
    late, compute = loop.lateness, loop.compute
    lines.append(
        f"loop: {st['steps']} steps at {result['rate']:g} Hz ({result['wait']}), {ticker.overruns} overruns, "
        f"{ticker.skipped} deadlines skipped, {st['gaps']} gaps over the bound ({st['skipped_ns'] / 1e9:.3f} s held)"
    )
    lines.append(
        f"  wake late p50 {late.p50 / 1e3:.1f} / p99 {late.p99 / 1e3:.1f} / max {loop.max_lateness_ns / 1e3:.0f} us; "
        f"step p50 {compute.p50 / 1e3:.1f} / p99 {compute.p99 / 1e3:.1f} / max {loop.max_compute_ns / 1e3:.0f} us"
    )
    share = 100.0 * cpu / wall if wall > 0 else 0.0
    lines.append(f"CPU: {cpu:.3f} s = {share:.1f} % of {wall:.3f} s wall")
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
