"""The python-can implementation of :class:`~drivers.base.IODriver`: any python-can interface, by config.

Receive: :meth:`CanDriver._read_frames` (the IO hook of the base class's ``read``, which owns ages, validity and
counts) drains the receive queue without blocking (``recv(timeout=0)`` until it is empty, at most
``max_frames_per_read`` frames) and runs each input frame (the sensors, the amplifier's status, the rig I/O node,
the power unit) through its E2E receiver into its sample. Error frames update the bus state. On SocketCAN the
kernel filters everything but the receive IDs (error frames pass separately, python-can enables them); on other
interfaces foreign frames are counted and dropped here.

Send: :meth:`CanDriver.write` packs the valve command with the next alive counter and sends it with timeout
0; ENOBUFS (SocketCAN's default ``txqueuelen`` is 10: raise it with ``ip link set can0 txqueuelen 1000``) and
any other send refusal are counted and reported as False. :meth:`CanDriver.request_hydraulics` sends the
power unit's request on its own cycle, and at once when the level changes. One ``can.Message`` per sent ID is
reused: every
python-can interface serialises or copies the message inside ``send``.
"""

from __future__ import annotations

import errno
import logging
import math
import time
from collections.abc import Callable
from typing import Any

import can

from drivers.base import IODriver
from drivers.busload import BusLoad, frame_bits
from drivers.can_config import CanConfig
from drivers.codec import FrameStatus, MessageCodec, Protocol
from drivers.e2e import E2EReceiver, E2ESender
from drivers.errorframes import record_error_frame
from drivers.errors import DriverConfigError, DriverInitError, DriverOperationError, EncodeError, ProtocolError
from drivers.signals import INPUTS, Input, ProtocolMap, Sample, expected_signals
from drivers.states import HpuLevel

log = logging.getLogger(__name__)

#: The signals of each message, in start-bit order, of the shipped declaration (:mod:`drivers.signals`).
EXPECTED_SIGNALS = expected_signals()
_BITS = tuple(frame_bits(n) for n in range(9))
_BITS_WORST = tuple(frame_bits(n, worst_case=True) for n in range(9))
_OK = FrameStatus.OK
_UNKNOWN = FrameStatus.UNKNOWN_ID
_HPU_OFF = int(HpuLevel.OFF)
_HPU_LEVELS = frozenset(int(x) for x in HpuLevel)
_HPU_PRESSURE = frozenset((int(HpuLevel.LOW), int(HpuLevel.HIGH)))
_NO_LEVEL = object()


class _Rx:
    """Receive side of one input: its E2E checks (``rx.lost`` counts the frames inferred lost), the decoded
    values of its last good frame, the sample they go to and how: ``(field, index in values)`` as decoded, and
    ``[field, index, scale, offset]`` for a calibrated field (:meth:`CanDriver.calibrate`: one multiply-add;
    the list is changed in place, so a new zero allocates nothing on the read)."""

    __slots__ = ("cal", "fields", "rx", "sample", "values")

    def __init__(self, codec: MessageCodec, max_lost: int | None, sample: Sample) -> None:
        self.rx = E2EReceiver(codec, max_lost)
        self.values = self.rx.values
        self.sample = sample
        self.fields = tuple((s.field, i) for i, s in enumerate(sample.spec.signals))
        self.cal: tuple[list[Any], ...] = ()


class CanDriver(IODriver):
    """The hild node on a CAN bus through python-can.

    Parameters
    ----------
    config : CanConfig, optional
        Interface, channel, bitrate and bounds (default: the ``virtual`` bus ``"hild"``).
    protocol : Protocol, optional
        The loaded DBC (default: loaded from ``config.dbc``).
    bus_factory : callable, optional
        Makes the bus from keyword arguments; ``can.Bus`` by default, always with ``ignore_config=True``.
    rx_clock : callable, optional
        Now on the clock of the receive timestamps (``Message.timestamp``) [s]: ``time.time`` by default, the
        clock of SocketCAN's kernel timestamps and of python-can's virtual bus. Injected where frames carry
        another clock (the lock-step emulator on a fake clock stamps them on the loop's own clock).
    rx_lag_floor : float
        Queue lag [s] up to which a frame counts as received at its read (default 2 ms).
    inputs : tuple of Input
        The declaration of the inputs (default the shipped one, :data:`drivers.signals.INPUTS`).

    Freshness from the frame: each read takes ``rx_clock()`` once; an input frame's lag is that minus its
    ``Message.timestamp``. A lag above ``rx_lag_floor`` dates the sample ``lag`` before the read on the loop's
    clock, so a frame that waited in a backed-up queue is as old as it is; a smaller one (the receive path's
    own latency) leaves the age at the read's resolution. Only the difference of two readings of the receive
    clock is used, never its absolute value, so it needs no mapping onto the loop's clock: a step of the wall
    clock between a frame's arrival and its read misjudges that frame once (forward: older, which is safe;
    backward: clamped to the read). A lag that is not a number reads as 1000 s (stale).
    """

    def __init__(
        self,
        config: CanConfig | None = None,
        protocol: Protocol | None = None,
        bus_factory: Callable[..., can.BusABC] = can.Bus,
        rx_clock: Callable[[], float] = time.time,
        rx_lag_floor: float = 2e-3,
        inputs: tuple[Input, ...] = INPUTS,
    ) -> None:
        super().__init__(inputs)
        self.config = config if config is not None else CanConfig()
        if protocol is None:
            if self.config.dbc is None:
                raise ProtocolError("the CAN driver needs a protocol: give CanConfig.dbc or a Protocol")
            protocol = Protocol.load(self.config.dbc)
        self.protocol = protocol
        try:
            self.map = ProtocolMap(protocol, inputs)
        except ProtocolError as err:
            raise DriverConfigError(str(err)) from err
        cmd, hb = self.map.outputs["VALVE_COMMAND"], self.map.outputs["HILD_HEARTBEAT"]
        lost = self.config.max_lost_frames
        samples = self.measurement.samples
        self._inputs = {
            codec.frame_id: _Rx(codec, lost, sample)
            for (_, codec), sample in zip(self.map.inputs, samples, strict=True)
        }
        self._foreign = frozenset(c.frame_id for c in self.protocol.values()) - set(self._inputs)
        self._pack_cmd, self._pack_hb = cmd.pack, hb.pack
        self._cmd_msg = can.Message(arbitration_id=cmd.frame_id, is_extended_id=False, data=bytes(cmd.dlc))
        self._hb_msg = can.Message(arbitration_id=hb.frame_id, is_extended_id=False, data=bytes(hb.dlc))
        self._cmd_alive, self._hb_alive = E2ESender(), E2ESender()
        self._hb_period_ns = hb.cycle_time_ms * 1_000_000
        self._hb_due_ns: int | None = None
        self._hb_state = self._hb_fault = -1  # what the last heartbeat said (none yet)
        hpu = self.map.outputs["HPU_REQUEST"]
        self._pack_hpu = hpu.pack
        self._hpu_msg = can.Message(arbitration_id=hpu.frame_id, is_extended_id=False, data=bytes(hpu.dlc))
        self._hpu_alive = E2ESender()
        self._hpu_period_ns = hpu.cycle_time_ms * 1_000_000
        self._hpu_due_ns = 0
        self._hpu_level: object = _NO_LEVEL  # the level last asked for (an object no level equals: none yet)
        self._hpu_queued: object = _NO_LEVEL  # the level last queued on the bus (a refused send is not one)
        self._bus_factory = bus_factory
        self._bus: can.BusABC | None = None
        self._max_frames = self.config.max_frames_per_read
        if not 0.0 <= rx_lag_floor <= 1.0:
            raise DriverConfigError(f"rx_lag_floor = {rx_lag_floor!r}: expected a number in [0, 1] s")
        self._rx_clock = rx_clock
        self._lag_floor = rx_lag_floor
        self._bits = self._bits_worst = 0
        self._load_since_ns: int | None = None
        self._bitrate = float(self.config.bitrate)  # a frozen config's, read once (a model's field read is slow)

    @property
    def receive_ids(self) -> tuple[int, ...]:
        """The IDs this node receives (the kernel filter on SocketCAN)."""
        return tuple(sorted(self._inputs))

    def calibrate(self, name: str, field: str, scale: float, offset: float) -> None:
        """Apply ``value = scale * decoded + offset`` to the field ``field`` of input ``name`` (``"force"``,
        ``"f"``) from the next frame on; its current value and plausibility reference are mapped onto the new
        calibration (a new zero is not a step that the rate check rejects). Not for the sensor's status field.
        :class:`~drivers.errors.DriverConfigError` naming the input, the field and the value otherwise."""
        where = f"calibration of {name}.{field}"
        if scale.__class__ is bool or not (isinstance(scale, float | int) and math.isfinite(scale) and scale != 0.0):
            raise DriverConfigError(f"{where}: scale = {scale!r}: expected a finite number, not 0")
        if offset.__class__ is bool or not (isinstance(offset, float | int) and math.isfinite(offset)):
            raise DriverConfigError(f"{where}: offset = {offset!r}: expected a finite number")
        inp = next((r for r in self._inputs.values() if r.sample.spec.name == name), None)
        sig = None if inp is None else next((s for s in inp.sample.spec.signals if s.field == field), None)
        if inp is None or sig is None or field == "sensor" or sig.rate is None:
            raise DriverConfigError(f"{where}: no such measured value (a rate-checked field of an input)")
        entry = next((c for c in inp.cal if c[0] == field), None)
        if entry is None:
            index = next(i for f, i in inp.fields if f == field)
            entry = [field, index, 1.0, 0.0]
            inp.fields = tuple(f for f in inp.fields if f[0] != field)
            inp.cal = (*inp.cal, entry)
        a0, b0, a1, b1 = entry[2], entry[3], float(scale), float(offset)
        entry[2], entry[3] = a1, b1
        self._recalibrated(inp.sample, field, lambda v: (v - b0) / a0 * a1 + b1)

    def calibration(self, name: str, field: str) -> tuple[float, float]:
        """``(scale, offset)`` applied to ``name.field`` (``(1.0, 0.0)``: as decoded)."""
        for inp in self._inputs.values():
            if inp.sample.spec.name == name:
                for c in inp.cal:
                    if c[0] == field:
                        return c[2], c[3]
        return 1.0, 0.0

    # -- lifecycle ---------------------------------------------------------------------------------------

    def bus_kwargs(self) -> dict[str, object]:
        """The keyword arguments ``open`` gives the bus factory."""
        cfg = self.config
        kwargs: dict[str, Any] = dict(cfg.bus_options)
        kwargs.update(interface=cfg.interface, channel=cfg.channel, bitrate=cfg.bitrate, ignore_config=True)
        if cfg.interface == "virtual":
            kwargs["rx_queue_size"] = cfg.rx_queue_size
        if cfg.interface == "socketcan":
            kwargs["can_filters"] = [
                {"can_id": frame_id, "can_mask": 0x7FF, "extended": False} for frame_id in self.receive_ids
            ]
        return kwargs

    def _open(self) -> None:
        cfg = self.config
        try:
            self._bus = self._bus_factory(**self.bus_kwargs())
        except (can.CanError, OSError, ValueError, TypeError, ImportError, NotImplementedError) as err:
            raise DriverInitError(
                f"cannot open python-can interface {cfg.interface!r} channel {cfg.channel!r}: {err}"
            ) from err
        log.info("CAN %s %s open, receiving %s", cfg.interface, cfg.channel, [hex(i) for i in self.receive_ids])

    def _close(self) -> None:
        bus = self._bus
        if bus is None:
            return
        if not self.write(0.0, False, now_ns=self.measurement.read_ns):
            log.warning("CAN close: the safe valve command (0 V, disabled) could not be queued")
        if self._hpu_level in _HPU_PRESSURE or self._hpu_queued in _HPU_PRESSURE:  # an OFF refused: once more
            self._hpu_level = _NO_LEVEL  # sent whatever was asked last
            if not self.request_hydraulics(_HPU_OFF, self.measurement.read_ns):
                log.warning("CAN close: the power unit's OFF request could not be queued")
        self._bus = None
        try:
            bus.shutdown()
        except (can.CanError, OSError) as err:
            log.warning("CAN close: shutting the bus down failed: %s", err)

    def _require_bus(self) -> can.BusABC:
        if self._bus is None:
            raise DriverOperationError(
                f"the CAN driver on {self.config.channel!r} is {'closed' if self._closed else 'not open'}"
            )
        return self._bus

    # -- hot path ----------------------------------------------------------------------------------------

    def _read_frames(self, now_ns: int) -> tuple[int, bool]:
        """Drain the receive queue (bounded) and decode each frame, dated by its receive timestamp; never blocks."""
        bus = self._bus
        recv = (bus if bus is not None else self._require_bus()).recv
        if self._load_since_ns is None:
            self._load_since_ns = now_ns  # the bus-load window starts at the first read
        stats = self.stats
        rx_frames, rx_bad, inputs, arrived = stats.rx_frames, stats.rx_bad, self._inputs, self._arrived
        frames = bits = worst = 0
        truncated = False
        rx_now = self._rx_clock()
        floor, max_frames = self._lag_floor, self._max_frames
        try:
            while True:
                if frames >= max_frames:
                    truncated = True
                    break
                msg = recv(0.0)
                if msg is None:
                    break
                frames += 1
                if msg.is_error_frame:
                    record_error_frame(stats, msg.arbitration_id, msg.data)
                    continue
                arb = msg.arbitration_id
                rx_frames[arb] = rx_frames.get(arb, 0) + 1
                dlc = msg.dlc
                if dlc > 8:
                    dlc = 8
                bits += _BITS[dlc]
                worst += _BITS_WORST[dlc]
                inp = inputs.get(arb)
                if inp is None or msg.is_extended_id or msg.is_remote_frame or msg.is_fd:
                    if arb in self._foreign and not (msg.is_extended_id or msg.is_remote_frame):
                        stats.foreign_frames += 1
                    else:
                        rx_bad[_UNKNOWN] += 1
                    continue
                rx = inp.rx
                lost = rx.lost
                status = rx.receive(msg.data)
                sample = inp.sample
                if status is _OK:
                    values = inp.values
                    for field, i in inp.fields:
                        setattr(sample, field, values[i])
                    for field, i, scale, offset in inp.cal:  # calibrated fields: () for the others
                        setattr(sample, field, values[i] * scale + offset)
                lag = rx_now - msg.timestamp
                if lag <= floor:
                    stamp = now_ns
                elif lag < 1e3:
                    stamp = now_ns - int(lag * 1e9)
                else:  # also NaN
                    stamp = now_ns - 1_000_000_000_000
                arrived(sample, status, rx.lost - lost, stamp)
        except (can.CanError, OSError) as err:
            stats.rx_errors += 1
            log.debug("CAN receive failed: %s", err)
        self._bits += bits
        self._bits_worst += worst
        return frames, truncated

    def write(self, command_v: float, enable: bool, rearm: bool = False, *, now_ns: int) -> bool:
        """Send VALVE_COMMAND; False (and counted) if it could not be queued.

        Raises :class:`~drivers.errors.EncodeError` if ``command_v`` is outside [-10, 10] V or not finite.
        """
        if self._bus is None:
            self._require_bus()
        data = self._pack_cmd(self._cmd_alive.next(), command_v, 1 if enable else 0, 1 if rearm else 0)
        return self._send(self._cmd_msg, data)

    def heartbeat(self, state: int, fault: int, bus_load: float | None, now_ns: int) -> bool:
        """Send HILD_HEARTBEAT if its cycle is due (first call: at once) or ``state`` or ``fault`` differ from the
        last one sent (then at once, and the cycle restarts from ``now_ns``: a trip or the STOPPED of the way out
        is told when it happens, not up to a cycle later); False if a due one failed.

        ``bus_load`` [%] is rounded and saturated to [0, 100] (NaN reads as 100); None sends the nominal load
        this node put on and took off the bus since the previous heartbeat (:meth:`bus_load`, computed only when
        one is due). Missed cycles are not caught up: after a gap the next one is due one cycle from now.
        """
        if self._bus is None:
            self._require_bus()
        due = self._hb_due_ns
        if state == self._hb_state and fault == self._hb_fault:
            if due is not None and now_ns < due:
                return True
            due = now_ns if due is None else due + self._hb_period_ns
        else:
            due = now_ns
        self._hb_state, self._hb_fault = state, fault
        self._hb_due_ns = due if due > now_ns else now_ns + self._hb_period_ns
        if bus_load is None:  # bus_load(now_ns).nominal * 100, without making the BusLoad
            bus_load = self._load_window(now_ns)[0] / self._bitrate * 100.0
        load = 100 if not bus_load <= 100 else (round(bus_load) if bus_load > 0 else 0)  # -inf: 0, not OverflowError
        data = self._pack_hb(self._hb_alive.next(), fault, load, state)
        return self._send(self._hb_msg, data)

    def request_hydraulics(self, level: int, now_ns: int) -> bool:
        """Send HPU_REQUEST with ``level`` (:class:`~drivers.states.HpuLevel`: 0 OFF, 1 LOW, 2 HIGH) when its
        cycle is due or the level differs from the last one sent (then at once, and the cycle restarts from
        ``now_ns``); True if nothing was due or it was queued, False if a due one could not be (counted).

        The power unit takes its pressure down when the requests (or the heartbeat) stop, so a controller that
        wants pressure calls this every cycle; a call that is not due costs two compares. :meth:`close` sends OFF
        if the last request was not OFF, or if the last one queued asked for pressure (an OFF the bus refused).
        Raises :class:`~drivers.errors.EncodeError` for a level that is not 0, 1 or 2 (a bool or a float
        included): the level is the caller's, and a bad one is a bug upstream.
        """
        if level != self._hpu_level:
            if level.__class__ is bool or level not in _HPU_LEVELS:
                raise EncodeError(
                    f"message 'HPU_REQUEST', signal 'HPUREQ_Level': level {level!r} is not 0 (OFF), 1 (LOW) or 2 (HIGH)"
                )
        elif now_ns < self._hpu_due_ns:
            return True
        self._require_bus()
        lv = self._hpu_level = int(level)
        self._hpu_due_ns = now_ns + self._hpu_period_ns
        if not self._send(self._hpu_msg, self._pack_hpu(self._hpu_alive.next(), lv)):
            return False
        self._hpu_queued = lv
        return True

    @property
    def hydraulics_level(self) -> int | None:
        """The power-unit level last requested (None: never)."""
        level = self._hpu_level
        return level if isinstance(level, int) else None

    def _send(self, msg: can.Message, data: bytes) -> bool:
        msg.data = data  # type: ignore[assignment]  # python-can copies/serialises any bytes-like in send
        stats = self.stats
        try:
            self._bus.send(msg, 0.0)  # type: ignore[union-attr]
        except (can.CanOperationError, OSError) as err:
            code = err.error_code if isinstance(err, can.CanError) else err.errno
            if code == errno.ENOBUFS:
                stats.enobufs += 1
            elif code is None:
                stats.tx_full += 1
            else:
                stats.tx_errors += 1
            return False
        except can.CanTimeoutError:
            stats.tx_full += 1
            return False
        except can.CanError:
            stats.tx_errors += 1
            return False
        arb = msg.arbitration_id
        stats.tx_frames[arb] = stats.tx_frames.get(arb, 0) + 1
        self._bits += _BITS[msg.dlc]
        self._bits_worst += _BITS_WORST[msg.dlc]
        return True

    def bus_load(self, now_ns: int) -> BusLoad:
        """Bits this node sent and received per second since the previous call (or the first read).

        Data frames only, at their nominal and worst-case stuffed lengths; zero for an empty window.
        """
        bits_per_s, worst_per_s = self._load_window(now_ns)
        return BusLoad(bits_per_s, worst_per_s, self._bitrate)

    def _load_window(self, now_ns: int) -> tuple[float, float]:
        """Bits and worst-case bits per second since the previous call (or the first read); a new window begins."""
        since, self._load_since_ns = self._load_since_ns, now_ns
        bits, worst = self._bits, self._bits_worst
        self._bits = self._bits_worst = 0
        if since is None or now_ns <= since:
            return 0.0, 0.0
        seconds = (now_ns - since) * 1e-9
        return bits / seconds, worst / seconds
