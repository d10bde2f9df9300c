"""The IO contract between the daemon's loop and the rig: :class:`IODriver`, :class:`Measurement`, stats.

The loop owns time: it passes its own monotonic clock (``now_ns``, e.g. ``time.monotonic_ns()``) into every
call, and the driver measures sample ages on that clock. A subclass dates each frame on it (``now_ns`` of the
read, or earlier by the time the frame waited in the receive queue, from its receive timestamp: see
:class:`~drivers.can_driver.CanDriver`), so a backed-up queue shows as old samples, not fresh ones. ``read`` updates one
preallocated :class:`Measurement` in place and returns it; ``write`` and ``heartbeat`` report a frame that
could not be queued by returning False and counting it, never by raising into the loop. Bad input frames are
never exceptions: they show up as statuses and counts.

Like python-can's ``BusABC`` (whose ``recv`` owns the filtering and timeouts and calls the interface's
``_recv_internal``), the base class owns the policy and subclasses only do IO: :meth:`IODriver.read` is a template
method that resets the per-read counts, calls the subclass's :meth:`IODriver._read_frames` (drain and decode, each
frame reported to :meth:`IODriver._arrived`), then sets every sample's age and validity and the loss and overwrite
counts, and rejects implausible samples (:meth:`IODriver.set_plausibility`). The base class also does
idempotent :meth:`IODriver.close`, the context manager, and the open/closed state.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from types import TracebackType

from drivers.busload import BusLoad
from drivers.codec import FrameStatus
from drivers.errors import DriverOperationError
from drivers.states import BusState, SensorStatus

_OK = FrameStatus.OK

#: Change per ns that stands for "no bound": finite, so that an infinite value still fails the check.
_NO_BOUND = 1e290

#: Age reported for a sensor that has never delivered a valid sample: larger than any freshness limit.
NO_SAMPLE_AGE_NS = (1 << 63) - 1


class Sample:
    """The newest sample of one input, and what the latest read saw of that input; updated in place.

    The driver subclass only decodes: it writes the values of an accepted frame into the sample's own fields and
    reports every frame to :meth:`IODriver._arrived`. The base class keeps the policy: ages, validity, bad and
    lost counts, overwritten samples.

    Attributes
    ----------
    age_ns : int
        ``now_ns`` of this read minus :attr:`sample_ns` (:data:`NO_SAMPLE_AGE_NS` if none yet).
    status : FrameStatus
        Status of the last frame of that message seen (OK if none was bad).
    valid : bool
        A sample exists, the last frame seen was OK, and the sensor reports no fault.
    sensor : int
        The sensor's own status (:class:`~drivers.states.SensorStatus`; OK for inputs without a self-check).
    bad, lost, overwritten, implausible : int
        This read: frames that were not OK, frames inferred lost from the alive counter, accepted samples
        replaced by a newer one, and samples rejected as implausible (the sample keeps its previous values).
    has_sample : bool
        A frame has been accepted since the driver was made.
    sample_ns : int
        When the newest sample was received, on the loop's clock: ``now_ns`` of the read that took it, less the
        time it waited in the receive queue where the driver knows it.
    """

    __slots__ = (
        "age_ns",
        "bad",
        "fresh",
        "has_sample",
        "implausible",
        "lost",
        "overwritten",
        "sample_ns",
        "sensor",
        "status",
        "valid",
    )

    def __init__(self) -> None:
        self.age_ns = NO_SAMPLE_AGE_NS
        self.status = FrameStatus.OK
        self.valid = False
        self.sensor = int(SensorStatus.OK)
        self.bad = self.lost = self.overwritten = self.implausible = 0
        self.fresh = False  # accepted a frame during this read
        self.has_sample = False
        self.sample_ns = 0


class PositionSample(Sample):
    """``y``: rod position [m] (NaN before the first sample); ``y_rejected``: the value of the sample this read
    rejected as implausible (valid while ``implausible``), for the limit checks."""

    __slots__ = ("y", "y_rejected")

    def __init__(self) -> None:
        super().__init__()
        self.y = self.y_rejected = math.nan

    def __repr__(self) -> str:
        return f"PositionSample(y={self.y!r} m, valid={self.valid}, age={self.age_ns} ns, {self.status.name})"


class PressureSample(Sample):
    """``p1``, ``p2``: chamber pressures [Pa] (NaN before the first sample); ``p1_rejected``, ``p2_rejected``:
    the values of the sample this read rejected as implausible (valid while ``implausible``)."""

    __slots__ = ("p1", "p1_rejected", "p2", "p2_rejected")

    def __init__(self) -> None:
        super().__init__()
        self.p1 = self.p2 = self.p1_rejected = self.p2_rejected = math.nan

    def __repr__(self) -> str:
        return (
            f"PressureSample(p1={self.p1!r} p2={self.p2!r} Pa, valid={self.valid}, age={self.age_ns} ns, "
            f"{self.status.name})"
        )


class AmpSample(Sample):
    """``state``: :class:`~drivers.states.AmpState` value (-1 before the first); ``applied``: command the spool
    got [V]; ``rx_errors``: bad command frames the amplifier counted."""

    __slots__ = ("applied", "rx_errors", "state")

    def __init__(self) -> None:
        super().__init__()
        self.state = -1
        self.applied = math.nan
        self.rx_errors = 0

    def __repr__(self) -> str:
        return f"AmpSample(state={self.state}, applied={self.applied!r} V, valid={self.valid}, age={self.age_ns} ns)"


class Measurement:
    """The newest sample of every input, updated in place by :meth:`IODriver.read` (nothing allocated per read).

    Attributes
    ----------
    position : PositionSample
    pressure : PressureSample
    amp : AmpSample
        The valve amplifier's status.
    bus_state : BusState
        From error frames; BUS_OFF and ERROR_PASSIVE stay until the controller reports it is active again.
    frames, overwritten, bad : int
        Frames taken off the receive queue by this read, valid samples replaced by a newer one of the same
        message within this read, and frames of the inputs that were not OK in this read.
    implausible : int
        Position and pressure samples this read rejected as implausible (:meth:`IODriver.set_plausibility`).
    truncated : bool
        This read stopped at the driver's frames-per-read bound; frames remain queued.
    read_ns : int
        ``now_ns`` of this read.
    """

    __slots__ = (
        "amp",
        "bad",
        "bus_state",
        "frames",
        "implausible",
        "overwritten",
        "position",
        "pressure",
        "read_ns",
        "truncated",
    )

    def __init__(self) -> None:
        self.position = PositionSample()
        self.pressure = PressureSample()
        self.amp = AmpSample()
        self.bus_state = BusState.ACTIVE
        self.frames = self.overwritten = self.bad = self.implausible = 0
        self.truncated = False
        self.read_ns = 0

    @property
    def samples(self) -> tuple[Sample, Sample, Sample]:
        """The three inputs (position, pressure, amplifier)."""
        return (self.position, self.pressure, self.amp)

    @property
    def sensor_fault(self) -> bool:
        """A sensor reports its own fault in its newest sample."""
        return self.position.sensor != 0 or self.pressure.sensor != 0

    def __repr__(self) -> str:
        return f"Measurement({self.position!r}, {self.pressure!r}, {self.amp!r}, bus={self.bus_state.name})"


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
    implausible : int
        Position and pressure samples rejected as implausible.
    """

    __slots__ = (
        "bus_off_events",
        "bus_state",
        "controller_overflows",
        "enobufs",
        "error_frames",
        "error_passive_events",
        "foreign_frames",
        "implausible",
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
        self.truncated_reads = self.implausible = 0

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

    Subclasses implement :meth:`_open`, :meth:`_close`, :meth:`_read_frames`, :meth:`write`, :meth:`heartbeat`
    and :meth:`bus_load`. :meth:`open` and :meth:`close` are idempotent; the context manager opens and closes.
    """

    def __init__(self) -> None:
        self._is_open = False
        self._closed = False
        self.measurement = Measurement()
        self.stats = DriverStats()
        m = self.measurement
        self._samples = (m.position, m.pressure, m.amp)
        # Plausibility (set_plausibility): largest change per ns, the shortest interval credited, the last
        # accepted position and pressures with their receive times (seen: a reference exists), and the last
        # rejected finite ones (pending: a new level that the next sample may confirm).
        self._dy_ns = self._dp_ns = _NO_BOUND
        self._dt_min_ns = 1
        self._y = self._p1 = self._p2 = self._y_rej = self._p1_rej = self._p2_rej = 0.0
        self._y_ns = self._p_ns = self._y_rej_ns = self._p_rej_ns = 0
        self._y_from_ns = self._p_from_ns = 0  # receive time of the accepted sample before the reference
        self._y_seen = self._p_seen = self._y_pending = self._p_pending = False

    def set_plausibility(self, max_velocity: float, max_pressure_rate: float, min_interval_s: float) -> None:
        """Reject a position or pressure sample whose change from the last accepted one implies a velocity
        above ``max_velocity`` [m/s] or a pressure rate above ``max_pressure_rate`` [Pa/s] (``inf``: no bound)
        over their receive times, at least ``min_interval_s`` [s] apart (the loop's period). Non-finite values
        are rejected always. A rejected sample keeps its previous values and age and counts in ``implausible``;
        the supervisor trips on a streak of them. A rejected finite sample is kept as a candidate: the next
        sample that is plausible from it (not from the last accepted one) is accepted, so one outlier is held
        off, and a real step (a stalled host catching up, a sensor offset) costs one sample, not a trip.

        The interval credited runs from the receive time of the accepted sample *before* the reference: the
        reference was measured after that one was sent and by its own receive time, and a frame that arrived
        late (a stalled sender catching up) must not count as newer than it may be. In steady flow that is
        two sample periods, so at 1 kHz the shipped bounds reject a position jump above ~2.5 mm."""
        for name, value in (("max_velocity", max_velocity), ("max_pressure_rate", max_pressure_rate)):
            if not value > 0.0:  # also NaN
                raise DriverOperationError(f"plausibility {name} = {value!r}: expected a number > 0 (inf: none)")
        if not 0.0 < min_interval_s <= 1.0:
            raise DriverOperationError(f"plausibility min_interval_s = {min_interval_s!r}: expected (0, 1] s")
        self._dy_ns = min(max_velocity * 1e-9, _NO_BOUND)  # finite: an infinite value never passes
        self._dp_ns = min(max_pressure_rate * 1e-9, _NO_BOUND)
        self._dt_min_ns = max(1, round(min_interval_s * 1e9))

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

    def read(self, now_ns: int) -> Measurement:
        """Take everything that arrived since the last read, without blocking; return :attr:`measurement`.

        The policy of every driver: the subclass's :meth:`_read_frames` does the IO, this sets the ages (on the
        loop's clock), validity, bad / lost / overwritten counts and the bus state.
        """
        pos, pres, amp = self._samples
        pos.bad = pos.lost = pos.overwritten = pres.bad = pres.lost = pres.overwritten = 0
        pos.implausible = pres.implausible = 0
        amp.bad = amp.lost = amp.overwritten = 0
        pos.fresh = pres.fresh = amp.fresh = False
        frames, truncated = self._read_frames(now_ns)
        m, stats = self.measurement, self.stats
        m.read_ns, m.frames, m.truncated = now_ns, frames, truncated
        if truncated:
            stats.truncated_reads += 1
        m.bus_state = stats.bus_state
        # Plausibility: the common case (a change within the bound from the last accepted sample) inline, the
        # rest (first sample, rejection, a confirmed new level) in the methods.
        dt_min = self._dt_min_ns
        if pos.fresh:
            t = pos.sample_ns
            dt = t - self._y_from_ns
            bound = self._dy_ns * (dt if dt > dt_min else dt_min)
            y = pos.y
            dy = y - self._y
            if self._y_seen and -bound <= dy <= bound:
                self._y_from_ns, self._y, self._y_ns, self._y_pending = self._y_ns, y, t, False
            else:
                self._plausible_position(pos)
        if pres.fresh:
            t = pres.sample_ns
            dt = t - self._p_from_ns
            bound = self._dp_ns * (dt if dt > dt_min else dt_min)
            p1, p2 = pres.p1, pres.p2
            d1, d2 = p1 - self._p1, p2 - self._p2
            if self._p_seen and -bound <= d1 <= bound and -bound <= d2 <= bound:
                self._p_from_ns, self._p1, self._p2, self._p_ns, self._p_pending = self._p_ns, p1, p2, t, False
            else:
                self._plausible_pressure(pres)
        # Unrolled over the three inputs: this runs every cycle.
        if pos.has_sample:
            pos.age_ns = now_ns - pos.sample_ns
            pos.valid = pos.status is _OK and pos.sensor == 0
        if pres.has_sample:
            pres.age_ns = now_ns - pres.sample_ns
            pres.valid = pres.status is _OK and pres.sensor == 0
        if amp.has_sample:
            amp.age_ns = now_ns - amp.sample_ns
            amp.valid = amp.status is _OK and amp.sensor == 0
        m.overwritten = over = pos.overwritten + pres.overwritten + amp.overwritten
        m.bad = pos.bad + pres.bad + amp.bad
        stats.overwritten += over
        m.implausible = implausible = pos.implausible + pres.implausible
        if implausible:
            stats.implausible += implausible
        stats.lost_frames += pos.lost + pres.lost + amp.lost
        return m

    def _plausible_position(self, s: PositionSample) -> None:
        y, t = s.y, s.sample_ns
        dt = t - self._y_from_ns
        if dt < self._dt_min_ns:
            dt = self._dt_min_ns
        bound = self._dy_ns * dt
        dy = y - self._y if self._y_seen else y - y  # NaN for a non-finite value
        if -bound <= dy <= bound:
            self._y_from_ns = self._y_ns if self._y_seen else t
            self._y, self._y_ns, self._y_seen, self._y_pending = y, t, True, False
            return
        if self._y_pending:
            dt = t - self._y_rej_ns
            if dt < self._dt_min_ns:
                dt = self._dt_min_ns
            bound = self._dy_ns * dt
            if -bound <= y - self._y_rej <= bound:  # confirms the rejected one: a new level
                self._y_from_ns = self._y_rej_ns
                self._y, self._y_ns, self._y_seen, self._y_pending = y, t, True, False
                return
        self._y_pending = y - y == 0.0  # finite
        self._y_rej, self._y_rej_ns = y, t
        s.implausible = 1
        s.fresh = False
        s.y_rejected = y
        s.y, s.sample_ns, s.has_sample = (self._y, self._y_ns, True) if self._y_seen else (math.nan, 0, False)

    def _plausible_pressure(self, s: PressureSample) -> None:
        p1, p2, t = s.p1, s.p2, s.sample_ns
        dt = t - self._p_from_ns
        if dt < self._dt_min_ns:
            dt = self._dt_min_ns
        bound = self._dp_ns * dt
        if self._p_seen:
            d1, d2 = p1 - self._p1, p2 - self._p2
        else:
            d1, d2 = p1 - p1, p2 - p2
        if -bound <= d1 <= bound and -bound <= d2 <= bound:
            self._p_from_ns = self._p_ns if self._p_seen else t
            self._p1, self._p2, self._p_ns, self._p_seen, self._p_pending = p1, p2, t, True, False
            return
        if self._p_pending:
            dt = t - self._p_rej_ns
            if dt < self._dt_min_ns:
                dt = self._dt_min_ns
            bound = self._dp_ns * dt
            if -bound <= p1 - self._p1_rej <= bound and -bound <= p2 - self._p2_rej <= bound:
                self._p_from_ns = self._p_rej_ns
                self._p1, self._p2, self._p_ns, self._p_seen, self._p_pending = p1, p2, t, True, False
                return
        self._p_pending = p1 - p1 == 0.0 and p2 - p2 == 0.0
        self._p1_rej, self._p2_rej, self._p_rej_ns = p1, p2, t
        s.implausible = 1
        s.fresh = False
        s.p1_rejected, s.p2_rejected = p1, p2
        if self._p_seen:
            s.p1, s.p2, s.sample_ns = self._p1, self._p2, self._p_ns
        else:
            s.p1 = s.p2 = math.nan
            s.sample_ns, s.has_sample = 0, False

    def _arrived(self, sample: Sample, status: FrameStatus, lost: int, now_ns: int) -> None:
        """Account one frame of ``sample``'s message (called by :meth:`_read_frames`, after it wrote the values of
        an OK frame into ``sample``); ``lost`` frames before it were inferred lost from its alive counter."""
        sample.status = status
        if lost:
            sample.lost += lost
        if status is _OK:
            if sample.fresh:
                sample.overwritten += 1
            sample.fresh = True
            sample.has_sample = True
            sample.sample_ns = now_ns
        else:
            sample.bad += 1
            self.stats.rx_bad[status] += 1

    @abstractmethod
    def _read_frames(self, now_ns: int) -> tuple[int, bool]:
        """The IO hook of :meth:`read`: take what arrived, without blocking, decode it into the samples of
        :attr:`measurement` and report each input frame to :meth:`_arrived`. Returns ``(frames, truncated)``:
        frames taken off the queue, and whether a bound stopped the drain with frames still queued."""

    @abstractmethod
    def write(self, command_v: float, enable: bool, rearm: bool = False, *, now_ns: int) -> bool:
        """Send the valve command [V]; False if it could not be queued (counted in :attr:`stats`).

        Raises :class:`~drivers.errors.EncodeError` for a command outside the protocol's range or not
        finite: limiting the command is the caller's job, and a value beyond the range is a bug upstream.
        """

    @abstractmethod
    def heartbeat(self, state: int, fault: int, bus_load: float | None, now_ns: int) -> bool:
        """Send the controller's heartbeat when its cycle is due; False if a due one could not be queued.

        ``bus_load`` is in percent of the bitrate; None: the load this driver measured since its last heartbeat
        (:meth:`bus_load`).
        """

    @abstractmethod
    def bus_load(self, now_ns: int) -> BusLoad:
        """Load this driver put on and took off the bus since the previous call (or since open)."""
