"""Recordings that identification reads: time, valve command, position and the two chamber pressures.

A :class:`Recording` holds SI arrays sampled at (nearly) uniform times, plus metadata (rate, source, free
key/values). Two file formats carry it losslessly, both with the units in the column names:

* CSV: ``# key = value`` metadata lines, then the header ``t_s,u_V,y_m,p1_Pa,p2_Pa[,yd_m][,f_N]`` and one row per
sample; * Parquet: the same column names, metadata in the schema's key/value metadata.

Column names are ``<signal>_<unit>``; any unit of :data:`UNITS` is accepted and converted (``y_mm`` is read as
millimetres), so a file labelled in mm is fine, while values that do not fit the labelled unit are caught by
:func:`hild.commission.checks.check_recording`. Readers for a candump log with a DBC (:mod:`hild.commission.candump`)
and for a Rerun ``.rrd`` (:mod:`hild.commission.rrd`) return the same object; :func:`read_recording` dispatches on
the suffix. CSV and Parquet are read by :func:`hild.model.columns.read_columns`, the reader of a program's drive
files: the file bounded (:data:`MAX_RECORDING_BYTES`, :data:`MAX_RECORDING_ROWS`, a CSV line :data:`MAX_LINE`),
a bad value named by its line and column.
"""

from __future__ import annotations

import io
import logging
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hild.errors import RecordingError
from hild.model.columns import PARQUET_SUFFIXES, read_columns

log = logging.getLogger(__name__)

#: Signals of a recording and their SI unit; ``yd`` (the reference) and ``f`` (the load cell's force, on a rig
#: with a specimen) are optional.
SIGNALS: dict[str, str] = {"t": "s", "u": "V", "y": "m", "p1": "Pa", "p2": "Pa", "yd": "m", "f": "N"}
REQUIRED = ("t", "u", "y", "p1", "p2")
#: Accepted units per SI unit, with their factor to SI.
UNITS: dict[str, dict[str, float]] = {
    "s": {"s": 1.0, "ms": 1e-3, "us": 1e-6},
    "V": {"V": 1.0, "mV": 1e-3},
    "m": {"m": 1.0, "mm": 1e-3, "um": 1e-6},
    "Pa": {"Pa": 1.0, "kPa": 1e3, "MPa": 1e6, "bar": 1e5},
    "N": {"N": 1.0, "kN": 1e3},
}
FORMAT_TAG = "hild-recording 1"
#: A CSV or Parquet recording: bytes, rows (an hour at 1 kHz is 3.6 million), and a CSV line (six numbers, or a
#: ``# key = value`` line).
MAX_RECORDING_BYTES = 1 << 30
MAX_RECORDING_ROWS = 20_000_000
MAX_LINE = 4096


@dataclass
class Recording:
    """One identification run, SI units: ``t`` [s], ``u`` [V] (the command sent), ``y`` [m] (measured),
    ``p1``, ``p2`` [Pa] (measured chamber pressures), optionally ``yd`` [m] (the reference) and ``f`` [N] (the
    load cell's measured force, on a rig with a specimen: :mod:`hild.commission.specimen_fit` identifies it)."""

    t: np.ndarray
    u: np.ndarray
    y: np.ndarray
    p1: np.ndarray
    p2: np.ndarray
    yd: np.ndarray | None = None
    source: str = ""
    meta: dict[str, str] = field(default_factory=dict)
    units: dict[str, str] = field(default_factory=lambda: {k: v for k, v in SIGNALS.items()})
    f: np.ndarray | None = None

    @property
    def n(self) -> int:
        return int(self.t.shape[0])

    @property
    def rate(self) -> float:
        """Sample rate [Hz] from the median period."""
        return 1.0 / float(np.median(np.diff(self.t))) if self.n > 1 else float("nan")

    @property
    def duration(self) -> float:
        return float(self.t[-1] - self.t[0]) if self.n else 0.0

    @property
    def p_l(self) -> np.ndarray:
        """Load pressure P_1 - P_2 [Pa]."""
        return self.p1 - self.p2

    def columns(self) -> dict[str, np.ndarray]:
        cols = {"t": self.t, "u": self.u, "y": self.y, "p1": self.p1, "p2": self.p2}
        if self.yd is not None:
            cols["yd"] = self.yd
        if self.f is not None:
            cols["f"] = self.f
        return cols

    def slice(self, start: int, stop: int) -> Recording:
        yd = self.yd[start:stop] if self.yd is not None else None
        return Recording(
            self.t[start:stop],
            self.u[start:stop],
            self.y[start:stop],
            self.p1[start:stop],
            self.p2[start:stop],
            yd,
            self.source,
            dict(self.meta),
            dict(self.units),
            self.f[start:stop] if self.f is not None else None,
        )

    @classmethod
    def from_rows(
        cls, rows: np.ndarray | Mapping[str, np.ndarray], source: str = "", meta: dict[str, str] | None = None
    ) -> Recording:
        """From per-cycle rows with fields ``t``, ``u``, ``y``, ``p1``, ``p2`` (SI) and optionally ``yd`` and ``f``:
        a numpy structured array or a mapping of column arrays."""
        names = rows.dtype.names if hasattr(rows, "dtype") and rows.dtype.names else tuple(rows)
        missing = [k for k in REQUIRED if k not in names]
        if missing:
            raise RecordingError(f"{source or 'rows'}: no field(s) {', '.join(missing)} (have {', '.join(names)})")

        def col(k: str) -> np.ndarray:
            return np.asarray(rows[k], dtype=float).copy()

        yd = col("yd") if "yd" in names else None
        f = col("f") if "f" in names else None
        return cls(col("t"), col("u"), col("y"), col("p1"), col("p2"), yd, source, dict(meta or {}), f=f)

    # -- files --------------------------------------------------------------------------------------------
    def metadata(self) -> dict[str, str]:
        return {"format": FORMAT_TAG, "rate_Hz": f"{self.rate:.6g}", "source": self.source, **self.meta}

    def write_csv(self, path: str | Path) -> None:
        cols = self.columns()
        header = ",".join(f"{k}_{SIGNALS[k]}" for k in cols)
        lines = [f"# {k} = {v}" for k, v in self.metadata().items()]
        buf = io.StringIO()
        np.savetxt(buf, np.column_stack(list(cols.values())), fmt="%.10g", delimiter=",")
        Path(path).write_text("\n".join([*lines, header]) + "\n" + buf.getvalue())

    def write_parquet(self, path: str | Path) -> None:
        import pyarrow as pa
        import pyarrow.parquet as pq

        cols = self.columns()
        table = pa.table({f"{k}_{SIGNALS[k]}": v for k, v in cols.items()})
        table = table.replace_schema_metadata({k.encode(): str(v).encode() for k, v in self.metadata().items()})
        pq.write_table(table, str(path))

    def write(self, path: str | Path) -> None:
        """Write by suffix: ``.csv`` or ``.parquet``."""
        suffix = Path(path).suffix.lower()
        if suffix == ".csv":
            self.write_csv(path)
        elif suffix in (".parquet", ".pq"):
            self.write_parquet(path)
        else:
            raise RecordingError(f"{path}: cannot write a recording as {suffix or 'no suffix'!r}; use .csv or .parquet")


def split_column(name: str, source: str) -> tuple[str, str, float]:
    """``'y_mm'`` -> ``('y', 'm', 1e-3)``: the signal, its SI unit and the factor to SI."""
    signal, sep, unit = name.strip().rpartition("_")
    if not sep or signal not in SIGNALS:
        raise RecordingError(
            f"{source}: column {name!r} is not <signal>_<unit> with a signal of {', '.join(SIGNALS)} (e.g. y_m, p1_Pa)"
        )
    si = SIGNALS[signal]
    if unit not in UNITS[si]:
        raise RecordingError(
            f"{source}: column {name!r}: unit {unit!r} is not a unit of {signal} "
            f"(expected one of {', '.join(UNITS[si])})"
        )
    return signal, si, UNITS[si][unit]


def from_columns(named: dict[str, np.ndarray], source: str, meta: dict[str, str]) -> Recording:
    """A recording from ``{column name with unit: values}``, in SI; names what is missing."""
    cols: dict[str, np.ndarray] = {}
    units: dict[str, str] = {}
    for name, values in named.items():
        signal, _, factor = split_column(name, source)
        if signal in cols:
            raise RecordingError(f"{source}: signal {signal!r} appears twice (column {name!r})")
        cols[signal] = np.asarray(values, dtype=float) * factor
        units[signal] = name.rpartition("_")[2]
    missing = [s for s in REQUIRED if s not in cols]
    if missing:
        raise RecordingError(
            f"{source}: missing column(s) for {', '.join(missing)} "
            f"(a recording needs t_s, u_V, y_m, p1_Pa, p2_Pa; units may vary)"
        )
    return Recording(
        cols["t"],
        cols["u"],
        cols["y"],
        cols["p1"],
        cols["p2"],
        cols.get("yd"),
        meta.pop("source", "") or source,
        meta,
        units,
        cols.get("f"),
    )


def read_columns_file(path: str | Path) -> Recording:
    """A CSV or Parquet recording, read bounded by :func:`hild.model.columns.read_columns`."""
    cols = read_columns(
        path,
        what="recording",
        error=RecordingError,
        max_bytes=MAX_RECORDING_BYTES,
        max_rows=MAX_RECORDING_ROWS,
        max_line=MAX_LINE,
        comments=True,
    )
    if not cols.values or not cols.values[0].size:
        raise RecordingError(f"{path}: the header is there but no samples follow")
    meta = dict(cols.meta)
    meta.pop("format", None)
    meta.pop("rate_Hz", None)
    return from_columns(dict(zip(cols.names, cols.values, strict=True)), str(path), meta)


def read_recording(path: str | Path, **options: object) -> Recording:
    """Read a recording by suffix: ``.csv``, ``.parquet``, ``.log`` (candump; ``dbc=`` optional), ``.rrd``."""
    p = Path(path)
    if not p.is_file():
        raise RecordingError(f"recording {str(p)!r} does not exist")
    suffix = p.suffix.lower()
    if suffix == ".csv" or suffix in PARQUET_SUFFIXES:
        return read_columns_file(p)
    if suffix == ".log":
        from hild.commission.candump import read_candump

        return read_candump(p, **options)
    if suffix == ".rrd":
        from hild.commission.rrd import read_rrd

        return read_rrd(p, **options)
    raise RecordingError(f"{p}: unknown recording format {suffix!r} (expected .csv, .parquet, .log or .rrd)")
