"""Start-up pieces shared by ``hild run`` and ``hild sim``: host report, real-time set-up, driver, telemetry."""

from __future__ import annotations

import logging
import os
import time
from collections.abc import Callable
from dataclasses import asdict
from typing import TYPE_CHECKING, Any

from drivers.can_driver import CanDriver
from hild.daemon.config import DaemonConfig
from hild.host.hostcheck import HostReport, format_host_report, probe_host
from hild.host.rt import (
    RtRequest,
    RtSetup,
    apply_realtime,
    default_syscalls,
    off_loop_cpus,
    set_affinity,
    set_sched_other,
)

if TYPE_CHECKING:
    from hild.telemetry.publisher import TelemetryPublisher

log = logging.getLogger(__name__)


def host_report() -> HostReport:
    """What the host lacks for a real-time loop (PREEMPT_RT, governor, isolated CPUs, limits), logged."""
    report = probe_host()
    for line in format_host_report(report).splitlines():
        log.info("host: %s", line)
    for finding in report.warnings:
        log.warning("host: %s", getattr(finding, "text", finding))
    return report


def realtime(cfg: DaemonConfig) -> RtSetup:
    """Apply the ``[realtime]`` section to the calling (loop) thread; every step reported, none fatal."""
    rc = cfg.realtime
    setup = apply_realtime(
        RtRequest(
            fifo_priority=rc.priority if rc.sched_fifo else None,
            cpus=tuple(rc.cpus) if rc.cpus else None,
            lock_memory=rc.mlockall,
            timer_slack_ns=1,
        )
    )
    for line in setup.format().splitlines():
        log.info("realtime: %s", line)
    return setup


def undo_realtime(setup: RtSetup | None) -> None:
    """Put the calling thread back under the normal policy on all CPUs (for in-process runs: tests, tools).

    A daemon process does not need this: it ends. Memory stays locked (harmless for a short-lived caller)."""
    if setup is None:
        return
    calls = default_syscalls()
    if setup.fifo:
        set_sched_other(calls)
    if setup.step("affinity").applied:
        set_affinity(range(os.cpu_count() or 1), calls)


def wait_strategy(cfg: DaemonConfig, setup: RtSetup | None) -> str:
    """The loop's wait: ``auto`` resolves to sleep+spin under SCHED_FIFO and to plain sleep without it."""
    if cfg.loop.wait != "auto":
        return cfg.loop.wait
    return "sleep+spin" if setup is not None and setup.fifo else "sleep"


def open_driver(cfg: DaemonConfig) -> CanDriver:
    """The CAN driver of ``[can]``, opened (a DriverInitError names the interface and channel on failure)."""
    driver = CanDriver(cfg.can)
    driver.open()
    log.info("CAN %s:%s open (bitrate %d)", cfg.can.interface, cfg.can.channel, cfg.can.bitrate)
    return driver


def summary(cfg: DaemonConfig, host: HostReport | None, setup: RtSetup | None) -> dict[str, object]:
    """Config, host and real-time facts for the status queryable."""
    out: dict[str, Any] = {"config": cfg.summary()}
    if host is not None:
        out["host"] = asdict(host)
    if setup is not None:
        out["realtime"] = [{"step": s.name, "status": s.status.value, "detail": s.detail} for s in setup.steps]
    return out


def open_telemetry(cfg, daemon, info, setup):
    """The Zenoh publisher on the daemon's ring, or None (logged) when the session cannot be opened. The
    session's runtime threads start off the loop's CPUs (``setup``: the loop thread's real-time set-up)."""
    from hild.telemetry.errors import TelemetryError
    from hild.telemetry.publisher import TelemetryPublisher

    try:
        with off_loop_cpus(setup):  # zenoh's threads inherit the calling thread's CPUs
            pub = TelemetryPublisher(cfg.telemetry, ring=daemon.ring)
    except TelemetryError as err:
        log.error("telemetry disabled: %s", err)
        return None
    pub.set_info(info)
    return pub


def wait_for_subscriber(
    publisher: TelemetryPublisher,
    timeout_s: float,
    clock: Callable[[], float] = time.monotonic,
    sleep: Callable[[float], None] = time.sleep,
) -> bool:
    """Before the loop starts: wait until subscribers match the events and the telemetry keys, at most
    ``timeout_s`` (both, so that a viewer sees INIT -> READY -> ACTIVE as well as every row).

    Returns whether they did; without them the run goes ahead (rows and events published before a subscriber
    arrives are not seen by it).
    """
    t_end = clock() + timeout_s
    while True:
        if publisher.subscribers_ready():
            return True
        if clock() >= t_end:
            log.warning("no subscriber to the telemetry and events keys within %.1f s: starting anyway", timeout_s)
            return False
        sleep(0.02)
