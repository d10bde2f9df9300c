"""Ticker: deadline arithmetic, skip policy, overrun streak, sleep/spin split (fake clock only)."""

from __future__ import annotations

import gc
import tracemalloc

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hild.errors import ConfigError
from hild.host.loopstats import CycleRecorder
from hild.host.timing import DEFAULT_MARGIN_NS, Ticker, WaitStrategy
from tests.fakeclock import FakeClock
from tests.worker_support import hold_other_threads, release_other_threads

P = 1_000_000  # 1 kHz


def make(strategy: str = "sleep", clock: FakeClock | None = None, **kw: object) -> tuple[Ticker, FakeClock]:
    clock = clock or FakeClock()
    ticker = Ticker(P, strategy=strategy, clock=clock, sleep=clock.sleep, **kw)  # type: ignore[arg-type]
    return ticker, clock


def test_deadlines_are_absolute_and_exact_whatever_the_work() -> None:
    ticker, clock = make("sleep")
    ticker.start()
    origin = ticker.origin_ns
    assert origin == clock.now + P
    works = [0, 123_456, 999_999, 1, 500_000, 0, 777]
    for k, work in enumerate(works):
        tick = ticker.wait()
        assert tick.index == k
        assert tick.scheduled_ns == origin + k * P
        assert tick.lateness_ns == 0
        assert tick.woke_ns == tick.scheduled_ns
        assert tick.skipped == 0
        clock.advance(work)
    assert ticker.overruns == 0 and ticker.skipped == 0 and ticker.cycles == len(works)


def test_constant_oversleep_shows_as_lateness_and_does_not_drift() -> None:
    ticker, _ = make("sleep", FakeClock(oversleep_ns=50_000))
    ticker.start()
    origin = ticker.origin_ns
    first = ticker.wait()
    assert (first.lateness_ns, first.period_ns) == (50_000, P + 50_000)
    for k in range(1, 100):
        tick = ticker.wait()
        assert tick.scheduled_ns == origin + k * P  # the grid does not move with the late wake-ups
        assert tick.lateness_ns == 50_000
        assert tick.period_ns == P


def test_measured_period_and_compute_time() -> None:
    ticker, clock = make("sleep", FakeClock(oversleep_ns=0))
    ticker.start()
    ticker.wait()
    clock.advance(300_000)
    tick = ticker.wait()
    assert tick.compute_ns == 300_000
    assert tick.period_ns == P
    first = Ticker(P, strategy="sleep", clock=clock, sleep=clock.sleep)
    assert first.wait().compute_ns == 0  # the first cycle has no previous one


def test_overrun_skips_missed_deadlines_and_never_bursts() -> None:
    ticker, clock = make("sleep")
    ticker.start()
    origin = ticker.origin_ns
    for _ in range(4):
        ticker.wait()  # cycles 0..3
    clock.advance(2 * P + P // 2)  # cycle 3 runs 2.5 periods: ends at origin + 5.5 P
    tick = ticker.wait()
    assert tick.skipped == 2  # deadlines 4 and 5 passed
    assert tick.index == 6 and tick.scheduled_ns == origin + 6 * P
    assert tick.lateness_ns == 0  # it waited for deadline 6, it did not run at once
    assert (ticker.overruns, ticker.skipped, ticker.overrun_streak) == (1, 2, 1)
    nxt = ticker.wait()  # no catch-up: the next cycle is one period later
    assert (nxt.index, nxt.skipped, nxt.scheduled_ns) == (7, 0, origin + 7 * P)
    assert ticker.overrun_streak == 0 and ticker.cycles == 6


@pytest.mark.parametrize(
    ("over_ns", "overrun", "skipped", "lateness"),
    [(0, False, 0, 0), (1, True, 1, 0), (P, True, 1, 0), (P + 1, True, 2, 0)],
)
def test_overrun_boundaries(over_ns: int, overrun: bool, skipped: int, lateness: int) -> None:
    ticker, clock = make("sleep")
    ticker.start()
    ticker.wait()
    clock.advance(P + over_ns)  # end of cycle 0 at next deadline + over_ns
    tick = ticker.wait()
    assert ticker.overruns == int(overrun)
    assert tick.skipped == skipped
    assert tick.index == 1 + skipped
    assert tick.lateness_ns == lateness


def test_a_late_wake_up_that_eats_the_next_deadline_is_an_overrun() -> None:
    ticker, clock = make("sleep")
    ticker.start()
    ticker.wait()
    clock.oversleep_ns = 3 * P + 10  # the hypervisor takes the CPU for 3 periods during the sleep
    tick = ticker.wait()
    assert tick.index == 1 and tick.lateness_ns == 3 * P + 10
    clock.oversleep_ns = 0
    tick = ticker.wait()
    assert ticker.overruns == 1 and tick.skipped == 3 and tick.index == 5


def test_streak_counts_consecutive_overruns_and_resets() -> None:
    ticker, clock = make("sleep")
    ticker.start()
    ticker.wait()
    for expected in (1, 2, 3):
        clock.advance(P + P // 2)
        ticker.wait()
        assert ticker.overrun_streak == expected
    ticker.wait()  # a cycle in time
    assert (ticker.overrun_streak, ticker.max_overrun_streak, ticker.overruns) == (0, 3, 3)
    clock.advance(2 * P)
    ticker.wait()
    assert (ticker.overrun_streak, ticker.max_overrun_streak, ticker.overruns) == (1, 3, 4)
    ticker.start()
    assert (ticker.overrun_streak, ticker.max_overrun_streak, ticker.overruns, ticker.cycles) == (0, 0, 0, 0)


def test_sleep_spin_sleeps_until_deadline_minus_margin_then_spins() -> None:
    clock = FakeClock(read_cost_ns=100)
    ticker, _ = make("sleep+spin", clock, margin_ns=200_000)
    ticker.start()
    ticker.wait()
    clock.advance(300_000)
    due = ticker.next_deadline_ns
    reads0, sleeps0 = clock.reads, len(clock.sleeps)
    tick = ticker.wait()
    assert len(clock.sleeps) == sleeps0 + 1
    # the previous cycle woke at due - P, worked 300 µs, and one clock read (100 ns) ended it
    entry = due - P + 300_000 + 100
    assert round(clock.sleeps[-1] * 1e9) == due - 200_000 - entry
    spin_reads = clock.reads - reads0 - 1
    assert spin_reads == 200_000 // 100  # the margin is spun away in clock reads
    assert tick.lateness_ns == 0 and tick.woke_ns == due


def test_sleep_spin_does_not_sleep_when_inside_the_margin() -> None:
    clock = FakeClock(read_cost_ns=100)
    ticker, _ = make("sleep+spin", clock, margin_ns=200_000)
    ticker.start()
    ticker.wait()
    n = len(clock.sleeps)
    clock.advance(P - 150_000)  # 150 µs left: less than the margin
    tick = ticker.wait()
    assert len(clock.sleeps) == n
    assert 0 <= tick.lateness_ns < 100


def test_spin_never_sleeps_and_sleep_never_spins() -> None:
    clock = FakeClock(read_cost_ns=60)
    ticker, _ = make("spin", clock)
    ticker.start()
    for _ in range(5):
        assert 0 <= ticker.wait().lateness_ns < 60
    assert clock.sleep_calls == 0
    clock = FakeClock(read_cost_ns=60, oversleep_ns=40_000)
    ticker, _ = make("sleep", clock)
    ticker.start()
    reads = clock.reads
    for _ in range(5):
        ticker.wait()
    assert clock.reads - reads == 10  # one read at the cycle end, one after the sleep
    assert clock.sleep_calls == 5


def test_sleep_that_returns_early_is_repeated_until_the_deadline() -> None:
    clock = FakeClock()
    asked: list[float] = []

    def half_sleep(seconds: float) -> None:  # a sleep cut short (a signal), down to 1 ns
        asked.append(seconds)
        clock.advance(max(1, round(seconds * 0.5e9)))

    ticker = Ticker(P, strategy="sleep", clock=clock, sleep=half_sleep)
    ticker.start()
    tick = ticker.wait()
    assert tick.lateness_ns == 0
    assert len(asked) > 2 and all(s > 0 for s in asked)


@given(
    works=st.lists(st.integers(min_value=0, max_value=5 * P), min_size=1, max_size=60),
    strategy=st.sampled_from(list(WaitStrategy)),
)
@settings(max_examples=60, deadline=None)
def test_policy_invariants(works: list[int], strategy: WaitStrategy) -> None:
    """On the grid, never early, skips = deadlines missed, and cycles + skipped = last index + 1."""
    ticker, clock = make(strategy.value, FakeClock(read_cost_ns=50), margin_ns=100_000)
    ticker.start()
    origin = ticker.origin_ns
    previous = -1
    for work in works:
        tick = ticker.wait()
        assert (tick.scheduled_ns - origin) % P == 0
        assert tick.index == (tick.scheduled_ns - origin) // P
        assert tick.index == previous + 1 + tick.skipped
        assert tick.lateness_ns >= 0
        previous = tick.index
        clock.advance(work)
    assert ticker.cycles + ticker.skipped == previous + 1
    assert ticker.max_overrun_streak <= ticker.overruns <= ticker.skipped


def test_configuration_errors_name_the_value() -> None:
    with pytest.raises(ConfigError, match="period_ns"):
        Ticker(0)
    with pytest.raises(ConfigError, match=r"margin_ns .*period_ns=1000000.*1000000"):
        Ticker(P, margin_ns=P)
    with pytest.raises(ConfigError, match="'busy'"):
        Ticker(P, strategy="busy")
    with pytest.raises(ConfigError, match="rate_hz"):
        Ticker.from_rate(0)
    assert Ticker.from_rate(2000).period_ns == 500_000
    assert Ticker(P).margin_ns == DEFAULT_MARGIN_NS and Ticker(P).strategy is WaitStrategy.SLEEP_SPIN


def test_recorder_gets_every_cycle_and_the_last_compute_on_stop() -> None:
    rec = CycleRecorder(16)
    ticker, clock = make("sleep", FakeClock(oversleep_ns=7_000), recorder=rec)
    ticker.start()
    for work in (100_000, 200_000, 300_000):
        ticker.wait()
        clock.advance(work)
    ticker.stop()
    assert rec.lateness() == [7_000, 7_000, 7_000]
    assert rec.compute() == [100_000, 200_000, 300_000]
    assert rec.periods() == [P + 7_000, P, P]


def test_the_loop_does_not_grow_the_heap() -> None:
    """20k cycles through the ticker and the recorder leave no net allocation (no growing container)."""
    rec = CycleRecorder(1024)
    clock = FakeClock(read_cost_ns=50, keep_sleeps=False)
    ticker, _ = make("sleep+spin", clock, margin_ns=1_000, recorder=rec)
    ticker.start()
    for _ in range(200):
        ticker.wait()
    was_enabled = gc.isenabled()
    gc.disable()
    held = hold_other_threads()  # the counts are the process's: no other thread's objects in them
    tracemalloc.start()
    try:
        gen0 = gc.get_count()[0]
        before = tracemalloc.get_traced_memory()[0]
        for _ in range(20_000):
            ticker.wait()
            clock.advance(10_000)
        grown = tracemalloc.get_traced_memory()[0] - before
        assert gc.get_count()[0] - gen0 <= 0  # no GC-tracked object survives a cycle
    finally:
        tracemalloc.stop()
        release_other_threads(held)
        if was_enabled:
            gc.enable()
    assert grown < 1024, f"heap grew by {grown} B over 20k cycles"
