"""Real-time set-up: every step reported, none fatal; the real calls where the kernel allows them."""

from __future__ import annotations

import errno
import os
import threading
from collections.abc import Callable
from typing import TypeVar

import pytest

from hild.errors import ConfigError
from hild.host.rt import (
    MCL_CURRENT,
    MCL_FUTURE,
    LinuxSyscalls,
    RtRequest,
    StepStatus,
    apply_realtime,
    default_syscalls,
    lock_memory,
    off_loop_cpus,
    set_affinity,
    set_sched_fifo,
    set_sched_other,
    set_timer_slack,
)

T = TypeVar("T")


class FakeSyscalls:
    """Records calls; the names in ``refuse`` raise EPERM like an unprivileged process gets."""

    def __init__(self, refuse: frozenset[str] = frozenset(), slack_readback: int | None = None) -> None:
        self.refuse = refuse
        self.calls: list[tuple[str, object]] = []
        self.slack = 50_000
        self.slack_readback = slack_readback
        self.mask = {0, 1, 2, 3}

    def _do(self, name: str, arg: object) -> None:
        self.calls.append((name, arg))
        if name in self.refuse:
            raise PermissionError(errno.EPERM, os.strerror(errno.EPERM))

    def sched_setscheduler(self, policy: int, priority: int) -> None:
        self._do("sched_setscheduler", (policy, priority))

    def sched_setaffinity(self, cpus: set[int]) -> None:
        self._do("sched_setaffinity", cpus)
        self.mask = set(cpus)

    def sched_getaffinity(self) -> set[int]:
        return set(self.mask)

    def mlockall(self, flags: int) -> None:
        self._do("mlockall", flags)

    def set_timer_slack(self, ns: int) -> None:
        self._do("set_timer_slack", ns)
        self.slack = ns

    def get_timer_slack(self) -> int:
        return self.slack if self.slack_readback is None else self.slack_readback


def test_everything_applied_in_order() -> None:
    calls = FakeSyscalls()
    setup = apply_realtime(RtRequest(fifo_priority=70, cpus=(1,)), calls)
    assert [s.name for s in setup.steps] == ["mlockall", "affinity", "timer_slack", "sched_fifo"]
    assert all(s.status is StepStatus.APPLIED for s in setup.steps)
    assert setup.fifo
    assert calls.calls == [
        ("mlockall", MCL_CURRENT | MCL_FUTURE),
        ("sched_setaffinity", {1}),
        ("set_timer_slack", 1),
        ("sched_setscheduler", (os.SCHED_FIFO | os.SCHED_RESET_ON_FORK, 70)),
    ]


def test_refusals_are_reported_with_a_hint_and_never_raised() -> None:
    calls = FakeSyscalls(refuse=frozenset({"sched_setscheduler", "mlockall"}))
    setup = apply_realtime(RtRequest(fifo_priority=50), calls)
    assert not setup.fifo
    fifo = setup.step("sched_fifo")
    assert fifo.status is StepStatus.REFUSED
    assert "Operation not permitted" in fifo.detail and "LimitRTPRIO=50" in fifo.detail
    assert "LimitMEMLOCK=infinity" in setup.step("mlockall").detail
    assert setup.step("timer_slack").applied  # the others still happen
    text = setup.format()
    assert "sched_fifo   refused" in text and "timer_slack  applied" in text


def test_skipped_steps_and_unsupported_platform() -> None:
    calls = FakeSyscalls()
    setup = apply_realtime(RtRequest(fifo_priority=None, lock_memory=False, timer_slack_ns=None), calls)
    assert {s.status for s in setup.steps} == {StepStatus.SKIPPED}
    assert calls.calls == []
    for step in (
        set_sched_fifo(10, None),
        set_affinity([0], None),
        lock_memory(None),
        set_timer_slack(1, None),
    ):
        assert step.status is StepStatus.UNSUPPORTED
    assert set_sched_other(None).status is StepStatus.UNSUPPORTED


def test_timer_slack_that_does_not_read_back_is_refused() -> None:
    step = set_timer_slack(1, FakeSyscalls(slack_readback=50_000))
    assert step.status is StepStatus.REFUSED and "50000 ns" in step.detail


def test_request_validation_names_the_key() -> None:
    with pytest.raises(ConfigError, match=r"fifo_priority.*100"):
        RtRequest(fifo_priority=100)
    with pytest.raises(ConfigError, match="cpus"):
        RtRequest(cpus=())
    with pytest.raises(ConfigError, match="cpus"):
        RtRequest(cpus=(-1,))
    with pytest.raises(ConfigError, match="timer_slack_ns"):
        RtRequest(timer_slack_ns=0)
    assert "MCL_ONFAULT" in lock_memory(FakeSyscalls(), on_fault=True).requested


needs_linux = pytest.mark.skipif(
    default_syscalls() is None, reason="no sched_setscheduler/prctl on this platform"
)


def _in_thread(fn: Callable[[], T]) -> T:
    """Run ``fn`` in a thread of its own (policy and slack are per thread) and return its result."""
    out: list[T] = []
    t = threading.Thread(target=lambda: out.append(fn()))
    t.start()
    t.join()
    return out[0]


@needs_linux
def test_real_timer_slack_round_trip() -> None:
    def run() -> tuple[int, int, StepStatus]:
        calls = LinuxSyscalls()
        before = calls.get_timer_slack()
        step = set_timer_slack(1, calls)
        return before, calls.get_timer_slack(), step.status

    before, after, status = _in_thread(run)
    assert status is StepStatus.APPLIED and after == 1 and before >= 1


@needs_linux
def test_real_sched_fifo_in_a_thread_of_its_own() -> None:
    def run() -> tuple[StepStatus, str, int, int]:
        calls = LinuxSyscalls()
        step = set_sched_fifo(10, calls)
        policy = os.sched_getscheduler(0) & ~os.SCHED_RESET_ON_FORK
        seen: list[int] = []
        child = threading.Thread(target=lambda: seen.append(os.sched_getscheduler(0)))
        child.start()
        child.join()
        set_sched_other(calls)
        return step.status, step.detail, policy, seen[0]

    status, detail, policy, child_policy = _in_thread(run)
    if status is StepStatus.REFUSED:
        pytest.skip(f"SCHED_FIFO refused here: {detail}")
    assert policy == os.SCHED_FIFO
    assert child_policy == os.SCHED_OTHER  # SCHED_RESET_ON_FORK: threads started later are not RT


@needs_linux
def test_real_affinity_to_the_cpus_we_have() -> None:
    cpus = sorted(os.sched_getaffinity(0))
    step = _in_thread(lambda: set_affinity(cpus, LinuxSyscalls()))
    assert step.status is StepStatus.APPLIED
    bad = _in_thread(lambda: set_affinity([4096], LinuxSyscalls()))
    assert bad.status is StepStatus.REFUSED


def test_threads_started_off_the_loop_cpus_get_the_others_and_the_loop_goes_back() -> None:
    calls = FakeSyscalls()
    setup = apply_realtime(RtRequest(cpus=(1,)), calls)
    assert setup.loop_cpus == {1} and setup.other_cpus == {0, 2, 3}
    with off_loop_cpus(setup, calls):
        assert calls.mask == {0, 2, 3}  # what a thread started here inherits
    assert calls.mask == {1}
    # not pinned, or pinned to every CPU there is: nothing to move
    for unpinned in (apply_realtime(RtRequest(), calls), apply_realtime(RtRequest(cpus=(0, 1, 2, 3)), calls)):
        before = list(calls.calls)
        with off_loop_cpus(unpinned, calls):
            pass
        assert calls.calls == before


def test_a_refused_move_is_logged_and_the_block_still_runs(caplog: pytest.LogCaptureFixture) -> None:
    calls = FakeSyscalls()
    setup = apply_realtime(RtRequest(cpus=(1,)), calls)
    calls.refuse = frozenset({"sched_setaffinity"})
    ran = False
    with off_loop_cpus(setup, calls):
        ran = True
    assert ran and calls.mask == {1}
    assert "threads started now share the loop's CPUs [1]" in caplog.text


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="needs two CPUs to keep one for the loop")
def test_on_linux_a_thread_started_off_the_loop_cpus_runs_elsewhere() -> None:
    import threading

    cpus = sorted(os.sched_getaffinity(0))
    seen: dict[str, set[int]] = {}

    def loop_thread() -> None:
        request = RtRequest(fifo_priority=None, cpus=(cpus[-1],), lock_memory=False, timer_slack_ns=None)
        setup = apply_realtime(request, LinuxSyscalls())
        with off_loop_cpus(setup):
            worker = threading.Thread(target=lambda: seen.setdefault("worker", os.sched_getaffinity(0)))
            worker.start()
        worker.join()
        seen["loop"] = os.sched_getaffinity(0)

    t = threading.Thread(target=loop_thread)
    t.start()
    t.join()
    assert seen["loop"] == {cpus[-1]}
    assert seen["worker"] == set(cpus[:-1])
