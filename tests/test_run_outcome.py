"""The outcome a program run's record gets says how it ended: an operator's stop is ``stopped`` (not ``done``),
an abort ``aborted``, a program that ends by itself ``done``, a daemon that stops while it runs ``interrupted``."""

from __future__ import annotations

from typing import Any

from hild.daemon.commands import Command, Mailbox, OpState
from hild.daemon.loop import Daemon
from tests.daemon_support import operator_says, run_sim, sim_config
from tests.test_operating import PROGRAM, SHORT


class Sink:
    def __init__(self) -> None:
        self.closed_runs: list[tuple[str, str]] = []

    def opened(self, program: Any, cycle: int) -> None:
        pass

    def closed(self, cycle: int, outcome: str, reason: str, counters: dict[str, Any] | None = None) -> None:
        self.closed_runs.append((outcome, reason))

    def event(self, record: tuple[Any, ...]) -> None:
        pass


def test_stop_abort_end_and_daemon_stop_are_recorded_as_what_they_were() -> None:
    cfg = sim_config(loop={"duration": 0.0}, reference={"autostart": False, "soft_start": 0.3})
    sink = Sink()
    plan = [
        (OpState.READY, Command.START, PROGRAM),
        (OpState.RUNNING, Command.STOP, None),
        (OpState.READY, Command.START, PROGRAM),
        (OpState.RUNNING, Command.ABORT, None),
        (OpState.FAULT, Command.RESET, None),
        (OpState.READY, Command.START, SHORT),  # ends by itself and goes home
        (OpState.READY, Command.START, PROGRAM),
        (OpState.RUNNING, None, None),  # the daemon stops while it runs
    ]
    at = {"i": 0, "since": 0, "last": None}

    def script(daemon: Daemon, now_ns: int) -> None:
        daemon.runs = sink
        st = daemon.op_state()
        at["since"] = at["since"] + 1 if st is at["last"] else 0
        at["last"] = st
        if at["i"] >= len(plan):
            return
        state, cmd, arg = plan[at["i"]]
        if st is state and at["since"] >= 300:
            if cmd is None:
                daemon.request_stop()
            else:
                operator_says(daemon, cmd, arg)
            at["i"] += 1
            at["since"] = -1000  # wait for the state to change (or settle again)

    run_sim(cfg, on_cycle=script, mailbox=Mailbox())
    assert [o for o, _ in sink.closed_runs] == ["stopped", "aborted", "done", "interrupted"], sink.closed_runs
