"""Telemetry of the real daemon: ``hild sim --telemetry`` runs at 1 kHz watched by other processes over loopback.

Every row arrives, in order; status, events and the query answer; the .rrd of ``--record`` reads back; the loop
keeps its deadlines when the subscriber stalls or the router or peer disappears; nothing put on the rig's keys
from outside reaches the loop. Probes and routers are processes of their own (multicast scouting off,
127.0.0.1 only), each ended by its handle.
"""

from __future__ import annotations

import itertools
import json
import signal
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hild.cli import main as hild_main
from hild.commission.recording import read_recording
from hild.telemetry import guard
from hild.telemetry.rerun_log import ENTITIES
from hild.telemetry.schema import SCHEMA_ID, SCHEMA_VERSION, describe
from tests.daemon_telemetry_support import (
    Procs,
    SimResult,
    expect_line,
    finish_probe,
    finish_sim,
    keeps_deadlines,
    run_sim,
    sim_argv,
    start_probe,
    start_router,
)
from tests.telemetry_probe import FOREIGN_PUTS
from tests.telemetry_support import free_port, rrd_index, rrd_scalar_rows

RUN_S = 2.5  # the live run: 2500 rows at 1 kHz, the query at row 1000, the puts at 1500 and 1000 rows after them
SHORT_S = 3.0
#: each rig's run beside the other's: 1500 rows apiece to count, every one of them, once both have ended
MULTI_S = 1.5


@pytest.fixture(scope="module")
def procs() -> Iterator[Procs]:
    p = Procs()
    yield p
    p.end_all()


@pytest.fixture(scope="module")
def work(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("daemon-telemetry")


@pytest.fixture(scope="module")
def off(procs: Procs, work: Path) -> SimResult:
    """The reference: the same run with telemetry off."""
    return run_sim(procs, work / "off.json", SHORT_S)


@pytest.fixture(scope="module")
def live(procs: Procs, work: Path) -> dict[str, Any]:
    """One 4 s run publishing to a probe that listens (the daemon connects to it), queries and puts from outside."""
    port = free_port()
    probe = start_probe(procs, work / "probe.json", "live1", "--listen", f"tcp/127.0.0.1:{port}",
                        query_after=1000, put_after=1500)  # fmt: skip
    rrd = work / "live.rrd"
    zen = ["--zenoh-connect", f"tcp/127.0.0.1:{port}", "--wait-subscriber", "30"]
    sim = run_sim(procs, work / "live.json", RUN_S, "--telemetry", "--rig", "live1", *zen, "--record", str(rrd))
    return {"sim": sim, "probe": finish_probe(probe, work / "probe.json"), "rrd": rrd}


def test_every_row_arrives_once_in_order(live: dict[str, Any]) -> None:
    sim, got = live["sim"], live["probe"]
    tel = sim.out["telemetry"]
    produced = tel["rows_written"]
    # one row per cycle run (a stalled host skips deadlines: fewer cycles in the run's RUN_S s, none unpublished)
    assert produced == sim.loop["cycles"] > 0 and tel["rows_lost"] == tel["rows_failed"] == tel["put_errors"] == 0
    assert len(got["cycles"]) / produced == 1.0
    seqs = got["seqs"]
    assert seqs[0][0] == 0 and all(b[0] == a[0] + a[1] for a, b in itertools.pairwise(seqs))
    # the daemon's cycle counter: every cycle run, once, in order (a skipped deadline is a gap in t, not here)
    assert np.array_equal(np.array(got["cycles"]), np.arange(produced))


def test_record_writes_every_row_under_the_expected_entities(live: dict[str, Any], work: Path) -> None:
    produced = live["sim"].out["telemetry"]["rows_written"]
    rows = rrd_scalar_rows(live["rrd"], work / "home")
    assert {e.path: rows.get(f"/rigs/live1/{e.path}") for e in ENTITIES} == dict.fromkeys(
        (e.path for e in ENTITIES), produced
    )
    recorded = np.sort(rrd_index(live["rrd"], "/rigs/live1/tracking", "cycle"))
    assert np.array_equal(recorded, np.array(live["probe"]["cycles"]))  # the rows received are the rows recorded


def test_every_state_change_arrives_with_its_reason(live: dict[str, Any]) -> None:
    events = [e for e in live["probe"]["events"] if not e.get("forged")]
    want = [(e["from"], e["to"], e["reason"]) for e in live["sim"].sup["events"]]
    assert [(e["previous"], e["state"], e["reason"]) for e in events] == want
    assert [w[1] for w in want] == ["READY", "ACTIVE", "STOPPED"]
    assert all(e["kind"] == "state" and e["rig"] == "live1" and e["fault"] == "NONE" for e in events)
    t = [e["t"] for e in events]
    assert t == sorted(t) and t[-1] >= RUN_S  # placed on the rows' timeline


def test_status_arrives_at_its_rate(live: dict[str, Any]) -> None:
    statuses = [s for s in live["probe"]["statuses"] if not s.get("forged")]
    assert len(statuses) >= RUN_S * 5 * 0.6  # status_rate 5 Hz
    active = [s for s in statuses if s["state"] == "ACTIVE"]
    assert active and all(s["rig"] == "live1" and s["fault"] == "NONE" for s in statuses)
    cycles = [s["cycles"] for s in statuses]
    assert cycles == sorted(cycles)
    last = statuses[-1]["telemetry"]
    assert last["rows_sent"] > 0 and last["subscribers"] is True and last["rows_lost"] == 0


def test_the_query_answers_with_status_and_config(live: dict[str, Any]) -> None:
    (reply,) = live["probe"]["reply"]
    assert reply["rig"] == "live1" and reply["status"]["state"] == "ACTIVE" and reply["status"]["cycles"] >= 1000
    assert reply["config"]["rig"] == "live1" and reply["config"]["listen"] == []
    assert reply["config"]["connect"][0].startswith("tcp/127.0.0.1:")
    info = reply["info"]["config"]
    assert (info["rig"], info["controller"], info["rate_hz"]) == ("live1", "eso-bsmc", 1000.0)
    assert (reply["schema"]["version"], reply["schema"]["schema_id"]) == (SCHEMA_VERSION, SCHEMA_ID)
    assert live["sim"].out["telemetry"]["queries_answered"] == 1
    payload = json.dumps(reply).encode()  # the reply of a real hild sim passes a client's checks, well within bounds
    assert guard.check_query_reply(payload, "live1")["schema"] == describe()
    assert len(payload) * 4 < guard.MAX_JSON_BYTES


def test_puts_from_outside_do_not_reach_the_loop(live: dict[str, Any]) -> None:
    got, sim = live["probe"], live["sim"]
    assert got["puts"] == len(FOREIGN_PUTS) and got["rejected"] == 1  # the garbage batch: refused by decoders
    assert [e["to"] for e in sim.sup["events"]] == ["READY", "ACTIVE", "STOPPED"]
    assert sim.sup["stop_cause"].startswith("duration") and sim.sup["fault"] == "NONE"


@pytest.mark.realtime  # lateness and skipped deadlines against a run without telemetry, on the wall clock
def test_deadlines_hold_while_the_subscriber_is_stopped(procs: Procs, work: Path, off: SimResult) -> None:
    port = free_port()
    probe = start_probe(procs, work / "stall.json", "stall1", "--listen", f"tcp/127.0.0.1:{port}")
    t0 = time.monotonic()
    sim_p = procs.start(sim_argv(work / "stall-sim.json", SHORT_S, "--telemetry", "--rig", "stall1",
                                 "--zenoh-connect", f"tcp/127.0.0.1:{port}", "--wait-subscriber", "30"),
                        stderr=subprocess.PIPE)  # fmt: skip
    expect_line(probe, "ROWS")
    probe.send_signal(signal.SIGSTOP)
    try:
        sim = finish_sim(sim_p, work / "stall-sim.json", t0)
    finally:
        probe.send_signal(signal.SIGCONT)
    probe.terminate()
    probe.wait(timeout=30)
    assert keeps_deadlines(sim, off) == []
    assert sim.out["telemetry"]["rows_written"] >= SHORT_S * 1000 * 0.8


@pytest.mark.realtime  # lateness and skipped deadlines against a run without telemetry, on the wall clock
@pytest.mark.parametrize("who", ["router", "peer"])
def test_deadlines_hold_when_the_router_or_peer_is_killed(who: str, procs: Procs, work: Path, off: SimResult) -> None:
    port = free_port()
    rig = f"gone-{who}"
    if who == "router":
        router = start_router(procs, port)
        zen = ["--zenoh-mode", "client", "--zenoh-connect", f"tcp/127.0.0.1:{port}"]
        probe = start_probe(procs, work / f"{rig}.json", rig, "--mode", "client", "--connect", f"tcp/127.0.0.1:{port}")
        victim = router
    else:
        zen = ["--zenoh-listen", f"tcp/127.0.0.1:{port}"]
        probe = start_probe(procs, work / f"{rig}.json", rig, "--connect", f"tcp/127.0.0.1:{port}")
        victim = probe
    t0 = time.monotonic()
    sim_p = procs.start(sim_argv(work / f"{rig}-sim.json", SHORT_S, "--telemetry", "--rig", rig,
                                 "--wait-subscriber", "30", *zen), stderr=subprocess.PIPE)  # fmt: skip
    expect_line(probe, "ROWS")
    time.sleep(0.5)
    victim.kill()
    victim.wait()
    sim = finish_sim(sim_p, work / f"{rig}-sim.json", t0)
    if probe.poll() is None:
        probe.terminate()
        probe.wait(timeout=30)
    assert keeps_deadlines(sim, off) == []
    assert sim.wall_s < SHORT_S + 25  # start-up, the run, and a close bounded at close_timeout_s
    tel = sim.out["telemetry"]
    assert tel["rows_written"] >= SHORT_S * 1000 * 0.8 and tel["rows_sent"] + tel["rows_failed"] == tel["rows_written"]


def test_several_rigs_at_once_each_on_its_own_endpoint(
    procs: Procs, work: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import argparse

    from hild.telemetry import view

    home = work / "home-view"
    home.mkdir(exist_ok=True)
    monkeypatch.setenv("HOME", str(home))
    ports = [free_port(), free_port()]
    sims = []
    t0 = time.monotonic()
    for i, port in enumerate(ports):
        argv = sim_argv(work / f"multi{i}.json", MULTI_S, "--telemetry", "--rig", f"multi{i}",
                        "--zenoh-listen", f"tcp/127.0.0.1:{port}", "--wait-subscriber", "30")  # fmt: skip
        sims.append(procs.start(argv, stderr=subprocess.PIPE))
    parser = argparse.ArgumentParser()
    view.add_parser(parser.add_subparsers(dest="command"))
    out = work / "multi.rrd"
    args = parser.parse_args(["view", "--save", str(out), "--duration", "120",
                              *(f"--zenoh-connect=tcp/127.0.0.1:{p}" for p in ports)])  # fmt: skip
    ended: list[float] = []

    def stop() -> bool:
        if not ended and all(p.poll() is not None for p in sims):
            ended.append(time.monotonic())
        return bool(ended) and time.monotonic() - ended[0] > 1.0

    stats = view.serve(args, stop)
    results = [finish_sim(p, work / f"multi{i}.json", t0) for i, p in enumerate(sims)]
    rows = rrd_scalar_rows(out, home)
    for i, r in enumerate(results):
        n = r.out["telemetry"]["rows_written"]
        assert stats["rigs"][f"multi{i}"]["rows"] == n and stats["rigs"][f"multi{i}"]["missing"] == 0
        assert rows[f"/rigs/multi{i}/tracking"] == n
        # what hild identify reads from the viewer's file: the controlled part of that rig's run
        # (a skipped deadline is a sample fewer in the run and in its file alike)
        assert read_recording(out, rig=f"multi{i}").n == r.out["metrics"]["rows"]


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--telemetry", "--rig", "two words"], "--rig: rig name 'two words'"),
        (["--telemetry", "--zenoh-listen", "127.0.0.1:7447"], "--zenoh-listen '127.0.0.1:7447': expected"),
        (["--telemetry", "--zenoh-connect", "tcp/127.0.0.1:99999"], "--zenoh-connect 'tcp/127.0.0.1:99999'"),
        (["--zenoh-listen", "tcp/127.0.0.1:7448"], "--zenoh-listen has no effect without --telemetry"),
        (["--wait-subscriber", "5"], "--wait-subscriber has no effect without --telemetry"),
        (["--telemetry", "--wait-subscriber", "-1"], "--wait-subscriber -1.0"),
        (["--telemetry", "--zenoh-mode", "client"], "--zenoh-mode client: give at least one --zenoh-connect"),
    ],
)
def test_bad_telemetry_options_are_named_before_anything_opens(
    argv: list[str], message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert hild_main(["sim", "--duration", "1", *argv]) == 2
    assert message in capsys.readouterr().err


def test_options_become_the_telemetry_config() -> None:
    from hild.cli import build_parser
    from hild.cli.sim import config_from_args

    def cfg(*argv: str) -> Any:
        return config_from_args(build_parser(load="sim").parse_args(["sim", *argv])).telemetry

    default = cfg("--telemetry")
    assert (default.enabled, default.rig, default.listen, default.connect) == (
        True, "sim", ("tcp/127.0.0.1:7447",), ())  # fmt: skip
    c = cfg("--telemetry", "--rig", "r2", "--zenoh-listen", "tcp/127.0.0.1:7448", "--zenoh-listen", "tcp/[::1]:7448")
    assert (c.rig, c.listen, c.connect) == ("r2", ("tcp/127.0.0.1:7448", "tcp/[::1]:7448"), ())
    c = cfg("--telemetry", "--zenoh-connect", "tcp/127.0.0.1:7447")  # connecting alone listens nowhere
    assert (c.listen, c.connect, c.mode) == ((), ("tcp/127.0.0.1:7447",), "peer")
    c = cfg("--telemetry", "--zenoh-mode", "client", "--zenoh-connect", "tcp/127.0.0.1:7447")
    assert (c.mode, c.listen) == ("client", ())
    assert cfg("--rig", "solo").enabled is False and cfg("--rig", "solo").rig == "solo"
    assert not (c.multicast_scouting or c.gossip)


def test_wait_for_subscriber_gives_up_after_its_timeout() -> None:
    from hild.app.runtime import wait_for_subscriber

    class Pub:
        def __init__(self, after: int) -> None:
            self.calls, self.after = 0, after

        def subscribers_ready(self) -> bool:
            self.calls += 1
            return self.calls > self.after

    now = [0.0]

    def sleep(s: float) -> None:
        now[0] += s

    assert wait_for_subscriber(Pub(3), 10.0, clock=lambda: now[0], sleep=sleep) is True and now[0] < 0.1
    now[0] = 0.0
    assert wait_for_subscriber(Pub(10**9), 2.0, clock=lambda: now[0], sleep=sleep) is False
    assert 2.0 <= now[0] < 2.1


def test_a_second_rig_on_a_taken_port_is_an_error(procs: Procs, work: Path) -> None:
    """With --telemetry asked for, a session that cannot open stops the run before the loop starts."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        p = procs.start(sim_argv(work / "taken.json", 1.0, "--telemetry", "--zenoh-listen", f"tcp/127.0.0.1:{port}"),
                        stderr=subprocess.PIPE)  # fmt: skip
        _, err = p.communicate(timeout=60)
    assert p.returncode == 1 and "--telemetry: no Zenoh session for rig 'sim'" in err
    assert not (work / "taken.json").exists()


def test_wait_subscriber_lets_hild_view_see_every_state_change(
    procs: Procs, work: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """``hild sim --wait-subscriber`` starts its loop only once ``hild view``'s events subscriber matched as well
    as its telemetry one: the viewer's ingest takes READY, ACTIVE and STOPPED, and every row."""
    from tests.telemetry_support import live_view

    port = free_port()
    t0 = time.monotonic()
    sim_p = procs.start(sim_argv(work / "wait.json", 1.5, "--telemetry", "--rig", "wait1",
                                 "--zenoh-listen", f"tcp/127.0.0.1:{port}", "--wait-subscriber", "30"),
                        stderr=subprocess.PIPE)  # fmt: skip
    made, serve = live_view(monkeypatch, work / "home-wait")
    ended: list[float] = []

    def stop() -> bool:  # one second after the daemon has ended
        if not ended and sim_p.poll() is not None:
            ended.append(time.monotonic())
        return bool(ended) and time.monotonic() - ended[0] > 1.0

    stats = serve(f"--zenoh-connect=tcp/127.0.0.1:{port}", stop=stop)
    sim = finish_sim(sim_p, work / "wait.json", t0)
    events = made[0].events
    want = [(e["from"], e["to"], e["reason"]) for e in sim.sup["events"]]
    assert [(e["previous"], e["state"], e["reason"]) for e in events] == want
    assert [w[:2] for w in want] == [("INIT", "READY"), ("READY", "ACTIVE"), ("ACTIVE", "STOPPED")]
    rig = stats["rigs"]["wait1"]
    assert rig["rows"] == sim.out["telemetry"]["rows_written"] and rig["missing"] == 0 and stats["rejected"] == 0
