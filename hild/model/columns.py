"""Files of numeric columns, read bounded: the one reader of a program's drive files (:mod:`hild.model.program`)
and of the recordings identification reads (:mod:`hild.commission.recording`).

A CSV file is a header line of column names (after ``# key = value`` lines where the caller allows them) and one
row of numbers per line; a Parquet file holds the same columns, its metadata in the schema's key/value metadata.
The file is read once with :func:`hild.configcore.read_bounded` (a regular file, its size from the open
descriptor), every line is bounded before the ``csv`` module sees it, rows are counted against a bound, and
every problem is raised as the caller's error class naming the file (as ``shown``) and the line: never the
file's text, but for a column name the header gave.
"""

from __future__ import annotations

import csv
import hashlib
import io
import warnings
from array import array
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hild.configcore import read_bounded
from hild.configcore import InputFileError

PARQUET_SUFFIXES = (".parquet", ".pq")


@dataclass(frozen=True, eq=False)
class Columns:
    """A file's columns as read: names in file order, float64 values, metadata and the digest of its bytes."""

    names: tuple[str, ...]
    values: tuple[np.ndarray, ...]
    meta: dict[str, str]
    sha256: str


def read_columns(
    path: str | Path,
    *,
    what: str,
    error: type[Exception],
    max_bytes: int,
    max_rows: int,
    max_line: int,
    header: tuple[str, ...] | None = None,
    comments: bool = False,
    shown: str = "",
    nofollow: bool = False,
) -> Columns:
    """The columns of a CSV or (by suffix) Parquet file. ``header``: the columns it must have (a CSV's header
    exactly those; a Parquet file at least those, read alone); ``comments``: a CSV may open with ``# key = value``
    metadata lines. Raises ``error`` naming the file and what is wrong (size, line length, encoding, header, a
    row's length, a value that is not a number, more than ``max_rows`` rows)."""
    name = shown or str(path)
    try:
        data = read_bounded(path, max_bytes=max_bytes, what=what, shown=name, nofollow=nofollow)
    except InputFileError as err:
        raise error(str(err)) from err
    digest = hashlib.sha256(data).hexdigest()
    if Path(path).suffix.lower() in PARQUET_SUFFIXES:
        names, values, meta = _parquet(data, name, error, max_rows, header)
    else:
        names, values, meta = _csv(data, name, error, max_rows, max_line, header, comments)
    return Columns(names, values, meta, digest)


def _csv(
    data: bytes,
    name: str,
    error: type[Exception],
    max_rows: int,
    max_line: int,
    header: tuple[str, ...] | None,
    comments: bool,
) -> tuple[tuple[str, ...], tuple[np.ndarray, ...], dict[str, str]]:
    # a line over the bound is refused before the csv module makes a field of each of its commas
    ends = np.flatnonzero(np.frombuffer(data, dtype=np.uint8) == 10)
    too_long = np.diff(ends, prepend=-1, append=len(data)) - 1 > max_line
    if too_long.any():
        raise error(f"{name}: line {int(np.argmax(too_long)) + 1} is longer than {max_line} bytes")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as err:
        raise error(f"{name}: not UTF-8 text (at byte {err.start})") from err
    buf = io.StringIO(text)
    meta: dict[str, str] = {}
    first, line = 1, buf.readline()
    while comments and line.startswith("#"):
        key, sep, value = line[1:].partition("=")
        if sep:
            meta[key.strip()] = value.strip()
        first, line = first + 1, buf.readline()
    body = text[buf.tell() :]
    rows = None
    try:
        names = tuple(h.strip() for h in next(csv.reader([line]), []))
        if header is not None and names != header:
            raise error(
                f"{name}: line {first} is not the header {','.join(header)!r}: {len(names)} field(s), not those names"
            )
        if not names:
            raise error(f"{name}: no header line (a line of column names comes first)")
        fast = _plain(body, len(names), max_rows)
        if fast is not None:
            return names, fast, meta
        rows = csv.reader(io.StringIO(body))  # row by row, to name the line that is wrong
        cols = [array("d") for _ in names]
        count = 0
        for row in rows:
            if not row or all(not c.strip() for c in row):
                continue
            n = first + rows.line_num
            if count >= max_rows:
                raise error(f"{name}: more than {max_rows} rows (the bound)")
            if len(row) != len(names):
                raise error(f"{name}: line {n}: {len(row)} values per row but {len(names)} column names")
            for k, (cell, col) in enumerate(zip(row, cols, strict=True)):
                try:
                    col.append(float(cell))
                except ValueError as err:
                    raise error(f"{name}: line {n}: {names[k][:40]} (field {k + 1}) is not a number") from err
            count += 1
    except csv.Error as err:  # a NUL, an unterminated quote, a field over the csv module's limit
        raise error(f"{name}: not CSV at line {first + rows.line_num if rows is not None else first}: {err}") from err
    return names, tuple(np.array(c, dtype=float) for c in cols), meta


def _plain(body: str, width: int, max_rows: int) -> tuple[np.ndarray, ...] | None:
    """The rows of ``body`` parsed at once by numpy when they are plainly rows of ``width`` numbers within the
    row bound (no quote, every row complete); None when anything is off, for the row-by-row reader to name."""
    if '"' in body or body.count("\n") > max_rows:
        return None
    try:
        with warnings.catch_warnings():  # no rows is the caller's to say, in words
            warnings.simplefilter("ignore", UserWarning)
            data = np.loadtxt(io.StringIO(body), delimiter=",", comments=None, ndmin=2, dtype=float)
    except ValueError:
        return None
    if data.size and data.shape[1] != width or data.shape[0] > max_rows:
        return None
    return tuple(np.ascontiguousarray(c) for c in data.T) if data.size else tuple(np.empty(0) for _ in range(width))


def _parquet(
    data: bytes, name: str, error: type[Exception], max_rows: int, header: tuple[str, ...] | None
) -> tuple[tuple[str, ...], tuple[np.ndarray, ...], dict[str, str]]:
    import pyarrow as pa
    import pyarrow.parquet as pq

    wanted = f" with columns {' and '.join(header)}" if header else ""
    try:
        rows = pq.read_metadata(pa.BufferReader(data)).num_rows
        table = None if rows > max_rows else pq.read_table(pa.BufferReader(data), columns=header and list(header))
    except (OSError, KeyError, ValueError, pa.ArrowException) as err:
        raise error(f"{name}: not a readable Parquet file{wanted} ({type(err).__name__})") from err
    if table is None:
        raise error(f"{name}: {rows} rows, above the bound {max_rows}")
    try:
        values = tuple(np.asarray(table.column(c).to_numpy(), dtype=float) for c in table.column_names)
    except (TypeError, ValueError, pa.ArrowException) as err:
        raise error(f"{name}: the columns must be numbers ({type(err).__name__})") from err
    md = {k.decode(): v.decode() for k, v in (table.schema.metadata or {}).items() if not k.startswith(b"ARROW")}
    return tuple(table.column_names), values, md
