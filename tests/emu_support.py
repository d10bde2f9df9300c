"""Shared harness of the emulator tests: an emulator and a daemon-side CanDriver on one virtual channel,
stepped in lock-step on a fake clock (the emulator first, then the driver reads and writes, as the loop does)."""

from __future__ import annotations

import copy
import itertools
from collections.abc import Iterable
from typing import Any

import can
from can.interfaces.virtual import VirtualBus

from drivers.base import Measurement, Sample
from drivers.can_config import CanConfig
from drivers.can_driver import CanDriver
from drivers.codec import Protocol
from hild.model.scenario import FaultSpec, Noise, Scenario
from sim_target.emulator import Emulator
from tests.conftest import DBC_PATH
from tests.fakeclock import stamped_bus

PROTOCOL = Protocol.load(DBC_PATH)
MS = 1_000_000
US = 1_000
_channels = itertools.count()


def new_channel(tag: str = "emu") -> str:
    return f"test-{tag}-{next(_channels)}"


def variant(
    base: Scenario, *, noise: Noise | None = None, faults: Iterable[FaultSpec] = (), **emulator: Any
) -> Scenario:
    """``base`` with other noise, faults and ``[emulator]`` values."""
    return base.with_overrides(
        noise=base.noise if noise is None else noise,
        faults=tuple(faults),
        emulator=base.emulator.replace(**emulator),
    )


class Snapshot:
    """A copy of the fields of a Measurement (the driver updates its one Measurement in place)."""

    def __init__(self, m: Measurement) -> None:
        for name in Measurement.__slots__:
            value = getattr(m, name)
            setattr(self, name, copy.copy(value) if isinstance(value, Sample) else value)

    def __getattr__(self, name: str) -> Any:  # for the type checker: attributes are set in __init__
        raise AttributeError(name)


class LockStep:
    """Emulator + CanDriver (+ an optional monitor bus that records every frame on the channel)."""

    def __init__(self, scenario: Scenario, *, monitor: bool = False, **emulator_kwargs: Any) -> None:
        self.channel = new_channel()
        # Sends stamped on the lock-step clock, which the driver reads as its receive clock.
        self.bus = stamped_bus(lambda: self.now, channel=self.channel, rx_queue_size=8192)
        self.emulator = Emulator(scenario, self.bus, PROTOCOL, **emulator_kwargs)
        self.monitor = VirtualBus(channel=self.channel, rx_queue_size=0) if monitor else None
        config = CanConfig(channel=self.channel, rx_queue_size=8192, max_frames_per_read=1024)
        self.now = 0
        self.driver = CanDriver(config, PROTOCOL, rx_clock=lambda: self.now * 1e-9)
        self.driver.open()
        self.seen: list[can.Message] = []

    def cycle(
        self, command: float | None = None, enable: bool = True, rearm: bool = False, period_ns: int = MS
    ) -> Snapshot:
        """One loop cycle at ``now``: step the emulator, read, write ``command`` (if any); then advance."""
        self.emulator.step(self.now)
        m = Snapshot(self.driver.read(self.now))
        if command is not None:
            self.driver.write(command, enable, rearm, now_ns=self.now)
        self.now += period_ns
        return m

    def rearm(self) -> None:
        """The controller's re-arm: one frame with Enable = 0, Rearm = 1."""
        self.cycle(0.0, enable=False, rearm=True)

    def frames(self) -> list[can.Message]:
        """Everything the monitor saw since the last call."""
        assert self.monitor is not None
        out = []
        while (msg := self.monitor.recv(0)) is not None:
            out.append(msg)
        return out

    def close(self) -> None:
        self.driver.close()
        self.bus.shutdown()
        if self.monitor is not None:
            self.monitor.shutdown()

    def __enter__(self) -> LockStep:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def sent_bus(channel: str) -> VirtualBus:
    """A bus for a test to send raw frames from (the controller's side)."""
    return VirtualBus(channel=channel, rx_queue_size=0)


def decode(msg: can.Message) -> tuple[Any, ...]:
    """(status, counter, values) of a frame of the protocol."""
    return PROTOCOL.unpack(msg.arbitration_id, bytes(msg.data))
