"""CycleRecorder rings and nearest-rank percentiles."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from hild.errors import ConfigError
from hild.host.loopstats import CycleRecorder, count_above, percentiles


def test_percentiles_of_1_to_1000() -> None:
    p = percentiles(list(range(1000, 0, -1)))
    assert (p.count, p.p50, p.p90, p.p99, p.p999, p.max) == (1000, 500, 900, 990, 999, 1000)
    assert p.mean == pytest.approx(500.5)
    assert p.scaled(1e-3)["p99"] == pytest.approx(0.99)


def test_percentiles_of_nothing_and_of_one() -> None:
    assert percentiles([]).count == 0 and percentiles([]).max == 0
    one = percentiles([42])
    assert (one.p50, one.p999, one.max) == (42, 42, 42)


@given(st.lists(st.integers(min_value=-(10**9), max_value=10**9), min_size=1, max_size=300))
def test_percentiles_are_observed_ordered_and_nearest_rank(values: list[int]) -> None:
    p = percentiles(values)
    assert p.p50 <= p.p90 <= p.p99 <= p.p999 <= p.max == max(values)
    for q, got in ((0.5, p.p50), (0.9, p.p90), (0.99, p.p99), (0.999, p.p999)):
        assert got in values
        # nearest rank: the smallest value with at least q*n samples at or below it
        need = math.ceil(q * len(values))
        assert sum(v <= got for v in values) >= need
        assert sum(v < got for v in values) < need


def test_ring_keeps_the_most_recent_window_in_order() -> None:
    rec = CycleRecorder(4)
    for i in range(10):
        rec.record(lateness_ns=i, period_ns=1000 + i, previous_compute_ns=100 + i)
    assert rec.count == 10
    assert rec.lateness() == [6, 7, 8, 9]
    assert rec.periods() == [1006, 1007, 1008, 1009]
    # compute of cycle k arrives with cycle k+1 (value 100 + k + 1 here): cycle 9's is still open
    assert rec.compute_count == 9
    assert rec.compute() == [106, 107, 108, 109]  # cycles 5..8
    rec.record_last_compute(555)
    assert rec.compute() == [107, 108, 109, 555]  # cycles 6..9, aligned with lateness() again


def test_work_spans_share_the_cycle_slot_and_window() -> None:
    rec = CycleRecorder(4)
    rec.record_work(7, 7)  # before any cycle: nowhere to put it
    assert rec.work_count == 0 and rec.work() == []
    for i in range(6):
        rec.record(lateness_ns=i, period_ns=1000, previous_compute_ns=0)
        if i != 4:  # cycle 4 ends before its work is recorded: its slot keeps the older value
            rec.record_work(work_ns=10 * i + 1, plant_ns=i)
    assert rec.work_count == 6
    assert rec.work() == [21, 31, 1, 51]  # cycles 2..5 (4 still holds cycle 0's), aligned with lateness()
    assert rec.lateness() == [2, 3, 4, 5]
    assert rec.plant() == [2, 3, 0, 5]
    rec.reset()
    assert rec.work() == [] and rec.plant() == []


def test_ring_compute_after_stop_covers_every_cycle() -> None:
    rec = CycleRecorder(8)
    for i in range(5):
        rec.record(0, 0, 10 * i)
    rec.record_last_compute(99)
    assert rec.compute() == [10, 20, 30, 40, 99]


def test_summary_counts_late_cycles_per_10k_and_overall_max() -> None:
    rec = CycleRecorder(1000)
    for i in range(2000):
        rec.record(lateness_ns=150_000 if i % 100 == 0 else 1_000, period_ns=1_000_000, previous_compute_ns=0)
    rec.record(0, 0, 0)
    s = rec.summary()
    assert s.cycles == 2001 and s.window == 1000
    # the window holds records 1001..2000: of them 1100, 1200, ..., 1900 are late
    assert s.late_per_10k == pytest.approx(1e4 * 9 / 1000)
    assert s.max_lateness_ns == 150_000 and s.late_threshold_ns == 100_000
    assert rec.late_count == 20  # the running counter covers the whole run, not only the window
    assert rec.summary(late_threshold_ns=200_000).late_per_10k == 0.0


def test_running_maxima_without_a_summary() -> None:
    rec = CycleRecorder(2, late_threshold_ns=50)
    for late, comp in ((10, 0), (40, 700), (30, 900), (60, 5)):
        rec.record(late, 1000, comp)
    assert (rec.max_lateness_ns, rec.late_count, rec.max_compute_ns) == (60, 1, 900)
    rec.record_last_compute(1200)
    assert rec.summary().max_compute_ns == 1200
    with pytest.raises(ConfigError, match="late_threshold_ns"):
        CycleRecorder(4, late_threshold_ns=-1)


def test_reset_and_validation() -> None:
    rec = CycleRecorder(3)
    rec.record(5, 5, 5)
    rec.reset()
    assert rec.lateness() == [] and rec.summary().lateness.count == 0
    with pytest.raises(ConfigError, match="capacity"):
        CycleRecorder(0)
    assert count_above([1, 2, 3], 2) == 1
