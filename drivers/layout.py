"""The layout of each message, read from the cantools database and checked against the protocol's rules.

The fast path of the codec is built from these layouts (:mod:`drivers.fastpath`), so everything it needs
comes from here: start bit, length, signedness, factor, offset, range, and which signal is the alive counter
and which the CRC (the DBC signal attribute ``E2ESignal``). Whatever the fast path cannot do, or the protocol
forbids, is refused at load time with a :class:`~drivers.errors.ProtocolError` naming the message and signal.

Text from the file is data. Message and signal names must be ASCII identifiers (cantools lets a
``SystemSignalLongSymbol`` attribute replace a name with any string); units must be short and printable.
A name or unit that breaks the rule is not repeated in the error, which names its position instead.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from drivers.errors import ProtocolError

if TYPE_CHECKING:
    from cantools.database.can import Database, Message, Signal

#: DBC signal attribute naming the E2E role of a signal ("None", "Counter" or "CRC").
E2E_SIGNAL_ATTR = "E2ESignal"
#: DBC message attribute: consecutive lost frames a receiver tolerates before reporting a counter jump.
MAX_LOST_ATTR = "E2EMaxLostFrames"
COUNTER_BITS = 4
CRC_BITS = 8
#: Bounds of a signal's numbers: a factor in [1e-12, 1e12] and an offset, minimum and maximum within +-1e12 (the
#: protocol's values are volts, metres and pascals, the largest ~1e8; a 64-bit raw field spans ~1.8e19 steps).
#: Within them every raw bound below is a finite number; beyond them (a factor of 1e400 reads as infinity) a
#: DBC is refused naming the message, the signal and the value.
MIN_FACTOR = 1e-12
MAX_FACTOR = 1e12
MAX_PHYSICAL = 1e12
#: Tolerance of the strict range check, in signal steps (the same as cantools' strict encoding), so that a
#: decoded value, which may differ from the limit by float rounding, encodes again.
RANGE_TOLERANCE_STEPS = 1e-6
#: What a message or signal name must be: an ASCII identifier of at most 64 characters.
NAME_RE = re.compile(r"[A-Za-z_][A-Za-z0-9_]{0,63}")
#: Longest unit string accepted [characters].
UNIT_MAX_CHARS = 32
_NAME_RULE = "is not an ASCII identifier of at most 64 characters"


@dataclass(frozen=True)
class SignalLayout:
    """One payload signal: where it sits, how raw maps to physical, and its range in both.

    The strict encoder accepts ``[encode_min, encode_max]`` (the range widened by
    :data:`RANGE_TOLERANCE_STEPS`); ``raw_min``/``raw_max`` are the raw values it produces for those
    limits, and the decoder reports a raw value outside them as out of range. ``identity`` signals
    (factor 1, offset 0) decode to ``int``, the others to ``float``.
    """

    name: str
    start: int
    length: int
    signed: bool
    factor: float
    offset: float
    minimum: float
    maximum: float
    unit: str
    raw_min: int
    raw_max: int

    @property
    def encode_min(self) -> float:
        return self.minimum - abs(self.factor) * RANGE_TOLERANCE_STEPS

    @property
    def encode_max(self) -> float:
        return self.maximum + abs(self.factor) * RANGE_TOLERANCE_STEPS

    @property
    def identity(self) -> bool:
        return self.factor == 1 and self.offset == 0

    @property
    def bit_min(self) -> int:
        return -(1 << (self.length - 1)) if self.signed else 0

    @property
    def bit_max(self) -> int:
        return (1 << (self.length - 1)) - 1 if self.signed else (1 << self.length) - 1

    @property
    def full_range(self) -> bool:
        """True if every raw value of the bit field is within range (the decoder need not check it)."""
        return self.raw_min <= self.bit_min and self.raw_max >= self.bit_max


@dataclass(frozen=True)
class MessageLayout:
    """One message: identity, timing, payload signals (in start-bit order) and its E2E fields."""

    name: str
    frame_id: int
    dlc: int
    cycle_time_ms: int
    max_lost_frames: int
    signals: tuple[SignalLayout, ...]
    counter_name: str
    counter_start: int
    crc_name: str
    senders: tuple[str, ...] = ()  #: the DBC nodes that send it
    receivers: tuple[str, ...] = ()  #: the DBC nodes that receive any of its signals


def _fail(message: str, signal: str | None, problem: str) -> ProtocolError:
    where = f"message {message!r}" + (f", signal {signal!r}" if signal else "")
    return ProtocolError(f"{where}: {problem}")


def _attribute(obj: Any, name: str, definitions: dict[str, Any], msg: str, sig: str | None = None) -> Any:
    """An attribute value of a cantools message or signal (of message ``msg``), or the DBC default; enum values
    as their string. An enum index outside the value table (cantools keeps it as given) is refused."""
    definition = definitions.get(name)
    attrs = obj.dbc.attributes if obj.dbc is not None else {}
    value = attrs[name].value if name in attrs else (definition.default_value if definition else None)
    if definition is not None and definition.type_name == "ENUM" and isinstance(value, int):
        n = len(definition.choices)
        if not 0 <= value < n:
            raise _fail(msg, sig, f"{name} = {value} is outside its value table (0..{n - 1})")
        value = definition.choices[value]
    return value


def _check_unit(msg: str, sig: str, unit: str) -> str:
    if len(unit) > UNIT_MAX_CHARS or not unit.isprintable():
        raise _fail(msg, sig, f"unit is not printable text of at most {UNIT_MAX_CHARS} characters")
    return unit


def _check_name(name: object) -> bool:
    return isinstance(name, str) and NAME_RE.fullmatch(name) is not None


def _raw_bounds(msg: str, sig: Signal) -> tuple[int, int]:
    """Raw values the strict encoder produces at its limits (the same expression as the encoder)."""
    if sig.minimum is None or sig.maximum is None:
        raise _fail(msg, sig.name, "has no [min|max] range; every signal needs one")
    if not (math.isfinite(sig.minimum) and math.isfinite(sig.maximum)) or sig.minimum > sig.maximum:
        raise _fail(msg, sig.name, f"range [{sig.minimum}, {sig.maximum}] is not a finite interval")
    if max(abs(sig.minimum), abs(sig.maximum)) > MAX_PHYSICAL:
        lo, hi = float(sig.minimum), float(sig.maximum)
        raise _fail(msg, sig.name, f"range [{lo:g}, {hi:g}] is beyond +-{MAX_PHYSICAL:g}")
    if not math.isfinite(sig.scale):
        raise _fail(msg, sig.name, f"factor {float(sig.scale):g} is not finite")
    if not sig.scale > 0:
        raise _fail(msg, sig.name, f"factor {sig.scale} is not positive (the fast path needs factor > 0)")
    if not MIN_FACTOR <= sig.scale <= MAX_FACTOR:
        raise _fail(msg, sig.name, f"factor {float(sig.scale):g} is outside [{MIN_FACTOR:g}, {MAX_FACTOR:g}]")
    if not math.isfinite(sig.offset) or abs(sig.offset) > MAX_PHYSICAL:
        raise _fail(msg, sig.name, f"offset {float(sig.offset):g} is not a finite number within +-{MAX_PHYSICAL:g}")
    tol = sig.scale * RANGE_TOLERANCE_STEPS
    lo, hi = sig.minimum - tol, sig.maximum + tol
    return round((lo - sig.offset) / sig.scale), round((hi - sig.offset) / sig.scale)


def signal_layout(msg: str, sig: Signal) -> SignalLayout:
    """Check one cantools signal and turn it into a :class:`SignalLayout`."""
    if sig.byte_order != "little_endian":
        raise _fail(msg, sig.name, "is big-endian; the protocol is little-endian (Intel) only")
    if sig.is_float:
        raise _fail(msg, sig.name, "is an IEEE float signal; the protocol uses scaled integers only")
    if sig.is_multiplexer or sig.multiplexer_ids:
        raise _fail(msg, sig.name, "is multiplexed; the protocol has no multiplexed messages")
    raw_min, raw_max = _raw_bounds(msg, sig)
    layout = SignalLayout(
        name=sig.name,
        start=sig.start,
        length=sig.length,
        signed=sig.is_signed,
        factor=float(sig.scale),
        offset=float(sig.offset),
        minimum=float(sig.minimum),
        maximum=float(sig.maximum),
        unit=_check_unit(msg, sig.name, sig.unit or ""),
        raw_min=raw_min,
        raw_max=raw_max,
    )
    if raw_min < layout.bit_min or raw_max > layout.bit_max:
        raise _fail(
            msg,
            sig.name,
            f"range [{sig.minimum}, {sig.maximum}] needs raw [{raw_min}, {raw_max}], "
            f"more than its {sig.length} bits hold [{layout.bit_min}, {layout.bit_max}]",
        )
    for raw in sig.choices or {}:
        if not raw_min <= raw <= raw_max:
            raise _fail(msg, sig.name, f"value table entry {raw} is outside raw range [{raw_min}, {raw_max}]")
    return layout


def _e2e_field(msg: str, sig: Signal, role: str, bits: int, start: int | None) -> None:
    if sig.length != bits or sig.is_signed or sig.scale != 1 or sig.offset != 0:
        raise _fail(msg, sig.name, f"the E2E {role} must be an unsigned {bits}-bit raw field")
    if start is not None and sig.start != start:
        raise _fail(msg, sig.name, f"the E2E {role} must be the last byte (start {start}), not {sig.start}")


def message_layout(message: Message, db: Database) -> MessageLayout:
    """Check one cantools message against the protocol's rules and turn it into a :class:`MessageLayout`."""
    name = message.name
    if not _check_name(name):
        raise ProtocolError(f"the message with ID {message.frame_id:#x}: name {_NAME_RULE}")
    for i, sig in enumerate(message.signals):
        if not _check_name(sig.name):
            raise _fail(name, None, f"signal {i + 1} (start bit {sig.start}): name {_NAME_RULE}")
    defs = db.dbc.attribute_definitions if db.dbc is not None else {}
    if message.is_extended_frame or not 0 <= message.frame_id <= 0x7FF:
        raise _fail(name, None, f"ID {message.frame_id:#x} is not an 11-bit (base format) identifier")
    if message.is_fd or not 2 <= message.length <= 8:
        raise _fail(name, None, f"DLC {message.length} is not classical CAN with room for counter and CRC")
    cycle = message.cycle_time
    if not cycle:
        raise _fail(name, None, "has no GenMsgCycleTime (ms); every message is cyclic")
    if not (isinstance(cycle, int | float) and math.isfinite(cycle) and cycle >= 1 and cycle == int(cycle)):
        shown = f" = {float(cycle):g}" if isinstance(cycle, int | float) else ""  # a number; text stays unsaid
        raise _fail(name, None, f"GenMsgCycleTime{shown} is not a whole number of ms >= 1")
    max_lost = _attribute(message, MAX_LOST_ATTR, defs, name)
    if not isinstance(max_lost, int) or not 0 <= max_lost <= 14:
        raise _fail(name, None, f"{MAX_LOST_ATTR} = {max_lost!r} is not an integer in [0, 14]")
    payload: list[SignalLayout] = []
    counter = crc = None
    for sig in message.signals:
        role = _attribute(sig, E2E_SIGNAL_ATTR, defs, name, sig.name) or "None"
        if role == "Counter":
            if counter is not None:
                raise _fail(name, sig.name, f"second alive counter (first is {counter.name!r})")
            _e2e_field(name, sig, "alive counter", COUNTER_BITS, None)
            counter = sig
        elif role == "CRC":
            if crc is not None:
                raise _fail(name, sig.name, f"second CRC (first is {crc.name!r})")
            _e2e_field(name, sig, "CRC", CRC_BITS, 8 * (message.length - 1))
            crc = sig
        else:
            payload.append(signal_layout(name, sig))
    if counter is None or crc is None:
        raise _fail(name, None, f"needs one signal with {E2E_SIGNAL_ATTR} Counter and one with CRC")
    return MessageLayout(
        name=name,
        frame_id=message.frame_id,
        dlc=message.length,
        cycle_time_ms=int(message.cycle_time),
        max_lost_frames=max_lost,
        signals=tuple(sorted(payload, key=lambda s: s.start)),
        counter_name=counter.name,
        counter_start=counter.start,
        crc_name=crc.name,
        senders=tuple(sorted(message.senders)),
        receivers=tuple(sorted({node for sig in message.signals for node in sig.receivers})),
    )


def node_names(names: tuple[str, ...]) -> str:
    """Node names for a message: the identifiers as they are, any other name (text from the file) not repeated."""
    return ", ".join(n if _check_name(n) else "(a name that is not an identifier)" for n in names) or "no node"
