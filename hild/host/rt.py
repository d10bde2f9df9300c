"""Real-time set-up of the loop thread: SCHED_FIFO, CPU affinity, locked memory, timer slack.

Every step is tried, reported as a :class:`RtStep` and never fatal: a host that refuses one (no privilege, no
such CPU, not Linux) still runs the loop, only with worse timing, and the report says which step and why.
What the host itself lacks (PREEMPT_RT, governor, isolated CPUs, RT throttling, limits) is
:mod:`hild.host.hostcheck`'s job.

Scheduling and timer slack apply to the **calling thread**: call :func:`apply_realtime` from the loop thread.
SCHED_FIFO is set with ``SCHED_RESET_ON_FORK`` so threads started later (a zenoh runtime, a logging thread)
run under the normal policy and never compete with the loop at its priority. The CPU affinity, by contrast, is
inherited by threads started later: start them inside :func:`off_loop_cpus`, which gives them the CPUs the
process had, less the loop's (with ``cpus = [1]`` on an isolated CPU, zenoh's runtime threads would otherwise
all run on the loop's CPU).
Locked memory (``mlockall``) is process-wide.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
import os
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from enum import StrEnum
from typing import Protocol

from hild.errors import ConfigError

log = logging.getLogger(__name__)

PR_SET_TIMERSLACK = 29
PR_GET_TIMERSLACK = 30
MCL_CURRENT = 1
MCL_FUTURE = 2
MCL_ONFAULT = 4


class StepStatus(StrEnum):
    """Outcome of one set-up step."""

    APPLIED = "applied"
    REFUSED = "refused"  # the kernel said no (privilege, limit, invalid CPU)
    SKIPPED = "skipped"  # not requested
    UNSUPPORTED = "unsupported"  # this platform has no such call


@dataclass(frozen=True)
class RtStep:
    """One step of the set-up: its name, what was asked, the outcome and why."""

    name: str
    requested: str
    status: StepStatus
    detail: str = ""

    @property
    def applied(self) -> bool:
        return self.status is StepStatus.APPLIED


@dataclass(frozen=True)
class RtRequest:
    """What to ask of the kernel for the loop thread.

    Attributes
    ----------
    fifo_priority : int or None
        SCHED_FIFO priority in [1, 99]; ``None`` keeps the normal policy.
    cpus : tuple of int or None
        CPUs the loop thread may run on; ``None`` leaves the affinity alone.
    lock_memory : bool
        ``mlockall(MCL_CURRENT | MCL_FUTURE)`` so no page of the process is swapped out or faulted in lazily.
    timer_slack_ns : int or None
        Timer slack of the thread [ns]; 1 makes sleeps end as asked (the kernel's default is 50 µs).
        ``None`` leaves it.
    """

    fifo_priority: int | None = 50
    cpus: tuple[int, ...] | None = None
    lock_memory: bool = True
    timer_slack_ns: int | None = 1

    def __post_init__(self) -> None:
        p = self.fifo_priority
        if p is not None and (not isinstance(p, int) or not 1 <= p <= 99):
            raise ConfigError(f"rt fifo_priority must be an integer in [1, 99] or unset, got {p!r}")
        if self.cpus is not None and (not self.cpus or any(not isinstance(c, int) or c < 0 for c in self.cpus)):
            raise ConfigError(f"rt cpus must be a non-empty list of CPU numbers >= 0, got {self.cpus!r}")
        s = self.timer_slack_ns
        if s is not None and (not isinstance(s, int) or s < 1):
            raise ConfigError(f"rt timer_slack_ns must be an integer >= 1 or unset, got {s!r}")


@dataclass(frozen=True)
class RtSetup:
    """The outcome of :func:`apply_realtime`, step by step, in the order applied."""

    steps: tuple[RtStep, ...]
    #: The loop thread's CPUs when the affinity step applied, and the CPUs the process had before, less those.
    loop_cpus: frozenset[int] = frozenset()
    other_cpus: frozenset[int] = frozenset()

    def step(self, name: str) -> RtStep:
        """The step called ``name`` (``mlockall``, ``affinity``, ``timer_slack``, ``sched_fifo``)."""
        for s in self.steps:
            if s.name == name:
                return s
        raise KeyError(name)

    @property
    def fifo(self) -> bool:
        """True when the loop thread runs under SCHED_FIFO."""
        return self.step("sched_fifo").applied

    def format(self) -> str:
        """One line per step, for a log or a terminal."""
        return "\n".join(
            f"{s.name:<12} {s.status.value:<11} {s.requested}" + (f": {s.detail}" if s.detail else "")
            for s in self.steps
        )


class Syscalls(Protocol):
    """The kernel calls the set-up uses (replaceable in tests); each raises ``OSError`` when refused."""

    def sched_setscheduler(self, policy: int, priority: int) -> None: ...
    def sched_setaffinity(self, cpus: set[int]) -> None: ...
    def sched_getaffinity(self) -> set[int]: ...
    def mlockall(self, flags: int) -> None: ...
    def set_timer_slack(self, ns: int) -> None: ...
    def get_timer_slack(self) -> int: ...


class LinuxSyscalls:
    """:class:`Syscalls` on the calling thread of this Linux process (``os`` and libc through ctypes)."""

    def __init__(self) -> None:
        name = ctypes.util.find_library("c")
        self._libc = ctypes.CDLL(name, use_errno=True)

    def sched_setscheduler(self, policy: int, priority: int) -> None:
        os.sched_setscheduler(0, policy, os.sched_param(priority))

    def sched_setaffinity(self, cpus: set[int]) -> None:
        os.sched_setaffinity(0, cpus)

    def sched_getaffinity(self) -> set[int]:
        return set(os.sched_getaffinity(0))

    def mlockall(self, flags: int) -> None:
        if self._libc.mlockall(ctypes.c_int(flags)) != 0:
            errno = ctypes.get_errno()
            raise OSError(errno, os.strerror(errno))

    def set_timer_slack(self, ns: int) -> None:
        if self._libc.prctl(PR_SET_TIMERSLACK, ctypes.c_ulong(ns), 0, 0, 0) != 0:
            errno = ctypes.get_errno()
            raise OSError(errno, os.strerror(errno))

    def get_timer_slack(self) -> int:
        return int(self._libc.prctl(PR_GET_TIMERSLACK, 0, 0, 0, 0))


def default_syscalls() -> Syscalls | None:
    """:class:`LinuxSyscalls`, or ``None`` where the platform has no such calls."""
    if not hasattr(os, "sched_setscheduler"):
        return None
    try:
        return LinuxSyscalls()
    except OSError:
        return None


def _attempt(name: str, requested: str, action: Callable[[], object], hint: str) -> RtStep:
    try:
        action()
    except (OSError, ValueError) as err:
        step = RtStep(name, requested, StepStatus.REFUSED, f"{err}; {hint}" if hint else str(err))
        log.warning("real-time set-up: %s %s refused: %s", name, requested, step.detail)
        return step
    log.info("real-time set-up: %s %s applied", name, requested)
    return RtStep(name, requested, StepStatus.APPLIED)


def _unsupported(name: str, requested: str) -> RtStep:
    log.warning("real-time set-up: %s %s unsupported on this platform", name, requested)
    return RtStep(name, requested, StepStatus.UNSUPPORTED, "no such call on this platform")


def set_sched_fifo(priority: int, calls: Syscalls | None) -> RtStep:
    """Put the calling thread under SCHED_FIFO at ``priority`` (threads it starts later reset to normal)."""
    requested = f"SCHED_FIFO priority {priority}"
    if calls is None:
        return _unsupported("sched_fifo", requested)
    flags = os.SCHED_FIFO | getattr(os, "SCHED_RESET_ON_FORK", 0)
    hint = f"needs CAP_SYS_NICE or RLIMIT_RTPRIO >= {priority} (systemd: LimitRTPRIO={priority})"
    return _attempt("sched_fifo", requested, lambda: calls.sched_setscheduler(flags, priority), hint)


def set_sched_other(calls: Syscalls | None) -> RtStep:
    """Put the calling thread back under the normal policy (SCHED_OTHER)."""
    if calls is None:
        return _unsupported("sched_other", "SCHED_OTHER")
    return _attempt("sched_other", "SCHED_OTHER", lambda: calls.sched_setscheduler(os.SCHED_OTHER, 0), "")


def set_affinity(cpus: Iterable[int], calls: Syscalls | None) -> RtStep:
    """Restrict the calling thread to ``cpus``."""
    wanted = sorted(set(cpus))
    requested = "CPUs " + ",".join(str(c) for c in wanted)
    if calls is None:
        return _unsupported("affinity", requested)
    return _attempt("affinity", requested, lambda: calls.sched_setaffinity(set(wanted)), "is every CPU online?")


def lock_memory(calls: Syscalls | None, *, on_fault: bool = False) -> RtStep:
    """``mlockall(MCL_CURRENT | MCL_FUTURE)`` (plus ``MCL_ONFAULT`` if asked) for the whole process."""
    flags = MCL_CURRENT | MCL_FUTURE | (MCL_ONFAULT if on_fault else 0)
    requested = "MCL_CURRENT|MCL_FUTURE" + ("|MCL_ONFAULT" if on_fault else "")
    if calls is None:
        return _unsupported("mlockall", requested)
    hint = "needs CAP_IPC_LOCK or a large RLIMIT_MEMLOCK (systemd: LimitMEMLOCK=infinity)"
    return _attempt("mlockall", requested, lambda: calls.mlockall(flags), hint)


def set_timer_slack(ns: int, calls: Syscalls | None) -> RtStep:
    """Set the calling thread's timer slack to ``ns`` and read it back."""
    requested = f"{ns} ns"
    if calls is None:
        return _unsupported("timer_slack", requested)

    def action() -> None:
        calls.set_timer_slack(ns)
        got = calls.get_timer_slack()
        if got != ns:
            raise OSError(f"timer slack reads back {got} ns, not {ns} ns")

    return _attempt("timer_slack", requested, action, "")


def apply_realtime(request: RtRequest | None = None, calls: Syscalls | None = None) -> RtSetup:
    """Apply ``request`` (default :class:`RtRequest`) to the calling thread and report every step.

    No step raises. Order: lock memory, affinity, timer slack, SCHED_FIFO last (so the set-up itself runs
    unprivileged). ``calls`` replaces the kernel calls (tests); by default :func:`default_syscalls`.
    """
    req = request or RtRequest()
    if calls is None:
        calls = default_syscalls()
    before: set[int] = set()
    if req.cpus and calls is not None:
        try:
            before = calls.sched_getaffinity()
        except OSError:
            before = set()
    memory = lock_memory(calls) if req.lock_memory else RtStep("mlockall", "off", StepStatus.SKIPPED)
    affinity = set_affinity(req.cpus, calls) if req.cpus else RtStep("affinity", "all CPUs", StepStatus.SKIPPED)
    steps = [
        memory,
        affinity,
        (
            set_timer_slack(req.timer_slack_ns, calls)
            if req.timer_slack_ns is not None
            else RtStep("timer_slack", "default", StepStatus.SKIPPED)
        ),
        (
            set_sched_fifo(req.fifo_priority, calls)
            if req.fifo_priority is not None
            else RtStep("sched_fifo", "SCHED_OTHER kept", StepStatus.SKIPPED)
        ),
    ]
    if not affinity.applied:
        return RtSetup(tuple(steps))
    loop = frozenset(req.cpus or ())
    return RtSetup(tuple(steps), loop_cpus=loop, other_cpus=frozenset(before - loop))


@contextmanager
def off_loop_cpus(setup: RtSetup | None, calls: Syscalls | None = None) -> Iterator[None]:
    """Threads started inside the block run off the loop's CPUs: the calling (loop) thread moves to
    ``setup.other_cpus`` for the block, so what it starts inherits them, and back to ``setup.loop_cpus`` after.
    A no-op when the loop was not pinned or no other CPU is left; never raises for a refused move (logged)."""
    if setup is None or not setup.loop_cpus or not setup.other_cpus:
        yield
        return
    if calls is None:
        calls = default_syscalls()
    try:
        if calls is None:
            raise OSError("no sched_setaffinity on this platform")
        calls.sched_setaffinity(set(setup.other_cpus))
    except OSError as err:
        log.warning("threads started now share the loop's CPUs %s: %s", sorted(setup.loop_cpus), err)
        yield
        return
    try:
        yield
    finally:
        try:
            calls.sched_setaffinity(set(setup.loop_cpus))
        except OSError as err:
            log.error("the loop thread could not return to CPUs %s: %s", sorted(setup.loop_cpus), err)
