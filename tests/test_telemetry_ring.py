"""The ring: rows in order, wrap, loss counting, clamping."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hild.telemetry.errors import TelemetryError
from hild.telemetry.ring import TelemetryRing, TelemetryRow
from hild.telemetry.schema import CONTROLLER_COLUMNS, FIELD_NAMES, N_FIELDS, ROW_SIZE, rows_to_array
from hild.telemetry.synthetic import synthetic_row


def _write(ring: TelemetryRing, start: int, n: int) -> None:
    for c in range(start, start + n):
        ring.write_values(*synthetic_row(c, c * 1e-3))


def _cycles(rows: bytes) -> list[int]:
    return rows_to_array(rows)["cycle"].tolist()


def test_take_returns_rows_since_last_take_in_order() -> None:
    ring = TelemetryRing(16)
    r = ring.reader()
    assert r.take() == (0, b"", 0)
    _write(ring, 0, 5)
    first, rows, lost = r.take()
    assert (first, _cycles(rows), lost) == (0, [0, 1, 2, 3, 4], 0)
    _write(ring, 5, 14)  # wraps the 16-row buffer
    first, rows, lost = r.take()
    assert (first, _cycles(rows), lost) == (5, list(range(5, 19)), 0)
    assert r.pending() == 0


def test_last_row_is_known_across_the_wrap() -> None:
    ring = TelemetryRing(4)
    assert ring.last() is None
    _write(ring, 10, 6)
    assert ring.last() == (15, pytest.approx(15e-3))


def test_reader_lapped_by_the_writer_counts_the_rows_lost() -> None:
    ring = TelemetryRing(8)
    r = ring.reader()
    _write(ring, 0, 21)
    first, rows, lost = r.take()
    assert (first, _cycles(rows), lost, r.lost) == (13, list(range(13, 21)), 13, 13)
    _write(ring, 21, 3)
    assert r.take()[2] == 0 and r.lost == 13


@settings(max_examples=60, deadline=None)
@given(cap=st.integers(2, 40), chunks=st.lists(st.integers(0, 100), min_size=1, max_size=12),
       limit=st.one_of(st.none(), st.integers(1, 50)))  # fmt: skip
def test_every_row_is_taken_once_or_counted_lost(cap: int, chunks: list[int], limit: int | None) -> None:
    ring = TelemetryRing(cap)
    r = ring.reader()
    seen: list[int] = []
    written = 0
    for n in chunks:
        _write(ring, written, n)
        written += n
        first, rows, _lost = r.take(limit)
        got = _cycles(rows)
        assert got == list(range(first, first + len(got)))  # contiguous and ordered
        seen += got
    while r.pending():
        seen += _cycles(r.take()[1])
    assert seen == sorted(set(seen)) and len(seen) + r.lost == written
    assert not seen or seen[-1] == written - 1


def test_values_that_do_not_fit_are_clamped_not_raised() -> None:
    ring = TelemetryRing(4)
    r = ring.reader()
    row = list(synthetic_row(1, 0.0))
    row[2], row[21], row[25] = 1e300, 999, -3  # yd beyond float32, state beyond u8, stale negative
    ring.write_values(*row)
    arr = rows_to_array(r.take()[1])
    assert ring.bad_rows == 1
    assert math.isinf(arr["yd"][0]) and arr["state"][0] == 255 and arr["stale"][0] == 0
    with pytest.raises(TelemetryError, match="has 3 fields, expected 31"):
        ring.write_values(1, 2, 3)


def test_an_integer_no_float_holds_is_clamped_to_inf_not_raised() -> None:
    """10**400 in a float field: the packer fails part way through the slot; the row must still be clamped
    (+-inf, counted), never raised into the loop with the oldest row of the ring left half overwritten."""
    ring = TelemetryRing(2)
    r = ring.reader()
    _write(ring, 0, 1)
    row = list(synthetic_row(1, 1e-3))
    row[4] = 10**400  # y
    ring.write_values(*row)
    typed = TelemetryRow()
    typed.cycle, typed.t, typed.yd = 2, 2e-3, -(10**400)
    ring.write(typed)
    first, rows, lost = r.take()
    a = rows_to_array(rows)
    assert (first, a["cycle"].tolist(), lost, ring.bad_rows) == (1, [1, 2], 1, 2)
    assert a["y"][0] == math.inf and a["yd"][1] == -math.inf and a["t"][1] == 2e-3


def test_capacity_is_checked() -> None:
    with pytest.raises(TelemetryError, match="capacity"):
        TelemetryRing(1)


def test_row_field_count_matches_the_schema() -> None:
    assert len(synthetic_row(0, 0.0)) == N_FIELDS and ROW_SIZE == 126


def test_a_reader_from_the_start_sees_the_rows_already_written() -> None:
    from hild.telemetry.ring import TelemetryRing
    from hild.telemetry.schema import N_FIELDS, rows_to_array

    ring = TelemetryRing(8)
    for i in range(5):
        ring.write_values(i, *([0.0] * (N_FIELDS - 1)))
    _, rows, lost = ring.reader(from_start=True).take()
    assert list(rows_to_array(rows)["cycle"]) == [0, 1, 2, 3, 4] and lost == 0
    for i in range(5, 12):
        ring.write_values(i, *([0.0] * (N_FIELDS - 1)))
    _, rows, _ = ring.reader(from_start=True).take()
    assert list(rows_to_array(rows)["cycle"]) == list(range(4, 12))  # the 8 the ring still holds
    assert ring.reader().pending() == 0


def test_a_typed_row_packs_every_field_in_schema_order() -> None:
    ring = TelemetryRing(4)
    r = ring.reader()
    row = TelemetryRow()
    # A distinct value in every field, so that a field packed in the wrong place shows.
    ctrl = tuple(float(10 + i) for i in range(len(CONTROLLER_COLUMNS)))
    plain = [n for n in FIELD_NAMES if n not in CONTROLLER_COLUMNS]
    ints = ("cycle", "state", "fault", "overruns", "e2e_errors", "stale", "segment", "cycle_count")
    for i, name in enumerate(plain):
        setattr(row, name, i + 1 if name in ints else i + 0.5)
    row.enable = True
    row.controller = ctrl
    assert set(TelemetryRow.__slots__) == {*plain, "controller"}
    ring.write(row)
    ring.write_values(*row.values())
    a = rows_to_array(r.take()[1])
    assert a[0].tobytes() == a[1].tobytes()
    for name, value in zip(CONTROLLER_COLUMNS, ctrl, strict=True):
        assert a[name][0] == value
    assert a["enable"][0] == 1 and a["cycle"][0] == 1 and a["truth_y"][0] == plain.index("truth_y") + 0.5
    assert ring.bad_rows == 0


def test_a_typed_row_that_does_not_fit_is_clamped_and_a_short_controller_tuple_refused() -> None:
    ring = TelemetryRing(4)
    r = ring.reader()
    row = TelemetryRow()
    row.yd, row.state, row.stale = 1e300, 999, -3
    ring.write(row)
    a = rows_to_array(r.take()[1])
    assert ring.bad_rows == 1
    assert math.isinf(a["yd"][0]) and a["state"][0] == 255 and a["stale"][0] == 0
    assert np.isnan(a["y_hat"][0])  # no controller: its columns are NaN
    row = TelemetryRow()
    row.controller = (1.0, 2.0)
    with pytest.raises(TelemetryError, match="2 controller values, expected 10"):
        ring.write(row)
