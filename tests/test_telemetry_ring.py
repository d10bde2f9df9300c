"""The ring: rows in order, wrap, loss counting, clamping, and a reader in another process."""

from __future__ import annotations

import math
import subprocess
import sys
import textwrap

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hild.telemetry.errors import TelemetryError
from hild.telemetry.ring import TelemetryRing
from hild.telemetry.schema import N_FIELDS, ROW_SIZE, rows_to_array
from hild.telemetry.synthetic import synthetic_row


def _write(ring: TelemetryRing, start: int, n: int) -> None:
    for c in range(start, start + n):
        ring.write(*synthetic_row(c, c * 1e-3))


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
    ring.write(*row)
    arr = rows_to_array(r.take()[1])
    assert ring.bad_rows == 1
    assert math.isinf(arr["yd"][0]) and arr["state"][0] == 255 and arr["stale"][0] == 0
    with pytest.raises(TelemetryError, match="has 3 fields, expected 27"):
        ring.write(1, 2, 3)


def test_capacity_and_buffer_are_checked() -> None:
    with pytest.raises(TelemetryError, match="capacity"):
        TelemetryRing(1)
    with pytest.raises(TelemetryError, match="need"):
        TelemetryRing(10, bytearray(100))


def test_a_reader_in_another_process_gets_every_row_of_a_shared_ring() -> None:
    ring = TelemetryRing.create_shared(64)
    try:
        reader = TelemetryRing.attach(str(ring.name))
        code = textwrap.dedent(f"""
            import sys, time
            from multiprocessing import shared_memory, resource_tracker
            from hild.telemetry.ring import TelemetryRing, buffer_size
            from hild.telemetry.synthetic import synthetic_row
            shm = shared_memory.SharedMemory(name={ring.name!r})
            resource_tracker.unregister(shm._name, "shared_memory")
            ring = TelemetryRing(64, shm.buf)
            for c in range(3000):
                ring.write(*synthetic_row(c, c * 1e-3))
                if c % 16 == 0:
                    time.sleep(0.0005)
            del ring
            shm.close()
        """)  # fmt: skip
        writer = subprocess.Popen([sys.executable, "-c", code])
        seen: list[int] = []
        try:
            while writer.poll() is None:
                seen += _cycles(reader.take()[1])
            seen += _cycles(reader.take()[1])
        finally:
            if writer.poll() is None:
                writer.kill()
            writer.wait()
        assert writer.returncode == 0
        assert np.all(np.diff(seen) > 0)  # never a torn or repeated row, always in order
        assert len(seen) + reader.lost == 3000 and seen[-1] == 2999
        reader.close()
    finally:
        ring.close()
        ring.unlink()


def test_attach_refuses_a_missing_segment() -> None:
    with pytest.raises(TelemetryError, match="does not exist"):
        TelemetryRing.attach("hild-no-such-ring")


def test_row_field_count_matches_the_schema() -> None:
    assert len(synthetic_row(0, 0.0)) == N_FIELDS and ROW_SIZE == 108
