"""The IO contract between the daemon's loop and the rig: :class:`IODriver`, :class:`Measurement`, stats.

The loop owns time: it passes its own monotonic clock (``now_ns``, e.g. ``time.monotonic_ns()``) into every
call, and the driver measures sample ages on that clock, never on frame timestamps. ``read`` updates one
preallocated :class:`Measurement` in place and returns it; ``write`` and ``heartbeat`` report a frame that
could not be queued by returning False and counting it, never by raising into the loop. Bad input frames are
never exceptions: they show up as statuses and counts.

Like python-can's ``BusABC``, the base class does the shared work: idempotent :meth:`IODriver.close`, the
context manager, and the open/closed state.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from types import TracebackType

from drivers.busload import BusLoad
from drivers.codec import FrameStatus
from drivers.errors import DriverOperationError
from drivers.states import BusState

#: Age reported for a sensor that has never delivered a valid sample: larger than any freshness limit.
NO_SAMPLE_AGE_NS = (1 << 63) - 1


class Measurement:
    """The newest sample of every input, updated in place by :meth:`IODriver.read`.

    Per input (``position``, ``pressure``, ``amp``):

    - the values of the newest accepted frame (NaN / 0 before the first);
    - ``*_age_ns``: ``now_ns`` of this read minus ``now_ns`` of the read that took that sample
      (:data:`NO_SAMPLE_AGE_NS` if none yet); resolution is one read;
    - ``*_status``: :class:`FrameStatus` of the last frame of that message seen (OK if none was bad);
    - ``*_valid``: a sample exists, the last frame seen was OK, and the sensor reports no fault;
    - ``*_bad``: frames of that message that were not OK during this read; ``*_lost``: frames inferred lost
      from the alive counter during this read.

    Attributes
    ----------
    position : float
        Rod position [m]. ``position_sensor`` is the sensor's own status (0 OK, 1 SENSOR_FAULT).
    p1, p2 : float
        Chamber pressures [Pa]. ``pressure_sensor`` as above.
    amp_state : int
        Valve amplifier state (0 DISABLED, 1 ENABLED, 2 WATCHDOG_LATCHED, 3 FAULT; -1 before the first).
    amp_applied : float
        Command the spool got [V]. ``amp_rx_errors``: bad command frames the amplifier counted.
    bus_state : BusState
        From error frames; BUS_OFF and ERROR_PASSIVE stay until the controller reports it is active again.
    frames, overwritten : int
        Frames taken off the receive queue by this read, and valid samples replaced by a newer one of the
        same message within this read.
    truncated : bool
        This read stopped at the driver's frames-per-read bound; frames remain queued.
    read_ns : int
        ``now_ns`` of this read.
    """

    __slots__ = (
        "amp_age_ns",
        "amp_applied",
        "amp_bad",
        "amp_lost",
        "amp_rx_errors",
        "amp_state",
        "amp_status",
        "amp_valid",
        "bus_state",
        "frames",
        "overwritten",
        "p1",
        "p2",
        "position",
        "position_age_ns",
        "position_bad",
        "position_lost",
        "position_sensor",
        "position_status",
        "position_valid",
        "pressure_age_ns",
        "pressure_bad",
        "pressure_lost",
        "pressure_sensor",
        "pressure_status",
        "pressure_valid",
        "read_ns",
        "truncated",
    )

    def __init__(self) -> None:
        self.position = math.nan
        self.position_sensor = 0
        self.p1 = self.p2 = math.nan
        self.pressure_sensor = 0
        self.amp_state = -1
        self.amp_applied = math.nan
        self.amp_rx_errors = 0
        self.position_age_ns = self.pressure_age_ns = self.amp_age_ns = NO_SAMPLE_AGE_NS
        self.position_status = self.pressure_status = self.amp_status = FrameStatus.OK
        self.position_valid = self.pressure_valid = self.amp_valid = False
        self.position_bad = self.pressure_bad = self.amp_bad = 0
        self.position_lost = self.pressure_lost = self.amp_lost = 0
        self.bus_state = BusState.ACTIVE
        self.frames = self.overwritten = 0
        self.truncated = False
        self.read_ns = 0

    def __repr__(self) -> str:
        return (
            f"Measurement(position={self.position!r} m valid={self.position_valid} "
            f"age={self.position_age_ns} ns, p1={self.p1!r} p2={self.p2!r} Pa valid={self.pressure_valid}, "
            f"amp_state={self.amp_state} applied={self.amp_applied!r} V, bus={self.bus_state.name})"
        )


class DriverStats:
    """Counters since :meth:`IODriver.open`, for reporting (not reset by reads).

    Attributes
    ----------
    rx_frames, tx_frames : dict[int, int]
        Data frames received / queued, by arbitration ID (IDs outside the protocol included in rx).
    rx_bad : dict[FrameStatus, int]
        Received frames that were not OK, by kind (UNKNOWN_ID: not a base-format data frame of the protocol).
    lost_frames, overwritten : int
        Frames inferred lost from alive counters; valid samples replaced before a read took them.
    foreign_frames : int
        Frames of the protocol that this node does not receive (another node sending, e.g., VALVE_COMMAND).
    error_frames, bus_off_events, error_passive_events, controller_overflows : int
        Error frames, and how often they reported bus-off, error-passive, or a controller RX/TX overflow.
    bus_state : BusState
        Current controller state.
    enobufs, tx_full, tx_errors, rx_errors : int
        Sends refused with ENOBUFS, sends refused because the transmit buffer or queue was full (or timed
        out), other send errors, and receive calls that raised.
    truncated_reads : int
        Reads that stopped at the frames-per-read bound.
    """

    __slots__ = (
        "bus_off_events",
        "bus_state",
        "controller_overflows",
        "enobufs",
        "error_frames",
        "error_passive_events",
        "foreign_frames",
        "lost_frames",
        "overwritten",
        "rx_bad",
        "rx_errors",
        "rx_frames",
        "truncated_reads",
        "tx_errors",
        "tx_frames",
        "tx_full",
    )

    def __init__(self) -> None:
        self.rx_frames: dict[int, int] = {}
        self.tx_frames: dict[int, int] = {}
        self.rx_bad: dict[FrameStatus, int] = dict.fromkeys(list(FrameStatus)[1:], 0)
        self.lost_frames = self.overwritten = self.foreign_frames = 0
        self.error_frames = self.bus_off_events = self.error_passive_events = self.controller_overflows = 0
        self.bus_state = BusState.ACTIVE
        self.enobufs = self.tx_full = self.tx_errors = self.rx_errors = 0
        self.truncated_reads = 0

    def as_dict(self) -> dict[str, object]:
        """A plain copy for logs and telemetry (allocates; not for the hot path)."""
        out: dict[str, object] = {name: getattr(self, name) for name in self.__slots__}
        out["rx_bad"] = {status.name: n for status, n in self.rx_bad.items()}
        out["bus_state"] = self.bus_state.name
        out["rx_frames"] = dict(self.rx_frames)
        out["tx_frames"] = dict(self.tx_frames)
        return out


class IODriver(ABC):
    """Abstract IO driver: sensors in, valve command out, on the loop's clock.

    Subclasses implement :meth:`_open`, :meth:`_close`, :meth:`read`, :meth:`write`, :meth:`heartbeat` and
    :meth:`bus_load`. :meth:`open` and :meth:`close` are idempotent; the context manager opens and closes.
    """

    def __init__(self) -> None:
        self._is_open = False
        self._closed = False
        self.measurement = Measurement()
        self.stats = DriverStats()

    @property
    def is_open(self) -> bool:
        return self._is_open

    def open(self) -> None:
        """Acquire the interface; :class:`~drivers.errors.DriverInitError` if it cannot be had."""
        if self._closed:
            raise DriverOperationError(f"{type(self).__name__} was closed; make a new one")
        if not self._is_open:
            self._open()
            self._is_open = True

    def close(self) -> None:
        """Command the valve safe where the driver can, release the interface. Safe to call again."""
        if self._closed:
            return
        self._closed = True
        if self._is_open:
            self._is_open = False
            self._close()

    def __enter__(self) -> IODriver:
        self.open()
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    @abstractmethod
    def _open(self) -> None:
        """Acquire the interface (called once by :meth:`open`)."""

    @abstractmethod
    def _close(self) -> None:
        """Send the safe command if possible, then release the interface (called once by :meth:`close`)."""

    @abstractmethod
    def read(self, now_ns: int) -> Measurement:
        """Take everything that arrived since the last read, without blocking; return :attr:`measurement`."""

    @abstractmethod
    def write(self, command_v: float, enable: bool, rearm: bool = False, *, now_ns: int) -> bool:
        """Send the valve command [V]; False if it could not be queued (counted in :attr:`stats`).

        Raises :class:`~drivers.errors.EncodeError` for a command outside the protocol's range or not
        finite: limiting the command is the caller's job, and a value beyond the range is a bug upstream.
        """

    @abstractmethod
    def heartbeat(self, state: int, fault: int, bus_load: float, now_ns: int) -> bool:
        """Send the controller's heartbeat when its cycle is due; False if a due one could not be queued.

        ``bus_load`` is in percent of the bitrate.
        """

    @abstractmethod
    def bus_load(self, now_ns: int) -> BusLoad:
        """Load this driver put on and took off the bus since the previous call (or since open)."""
