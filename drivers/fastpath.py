"""The fast pack/decode functions of one message, built as closures over numbers from its :class:`MessageLayout`.

Nothing is generated as source and nothing is compiled: the two functions below are the same code for every
message, and what differs between messages is only the integers and floats they close over (start bits,
masks, sign bits, factors, offsets, range limits, the CRC start register), all taken from a layout that
:mod:`drivers.layout` has checked. Text from the DBC (names, units, comments) never reaches them.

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
    """
    ok, wrong_dlc, bad_crc, out_of_range = statuses
    table = crc.TABLE
    c0 = path.crc_start_register
    residue = table[crc.XOR_OUT]
    dlc = path.dlc
    payload_len = dlc - 1
    crc_shift = 8 * payload_len
    counter_start = path.counter_start
    n = len(path.fields)
    encode = tuple((f.encode_min, f.encode_max, f.offset, f.factor, f.mask, f.start) for f in path.fields)
    checks = tuple((f.start, f.mask, f.sign, f.raw_min, f.raw_max) for f in path.fields if f.checked)
    convert = tuple((f.start, f.mask, f.sign, f.factor, f.offset) for f in path.fields)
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
