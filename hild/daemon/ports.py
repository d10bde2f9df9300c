"""What the loop is given and gives back: the lock-step plant, the run and telemetry sinks, the run's report."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol

from hild.daemon.operation import ProgramRun
from hild.daemon.supervisor import Event, Supervisor
from hild.host.loopstats import CycleRecorder, percentiles
from hild.host.signals import FatalSignal
from hild.host.timing import Ticker


class Truth(Protocol):
    @property
    def y(self) -> float: ...


class LockstepPlant(Protocol):
    """An emulated rig stepped by the loop itself (``hild sim``): advance to ``now_ns``, send the sensor frames;
    ``truth.y`` is its true position at that instant."""

    @property
    def truth(self) -> Truth: ...

    def step(self, now_ns: int) -> None: ...


class RunSink(Protocol):
    """Records each program run (``hild.app.runrecord``): told on the loop's rare path when a program starts
    and ends, by cycle; it reads the rows from the ring and writes them off the loop's thread."""

    def opened(self, program: ProgramRun, cycle: int) -> None: ...
    def closed(self, cycle: int, outcome: str, reason: str, counters: dict[str, object] | None = None) -> None: ...
    def event(self, record: tuple[Any, ...]) -> None: ...


class TelemetrySink(Protocol):
    def service(self, until_ns: int = 0) -> None: ...
    def status(self, status: Mapping[str, object]) -> None: ...
    def event(self, kind: str, reason: str, **fields: object) -> None: ...
    def close(self) -> None: ...


@dataclass
class RunReport:
    """What a run did: loop timing, supervisor history, bus figures (filled by :meth:`Daemon.run`)."""

    cycles: int = 0
    overruns: int = 0
    skipped: int = 0
    max_overrun_streak: int = 0
    lateness_us: dict[str, float] = field(default_factory=dict)
    compute_us: dict[str, float] = field(default_factory=dict)
    plant_step_us: dict[str, float] = field(default_factory=dict)
    final_state: str = ""
    fault: str = "NONE"
    reason: str = ""
    events: list[dict[str, object]] = field(default_factory=list)
    active_from_cycle: int = -1
    stop_cause: str = ""
    watchdog_pets: int = 0
    realtime: str = ""
    exit_code: int = 0

    def ended_by(self, err: BaseException) -> None:
        """The run ended by ``err``: a fatal signal (exit 128 + its number) or an exception (exit 1)."""
        if isinstance(err, FatalSignal):
            self.stop_cause, self.exit_code = str(err), 128 + err.signum
        else:
            self.stop_cause, self.exit_code = f"exception: {type(err).__name__}: {err}", 1

    def fill(self, t: Ticker, rec: CycleRecorder, sup: Supervisor, events: list[Event], plant: bool) -> None:
        """The run's figures at its end: the ticker's counts, the recorder's percentiles [us], the supervisor's
        state, and every event of the run on the loop's time axis."""
        r = self
        r.cycles = t.cycles
        r.overruns = t.overruns
        r.skipped = t.skipped
        r.max_overrun_streak = t.max_overrun_streak
        r.lateness_us = percentiles(rec.lateness()).scaled(1e-3)
        r.compute_us = percentiles(rec.work()).scaled(1e-3) if rec.work_count else {}
        if plant and rec.work_count:
            r.plant_step_us = percentiles(rec.plant()).scaled(1e-3)
        r.final_state = sup.state.name
        r.fault = sup.fault.name
        r.reason = sup.reason
        r.events = [
            {
                "t_s": (e.time_ns - t.origin_ns) * 1e-9,
                "from": e.previous.name,
                "to": e.state.name,
                "fault": e.fault.name,
                "reason": e.reason,
            }
            for e in events
        ]
