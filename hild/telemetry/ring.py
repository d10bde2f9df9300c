"""A preallocated ring of telemetry rows in the loop's own memory.

The loop fills one preallocated :class:`TelemetryRow` per cycle (named fields, the controller's columns as one
tuple from :func:`~hild.telemetry.schema.controller_columns`) and calls :meth:`TelemetryRing.write` with it; the
row is packed in place with :data:`~hild.telemetry.schema.ROW` (``struct.pack_into``), so nothing is allocated
per row beyond the controller tuple. :meth:`TelemetryRing.write_values` writes a row given as raw values. A
:class:`RingReader` takes every row written since its last take as one contiguous ``bytes`` (handling the wrap)
and counts the rows it lost when it fell more than the capacity behind.

Layout of the buffer (a ``bytearray``)::

    offset 0   4s  magic b"HILR"
    offset 4   u16 schema version of the rows
    offset 6   u16 row size
    offset 8   u32 capacity (rows)
    offset 16  u64 rows written so far (native byte order, 8-byte aligned: one store per update)
    offset 32  capacity * row size bytes of rows; row ``seq`` lives in slot ``seq % capacity``

The publisher's reader is serviced from the loop, so its take never races a write. A reader on another thread
(the run recorder's) can: the writer packs row ``n`` into the slot of row ``n - capacity`` before it stores the
counter ``n + 1``, so such a reader treats the rows up to ``written() - capacity`` (one more than a lap) as
possibly overwritten.
"""

from __future__ import annotations

import math
import struct

from hild.telemetry.errors import TelemetryError
from hild.telemetry.schema import CONTROLLER_COLUMNS, FIELD_NAMES, FIELDS, ROW, ROW_SIZE, SCHEMA_VERSION

_MAGIC = b"HILR"
_CONTROL = struct.Struct("<4sHHI")
_COUNTER = struct.Struct("Q")  # native, aligned: written with a single 8-byte store
_COUNTER_OFFSET = 16
_CYCLE_T = struct.Struct("<Qd")  # the first two fields of a row
DATA_OFFSET = 32

_FLOAT_CODES = frozenset("fd")
_INT_LIMITS = {"B": 0xFF, "H": 0xFFFF, "I": 0xFFFF_FFFF, "Q": 0xFFFF_FFFF_FFFF_FFFF}


def _sanitize(values: tuple[float | int, ...]) -> tuple[float | int, ...]:
    """Make a row packable: floats beyond float32 become +-inf, integers are clamped to their range."""
    out: list[float | int] = []
    for (_name, code, _unit, _doc), v in zip(FIELDS, values, strict=True):
        if code in _FLOAT_CODES:
            try:
                f = float(v)
            except OverflowError:  # an integer beyond any float (10**400)
                f = math.inf if v > 0 else -math.inf
            except (TypeError, ValueError):
                f = math.nan
            if code == "f" and math.isfinite(f) and abs(f) > 3.4028234e38:
                f = math.copysign(math.inf, f)
            out.append(f)
        else:
            try:
                i = int(v)
            except (TypeError, ValueError, OverflowError):
                i = 0
            out.append(min(max(i, 0), _INT_LIMITS[code]))
    return tuple(out)


_NAN = math.nan
_NO_CONTROLLER = (_NAN,) * len(CONTROLLER_COLUMNS)


class TelemetryRow:
    """One cycle's telemetry, by name: the fields of :data:`~hild.telemetry.schema.FIELDS` except the
    controller's, which ``controller`` holds as a tuple in :data:`~hild.telemetry.schema.CONTROLLER_COLUMNS`
    order. Preallocate one and reuse it every cycle (the loop does). Units are those of the schema."""

    __slots__ = (
        "compute_us",
        "controller",
        "cycle",
        "cycle_count",
        "e2e_errors",
        "enable",
        "fault",
        "fd",
        "force",
        "lateness_us",
        "overruns",
        "p1",
        "p2",
        "segment",
        "stale",
        "state",
        "t",
        "truth_y",
        "u",
        "y",
        "yd",
        "yd1",
    )

    def __init__(self) -> None:
        self.cycle = 0
        self.t = 0.0
        self.yd = self.yd1 = self.y = self.p1 = self.p2 = _NAN
        self.controller: tuple[float, ...] = _NO_CONTROLLER
        self.u = 0.0
        self.enable = False
        self.lateness_us = self.compute_us = 0.0
        self.state = self.fault = self.overruns = self.e2e_errors = self.stale = 0
        self.truth_y = self.force = self.fd = _NAN
        self.segment = self.cycle_count = 0

    def values(self) -> tuple[float | int, ...]:
        """The row's values in :data:`~hild.telemetry.schema.FIELD_NAMES` order (allocates; not for the loop)."""
        ctrl = dict(zip(CONTROLLER_COLUMNS, self.controller, strict=True))
        return tuple(ctrl[n] if n in ctrl else getattr(self, n) for n in FIELD_NAMES)


class TelemetryRing:
    """A ring of ``capacity`` rows; write one row per cycle, read with :meth:`reader`.

    Parameters
    ----------
    capacity : rows held (e.g. 4096 = 4 s at 1 kHz); a reader that falls further behind loses rows.
    """

    def __init__(self, capacity: int = 4096) -> None:
        if not isinstance(capacity, int) or not 2 <= capacity <= 0xFFFF_FFFF:
            raise TelemetryError(f"ring capacity {capacity!r}: expected an integer in [2, 2**32-1] rows")
        size = buffer_size(capacity)
        self._buf = memoryview(bytearray(size))
        _CONTROL.pack_into(self._buf, 0, _MAGIC, SCHEMA_VERSION, ROW_SIZE, capacity)
        _COUNTER.pack_into(self._buf, _COUNTER_OFFSET, 0)
        self.capacity = capacity
        self.bad_rows = 0  # rows whose values did not fit their fields and were clamped
        self._written = 0
        self._offset = DATA_OFFSET
        self._end = DATA_OFFSET + capacity * ROW_SIZE

    @property
    def written(self) -> int:
        """Rows written since creation."""
        return self._written

    def write(self, row: TelemetryRow) -> None:
        """Append ``row``. Never raises for out-of-range values: they are clamped (and counted in
        :attr:`bad_rows`); a ``controller`` tuple of the wrong length is a :class:`TelemetryError`."""
        off = self._offset
        c = row.controller
        try:
            ROW.pack_into(
                self._buf,
                off,
                row.cycle,
                row.t,
                row.yd,
                row.yd1,
                row.y,
                c[0],
                c[1],
                row.p1,
                row.p2,
                row.u,
                row.enable,
                c[2],
                c[3],
                c[4],
                c[5],
                c[6],
                c[7],
                c[8],
                c[9],
                row.lateness_us,
                row.compute_us,
                row.state,
                row.fault,
                row.overruns,
                row.e2e_errors,
                row.stale,
                row.truth_y,
                row.force,
                row.fd,
                row.segment,
                row.cycle_count,
            )
        except (struct.error, OverflowError, TypeError, IndexError):
            if len(c) != len(CONTROLLER_COLUMNS):
                raise TelemetryError(
                    f"telemetry row: {len(c)} controller values, expected {len(CONTROLLER_COLUMNS)}"
                ) from None
            ROW.pack_into(self._buf, off, *_sanitize(row.values()))
            self.bad_rows += 1
        off += ROW_SIZE  # as _advance, inlined: this runs every cycle
        self._offset = DATA_OFFSET if off >= self._end else off
        self._written += 1
        _COUNTER.pack_into(self._buf, _COUNTER_OFFSET, self._written)

    def write_values(self, *values: float | int) -> None:
        """Append one row given as raw values in :data:`~hild.telemetry.schema.FIELD_NAMES` order.

        Never raises for out-of-range values: they are clamped (and counted in :attr:`bad_rows`).
        """
        off = self._offset
        try:
            ROW.pack_into(self._buf, off, *values)
        except (struct.error, OverflowError, TypeError):
            if len(values) != len(FIELDS):
                raise TelemetryError(f"telemetry row has {len(values)} fields, expected {len(FIELDS)}") from None
            ROW.pack_into(self._buf, off, *_sanitize(values))
            self.bad_rows += 1
        self._advance()

    def _advance(self) -> None:
        off = self._offset + ROW_SIZE
        self._offset = DATA_OFFSET if off >= self._end else off
        self._written += 1
        _COUNTER.pack_into(self._buf, _COUNTER_OFFSET, self._written)

    def last(self) -> tuple[int, float] | None:
        """``(cycle, t)`` of the last row written, or None before the first."""
        if not self._written:
            return None
        off = self._offset - ROW_SIZE if self._offset > DATA_OFFSET else self._end - ROW_SIZE
        return _CYCLE_T.unpack_from(self._buf, off)  # type: ignore[return-value]

    def reader(self, from_start: bool = False) -> RingReader:
        """A reader in this process; it starts at the current end, or with ``from_start`` at the oldest row the
        ring still holds."""
        r = RingReader(self._buf, self.capacity)
        r.seq = max(0, self._written - self.capacity) if from_start else self._written
        return r


def buffer_size(capacity: int) -> int:
    """Bytes a ring of ``capacity`` rows needs."""
    return DATA_OFFSET + capacity * ROW_SIZE


class RingReader:
    """A cursor over a ring: :meth:`take` returns every row written since the last take."""

    def __init__(self, buf: memoryview, capacity: int) -> None:
        self._buf = buf
        self.capacity = capacity
        self.seq = _COUNTER.unpack_from(buf, _COUNTER_OFFSET)[0]
        self.lost = 0  # cumulative rows lost (overwritten before they were taken)

    def written(self) -> int:
        """The writer's row counter as this reader sees it now."""
        return int(_COUNTER.unpack_from(self._buf, _COUNTER_OFFSET)[0])

    def pending(self) -> int:
        """Rows waiting to be taken (may exceed the capacity: the excess is lost at the next take)."""
        return max(0, self.written() - self.seq)

    def take(self, max_rows: int | None = None) -> tuple[int, bytes, int]:
        """Take the rows written since the last take, oldest first.

        Returns ``(first_seq, rows, lost)``: the sequence number of the first row, the rows as one contiguous
        ``bytes`` (``len(rows) // ROW_SIZE`` rows, possibly none) and the rows lost since the last take
        because the writer lapped this reader. ``max_rows`` takes at most that many (the oldest).
        """
        cap = self.capacity
        w = self.written()
        start = self.seq
        lost = 0
        if w - start > cap:
            lost = w - start - cap
            start = w - cap
        end = w if w > start else start
        if max_rows is not None and end - start > max_rows:
            end = start + max_rows
        rows = self._copy(start, end)
        self.seq = end
        self.lost += lost
        return start, rows, lost

    def _copy(self, start: int, end: int) -> bytes:
        n = end - start
        if n <= 0:
            return b""
        cap = self.capacity
        a = DATA_OFFSET + (start % cap) * ROW_SIZE
        first = min(n, cap - start % cap)
        if first == n:
            return bytes(self._buf[a : a + n * ROW_SIZE])
        return bytes(self._buf[a : a + first * ROW_SIZE]) + bytes(
            self._buf[DATA_OFFSET : DATA_OFFSET + (n - first) * ROW_SIZE]
        )
