"""The daemon with the plant emulator embedded on the in-process virtual CAN bus (``hild sim``, ``hild excite
--sim``, the benchmarks).

Every frame is still encoded, sent, received and decoded. The emulator runs in lock-step by default: the loop
steps it once per cycle before draining its driver (one Python thread; an emulator thread shares the GIL with the
loop and costs it its deadlines: ``benchmarks/bench_embedded.py``), or in a thread (``[sim] emulator``).
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import can
import numpy as np

from drivers.busload import cyclic_load
from drivers.can_driver import CanDriver
from drivers.codec import Protocol
from hild.app import runtime
from hild.daemon.config import DaemonConfig
from hild.daemon.loop import Daemon, RunReport
from hild.daemon.runmetrics import daemon_rows, run_metrics
from hild.errors import HildError
from hild.host.rt import RtSetup, off_loop_cpus
from hild.model.scenario import Scenario

log = logging.getLogger(__name__)


def embedded_scenario(cfg: DaemonConfig, scenario: Scenario) -> Scenario:
    """The scenario as the embedded emulator plays it: sensors at least at the loop rate (at 2 kHz, 1 kHz sensors
    would feed every other cycle a stale sample; a rig's own rates are what its scenario says), and the
    amplifier watchdog of ``[sim] amp_watchdog`` when set. Its control rate is the loop's: the emulator draws
    the input noise once per control period, as ``hild simulate`` at that rate does."""
    if scenario.rate != cfg.loop.rate:
        scenario = scenario.with_overrides(rate=cfg.loop.rate)
    em = scenario.emulator
    if min(em.position_rate, em.pressure_rate) < cfg.loop.rate:
        log.info("emulated sensors raised to the loop's %g Hz", cfg.loop.rate)
        em = dataclasses.replace(
            em,
            position_rate=max(em.position_rate, cfg.loop.rate),
            pressure_rate=max(em.pressure_rate, cfg.loop.rate),
            integration_rate=max(em.integration_rate, 2 * cfg.loop.rate),
        )
    if cfg.sim.amp_watchdog > 0:
        em = dataclasses.replace(em, watchdog=cfg.sim.amp_watchdog)
    return scenario.with_overrides(emulator=em) if em is not scenario.emulator else scenario


def simulate_in_loop(
    cfg: DaemonConfig,
    scenario: Any,
    *,
    faults: list[Any] | None = None,
    seed: int | None = None,
    can_log: Path | None = None,
    telemetry: bool = False,
    controller: Any = None,
    reference: Any = None,
    wait_subscriber_s: float = 0.0,
    clock: Callable[[], int] | None = None,
    sleep: Callable[[float], None] | None = None,
) -> tuple[RunReport, dict[str, Any]]:
    """Run the daemon against the embedded emulator; returns the report and the summary dict (whose ``_rows``
    holds every telemetry row of the run). ``controller`` and ``reference`` replace the config's. With
    ``telemetry`` the run publishes (``HildError`` if the Zenoh session cannot be opened), after waiting up to
    ``wait_subscriber_s`` for a subscriber. ``clock`` and ``sleep`` replace the loop's (a fake clock runs the
    lock-step loop as fast as it computes; the ``can_log`` timestamps then come from that clock too)."""
    from sim_target.emulator import Emulator
    from sim_target.runner import EmulatorThread

    protocol = Protocol.load(cfg.can.dbc)
    emu_bus = can.Bus(interface="virtual", channel=cfg.can.channel, ignore_config=True, rx_queue_size=4096)
    tap = None
    if can_log is not None:
        tap = FrameTap(now=time.time if clock is None else lambda: clock() * 1e-9)
    if faults:
        scenario = scenario.with_overrides(faults=tuple(scenario.faults) + tuple(faults))
    scenario = embedded_scenario(cfg, scenario)
    emulator = Emulator(scenario, emu_bus, protocol, seed=seed)
    host = runtime.host_report()
    driver = CanDriver(cfg.can, protocol, bus_factory=tap.factory(can.Bus) if tap is not None else can.Bus)
    if tap is not None:
        tap.attach(emu_bus, rx=True)
    driver.open()
    thread = None
    publisher = None
    setup = None
    try:
        setup = runtime.realtime(cfg)
        lockstep = cfg.sim.emulator == "lockstep"
        daemon = Daemon(
            cfg,
            driver,
            plant=emulator if lockstep else None,
            wait=runtime.wait_strategy(cfg, setup),
            controller=controller,
            reference=reference,
            clock=clock or time.perf_counter_ns,
            sleep=sleep or time.sleep,
        )
        if telemetry:
            info = runtime.summary(cfg, host, setup)
            publisher = open_telemetry_for_run(cfg, daemon, info, setup, wait_subscriber_s)
        if not lockstep:
            with off_loop_cpus(setup):  # the emulator thread inherits the CPUs: not the loop's
                thread = EmulatorThread(emulator)
                thread.start()
        report = daemon.run()
    finally:
        runtime.undo_realtime(setup)
        if thread is not None:
            thread.stop()
        emu_bus.shutdown()
        # Written on every way out (a fatal signal included): the frames up to the null command are the record.
        frames_logged = tap.write(can_log, cfg.can.channel) if tap is not None and can_log is not None else 0
    rows = daemon_rows(daemon)
    out = summary(cfg, daemon, report, rows, emulator, protocol, lockstep)
    out["bus"]["frames_logged"] = frames_logged
    if publisher is not None:
        out["telemetry"] = {"rig": cfg.rig.name, **publisher.stats()}
    out["_rows"] = rows
    out["_lateness_ns"] = daemon.recorder.lateness()
    out["_compute_ns"] = list(daemon._compute[: min(daemon.cycles_run, len(daemon._compute))])
    return report, out


def open_telemetry_for_run(
    cfg: DaemonConfig, daemon: Daemon, info: dict[str, Any], setup: RtSetup | None, wait_s: float
) -> Any:
    """The daemon's publisher, after waiting up to ``wait_s`` for a subscriber; ``HildError`` (driver closed)
    when it cannot be opened, since the run was asked to publish."""
    publisher = runtime.open_telemetry(cfg, daemon, info, setup)
    if publisher is None:
        daemon.driver.close()
        raise HildError(
            f"--telemetry: no Zenoh session for rig {cfg.rig.name!r} on listen {list(cfg.telemetry.listen)} "
            f"connect {list(cfg.telemetry.connect)} (see the error above; another rig on the same port? "
            "give each its own --zenoh-listen)"
        )
    if wait_s > 0:
        runtime.wait_for_subscriber(publisher, wait_s)
    daemon.telemetry = publisher
    return publisher


def summary(
    cfg: DaemonConfig,
    daemon: Daemon,
    report: RunReport,
    rows: np.ndarray,
    emulator: Any,
    protocol: Protocol,
    lockstep: bool,
) -> dict[str, Any]:
    metrics = run_metrics(cfg, rows, report, scenario=cfg.sim.scenario)
    stats = daemon.driver.stats
    load = cyclic_load(protocol, cfg.can.bitrate, loop_hz=cfg.loop.rate)
    bus = {
        "bitrate": cfg.can.bitrate,
        "load_nominal": load.nominal,
        "load_worst": load.worst,
        "driver": stats.as_dict(),
        "emulator": emulator.summary(),
    }
    loop = {
        "rate_hz": cfg.loop.rate,
        "wait": daemon.wait_strategy,
        "emulator": "lockstep" if lockstep else "thread",
        "cycles": report.cycles,
        "overruns": report.overruns,
        "skipped": report.skipped,
        "max_overrun_streak": report.max_overrun_streak,
        "lateness_us": report.lateness_us,
        "compute_us": report.compute_us,
        "emulator_step_us": report.plant_step_us,
    }
    sup = {
        "final_state": report.final_state,
        "fault": report.fault,
        "reason": report.reason,
        "events": report.events,
        "stop_cause": report.stop_cause,
    }
    return {"metrics": metrics, "loop": loop, "bus": bus, "supervisor": sup}


class FrameTap:
    """Records every frame the two nodes of the embedded bus send, for ``--can-log``.

    A third virtual bus listening would cost the loop a deep copy of every frame and a growing queue of
    messages (measured: 3-5x the overruns); this keeps (time, id, flags, data) per send instead, and builds the
    messages for the log writer after the run.
    """

    def __init__(self, now: Callable[[], float] = time.time) -> None:
        self.frames: list[tuple[float, int, bool, bool, bytes, bool]] = []
        self._now = now

    def attach(self, bus: can.BusABC, rx: bool) -> can.BusABC:
        """Record what ``bus`` sends; ``rx``: the frames are received ones from the daemon's point of view."""
        send = bus.send
        frames = self.frames
        now = self._now

        def tapped(msg: can.Message, timeout: float | None = None) -> None:
            send(msg, timeout)  # raises when the frame was not sent: then it is not logged either
            frames.append((now(), msg.arbitration_id, msg.is_extended_id, msg.is_error_frame, bytes(msg.data), rx))

        bus.send = tapped  # type: ignore[method-assign]
        return bus

    def factory(self, make: Any) -> Any:
        def bus_factory(**kwargs: Any) -> can.BusABC:
            return self.attach(make(**kwargs), rx=False)

        return bus_factory

    def write(self, path: Path, channel: str) -> int:
        """Write the frames in candump's log format (or by ``path``'s suffix, as python-can's Logger does)."""
        with can.Logger(str(path)) as writer:
            for ts, fid, ext, err, data, rx in self.frames:
                writer.on_message_received(
                    can.Message(
                        timestamp=ts,
                        arbitration_id=fid,
                        is_extended_id=ext,
                        is_error_frame=err,
                        data=data,
                        channel=channel,
                        is_rx=rx,
                    )
                )
        return len(self.frames)
