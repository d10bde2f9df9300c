"""The telemetry row and batch formats, version 2: one fixed row per control cycle, rows sent in batches.

A row is a little-endian, unpadded C struct (:data:`ROW`, :data:`ROW_SIZE` bytes). A batch is a header
(:data:`HEADER` followed by the UTF-8 rig name) and then ``count`` rows back to back. The byte layout is
documented, with a decoding example, in ``docs/telemetry.md``; :data:`DTYPE` is the numpy structured dtype
of a row and is what every decoder in this package uses.

A decoder built for one schema rejects a batch of another (magic, version, schema id or row size differ)
with a :class:`~hild.telemetry.errors.SchemaError` naming what differs, instead of decoding garbage.

Version 2 appended ``force``, ``fd``, ``segment`` and ``cycle_count`` to version 1's fields (whose offsets are unchanged);
a version-1 batch is refused naming both versions. Archived rows (Parquet) are read by column name, so an archive
of version 1 reads as before, without those three columns (:data:`SINCE`).
"""

from __future__ import annotations

import math
import re
import struct
import zlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import partial
from operator import attrgetter
from typing import Protocol

import numpy as np

from drivers.states import HildState
from hild.telemetry.errors import SchemaError

#: Version of the row and header layout; bumped on any change to :data:`FIELDS` or :data:`HEADER`.
SCHEMA_VERSION = 2
#: First four bytes of every batch.
MAGIC = b"HILT"


#: Lifecycle state carried in the ``state`` field: the heartbeat's ``HB_State``, defined once in drivers.
LoopState = HildState


#: (name, struct code, unit, meaning) of every row field, in row order.
FIELDS: tuple[tuple[str, str, str, str], ...] = (
    ("cycle", "Q", "", "cycle index since loop start"),
    ("t", "d", "s", "scheduled time of the cycle since loop start"),
    ("yd", "f", "m", "reference position"),
    ("yd1", "f", "m/s", "reference velocity"),
    ("y", "f", "m", "measured position"),
    ("y_hat", "f", "m", "estimated position (NaN if none)"),
    ("v_hat", "f", "m/s", "estimated velocity (NaN if none)"),
    ("p1", "f", "Pa", "chamber 1 pressure"),
    ("p2", "f", "Pa", "chamber 2 pressure"),
    ("u", "f", "V", "valve command sent"),
    ("enable", "B", "", "valve enable sent (0/1)"),
    ("s1", "f", "m", "sliding surface 1 (NaN if none)"),
    ("s2", "f", "m/s", "sliding surface 2 (NaN if none)"),
    ("s3", "f", "m/s^2", "sliding surface 3 (NaN if none)"),
    ("d2_hat", "f", "m/s^2", "ESO disturbance estimate d2 (NaN if none)"),
    ("d3_hat", "f", "m/s^3", "ESO disturbance estimate d3 (NaN if none)"),
    ("p_term", "f", "V", "PID proportional term (NaN if none)"),
    ("i_term", "f", "V", "PID integral term (NaN if none)"),
    ("d_term", "f", "V", "PID derivative term (NaN if none)"),
    ("lateness_us", "f", "us", "wake-up lateness against the scheduled time"),
    ("compute_us", "f", "us", "the cycle's own time (sensors read to command sent)"),
    ("state", "B", "", "lifecycle state, see LoopState"),
    ("fault", "H", "", "latched fault code (0 = none)"),
    ("overruns", "I", "", "cumulative overrun count"),
    ("e2e_errors", "I", "", "cumulative E2E check failures"),
    ("stale", "I", "", "cumulative stale-sensor cycles"),
    ("truth_y", "f", "m", "emulator's true position (NaN on a real rig)"),
    ("force", "f", "N", "load cell's measured force (NaN before its first frame, or without one)"),
    ("fd", "f", "N", "reference force in force control (NaN in position control, where yd is the reference)"),
    ("segment", "H", "", "the program's top-level segment, from 1 (0: no program runs)"),
    ("cycle_count", "Q", "", "cycles of the test done, cumulative over its resumed runs (0: no program runs)"),
)
#: The schema version each field first appeared in (fields absent here are of version 1): an archive written
#: before has no such column.
SINCE: dict[str, int] = {"force": 2, "fd": 2, "segment": 2, "cycle_count": 2}

FIELD_NAMES: tuple[str, ...] = tuple(f[0] for f in FIELDS)
#: The row's controller columns, in row order: a control law's declared signals (``Controller.SIGNALS``) of
#: these names (and units) fill them, the others are NaN (:func:`controller_columns`).
CONTROLLER_COLUMNS: tuple[str, ...] = (
    "y_hat",
    "v_hat",
    "s1",
    "s2",
    "s3",
    "d2_hat",
    "d3_hat",
    "p_term",
    "i_term",
    "d_term",
)
FIELD_UNITS: dict[str, str] = {f[0]: f[2] for f in FIELDS}
ROW_FORMAT = "<" + "".join(f[1] for f in FIELDS)
#: The row struct: ``ROW.pack_into(buf, offset, *values)``, values in :data:`FIELD_NAMES` order.
ROW = struct.Struct(ROW_FORMAT)
ROW_SIZE = ROW.size
N_FIELDS = len(FIELDS)

_NP_CODES = {"Q": "<u8", "d": "<f8", "f": "<f4", "B": "u1", "H": "<u2", "I": "<u4"}
FIELD_OFFSETS: dict[str, int] = {}
_offset = 0
for _name, _code, _unit, _doc in FIELDS:
    FIELD_OFFSETS[_name] = _offset
    _offset += struct.calcsize("<" + _code)
del _name, _code, _unit, _doc, _offset

#: numpy structured dtype of one row (packed, little-endian): ``np.frombuffer(rows, DTYPE)``.
DTYPE = np.dtype(
    {
        "names": list(FIELD_NAMES),
        "formats": [_NP_CODES[f[1]] for f in FIELDS],
        "offsets": [FIELD_OFFSETS[n] for n in FIELD_NAMES],
        "itemsize": ROW_SIZE,
    }
)

#: CRC-32 of the canonical schema text (``name:code`` pairs and the version): any layout change changes it.
SCHEMA_ID = zlib.crc32(f"v{SCHEMA_VERSION};{ROW_FORMAT};{','.join(FIELD_NAMES)}".encode())

#: Batch header: magic, version, row size, schema id, first sequence number, first cycle, row count,
#: cumulative rows lost by the producer, rig name length; then the rig name and the rows.
HEADER = struct.Struct("<4sHHIQQIIB")
HEADER_SIZE = HEADER.size
#: Most rows one batch may hold (a decoder refuses more; the publisher never puts more in one message).
MAX_BATCH_ROWS = 16_384

_RIG_RE = re.compile(r"[A-Za-z0-9_-]{1,64}")


class _SignalSource:
    """What :func:`controller_columns`' getter reads from: the controller, and NaN for undeclared columns."""

    __slots__ = ("c",)
    nan = math.nan

    def __init__(self, controller: object) -> None:
        self.c = controller


class DeclaredSignal(Protocol):
    """One signal a control law declares (:class:`hild.model.controllers.Signal`, which telemetry does not import)."""

    @property
    def name(self) -> str: ...
    @property
    def unit(self) -> str: ...


class Signalling(Protocol):
    """What telemetry reads of a control law: its name and its declared signals (attributes of it by name)."""

    @property
    def name(self) -> str: ...
    @property
    def SIGNALS(self) -> Sequence[DeclaredSignal]: ...  # noqa: N802 - the law's class constant


def controller_columns(controller: Signalling) -> tuple[Callable[[], tuple[float, ...]], tuple[str, ...]]:
    """Map a control law's declared signals into the row's :data:`CONTROLLER_COLUMNS`.

    Returns ``(get, unmapped)``: ``get()`` gives the values of the ten columns in row order in one C-level call
    (``operator.attrgetter`` on the controller; NaN for a column the law does not declare), and ``unmapped``
    names the declared signals the row has no column for (not published). A declared signal whose unit differs
    from its column's raises :class:`SchemaError` naming both.
    """
    declared = {sig.name: sig for sig in controller.SIGNALS}
    for name, sig in declared.items():
        if name in CONTROLLER_COLUMNS and sig.unit != FIELD_UNITS[name]:
            raise SchemaError(
                f"controller {controller.name!r}: signal {name!r} in {sig.unit!r}, "
                f"the telemetry column is in {FIELD_UNITS[name]!r}"
            )
    getter = attrgetter(*(f"c.{n}" if n in declared else "nan" for n in CONTROLLER_COLUMNS))
    source = _SignalSource(controller)
    try:
        getter(source)
    except AttributeError as err:
        raise SchemaError(f"controller {controller.name!r} declares a signal it does not set: {err}") from err

    return partial(getter, source), tuple(n for n in declared if n not in CONTROLLER_COLUMNS)


def check_rig_name(rig: str) -> str:
    """Return ``rig`` if it can stand in a key expression and a header, else raise :class:`SchemaError`."""
    if not isinstance(rig, str) or not _RIG_RE.fullmatch(rig):
        raise SchemaError(f"rig name {rig!r}: expected 1-64 characters of A-Z a-z 0-9 _ -")
    return rig


@dataclass(frozen=True)
class BatchHeader:
    """The decoded header of a batch; ``rows_offset`` is where the rows start in the message."""

    rig: str
    first_seq: int
    first_cycle: int
    count: int
    lost: int
    rows_offset: int


def encode_header(rig: str, first_seq: int, first_cycle: int, count: int, lost: int) -> bytes:
    """The header bytes of a batch of ``count`` rows from ``rig``."""
    name = check_rig_name(rig).encode()
    return (
        HEADER.pack(MAGIC, SCHEMA_VERSION, ROW_SIZE, SCHEMA_ID, first_seq, first_cycle, count, lost, len(name)) + name
    )


def encode_batch(rig: str, first_seq: int, rows: bytes | bytearray | memoryview, lost: int = 0) -> bytes:
    """A whole batch: header then ``rows`` (a multiple of :data:`ROW_SIZE` bytes, possibly empty)."""
    n, rest = divmod(len(rows), ROW_SIZE)
    if rest:
        raise SchemaError(f"rows: {len(rows)} bytes is not a multiple of the row size {ROW_SIZE}")
    first_cycle = struct.unpack_from("<Q", rows, 0)[0] if n else 0
    return encode_header(rig, first_seq, first_cycle, n, lost) + bytes(rows)


def decode_header(buf: bytes | bytearray | memoryview) -> BatchHeader:
    """Check and decode the header of a batch; raise :class:`SchemaError` on any mismatch."""
    if len(buf) < HEADER_SIZE:
        raise SchemaError(f"batch: {len(buf)} bytes is shorter than the {HEADER_SIZE}-byte header")
    magic, version, row_size, schema_id, first_seq, first_cycle, count, lost, n = HEADER.unpack_from(buf, 0)
    if magic != MAGIC:
        raise SchemaError(f"batch magic {bytes(magic)!r}: expected {MAGIC!r} (not a hild telemetry batch)")
    if version != SCHEMA_VERSION:
        raise SchemaError(
            f"batch schema version {version}: this decoder reads version {SCHEMA_VERSION}; "
            "use a hild of the producer's version"
        )
    if schema_id != SCHEMA_ID:
        raise SchemaError(f"batch schema id {schema_id:#010x}: expected {SCHEMA_ID:#010x} for version {version}")
    if row_size != ROW_SIZE:
        raise SchemaError(f"batch row size {row_size}: expected {ROW_SIZE}")
    if count > MAX_BATCH_ROWS:
        raise SchemaError(f"batch count {count} rows: more than the {MAX_BATCH_ROWS} a batch may hold")
    rows_offset = HEADER_SIZE + n
    expected = rows_offset + count * ROW_SIZE
    if len(buf) != expected:
        raise SchemaError(f"batch length {len(buf)} bytes: expected {expected} for {count} rows")
    try:
        rig = bytes(buf[HEADER_SIZE:rows_offset]).decode()
    except UnicodeDecodeError as err:
        raise SchemaError(f"batch rig name is not UTF-8: {err}") from err
    return BatchHeader(rig, first_seq, first_cycle, count, lost, rows_offset)


def decode_batch(buf: bytes | bytearray | memoryview) -> tuple[BatchHeader, np.ndarray]:
    """Decode a batch into its header and a structured array of :data:`DTYPE` (a view on ``buf``)."""
    header = decode_header(buf)
    rows = np.frombuffer(buf, dtype=DTYPE, count=header.count, offset=header.rows_offset)
    return header, rows


def rows_to_array(rows: bytes | bytearray | memoryview) -> np.ndarray:
    """View raw rows (a multiple of :data:`ROW_SIZE` bytes) as a structured array of :data:`DTYPE`."""
    if len(rows) % ROW_SIZE:
        raise SchemaError(f"rows: {len(rows)} bytes is not a multiple of the row size {ROW_SIZE}")
    return np.frombuffer(rows, dtype=DTYPE)


def describe() -> dict[str, object]:
    """The schema as plain data (answered by the query key, and printed by the docs)."""
    return {
        "version": SCHEMA_VERSION,
        "schema_id": SCHEMA_ID,
        "magic": MAGIC.decode(),
        "row_format": ROW_FORMAT,
        "row_size": ROW_SIZE,
        "header_format": HEADER.format,
        "header_size": HEADER_SIZE,
        "max_batch_rows": MAX_BATCH_ROWS,
        "fields": [{"name": n, "code": c, "offset": FIELD_OFFSETS[n], "unit": u, "doc": d} for n, c, u, d in FIELDS],
        "states": {s.name: int(s) for s in LoopState},
    }
