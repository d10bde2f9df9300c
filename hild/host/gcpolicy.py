"""Garbage-collector policy around the control loop.

A full collection of the heap a daemon carries after importing numpy, scipy, python-can, cantools and zenoh
takes tens of milliseconds, tens of periods at 1 kHz. Before the loop: ``gc.collect()`` (clear what start-up
left), ``gc.freeze()`` (move every surviving object to the permanent generation, which no collection scans)
and, for :attr:`GcPolicy.FREEZE_DISABLE`, ``gc.disable()``. Afterwards the previous state is restored.

With the collector disabled, reference cycles made in the loop are never freed: the loop must not make any.
:class:`LoopGc` counts, on exit, the unreachable objects a collection finds, so such a leak shows in the log.
``benchmarks/bench_gc.py`` measures what each policy does to the loop's tail.
"""

from __future__ import annotations

import gc
import logging
from enum import StrEnum
from types import TracebackType

from hild.errors import ConfigError

log = logging.getLogger(__name__)


class GcPolicy(StrEnum):
    """What happens to the garbage collector while the loop runs."""

    DEFAULT = "default"  # leave it as it is
    FREEZE = "freeze"  # collect and freeze start-up objects; collections go on over newer objects
    FREEZE_DISABLE = "freeze+disable"  # collect, freeze, and no automatic collection at all

    @classmethod
    def parse(cls, value: str | GcPolicy) -> GcPolicy:
        """The policy named ``value``; :class:`~hild.errors.ConfigError` naming the valid ones otherwise."""
        try:
            return cls(value)
        except ValueError as err:
            valid = ", ".join(repr(p.value) for p in cls)
            raise ConfigError(f"gc policy {value!r} is unknown: valid ones are {valid}") from err


class LoopGc:
    """Context manager applying a :class:`GcPolicy` for the duration of the loop.

    Parameters
    ----------
    policy : GcPolicy or str
        The policy; :attr:`GcPolicy.FREEZE_DISABLE` by default.
    collect_on_exit : bool
        After restoring, run one collection and record in :attr:`garbage_found` how many unreachable
        objects the loop left (non-zero means the loop made reference cycles). Do it only once the valve
        is safe: the collection may take tens of milliseconds.

    Attributes
    ----------
    frozen : int
        Objects moved to the permanent generation on entry.
    start_up_garbage : int
        Unreachable objects the entry collection freed.
    garbage_found : int or None
        Unreachable objects the exit collection found; ``None`` if not collected.
    """

    def __init__(self, policy: GcPolicy | str = GcPolicy.FREEZE_DISABLE, *, collect_on_exit: bool = True):
        self.policy = GcPolicy.parse(policy)
        self.collect_on_exit = collect_on_exit
        self.frozen = 0
        self.start_up_garbage = 0
        self.garbage_found: int | None = None
        self._was_enabled = gc.isenabled()
        self._active = False

    def __enter__(self) -> LoopGc:
        self._was_enabled = gc.isenabled()
        if self.policy is not GcPolicy.DEFAULT:
            self.start_up_garbage = gc.collect()
            gc.freeze()
            self.frozen = gc.get_freeze_count()
            if self.policy is GcPolicy.FREEZE_DISABLE:
                gc.disable()
        self._active = True
        log.info(
            "gc policy %s: %d start-up objects frozen, %d garbage collected before the loop",
            self.policy.value,
            self.frozen,
            self.start_up_garbage,
        )
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.restore()

    def restore(self) -> None:
        """Undo the policy (idempotent): unfreeze, re-enable if it was enabled, optionally collect."""
        if not self._active:
            return
        self._active = False
        if self.policy is not GcPolicy.DEFAULT:
            gc.unfreeze()
            if self._was_enabled:
                gc.enable()
        if self.collect_on_exit:
            self.garbage_found = gc.collect()
            level = logging.WARNING if self.garbage_found else logging.INFO
            log.log(level, "gc after the loop: %d unreachable objects the loop left", self.garbage_found)
