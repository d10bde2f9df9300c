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
counts, and rejects implausible samples (:meth:`IODriver.set_rates`), the same for every input of the table
that :mod:`drivers.signals` declares. The base class also does
idempotent :meth:`IODriver.close`, the context manager, and the open/closed state.
"""

from __future__ import annotations

import math
import operator
from abc import ABC, abstractmethod
from collections.abc import Callable
from types import TracebackType

from drivers.busload import BusLoad
from drivers.codec import FrameStatus
from drivers.errors import DriverOperationError
from drivers.signals import INPUTS, NO_SAMPLE_AGE_NS, Input, Measurement, MeasurementBase, Sample, measurement_class
from drivers.states import BusState

__all__ = ["NO_SAMPLE_AGE_NS", "BusState", "DriverStats", "IODriver", "Measurement", "Sample"]

_OK = FrameStatus.OK

#: Change per ns that stands for "no bound": finite, so that an infinite value still fails the check.
_NO_BOUND = 1e290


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

    def __init__(self, inputs: tuple[Input, ...] = INPUTS) -> None:
        self._is_open = False
        self._closed = False
        self.measurement: MeasurementBase = measurement_class(inputs)()
        self.stats = DriverStats()
        self._samples = self.measurement.samples
        self._rates = tuple(_Rate(s, self.measurement) for s in self._samples if any(g.rate for g in s.spec.signals))
        rates = {id(r.sample): r for r in self._rates}
        self._table = tuple((s, rates.get(id(s))) for s in self._samples)  # (sample, its rate check or None)

    def set_rates(self, bounds: dict[str, float], min_interval_s: float) -> None:
        """Reject a sample whose change from the last accepted one implies, for any of its rate-checked fields
        (:class:`~drivers.signals.Signal` ``rate``), a rate above its bound in ``bounds`` [unit/s] (``inf`` or
        absent: no bound) over their receive times, at least ``min_interval_s`` [s] apart (the loop's period).
        Non-finite values are rejected always. A rejected sample keeps its previous values and age and counts
        in ``implausible``; the supervisor trips on a streak of them. A rejected finite sample is kept as a
        candidate: the next sample that is plausible from it (not from the last accepted one) is accepted, so
        one outlier is held off, and a real step (a stalled host catching up, a sensor offset) costs one
        sample, not a trip.

        The interval credited runs from the receive time of the accepted sample *before* the reference: the
        reference was measured after that one was sent and by its own receive time, and a frame that arrived
        late (a stalled sender catching up) must not count as newer than it may be. In steady flow that is
        two sample periods, so at 1 kHz the shipped bounds reject a position jump above ~2.5 mm."""
        known = {s.rate for rate in self._rates for s in rate.sample.spec.signals if s.rate is not None}
        for name, value in bounds.items():
            if name not in known:
                raise DriverOperationError(
                    f"plausibility {name}: no input signal is checked by that bound (known: {', '.join(sorted(known))})"
                )
            if not value > 0.0:  # also NaN
                raise DriverOperationError(f"plausibility {name} = {value!r}: expected a number > 0 (inf: none)")
        if not 0.0 < min_interval_s <= 1.0:
            raise DriverOperationError(f"plausibility min_interval_s = {min_interval_s!r}: expected (0, 1] s")
        for rate in self._rates:
            rate.bound(bounds, max(1, round(min_interval_s * 1e9)))

    def calibrate(self, name: str, field: str, scale: float, offset: float) -> None:
        """Apply ``value = scale * decoded + offset`` to field ``field`` of input ``name`` from the next frame on
        (a transducer's calibration); a driver that decodes no frames itself raises
        :class:`~drivers.errors.DriverOperationError`."""
        raise DriverOperationError(f"{type(self).__name__} applies no calibration ({name}.{field})")

    def _recalibrated(self, sample: Sample, field: str, to_new: Callable[[float], float]) -> None:
        """A calibration of ``sample``'s ``field`` changed: its current value and its plausibility reference
        (and a pending rejected level) are mapped onto the new one, so the change is not a step of the signal."""
        setattr(sample, field, to_new(getattr(sample, field)))
        for rate in self._rates:
            if rate.sample is sample:
                rate.recalibrated(field, to_new)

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

    def read(self, now_ns: int) -> MeasurementBase:
        """Take everything that arrived since the last read, without blocking; return :attr:`measurement`.

        The policy of every driver: the subclass's :meth:`_read_frames` does the IO, this sets the ages (on the
        loop's clock), validity, plausibility, bad / lost / overwritten counts and the bus state, the same for
        every input of the table.
        """
        samples = self._samples
        for s in samples:
            s.bad = s.lost = s.overwritten = s.implausible = 0
            s.fresh = False
        m, stats = self.measurement, self.stats
        m.bad = m.overwritten = m.implausible = 0  # the frames' counts add up in _arrived, the rejections in _Rate
        frames, truncated = self._read_frames(now_ns)
        m.read_ns, m.frames, m.truncated = now_ns, frames, truncated
        if truncated:
            stats.truncated_reads += 1
        m.bus_state = stats.bus_state
        for s, rate in self._table:
            if s.fresh and rate is not None:
                rate.check(s)
            if s.has_sample:
                s.age_ns = now_ns - s.sample_ns
                s.valid = s.status is _OK and s.sensor == 0
        if m.implausible:
            stats.implausible += m.implausible
        return m

    def _arrived(self, sample: Sample, status: FrameStatus, lost: int, now_ns: int) -> None:
        """Account one frame of ``sample``'s message (called by :meth:`_read_frames`, after it wrote the values of
        an OK frame into ``sample``); ``lost`` frames before it were inferred lost from its alive counter."""
        sample.status = status
        if lost:
            sample.lost += lost
            self.stats.lost_frames += lost
        if status is _OK:
            if sample.fresh:
                sample.overwritten += 1
                self.measurement.overwritten += 1
                self.stats.overwritten += 1
            sample.fresh = True
            sample.has_sample = True
            sample.sample_ns = now_ns
        else:
            sample.bad += 1
            self.measurement.bad += 1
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

    def request_hydraulics(self, level: int, now_ns: int) -> bool:
        """Request supply pressure of the power unit (:class:`~drivers.states.HpuLevel`) when its cycle is due or
        the level changes; False if a due request could not be queued. A driver without a power unit raises
        :class:`~drivers.errors.DriverOperationError`."""
        raise DriverOperationError(f"{type(self).__name__} has no power unit to request hydraulics of")

    @abstractmethod
    def bus_load(self, now_ns: int) -> BusLoad:
        """Load this driver put on and took off the bus since the previous call (or since open)."""


class _Rate:
    """The plausibility state of one input's rate-checked fields: the last accepted values with their receive
    times (seen: a reference exists), and the last rejected finite ones (pending: a new level that the next
    sample may confirm). ``fields`` holds ``(field, rejected field, largest change per ns, index)``; the common
    case reads them with ``get`` (one call: the value of one field, a tuple of several) against ``rates``."""

    __slots__ = (
        "dt_min",
        "fields",
        "from_ns",
        "get",
        "m",
        "pending",
        "rates",
        "ref",
        "ref_ns",
        "rej",
        "rej_ns",
        "sample",
        "seen",
    )

    def __init__(self, sample: Sample, m: MeasurementBase) -> None:
        self.sample, self.m = sample, m
        self.dt_min = 1
        self.bound({}, 1)
        n = len(self.fields)
        self.ref, self.rej = [0.0] * n, [0.0] * n
        self.ref_ns = self.rej_ns = self.from_ns = 0  # from: receive time of the accepted sample before ref
        self.seen = self.pending = False

    def bound(self, bounds: dict[str, float], dt_min_ns: int) -> None:
        checked = [(s.field, s.rate) for s in self.sample.spec.signals if s.rate is not None]
        self.fields = tuple(
            (field, field + "_rejected", min(bounds.get(rate, math.inf) * 1e-9, _NO_BOUND), i)
            for i, (field, rate) in enumerate(checked)
        )
        self.get = operator.attrgetter(*(f[0] for f in self.fields))
        self.rates = tuple(f[2] for f in self.fields)
        self.dt_min = dt_min_ns

    def check(self, s: Sample) -> None:
        """Accept or reject the fresh sample ``s``: the common case (every change within its bound from the last
        accepted sample) first, the rest (first sample, rejection, a confirmed new level) in :meth:`_rare`."""
        t = s.sample_ns
        dt = t - self.from_ns
        if dt < self.dt_min:
            dt = self.dt_min
        if self.seen:
            ref, rates = self.ref, self.rates
            if len(rates) == 1:  # one field (the position, the force): one read, one compare
                v = self.get(s)
                bound = rates[0] * dt
                if -bound <= v - ref[0] <= bound:
                    ref[0] = v
                    self.from_ns, self.ref_ns, self.pending = self.ref_ns, t, False
                    return
            elif len(rates) == 2:  # two (the pressures): unrolled, the same compares
                v0, v1 = self.get(s)
                b0, b1 = rates[0] * dt, rates[1] * dt
                if -b0 <= v0 - ref[0] <= b0 and -b1 <= v1 - ref[1] <= b1:
                    ref[0], ref[1] = v0, v1
                    self.from_ns, self.ref_ns, self.pending = self.ref_ns, t, False
                    return
            else:
                values = self.get(s)
                for v, r, rate in zip(values, ref, rates):
                    bound = rate * dt
                    if not -bound <= v - r <= bound:
                        break
                else:
                    ref[:] = values
                    self.from_ns, self.ref_ns, self.pending = self.ref_ns, t, False
                    return
        self._rare(s, t, dt)

    def _rare(self, s: Sample, t: int, dt: int) -> None:
        values = [getattr(s, f[0]) for f in self.fields]
        d = [v - r for v, r in zip(values, self.ref)] if self.seen else [v - v for v in values]  # NaN: non-finite
        if _within(self.fields, d, dt):
            self.from_ns = self.ref_ns if self.seen else t
            self._accept(values, t)
            return
        if self.pending:
            dt = max(t - self.rej_ns, self.dt_min)
            if _within(self.fields, [v - r for v, r in zip(values, self.rej)], dt):  # confirms: a new level
                self.from_ns = self.rej_ns
                self._accept(values, t)
                return
        self.pending = all(v - v == 0.0 for v in values)  # finite
        self.rej[:], self.rej_ns = values, t
        s.implausible = 1
        self.m.implausible += 1
        s.fresh = False
        for (name, rejected, _, i), v in zip(self.fields, values):
            setattr(s, rejected, v)
            setattr(s, name, self.ref[i] if self.seen else math.nan)
        if self.seen:
            s.sample_ns = self.ref_ns
        else:
            s.sample_ns, s.has_sample = 0, False

    def recalibrated(self, field: str, to_new: Callable[[float], float]) -> None:
        """The engineering value of ``field`` changed its calibration: the references follow (no step)."""
        for name, _, _, i in self.fields:
            if name == field:
                self.ref[i] = to_new(self.ref[i])
                self.rej[i] = to_new(self.rej[i])

    def _accept(self, values: list[float], t: int) -> None:
        self.ref[:], self.ref_ns, self.seen, self.pending = values, t, True, False


def _within(fields: tuple[tuple[str, str, float, int], ...], changes: list[float], dt: int) -> bool:
    return all(-f[2] * dt <= d <= f[2] * dt for f, d in zip(fields, changes))
