"""A request refused before it reached the loop is an audit event on the loop's rare path, never its end."""

from __future__ import annotations

from hild.daemon.commands import Mailbox
from hild.daemon.loop import AUDITS_PER_CYCLE, Daemon
from tests.daemon_support import run_sim, sim_config


def test_audits_of_refused_requests_are_events_and_the_loop_goes_on() -> None:
    # Never ACTIVE (no autostart): a loop.duration would end it only 10 s past it (the time for a reset); the
    # test ends it itself, 250 cycles after the burst.
    cfg = sim_config(loop={"duration": 0.0}, reference={"autostart": False})
    events: list[dict] = []
    burst = 3 * AUDITS_PER_CYCLE + 1

    def refuse(daemon: Daemon, now_ns: int) -> None:
        if not daemon.operator.listeners:
            daemon.operator.listeners.append(events.append)
        if daemon.ticker.cycles == 50:
            for k in range(burst):
                refusal = {"who": "uid 0 (x) pid 1", "command": "load", "reason": f"no such program {k}"}
                daemon.operator.audits.append(refusal)
        if daemon.ticker.cycles == 300:
            daemon.supervisor.request_stop("the test's 0.3 s")

    run = run_sim(cfg, on_cycle=refuse, mailbox=Mailbox())
    assert run.report.fault == "NONE" and run.report.exit_code == 0
    assert run.report.events[-1]["reason"] == "the test's 0.3 s"  # the loop went on to the test's end
    refused = [e for e in events if e["event"] == "command"]
    assert [e["reason"] for e in refused] == [f"no such program {k}" for k in range(burst)]
    assert all(not e["accepted"] and e["command"] == "load" and e["state"] == "READY" for e in refused)
    cycles = sorted({e["cycle"] for e in refused})
    assert len(cycles) == 4  # at most AUDITS_PER_CYCLE a cycle: a burst is spread, the loop's tail stays short
