"""The embedded rig of ``hild sim``: the plant emulator on the other end of python-can's in-process virtual bus.

Every frame is still encoded, sent, received and decoded. The emulator runs in lock-step by default: the loop
steps it once per cycle before draining its driver (one Python thread; an emulator thread shares the GIL with the
loop and costs it its deadlines: ``benchmarks/bench_embedded.py``), or in a thread (``[sim] emulator``).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can

from hild.daemon.config import DaemonConfig
from hild.errors import ConfigError
from hild.model.scenario import FaultSpec, Scenario

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class EmbeddedRig:
    """The plant emulator of ``hild sim``: the scenario it plays, faults added to the scenario's, its seed."""

    scenario: Scenario
    faults: tuple[FaultSpec, ...] = ()
    seed: int | None = None
    can_log: Path | None = None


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
        em = em.replace(
            position_rate=max(em.position_rate, cfg.loop.rate),
            pressure_rate=max(em.pressure_rate, cfg.loop.rate),
            integration_rate=max(em.integration_rate, 2 * cfg.loop.rate),
        )
    scenario = scenario.with_overrides(emulator=em) if em is not scenario.emulator else scenario
    return with_amp_watchdog(scenario, cfg.sim.amp_watchdog)


def with_amp_watchdog(scenario: Scenario, seconds: float) -> Scenario:
    """The scenario with the emulated amplifier's command watchdog of ``[sim] amp_watchdog`` (0: the scenario's
    own), for the embedded emulator and ``hild-sim`` alike."""
    if seconds <= 0 or seconds == scenario.emulator.watchdog:
        return scenario
    return scenario.with_overrides(emulator=scenario.emulator.replace(watchdog=seconds))


def open_embedded(cfg: DaemonConfig, rig: EmbeddedRig, clock: Callable[[], int] | None) -> tuple[Any, Any, Any, Any]:
    """The daemon's driver and the emulator on the two ends of an in-process virtual bus, opened."""
    import can

    from drivers.can_driver import CanDriver
    from drivers.codec import Protocol
    from sim_target.emulator import Emulator
    from sim_target.errors import SimConfigError

    protocol = Protocol.load(cfg.can.dbc)
    scenario = rig.scenario
    if rig.faults:
        scenario = scenario.with_overrides(faults=tuple(scenario.faults) + tuple(rig.faults))
    scenario = embedded_scenario(cfg, scenario)
    # Receive timestamps on the emulator's own time: each frame carries the ``now_ns`` of the step that sent it
    # (the loop's clock), and the driver's receive clock is the latest step's, so a frame's lag is how many
    # steps it waited in the queue, whatever the host's wall clock did (a --fast run, a busy host).
    emu_bus = can.Bus(
        interface="virtual",
        channel=cfg.can.channel,
        ignore_config=True,
        rx_queue_size=4096,
        preserve_timestamps=True,
    )
    step_ns = [0]
    send = emu_bus.send

    def stamped(msg: can.Message, timeout: float | None = None) -> None:
        msg.timestamp = step_ns[0] * 1e-9
        send(msg, timeout)

    emu_bus.send = stamped  # type: ignore[method-assign]
    try:
        tap = None
        if rig.can_log is not None:
            tap = FrameTap(now=time.time if clock is None else lambda: clock() * 1e-9)
            tap.attach(emu_bus, rx=True)
        try:
            emulator = Emulator(scenario, emu_bus, protocol, seed=rig.seed)
        except SimConfigError as err:  # the scenario with the faults added (--fault): a bad argument, as in hild-sim
            raise ConfigError(f"{scenario.source}: {err}") from err
        emu_step = emulator.step

        def step(now_ns: int) -> None:
            step_ns[0] = now_ns
            emu_step(now_ns)

        emulator.step = step  # type: ignore[method-assign]
        driver = CanDriver(
            cfg.can,
            protocol,
            bus_factory=tap.factory(can.Bus) if tap is not None else can.Bus,
            rx_clock=lambda: step_ns[0] * 1e-9,
        )
        driver.open()
    except BaseException:
        emu_bus.shutdown()
        raise
    return driver, emulator, emu_bus, tap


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

    def factory(self, make: Callable[..., can.BusABC]) -> Callable[..., can.BusABC]:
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
