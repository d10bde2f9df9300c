"""The paced runners: Pacer on an injected clock, EmulatorThread on a fake clock and, briefly, the real one."""

from __future__ import annotations

import threading
import time
from collections import Counter

import pytest

from hild.scenario import Scenario
from sim_target.errors import SimConfigError, SimOperationError
from sim_target.runner import EmulatorThread, Pacer
from tests.emu_support import MS, US, LockStep


class FakeTime:
    """A clock that advances ``tick_ns`` per reading and by the requested time per sleep; it sets ``reached``
    once it passes ``until_ns``. ``late`` maps a sleep's index to extra ns of oversleep."""

    def __init__(self, tick_ns: int = 2 * US, until_ns: int = 10**18, late: dict[int, int] | None = None) -> None:
        self.t = 0
        self.tick = tick_ns
        self.until = until_ns
        self.late = late or {}
        self.sleeps: list[float] = []
        self.reached = threading.Event()

    def clock(self) -> int:
        self.t += self.tick
        if self.t >= self.until:
            self.reached.set()
        return self.t

    def sleep(self, seconds: float) -> None:
        self.t += round(seconds * 1e9) + self.late.get(len(self.sleeps), 0)
        self.sleeps.append(seconds)


def test_pacer_sleeps_to_the_margin_then_spins_to_the_deadline() -> None:
    fake = FakeTime(tick_ns=1 * US)
    pacer = Pacer(500 * US, fake.clock, fake.sleep, spin_margin_ns=200 * US)
    pacer.start(1 * MS)
    woke = pacer.wait()
    assert fake.sleeps == [pytest.approx((1 * MS - 1 * US - 200 * US) * 1e-9)]
    assert 1 * MS <= woke <= 1 * MS + 1 * US
    assert pacer.deadline == 1 * MS + 500 * US
    woke = pacer.wait()
    assert 1500 * US <= woke <= 1501 * US
    assert pacer.cycles == 2 and pacer.skipped == 0


def test_pacer_skips_missed_deadlines_and_stays_on_its_grid() -> None:
    fake = FakeTime(tick_ns=1 * US, late={0: 1_300 * US})  # the first sleep overshoots by 1.3 ms
    pacer = Pacer(500 * US, fake.clock, fake.sleep, spin_margin_ns=200 * US)
    pacer.start(0)
    pacer.wait()
    woke = pacer.wait()  # deadline 0.5 ms, woken ~1.6 ms
    assert woke > 1500 * US
    assert pacer.skipped == 2  # the deadlines at 1.0 and 1.5 ms
    assert pacer.deadline == 2 * MS
    assert pacer.late_max_ns >= 1_100 * US


def test_pacer_never_sleeps_for_less_than_the_margin() -> None:
    fake = FakeTime(tick_ns=50 * US)
    pacer = Pacer(250 * US, fake.clock, fake.sleep, spin_margin_ns=200 * US)
    pacer.start(0)
    for _ in range(20):
        pacer.wait()
    assert all(s > 0 for s in fake.sleeps)  # no sleep(0) to yield
    assert all(s * 1e9 <= 250 * US - 200 * US for s in fake.sleeps)


@pytest.mark.parametrize(("period", "margin"), [(0, 0), (-5, 0), (1000, -1)])
def test_pacer_arguments_are_checked(period: int, margin: int) -> None:
    with pytest.raises(SimConfigError, match="pacer"):
        Pacer(period, time.monotonic_ns, time.sleep, margin)


def test_thread_steps_at_the_integration_rate_on_an_injected_clock(realistic: Scenario) -> None:
    fake = FakeTime(until_ns=200 * MS)
    with LockStep(realistic, monitor=True) as rig:
        runner = EmulatorThread(rig.emulator, fake.clock, sleep=fake.sleep)
        runner.start()
        assert fake.reached.wait(30.0)
        runner.stop()
        runner.stop()  # idempotent
        assert not runner.running and runner.error is None
        emu = rig.emulator
        counts = Counter(m.arbitration_id for m in rig.frames())
        assert emu.origin_ns is not None
        last_ms = (emu.truth.t_ns - emu.origin_ns) // MS
        assert counts[0x110] == counts[0x111] == last_ms + 1
        assert counts[0x120] == last_ms // 10 + 1
        assert runner.pacer.skipped == 0
        # one step per 0.5 ms deadline: every step integrated one grid step
        assert abs(emu.summary()["integration_steps"] - (runner.pacer.cycles - 1)) <= 1
        assert runner.cpu_s > 0.0


def test_thread_start_stop_rules(realistic: Scenario) -> None:
    with LockStep(realistic) as rig:
        runner = EmulatorThread(rig.emulator, FakeTime().clock, sleep=FakeTime().sleep)
        runner.stop()  # before start: nothing to do
        with pytest.raises(SimConfigError, match="rate = 0"):
            EmulatorThread(rig.emulator, rate=0)
        fake = FakeTime(until_ns=5 * MS)
        runner = EmulatorThread(rig.emulator, fake.clock, sleep=fake.sleep)
        with runner:
            with pytest.raises(SimOperationError, match="already started"):
                runner.start()
            assert fake.reached.wait(30.0)
        assert not runner.running


def test_an_error_in_the_thread_is_kept_not_lost(realistic: Scenario) -> None:
    with LockStep(realistic) as rig:

        def broken(now_ns: int) -> None:
            raise ZeroDivisionError("boom")

        rig.emulator.step = broken  # type: ignore[method-assign]
        fake = FakeTime()
        runner = EmulatorThread(rig.emulator, fake.clock, sleep=fake.sleep)
        runner.start()
        runner._thread.join(30.0)
        assert isinstance(runner.error, ZeroDivisionError)
        runner.stop()


def test_thread_on_the_real_clock_feeds_the_daemon_driver(realistic: Scenario) -> None:
    with LockStep(realistic) as rig:
        runner = EmulatorThread(rig.emulator)  # time.monotonic_ns, time.sleep
        runner.start()
        received = 0
        deadline = time.monotonic() + 0.3
        while time.monotonic() < deadline:
            time.sleep(0.002)
            received += rig.driver.read(time.monotonic_ns()).frames
        runner.stop()
        assert runner.error is None
    assert received > 200  # ~2.1 frames per ms; the VM may steal some time
