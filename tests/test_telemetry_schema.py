"""Row and batch format: round trips through struct and numpy, and rejection of anything else."""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hild.telemetry import schema as s
from hild.telemetry.errors import SchemaError

_F32 = st.floats(width=32, allow_nan=True, allow_infinity=True)
_F64 = st.floats(allow_nan=False, allow_infinity=False, min_value=0.0, max_value=1e9)
_INT = {"Q": st.integers(0, 2**64 - 1), "B": st.integers(0, 255), "H": st.integers(0, 2**16 - 1),
        "I": st.integers(0, 2**32 - 1)}  # fmt: skip


def _field(code: str) -> st.SearchStrategy[float | int]:
    return _F32 if code == "f" else _F64 if code == "d" else _INT[code]


ROWS = st.tuples(*(_field(code) for _name, code, _u, _d in s.FIELDS))


def _same(a: float | int, b: float | int) -> bool:
    if isinstance(a, float) and math.isnan(a):
        return isinstance(b, float) and math.isnan(b)
    return a == b


def test_layout_is_packed_little_endian_and_matches_the_dtype() -> None:
    assert s.ROW_FORMAT.startswith("<")
    assert s.ROW_SIZE == struct.calcsize(s.ROW_FORMAT) == s.DTYPE.itemsize == 126
    assert s.FIELD_NAMES[:2] == ("cycle", "t") and s.FIELD_NAMES[-1] == "cycle_count"
    for name in s.FIELD_NAMES:
        assert s.DTYPE.fields[name][1] == s.FIELD_OFFSETS[name]
    assert s.HEADER_SIZE == 37


@settings(max_examples=200, deadline=None)
@given(
    rows=st.lists(ROWS, min_size=0, max_size=20),
    first_seq=st.integers(0, 2**40),
    lost=st.integers(0, 2**32 - 1),
)
def test_batch_round_trip(rows: list[tuple[float | int, ...]], first_seq: int, lost: int) -> None:
    raw = b"".join(s.ROW.pack(*r) for r in rows)
    msg = s.encode_batch("rig-1", first_seq, raw, lost)
    header, arr = s.decode_batch(msg)
    assert (header.rig, header.first_seq, header.count, header.lost) == ("rig-1", first_seq, len(rows), lost)
    assert header.first_cycle == (rows[0][0] if rows else 0)
    assert len(arr) == len(rows)
    for r, rec in zip(rows, arr, strict=True):
        for name, value in zip(s.FIELD_NAMES, r, strict=True):
            assert _same(value, rec[name].item()), name
        assert all(_same(a, b) for a, b in zip(r, s.ROW.unpack(rec.tobytes()), strict=True))


def _patched(msg: bytes, offset: int, fmt: str, value: int | bytes) -> bytes:
    b = bytearray(msg)
    struct.pack_into(fmt, b, offset, value)
    return bytes(b)


@settings(max_examples=50, deadline=None)
@given(version=st.integers(0, 2**16 - 1).filter(lambda v: v != s.SCHEMA_VERSION))
def test_another_schema_version_is_rejected_by_name(version: int) -> None:
    msg = s.encode_batch("r", 0, s.ROW.pack(*([0] * s.N_FIELDS)))
    with pytest.raises(SchemaError, match=f"schema version {version}: this decoder reads version"):
        s.decode_batch(_patched(msg, 4, "<H", version))


@pytest.mark.parametrize(
    ("offset", "fmt", "value", "match"),
    [(0, "<4s", b"XXXX", "magic"), (6, "<H", 100, "row size 100"), (8, "<I", 123, "schema id 0x0000007b"),
     (28, "<I", 2, "expected 290 for 2 rows")],
)  # fmt: skip
def test_bad_headers_are_rejected(offset: int, fmt: str, value: int | bytes, match: str) -> None:
    msg = s.encode_batch("r", 0, s.ROW.pack(*([0] * s.N_FIELDS)))
    with pytest.raises(SchemaError, match=match):
        s.decode_batch(_patched(msg, offset, fmt, value))


def test_short_and_truncated_messages_are_rejected() -> None:
    msg = s.encode_batch("r", 0, s.ROW.pack(*([0] * s.N_FIELDS)))
    with pytest.raises(SchemaError, match="shorter than"):
        s.decode_header(msg[:10])
    with pytest.raises(SchemaError, match="length"):
        s.decode_header(msg[:-1])
    with pytest.raises(SchemaError, match="multiple of the row size"):
        s.encode_batch("r", 0, b"x" * 5)


@pytest.mark.parametrize("bad", ["", "a/b", "a*", "x" * 65, "é", "a b"])
def test_rig_names_that_cannot_stand_in_a_key_are_refused(bad: str) -> None:
    with pytest.raises(SchemaError, match="rig name"):
        s.check_rig_name(bad)


def test_documented_numpy_decoding_works_on_a_raw_message() -> None:
    """The recipe of docs/telemetry.md, written out without the package's own decoder."""
    rows = b"".join(s.ROW.pack(i, i * 1e-3, *([0.5] * 8), 1, *([0.25] * 10), 2, 0, 0, 0, 0, math.nan, math.nan, math.nan, 3, 7)
                    for i in range(3))  # fmt: skip
    msg = s.encode_batch("demo", 7, rows)
    magic, version, row_size, _sid, first_seq, first_cycle, count, lost, n = struct.unpack_from("<4sHHIQQIIB", msg)
    assert (magic, version, row_size, first_seq, first_cycle, count, lost) == (b"HILT", 2, 126, 7, 0, 3, 0)
    names = list(s.FIELD_NAMES)
    formats = [s.DTYPE.fields[f][0] for f in names]
    offsets = [s.FIELD_OFFSETS[f] for f in names]
    dtype = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": row_size})
    arr = np.frombuffer(msg, dtype=dtype, count=count, offset=37 + n)
    assert msg[37 : 37 + n] == b"demo"
    assert arr["cycle"].tolist() == [0, 1, 2]
    assert arr["enable"].tolist() == [1, 1, 1] and np.isnan(arr["truth_y"]).all()
    assert arr["segment"].tolist() == [3, 3, 3] and arr["cycle_count"].tolist() == [7, 7, 7]


def test_describe_lists_every_field_with_its_offset() -> None:
    d = s.describe()
    assert d["version"] == s.SCHEMA_VERSION and d["row_size"] == s.ROW_SIZE
    assert [f["name"] for f in d["fields"]] == list(s.FIELD_NAMES)
    assert d["fields"][-1]["offset"] == 118 and d["states"]["FAULT"] == 3


def test_the_controller_columns_are_the_shipped_laws_declared_signals_in_the_schema_units() -> None:
    from hild.model import controllers

    declared = {sig.name: sig.unit for n in controllers.NAMES for sig in controllers.REGISTRY[n].cls.SIGNALS}
    assert set(declared) == set(s.CONTROLLER_COLUMNS)
    assert all(s.FIELD_UNITS[name] == unit for name, unit in declared.items())
    assert [n for n in s.FIELD_NAMES if n in s.CONTROLLER_COLUMNS] == list(s.CONTROLLER_COLUMNS)  # row order


def test_a_law_maps_its_declared_signals_by_name_and_nan_elsewhere() -> None:
    from hild.model.controllers.base import Signal

    class Law:
        name = "lab"
        SIGNALS = (Signal("v_hat", "m/s", "v"), Signal("p_term", "V", "p"), Signal("e_int", "m s", "not in the row"))

        def __init__(self) -> None:
            self.v_hat, self.p_term, self.e_int = 0.25, -3.0, 7.0

    law = Law()
    get, unmapped = s.controller_columns(law)
    values = dict(zip(s.CONTROLLER_COLUMNS, get(), strict=True))
    assert (values["v_hat"], values["p_term"]) == (0.25, -3.0) and unmapped == ("e_int",)
    assert all(math.isnan(v) for k, v in values.items() if k not in ("v_hat", "p_term"))
    law.v_hat = 0.5  # read live on every call
    assert get()[s.CONTROLLER_COLUMNS.index("v_hat")] == 0.5

    Law.SIGNALS = (Signal("v_hat", "mm/s", "v"),)
    with pytest.raises(SchemaError, match="controller 'lab': signal 'v_hat' in 'mm/s', the telemetry column is in"):
        s.controller_columns(law)
    Law.SIGNALS = (Signal("s1", "m", "declared but never set"),)
    with pytest.raises(SchemaError, match="controller 'lab' declares a signal it does not set"):
        s.controller_columns(law)
