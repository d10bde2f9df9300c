"""The paced runners: their Ticker and EmulatorThread on an injected clock and, briefly, on the real one."""

from __future__ import annotations

import itertools
import threading
import time
from collections import Counter
from typing import Any

import pytest

from hild.model.scenario import Scenario
from sim_target.emulator import Emulator
from sim_target.errors import SimConfigError, SimOperationError
from sim_target.runner import EmulatorThread, make_ticker, run_paced
from tests.emu_support import MS, PROTOCOL, US, LockStep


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


def test_ticker_of_a_runner_sleeps_to_the_margin_then_spins() -> None:
    fake = FakeTime(tick_ns=1 * US)
    ticker = make_ticker(2000.0, fake.clock, fake.sleep, "sleep+spin", 200e-6)
    ticker.start(1 * MS)
    tick = ticker.wait()
    assert fake.sleeps == [pytest.approx((1 * MS - 2 * US - 200 * US) * 1e-9)]
    assert 1 * MS <= tick.woke_ns <= 1 * MS + 1 * US
    assert 1500 * US <= ticker.wait().woke_ns <= 1501 * US
    assert all(s > 0 for s in fake.sleeps)  # never sleep(0) to yield


def test_ticker_of_a_runner_that_only_sleeps() -> None:
    fake = FakeTime(tick_ns=1 * US)
    ticker = make_ticker(1000.0, fake.clock, fake.sleep, "sleep")
    ticker.start(1 * MS)
    ticker.wait()
    assert fake.sleeps == [pytest.approx((1 * MS - 2 * US) * 1e-9)]


@pytest.mark.parametrize(
    ("kwargs", "named"),
    [
        ({"rate": 0.0}, "rate = 0.0"),
        ({"rate": True}, "rate = True"),
        ({"wait": "spin"}, "wait = 'spin'"),
        ({"rate": 10_000.0, "spin_margin": 200e-6}, "spin_margin = 0.0002 s"),
        ({"spin_margin": -1e-6}, "spin_margin = -1e-06 s"),
    ],
)
def test_runner_arguments_name_the_bad_one(kwargs: dict[str, Any], named: str) -> None:
    args: dict[str, Any] = {"rate": 2000.0, "clock": time.monotonic_ns, **kwargs}
    with pytest.raises(SimConfigError, match=named.replace("(", r"\(")):
        make_ticker(**args)


def test_a_late_wake_skips_deadlines_and_the_plant_integrates_the_gap(realistic: Scenario) -> None:
    fake = FakeTime(tick_ns=1 * US, late={3: 3 * MS})  # one sleep overshoots by 3 ms
    with LockStep(realistic) as rig:
        ticker = make_ticker(2000.0, fake.clock, fake.sleep)
        ticker.start(1 * MS)
        run_paced(rig.emulator, ticker, lambda: False, until_ns=20 * MS)
        assert ticker.skipped >= 5 and ticker.overruns == 1
        emu = rig.emulator
        assert emu.origin_ns is not None and emu.truth.t_ns >= 20 * MS - 500 * US
        # every grid step since the start was integrated, although fewer steps were called
        assert emu.integration_steps == (emu.truth.t_ns - emu.origin_ns) // (500 * US)
        assert emu.stats.steps < emu.integration_steps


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
        assert runner.ticker.skipped == 0
        # one step per 0.5 ms deadline: every step integrated one grid step
        assert abs(emu.integration_steps - (runner.ticker.cycles - 1)) <= 1
        assert runner.cpu_s > 0.0


def test_thread_start_stop_rules(realistic: Scenario) -> None:
    with LockStep(realistic) as rig:
        runner = EmulatorThread(rig.emulator, FakeTime().clock, sleep=FakeTime().sleep)
        runner.stop()  # before start: nothing to do
        with pytest.raises(SimConfigError, match="rate = 0"):
            EmulatorThread(rig.emulator, rate=0)
        with pytest.raises(SimConfigError, match="wait = 'spin'"):
            EmulatorThread(rig.emulator, wait="spin")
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
        runner.join(30.0)
        assert isinstance(runner.error, ZeroDivisionError) and not runner.running
        runner.stop()


def test_thread_on_the_real_clock_feeds_the_daemon_driver(realistic: Scenario) -> None:
    with LockStep(realistic) as rig:
        runner = EmulatorThread(rig.emulator)  # time.monotonic_ns, time.sleep
        runner.start()
        received = 0
        deadline = time.monotonic() + 10.0  # ~0.1 s normally; the VM may stall a thread for a while
        while received < 200 and time.monotonic() < deadline:
            time.sleep(0.002)
            m = rig.driver.read(time.monotonic_ns())
            received += m.frames
        runner.stop()
        assert runner.error is None and not runner.running
    assert received >= 200 and m.position.valid and m.pressure.valid


class StampingBus:
    """Passes frames on to a bus and notes the fake clock's time at every position frame sent."""

    def __init__(self, bus: Any, fake: FakeTime) -> None:
        self.bus, self.fake, self.recv = bus, fake, bus.recv
        self.sent_at: list[int] = []

    def send(self, msg: Any, timeout: float | None = None) -> None:
        self.bus.send(msg, timeout)
        if msg.arbitration_id == 0x110:
            self.sent_at.append(self.fake.t)


def test_frames_keep_their_period_when_later_wakes_come_closer_to_their_deadline(realistic: Scenario) -> None:
    # the first wake is 30 us late, the later ones about 1 us: the emulator steps on the deadlines, so each
    # position frame goes out at the step of its own instant (1 ms apart), none half a step later
    fake = FakeTime(tick_ns=1 * US, late={0: 230 * US})  # past the 200 us spin margin: 30 us late
    with LockStep(realistic) as rig:
        stamping = StampingBus(rig.bus, fake)
        emu = Emulator(realistic, stamping, PROTOCOL)  # type: ignore[arg-type]
        ticker = make_ticker(2000.0, fake.clock, fake.sleep)
        ticker.start(1 * MS)
        run_paced(emu, ticker, lambda: False, until_ns=50 * MS)
    periods = [b - a for a, b in itertools.pairwise(stamping.sent_at)]
    assert len(periods) >= 45
    assert periods[0] == pytest.approx(1 * MS - 30 * US, abs=5 * US)  # the first frame went out with the late wake
    assert all(abs(p - 1 * MS) <= 5 * US for p in periods[1:]), sorted(set(periods))
