"""The fast pack/decode functions of one message, built as closures over numbers from its :class:`MessageLayout`.

Nothing is generated as source and nothing is compiled: the functions below are fixed code, and what differs
between messages is only the integers and floats they close over (start bits, masks, sign bits, factors,
offsets, range limits, the CRC start register), all taken from a layout that :mod:`drivers.layout` has
checked. Text from the DBC (names, units, comments) never reaches them. Messages of two and three signals get
the loop over the signals unrolled (about 1.3x faster per frame than the loop; ``benchmarks/bench_codec.py``).

``pack(counter, v0, v1, ...) -> bytes``
    Range-checks every physical value (NaN and infinities fail the comparison), converts with the same
    expression as cantools (``round((v - offset) / factor)``), shifts the raw fields into one integer, runs
    the payload bytes through the CRC table starting from the message's data-ID register, returns the frame.
``decode_into(data, out) -> FrameStatus``
    Checks the DLC and the CRC, then extracts the counter into ``out[n]`` and the raw fields, checks their raw
    ranges (integer compares) and writes the physical values into ``out[0..n-1]``
    (``raw * factor + offset``, as cantools). It never raises for a bad frame.

The CRC check runs the whole frame, CRC byte included, through the table: with the final XOR of 0xFF the
register then ends at ``TABLE[0xFF]`` exactly when the CRC byte is right (the table is a bijection), which
saves a separate compare of the last byte.

Identity signals (factor 1, offset 0) keep the integer ``1`` and ``0`` as factor and offset, so they decode to
``int`` as cantools does; the others decode to ``float``. A signed field's sign bit is ``1 << (length - 1)``
and ``((raw & mask) ^ sign) - sign`` sign-extends it; an unsigned field has ``sign = 0``, which leaves it alone.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from drivers import crc
from drivers.layout import COUNTER_BITS, MessageLayout

_COUNTER_MASK = (1 << COUNTER_BITS) - 1


@dataclass(frozen=True)
class FieldSpec:
    """The numbers of one payload signal the fast path uses (all from a checked :class:`SignalLayout`)."""

    start: int
    mask: int
    sign: int  #: the sign bit of a signed field, 0 for an unsigned one
    factor: float | int
    offset: float | int
    encode_min: float
    encode_max: float
    raw_min: int
    raw_max: int
    checked: bool  #: False if every raw value of the field is in range (the decoder skips the compare)


@dataclass(frozen=True)
class FastPath:
    """Everything :func:`build` closes over, kept for inspection and tests."""

    dlc: int
    counter_start: int
    crc_start_register: int
    fields: tuple[FieldSpec, ...]


def fast_path(layout: MessageLayout) -> FastPath:
    """The numbers of ``layout`` the pack and decode closures need."""
    fields = []
    for sig in layout.signals:
        identity = sig.identity
        fields.append(
            FieldSpec(
                start=sig.start,
                mask=(1 << sig.length) - 1,
                sign=(1 << (sig.length - 1)) if sig.signed else 0,
                factor=1 if identity else sig.factor,
                offset=0 if identity else sig.offset,
                encode_min=sig.encode_min,
                encode_max=sig.encode_max,
                raw_min=sig.raw_min,
                raw_max=sig.raw_max,
                checked=not sig.full_range,
            )
        )
    return FastPath(
        dlc=layout.dlc,
        counter_start=layout.counter_start,
        crc_start_register=crc.data_id_register(layout.frame_id),
        fields=tuple(fields),
    )


Pack = Callable[..., bytes]
DecodeInto = Callable[[Any, list[Any]], Any]


def build(
    path: FastPath,
    statuses: tuple[Any, Any, Any, Any],
    range_error: Callable[[int, Any], Exception],
    counter_error: Callable[[Any], Exception],
) -> tuple[Pack, DecodeInto]:
    """``(pack, decode_into)`` of one message.

    ``statuses`` are the values ``decode_into`` returns for OK, wrong DLC, bad CRC and out of range;
    ``range_error(index, value)`` and ``counter_error(value)`` make the exceptions ``pack`` raises.
    Messages of two or three signals (every message of the shipped protocol) get functions with one
    straight-line step per signal; any other count, the loop over the signals that does the same.
    """
    frame = _Frame(path, statuses, range_error, counter_error)
    n = len(path.fields)
    if n == 2:
        return _build2(frame, *path.fields)
    if n == 3:
        return _build3(frame, *path.fields)
    return _build_any(frame, path.fields)


class _Frame:
    """What every message's functions share: its frame constants, the statuses and the error factories."""

    def __init__(
        self,
        path: FastPath,
        statuses: tuple[Any, Any, Any, Any],
        range_error: Callable[[int, Any], Exception],
        counter_error: Callable[[Any], Exception],
    ) -> None:
        self.ok, self.wrong_dlc, self.bad_crc, self.out_of_range = statuses
        self.range_error, self.counter_error = range_error, counter_error
        self.c0 = path.crc_start_register
        self.residue = crc.TABLE[crc.XOR_OUT]
        self.dlc = path.dlc
        self.payload_len = path.dlc - 1
        self.crc_shift = 8 * (path.dlc - 1)
        self.counter_start = path.counter_start
        self.n = len(path.fields)


def _build_any(frame: _Frame, fields: tuple[FieldSpec, ...]) -> tuple[Pack, DecodeInto]:
    ok, wrong_dlc, bad_crc, out_of_range = frame.ok, frame.wrong_dlc, frame.bad_crc, frame.out_of_range
    range_error, counter_error = frame.range_error, frame.counter_error
    table, c0, residue = crc.TABLE, frame.c0, frame.residue
    dlc, payload_len, crc_shift, n = frame.dlc, frame.payload_len, frame.crc_shift, frame.n
    counter_start = frame.counter_start
    encode = tuple((f.encode_min, f.encode_max, f.offset, f.factor, f.mask, f.start) for f in fields)
    checks = tuple((f.start, f.mask, f.sign, f.raw_min, f.raw_max) for f in fields if f.checked)
    convert = tuple((f.start, f.mask, f.sign, f.factor, f.offset) for f in fields)
    from_bytes = int.from_bytes

    def pack(counter: int, *values: float | int) -> bytes:
        if len(values) != n:
            raise TypeError(f"pack() takes the counter and {n} values ({len(values)} given)")
        x = 0
        for i, (lo, hi, offset, factor, mask, start) in enumerate(encode):
            v = values[i]
            if not lo <= v <= hi:
                raise range_error(i, v)
            x |= (round((v - offset) / factor) & mask) << start
        if (counter & _COUNTER_MASK) != counter:
            raise counter_error(counter)
        x |= counter << counter_start
        c = c0
        for b in x.to_bytes(payload_len, "little"):
            c = table[c ^ b]
        return (x | ((c ^ 255) << crc_shift)).to_bytes(dlc, "little")

    def decode_into(data: Any, out: list[Any]) -> Any:
        if len(data) != dlc:
            return wrong_dlc
        c = c0
        for b in data:
            c = table[c ^ b]
        if c != residue:
            return bad_crc
        x = from_bytes(data, "little")
        out[n] = (x >> counter_start) & _COUNTER_MASK
        for start, mask, sign, lo, hi in checks:
            r = (((x >> start) & mask) ^ sign) - sign
            if r < lo or r > hi:
                return out_of_range
        for i, (start, mask, sign, factor, offset) in enumerate(convert):
            out[i] = ((((x >> start) & mask) ^ sign) - sign) * factor + offset
        return ok

    return pack, decode_into


# The two- and three-signal functions below are _build_any's with its loops unrolled: the same expressions,
# signal by signal. (A field whose raw values are all in range keeps its raw limits, which every value passes.)


def _build2(frame: _Frame, f0: FieldSpec, f1: FieldSpec) -> tuple[Pack, DecodeInto]:
    ok, wrong_dlc, bad_crc, out_of_range = frame.ok, frame.wrong_dlc, frame.bad_crc, frame.out_of_range
    range_error, counter_error = frame.range_error, frame.counter_error
    table, c0, residue = crc.TABLE, frame.c0, frame.residue
    dlc, payload_len, crc_shift, cs = frame.dlc, frame.payload_len, frame.crc_shift, frame.counter_start
    lo0, hi0, o0, k0, m0, s0, g0, a0, b0 = _unrolled(f0)
    lo1, hi1, o1, k1, m1, s1, g1, a1, b1 = _unrolled(f1)
    from_bytes = int.from_bytes

    def pack(counter: int, v0: float | int, v1: float | int) -> bytes:
        if not lo0 <= v0 <= hi0:
            raise range_error(0, v0)
        if not lo1 <= v1 <= hi1:
            raise range_error(1, v1)
        if (counter & _COUNTER_MASK) != counter:
            raise counter_error(counter)
        x = ((round((v0 - o0) / k0) & m0) << s0) | ((round((v1 - o1) / k1) & m1) << s1) | (counter << cs)
        c = c0
        for b in x.to_bytes(payload_len, "little"):
            c = table[c ^ b]
        return (x | ((c ^ 255) << crc_shift)).to_bytes(dlc, "little")

    def decode_into(data: Any, out: list[Any]) -> Any:
        if len(data) != dlc:
            return wrong_dlc
        c = c0
        for b in data:
            c = table[c ^ b]
        if c != residue:
            return bad_crc
        x = from_bytes(data, "little")
        out[2] = (x >> cs) & _COUNTER_MASK
        r0 = (((x >> s0) & m0) ^ g0) - g0
        r1 = (((x >> s1) & m1) ^ g1) - g1
        if r0 < a0 or r0 > b0 or r1 < a1 or r1 > b1:
            return out_of_range
        out[0] = r0 * k0 + o0
        out[1] = r1 * k1 + o1
        return ok

    return pack, decode_into


def _build3(frame: _Frame, f0: FieldSpec, f1: FieldSpec, f2: FieldSpec) -> tuple[Pack, DecodeInto]:
    ok, wrong_dlc, bad_crc, out_of_range = frame.ok, frame.wrong_dlc, frame.bad_crc, frame.out_of_range
    range_error, counter_error = frame.range_error, frame.counter_error
    table, c0, residue = crc.TABLE, frame.c0, frame.residue
    dlc, payload_len, crc_shift, cs = frame.dlc, frame.payload_len, frame.crc_shift, frame.counter_start
    lo0, hi0, o0, k0, m0, s0, g0, a0, b0 = _unrolled(f0)
    lo1, hi1, o1, k1, m1, s1, g1, a1, b1 = _unrolled(f1)
    lo2, hi2, o2, k2, m2, s2, g2, a2, b2 = _unrolled(f2)
    from_bytes = int.from_bytes

    def pack(counter: int, v0: float | int, v1: float | int, v2: float | int) -> bytes:
        if not lo0 <= v0 <= hi0:
            raise range_error(0, v0)
        if not lo1 <= v1 <= hi1:
            raise range_error(1, v1)
        if not lo2 <= v2 <= hi2:
            raise range_error(2, v2)
        if (counter & _COUNTER_MASK) != counter:
            raise counter_error(counter)
        x = (
            ((round((v0 - o0) / k0) & m0) << s0)
            | ((round((v1 - o1) / k1) & m1) << s1)
            | ((round((v2 - o2) / k2) & m2) << s2)
            | (counter << cs)
        )
        c = c0
        for b in x.to_bytes(payload_len, "little"):
            c = table[c ^ b]
        return (x | ((c ^ 255) << crc_shift)).to_bytes(dlc, "little")

    def decode_into(data: Any, out: list[Any]) -> Any:
        if len(data) != dlc:
            return wrong_dlc
        c = c0
        for b in data:
            c = table[c ^ b]
        if c != residue:
            return bad_crc
        x = from_bytes(data, "little")
        out[3] = (x >> cs) & _COUNTER_MASK
        r0 = (((x >> s0) & m0) ^ g0) - g0
        r1 = (((x >> s1) & m1) ^ g1) - g1
        r2 = (((x >> s2) & m2) ^ g2) - g2
        if r0 < a0 or r0 > b0 or r1 < a1 or r1 > b1 or r2 < a2 or r2 > b2:
            return out_of_range
        out[0] = r0 * k0 + o0
        out[1] = r1 * k1 + o1
        out[2] = r2 * k2 + o2
        return ok

    return pack, decode_into


def _unrolled(f: FieldSpec) -> tuple[float, float, float | int, float | int, int, int, int, int, int]:
    """encode_min, encode_max, offset, factor, mask, start, sign, raw_min, raw_max of one field."""
    return f.encode_min, f.encode_max, f.offset, f.factor, f.mask, f.start, f.sign, f.raw_min, f.raw_max
