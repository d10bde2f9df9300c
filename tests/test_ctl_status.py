"""`hild ctl status` renders the status document the daemon sends: the segment as the daemon counts it (1-based),
its name, cycles and seconds left from the keys the program's progress has."""

from __future__ import annotations

import re
from typing import Any

from hild.app.programs import checked_program
from hild.cli.ctl import format_status
from hild.daemon.commands import Mailbox
from hild.daemon.loop import Daemon
from tests.daemon_support import run_sim, sim_config


def test_status_of_a_running_demo_is_rendered_from_what_the_daemon_sends() -> None:
    cfg = sim_config(loop={"duration": 0.0}, reference={"autostart": True})
    docs: list[dict[str, Any]] = []

    def take(daemon: Daemon, now_ns: int) -> None:
        if daemon.ticker.cycles in (600, 4000) and daemon.operator.last_status:
            status = dict(daemon.operator.last_status)
            docs.append({"accepted": True, "state": daemon.op_state().value, "status": status})
        if daemon.ticker.cycles > 4000:
            daemon.request_stop()

    run_sim(cfg, on_cycle=take, mailbox=Mailbox(), armed=checked_program(cfg, "demo", start=0.0))
    assert len(docs) == 2
    for reply in docs:
        prog = reply["status"]["program"]
        text = format_status(reply)
        seg = re.search(r"segment (\d+) of (\d+) \((.*)\), ", text)
        assert seg, text
        assert (int(seg[1]), int(seg[2]), seg[3]) == (prog["segment"], prog["segments"], prog["segment_name"]), text
        assert f"{prog['elapsed_s']:.1f} s done, {prog['seconds_left']:.1f} s left" in text, text
        assert text.startswith("sim: RUNNING") and "demo (run)" in text
    assert docs[0]["status"]["program"]["segment"] == 1 and docs[1]["status"]["program"]["segment"] == 3
    sine = format_status(docs[1])
    cycles = docs[1]["status"]["program"]
    assert cycles["cycles"] and f"{cycles['cycles_done']} of {cycles['cycles']} cycles" in sine, sine
