"""Configuration of :class:`~drivers.can_driver.CanDriver`: which python-can interface, and the read bounds.

Every value is checked when the config is made; a wrong one raises
:class:`~drivers.errors.DriverConfigError` naming the key, the value and the limit, before anything opens.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

from drivers.errors import DriverConfigError

#: Bitrates of classical CAN controllers [bit/s].
STANDARD_BITRATES = (10_000, 20_000, 50_000, 100_000, 125_000, 250_000, 500_000, 800_000, 1_000_000)


@dataclass(frozen=True)
class CanConfig:
    """How to reach the bus.

    Parameters
    ----------
    interface : str
        python-can interface name: ``"socketcan"`` on a rig, ``"virtual"`` in-process, or any other.
    channel : str
        Interface channel (``"can0"``, ``"vcan0"``, or a virtual bus name shared by the nodes).
    bitrate : int
        Nominal bitrate [bit/s]. Passed to python-can (SocketCAN takes it from ``ip link`` instead) and
        the reference of the reported bus load.
    rx_queue_size : int
        Receive queue bound of a ``virtual`` bus [frames] (python-can's default is unbounded). When it is
        full the *sender* gets an error; ignored by other interfaces (SocketCAN: ``SO_RCVBUF``).
    max_frames_per_read : int
        At most this many frames are taken per :meth:`read`, so that a flood cannot stall the loop.
    max_lost_frames : int or None
        E2E bound: lost frames in a row still OK (0..14); None takes the DBC's ``E2EMaxLostFrames``.
    dbc : Path or None
        The DBC to use; None for the shipped one.
    bus_options : Mapping[str, Any]
        Extra keyword arguments for ``can.Bus`` (interface specific).
    """

    interface: str = "virtual"
    channel: str = "hild"
    bitrate: int = 1_000_000
    rx_queue_size: int = 1024
    max_frames_per_read: int = 64
    max_lost_frames: int | None = None
    dbc: Path | None = None
    bus_options: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        def fail(key: str, problem: str) -> DriverConfigError:
            return DriverConfigError(f"CAN config {key} = {getattr(self, key)!r}: {problem}")

        def is_int(value: object) -> bool:
            return isinstance(value, int) and not isinstance(value, bool)

        if not isinstance(self.interface, str) or not self.interface:
            raise fail("interface", "must be a python-can interface name such as 'socketcan' or 'virtual'")
        if not isinstance(self.channel, str) or not self.channel:
            raise fail("channel", "must be a non-empty channel name")
        if not is_int(self.bitrate) or self.bitrate not in STANDARD_BITRATES:
            raise fail("bitrate", f"must be one of {', '.join(map(str, STANDARD_BITRATES))} bit/s")
        if not is_int(self.rx_queue_size) or not 16 <= self.rx_queue_size <= 1_000_000:
            raise fail("rx_queue_size", "must be an integer in [16, 1000000] frames")
        if not is_int(self.max_frames_per_read) or not 4 <= self.max_frames_per_read <= 10_000:
            raise fail("max_frames_per_read", "must be an integer in [4, 10000]")
        if self.max_lost_frames is not None and (
            not is_int(self.max_lost_frames) or not 0 <= self.max_lost_frames <= 14
        ):
            raise fail("max_lost_frames", "must be an integer in [0, 14] or absent (the DBC's value)")
        if self.dbc is not None and not isinstance(self.dbc, Path):
            if not isinstance(self.dbc, str) or not self.dbc:
                raise fail("dbc", "must be the path of a DBC file")
            object.__setattr__(self, "dbc", Path(self.dbc))
        if not isinstance(self.bus_options, Mapping):
            raise fail("bus_options", "must be a table of keyword arguments for can.Bus")
        reserved = {"interface", "channel", "bitrate", "ignore_config", "can_filters", "rx_queue_size"}
        clash = sorted(reserved & set(self.bus_options))
        if clash:
            raise fail("bus_options", f"must not set {', '.join(clash)} (they have their own keys)")

    @classmethod
    def from_mapping(cls, table: Mapping[str, Any]) -> CanConfig:
        """Build from a TOML-like table; unknown keys are refused, not ignored."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(table) - known)
        if unknown:
            raise DriverConfigError(
                f"CAN config has unknown key(s) {', '.join(unknown)}; known are {', '.join(sorted(known))}"
            )
        return cls(**dict(table))
