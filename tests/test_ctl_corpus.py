"""The hostile corpus of the control socket: every kind of refused request, sent over the real Unix socket to a
running daemon (lock-step emulator, simulated clock) in every operator state it can be held in: INIT, READY,
RUNNING, HELD, STOPPING (homing) and FAULT. For each: the reply refuses and names the problem, the audit event
reaches a ``watch`` client with the same reason, and the loop runs on (its cycles advance by what the test
granted, its state and fault are what they were). The daemon ends its run cleanly."""

from __future__ import annotations

import csv
import json
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hild.app.programs import RigPrograms
from hild.app.resume import Resumer
from hild.app.startup import control_plane
from hild.daemon.commands import RUN, Command, OpState, decide
from hild.daemon.ctlsocket import MAX_LINE, ControlPlane, request
from hild.daemon.loop import Daemon
from hild.daemon.operation import ProgramRun
from hild.model.reference import follow
from hild.model.trajectories import Sine
from tests.ctl_support import FakeQuery, Rig, send_line, served_daemon
from tests.daemon_support import sim_config

#: a sine about 0 whose home is 10 mm away at 5 mm/s: homing lasts over a second of loop time
PROGRAM = ProgramRun(
    "sine-5mm", follow(Sine(0.005, 1.0), name="sine-5mm", home=-0.01, stop_velocity=0.005, acceleration=0.5)
)

TOO_FAR = """[program]
name = "too-far"
home = 0.0
stop_velocity = 0.01
acceleration = 0.5

[[segments]]
type = "ramp"
to = 0.2
velocity = 0.01
"""

#: exceptions a program check may raise that name nothing (what a parser or a library throws)
BOOMS: dict[str, BaseException] = {
    "boom-csv": csv.Error("line contains NUL"),
    "boom-recursion": RecursionError("maximum recursion depth exceeded"),
    "boom-memory": MemoryError(),
    "boom-linalg": np.linalg.LinAlgError("Singular matrix"),
    "boom-key": KeyError("segments"),
    "boom-type": TypeError("unsupported operand"),
}


def _j(doc: Any) -> bytes:
    return json.dumps(doc).encode()


def run_records(runs: Path) -> list[tuple[str, bytes, str]]:
    """Run records a ``resume-test`` may name, each unusable in its own way, and names that are no record's."""
    base: dict[str, Any] = {
        "format": "hild-run 1", "rig": "sim", "program": "demo", "program_source": "demo",
        "program_sha256": "ab" * 32, "drive_files": [], "config": "sim.toml", "config_sha256": "", "rate_hz": 1000.0,
        "start_utc": "2026-01-01T00:00:00Z", "end_utc": "2026-01-01T00:01:00Z", "start_cycle": 0, "end_cycle": 10,
        "rows": 11, "controlled_rows": 11, "rows_lost": 0, "outcome": "fault", "reason": "x", "row_schema": 2,
        "test": {"id": "0" * 32, "run": 1, "resumed_from": "", "start_m": 0.0},
        "counters": {"total_cycles": 2, "programmed_cycles": 5, "piece": 2},
    }  # fmt: skip
    records = {
        "changed": ({}, r"changed since the test ran"),
        "done": ({"outcome": "done"}, r"the test is over"),
        "old": ({"test": None, "counters": None}, r"no 'test' and 'counters'"),
        "bad-id": ({"test": {"id": "../../etc", "run": 1}}, r"test\.id"),
        "huge-count": ({"counters": {"total_cycles": 10**30, "programmed_cycles": 5, "piece": 2}}, r"total_cycles"),
        "nan-start": ({"test": {"id": "0" * 32, "run": 1, "start_m": "NaN"}}, r"start_m"),
        "not-json": (None, r"not a run record"),
    }
    items = []
    for stem, (changes, pattern) in records.items():
        path = runs / f"{stem}.json"
        if changes is None:
            path.write_bytes(b"\xff{" * 1000)
        else:
            path.write_text(json.dumps(base | {"files": [f"{stem}.parquet"]} | changes))
        items.append((f"resume-test of a record: {stem}", _j({"command": "resume-test", "run": stem}), pattern))
    (runs / "link.json").symlink_to(runs / "done.json")
    items += [
        ("resume-test of a symbolic link", _j({"command": "resume-test", "run": "link"}), r"symbolic link"),
        ("resume-test of no record", _j({"command": "resume-test", "run": "nonesuch"}), r"no such run record"),
        ("resume-test without a run", _j({"command": "resume-test"}), r"name the run"),
        ("resume-test with a program", _j({"command": "resume-test", "run": "x", "program": "d"}), r"takes no program"),
        ("start with a run", _j({"command": "start", "run": "done"}), r"start takes no run"),
    ]
    for v in ["../../etc/passwd", "/etc/passwd", "runs/done", "..", ".json", "", "r" * 5000, "done\u0000", "d one",
              "dönë"]:  # fmt: skip
        items.append((f"resume-test run = {v[:20]!r}", _j({"command": "resume-test", "run": v}), r"not a path"))
    for v in [5, 2.5, True, None, [], ["done"] * 5000, {"a": ["done"]}]:
        items.append((f"resume-test run = {str(v)[:20]}", _j({"command": "resume-test", "run": v}),
                      rf"run: the name of a run record, not {type(v).__name__}"))  # fmt: skip
    return items


def corpus(bad_program: Path) -> list[tuple[str, bytes, str]]:
    """(what, the request line, a pattern its reason matches when nothing else refuses it first)."""
    nested9 = {"command": "start", "timeout_s": 1}
    inner: Any = 1
    for _ in range(8):
        inner = [inner]
    nested9["x"] = inner  # type: ignore[assignment]
    items = [
        ("unknown command", _j({"command": "fly"}), r"'fly' is not one of"),
        ("not JSON", b"start demo", r"not JSON"),
        ("empty line", b"", r"not JSON"),
        ("whitespace line", b"   \t", r"not JSON"),
        ("over 64 KiB", _j({"command": "load", "program": "x" * (MAX_LINE + 10)}), r"longer than 65536"),
        ("nested 9 deep", _j({"command": "start", "program": [[[[[[[[["demo"]]]]]]]]]}), r"nests deeper than 8"),
        ("nested 30000 deep", b"[" * 30000 + b"]" * 30000, r"nests deeper than 8"),
        ("invalid UTF-8", b'{"command": "st\xffart"}', r"not UTF-8"),
        ("5000-digit integer", b'{"command": "start", "timeout_s": ' + b"9" * 5000 + b"}", r"4300"),
        ("NaN", b'{"command": "start", "timeout_s": NaN}', r"NaN is not a number"),
        ("Infinity", b'{"command": "load", "program": "demo", "timeout_s": Infinity}', r"Infinity is not a number"),
        ("-Infinity", b'{"command": "hold", "timeout_s": -Infinity}', r"-Infinity is not a number"),
        ("not an object: string", b'"start"', r"JSON object"),
        ("not an object: array", b'["start"]', r"JSON object"),
        ("not an object: null", b"null", r"JSON object"),
        ("no command", _j({"program": "demo"}), r"of type NoneType is not one of"),
        ("unknown key (a misspelt program)", _j({"command": "start", "programme": "demo"}), r"'programme'"),
        ("a who of its own", _j({"command": "abort", "who": "root"}), r"key 'who'"),
        ("huge array", _j({"command": "start", "program": [0] * 20000}), r"not list"),
        ("huge object", _j({"command": "load", "program": {str(k): k for k in range(4000)}}), r"not dict"),
        ("a line the client ends without a newline", _j({"command": "status"}), r"no end of line"),
        ("hold with a program", _j({"command": "hold", "program": "demo"}), r"^hold takes no program$"),
        ("abort with a program", _j({"command": "abort", "program": "demo"}), r"^abort takes no program$"),
        ("program too long", _j({"command": "load", "program": "p" * 5000}), r"1 to 4096 characters"),
        ("program empty", _j({"command": "load", "program": ""}), r"1 to 4096 characters"),
        ("program with NUL", _j({"command": "load", "program": "demo\u0000x"}), r"without NUL"),
        ("load without a program", _j({"command": "load"}), r"name the program"),
        ("program-name typo", _j({"command": "load", "program": "dmeo"}), r"dmeo"),
        ("program refused by its check", _j({"command": "start", "program": str(bad_program)}), r"."),
        ("jog without a step", _j({"command": "jog"}), r"name the step"),
        ("jog of 0", _j({"command": "jog", "step": 0}), r"step = 0 m: expected a finite step, not 0"),
        ("jog of 1e308", _j({"command": "jog", "step": 1e308}), r"of at most 1 m"),
        ("jog of NaN", b'{"command": "jog", "step": NaN}', r"NaN is not a number"),
        ("jog of a string", _j({"command": "jog", "step": "2.5"}), r"step: a number of metres, not str"),
        ("jog of true", _j({"command": "jog", "step": True}), r"step: a number of metres, not bool"),
        ("jog of a list", _j({"command": "jog", "step": [0.001] * 5000}), r"step: a number of metres, not list"),
        ("jog with a program", _j({"command": "jog", "step": 0.001, "program": "demo"}), r"jog takes no program"),
        ("hydraulics without a level", _j({"command": "hydraulics"}), r"name the level"),
        ("hydraulics max", _j({"command": "hydraulics", "level": "max"}), r"level = 'max': expected one of on"),
        ("hydraulics 1", _j({"command": "hydraulics", "level": 1}), r"level = 1: expected one of"),
        ("hydraulics nested", _j({"command": "hydraulics", "level": {"a": ["on"]}}), r"level = \{'a'"),
        ("hydraulics huge", _j({"command": "hydraulics", "level": "o" * 60000}), r"level = 'ooo"),
        ("mode without one", _j({"command": "mode"}), r"name the mode"),
        ("mode speed", _j({"command": "mode", "mode": "speed"}), r"mode = 'speed': expected position, force"),
        ("mode of a number", _j({"command": "mode", "mode": 1}), r"mode: position, force or force:N"),
        ("mode nested", _j({"command": "mode", "mode": {"force": [1]}}), r"not dict"),
        ("mode huge", _j({"command": "mode", "mode": "force:" + "9" * 60000}), r"expected position, force"),
        ("mode force of NaN", _j({"command": "mode", "mode": "force:nan"}), r"the force must be finite"),
        ("mode force of inf", _j({"command": "mode", "mode": "force:inf"}), r"the force must be finite"),
        ("mode force of 1e300", _j({"command": "mode", "mode": "force:1e300"}), r"at most 1e\+07 N"),
        ("mode force of words", _j({"command": "mode", "mode": "force:lots"}), r"'lots' is not a number of newtons"),
        ("mode position with a force", _j({"command": "mode", "mode": "position:5"}), r"expected position, force"),
        ("mode with a program", _j({"command": "mode", "mode": "force", "program": "demo"}), r"mode takes no program"),
        ("zero without a channel", _j({"command": "zero"}), r"name the channel"),
        ("zero of the position", _j({"command": "zero", "channel": "position"}), r"channel = 'position': expected"),
        ("zero of p1", _j({"command": "zero", "channel": "p1"}), r"channel = 'p1': expected force \(position and"),
        ("zero of FORCE", _j({"command": "zero", "channel": "FORCE"}), r"channel = 'FORCE': expected force"),
        ("zero of 0", _j({"command": "zero", "channel": 0}), r"channel = 0: expected force"),
        ("zero of 1e308", _j({"command": "zero", "channel": 1e308}), r"channel = 1e\+308: expected force"),
        ("zero of NaN", b'{"command": "zero", "channel": NaN}', r"NaN is not a number"),
        ("zero of Infinity", b'{"command": "zero", "channel": Infinity}', r"Infinity is not a number"),
        ("zero of true", _j({"command": "zero", "channel": True}), r"channel = True: expected force"),
        ("zero of null", _j({"command": "zero", "channel": None}), r"channel = None: expected force"),
        ("zero nested", _j({"command": "zero", "channel": {"a": ["force"]}}), r"channel = \{'a'"),
        ("zero of a list", _j({"command": "zero", "channel": ["force"] * 5000}), r"channel = \['force'"),
        ("zero huge", _j({"command": "zero", "channel": "f" * 60000}), r"channel = 'fff"),
        ("zero with NUL", _j({"command": "zero", "channel": "force\u0000"}), r"channel = 'force\\x00'"),
        ("zero with a program", _j({"command": "zero", "channel": "force", "program": "x"}), r"zero takes no program"),
        ("zero with a step", _j({"command": "zero", "channel": "force", "step": 0.001}), r"zero takes no step"),
        ("hold with a channel", _j({"command": "hold", "channel": "force"}), r"hold takes no channel"),
    ]
    for field, values in {
        "command": [1, 2.5, True, None, [], {}, ["start"]],
        "program": [1, 2.5, True, None, [], {"a": 1}],
        "timeout_s": ["1", True, None, [], {}, -1, 0, 1e9, 61],
    }.items():
        for v in values:
            doc = {"command": "load", "program": "demo", "timeout_s": 2} | {field: v}
            if field == "command":
                pattern = r"is not one of"
            elif field == "program":
                pattern = r"program: a name or a path, not"
            else:
                pattern = r"timeout_s: a number of seconds"
            items.append((f"{field} = {v!r}", _j(doc), pattern))
    for name, err in BOOMS.items():
        want = {
            "boom-recursion": r"nests too deeply.*RecursionError",
            "boom-memory": r"more memory.*MemoryError",
            "boom-csv": r"_csv\.Error: line contains NUL",
            "boom-linalg": r"numpy\.LinAlgError: Singular matrix",
            "boom-key": r"KeyError: 'segments'",
            "boom-type": r"TypeError: unsupported operand",
        }[name]
        items.append((f"a check that raises {type(err).__name__}", _j({"command": "load", "program": name}), want))
    return items


#: the runs directory of the corpus' daemon (its records are made by the test)
RUNS: list[Path] = [Path("/nonexistent")]


def _plane(daemon: Daemon) -> ControlPlane:
    """The daemon's own control plane, with a check that raises what a parser would for the boom-* names."""
    plane = control_plane(daemon)
    daemon.operator.checker = RigPrograms(daemon.cfg)  # the checker the start-up gives a rig's daemon
    daemon.operator.resumer = Resumer(RUNS[0], daemon.operator.checker)  # and its resumer, where runs are recorded

    def validate(command: Command, doc: dict[str, Any]) -> Any:
        err = BOOMS.get(doc.get("program", ""))
        if err is not None:
            raise err
        return daemon.operator.validate(command, doc)

    plane._validate = validate
    return plane


def _table_refusal(line: bytes, state: OpState) -> str | None:
    """The table's reason if a well-formed start/load with a program is refused in ``state`` before any check."""
    try:
        doc = json.loads(line)
    except (ValueError, RecursionError):
        return None
    if not isinstance(doc, dict) or doc.get("command") not in ("start", "load", "resume-test"):
        return None
    key = "run" if doc["command"] == "resume-test" else "program"
    try:
        RUN.check(doc.get(key)) if key == "run" else None
    except ValueError:
        return None
    if not isinstance(doc.get(key), str) or not 0 < len(doc[key]) <= 4096 or "\0" in doc[key]:
        return None
    if set(doc) - {"command", key, "timeout_s"} or isinstance(doc.get("timeout_s"), bool):
        return None
    t = doc.get("timeout_s", 1)
    if not isinstance(t, int | float) or not 0.05 <= t <= 60:
        return None
    return decide(Command(doc["command"]), state)


def _send_corpus(rig: Rig, items: list[tuple[str, bytes, str]], tally: dict[str, int]) -> None:
    d = rig.daemon
    state, fault = d.op_state(), d.supervisor.fault
    for what, line, pattern in items:
        cycles = d.ticker.cycles
        end = b"" if what.startswith("a line the client ends") else b"\n"
        reply = send_line(rig.path, line, end)
        assert reply["accepted"] is False, (state, what, reply)
        table = _table_refusal(line, state)
        if table is not None:
            assert reply["reason"] == table, (state, what, reply)
        else:
            assert re.search(pattern, reply["reason"]), (state, what, reply["reason"])
        assert reply["who"].startswith("uid ") and reply["state"] == state.value, (what, reply)
        rig.gate.cycles(2)  # the audit is published on the loop's rare path
        ev = rig.watcher.next_command_event(reply["reason"])
        assert ev["accepted"] is False and ev["who"] == reply["who"] and ev["state"] == state.value, (what, ev)
        assert d.ticker.cycles == cycles + 2, (what, d.ticker.cycles, cycles)  # the loop ran on
        assert d.op_state() is state and d.supervisor.fault is fault, (what, d.op_state(), d.supervisor.reason)
        tally[state.value] = tally.get(state.value, 0) + 1


def _command(rig: Rig, hold_at: OpState, doc: dict[str, Any]) -> dict[str, Any]:
    """A command the loop decides, with the loop running free until it is in ``hold_at`` (then held)."""
    rig.gate.run_free(hold_when=lambda d: d.op_state() is hold_at)
    reply = request(rig.path, doc, timeout_s=10.0)
    rig.gate.wait_held()
    return reply


def test_every_refused_request_in_every_state_is_answered_audited_and_the_loop_runs_on(tmp_path: Path) -> None:
    bad = tmp_path / "too-far.toml"
    bad.write_text(TOO_FAR)
    RUNS[:] = [tmp_path / "runs"]
    RUNS[0].mkdir()
    items = corpus(bad) + run_records(RUNS[0])
    cfg = sim_config(
        loop={"duration": 0.0},
        reference={"autostart": False, "soft_start": 0.3},
        safety={"ready_cycles": 1000},  # INIT lasts long enough to send the corpus in it
    )
    tally: dict[str, int] = {}
    with served_daemon(cfg, tmp_path / "rig.sock", _plane) as rig:
        d = rig.daemon
        assert d.op_state() is OpState.INIT
        _send_corpus(rig, items, tally)

        rig.gate.run_free(hold_when=lambda d: d.op_state() is OpState.READY)
        rig.gate.wait_held()
        _send_corpus(rig, items, tally)

        d.motion.armed = PROGRAM
        assert _command(rig, OpState.RUNNING, {"command": "start"})["accepted"]
        rig.gate.cycles(300)
        _send_corpus(rig, items, tally)

        assert _command(rig, OpState.HELD, {"command": "hold"})["accepted"]
        rig.gate.cycles(300)
        _send_corpus(rig, items, tally)

        assert _command(rig, OpState.STOPPING, {"command": "stop"})["accepted"]
        rig.gate.cycles(5)
        _send_corpus(rig, items, tally)

        rig.gate.run_free(hold_when=lambda d: d.op_state() is OpState.READY)  # home
        rig.gate.wait_held()
        assert _command(rig, OpState.FAULT, {"command": "abort"})["accepted"]
        _send_corpus(rig, items, tally)

        assert _command(rig, OpState.READY, {"command": "reset"})["accepted"]
        status = request(rig.path, {"command": "status"})
        assert status["accepted"] and status["state"] == "READY"
        stats = (rig.ctl.accepted, rig.ctl.timed_out, rig.ctl.evicted)
    [run] = rig.result
    assert run.report.exit_code == 0 and run.report.final_state == "STOPPED"
    assert [e["fault"] for e in run.report.events if e["to"] == "FAULT"] == ["OPERATOR_ABORT"]
    states = ["INIT", "READY", "RUNNING", "HELD", "STOPPING", "FAULT"]
    assert tally == {s: len(items) for s in states}
    assert stats[1:] == (0, 0)  # nobody timed out or evicted: every reply came on its connection
    print(f"\ncorpus: {len(items)} requests x {len(states)} states = {sum(tally.values())} refused, all answered "
          f"and audited; loop ran {run.report.cycles} cycles, exit {run.report.exit_code}; {stats[0]} connections")


def test_a_remote_request_whose_key_and_payload_disagree_is_answered_and_audited() -> None:
    """The remote path at the ControlPlane level (tests/test_remote.py has it over Zenoh with TLS): the refusal
    goes through the same audit, which the loop publishes as an event (this was the TypeError)."""
    from hild.daemon.remote import RemoteControl

    audits: list[tuple[str, str, str]] = []
    from hild.daemon.commands import Mailbox

    plane = ControlPlane(Mailbox(), lambda c, d: None, dict, lambda: "RUNNING", lambda *a: audits.append(a))
    rc = RemoteControl.__new__(RemoteControl)
    rc.plane, rc.rig, rc.prefix, rc.refused, rc.answered = plane, "rig1", "hild", 0, 0
    reply = rc._answer("op1", FakeQuery("hild/rig1/ctl/op1/start", b'{"command": "abort"}'), 0.0)
    assert reply == {
        "accepted": False,
        "reason": "the request says 'abort' but the key says 'start'",
        "state": "RUNNING",
        "who": "cert CN op1 (zenoh)",
    }
    assert audits == [("cert CN op1 (zenoh)", "start", reply["reason"])]
    for payload, want in [(b"[" * 30000, "nests deeper"), (b'{"command": "start", "x": NaN}', "NaN")]:
        r = rc._answer("op1", FakeQuery("hild/rig1/ctl/op1/start", payload), 0.0)
        assert not r["accepted"] and want in r["reason"]


@pytest.mark.parametrize("name", sorted(BOOMS))
def test_whatever_a_check_raises_is_a_refusal_naming_it(name: str) -> None:
    from hild.daemon.commands import Mailbox

    audits: list[tuple[str, str, str]] = []

    def validate(c: Command, d: dict[str, Any]) -> Any:
        raise BOOMS[name]

    plane = ControlPlane(Mailbox(), validate, dict, lambda: "READY", lambda *a: audits.append(a))
    reply = plane.handle({"command": "load", "program": name}, "uid 1 (x) pid 2")
    assert not reply["accepted"] and reply["reason"] and audits == [("uid 1 (x) pid 2", "load", reply["reason"])]


def test_a_remote_query_without_a_payload_for_a_command_that_needs_its_argument_is_refused_naming_it() -> None:
    """An empty payload stands for ``{"command": <the key's command>}``, and must be refused as the socket refuses
    that line: ``hydraulics`` without its level reached the loop with None, whose handler raised there (the
    daemon ended on an EXCEPTION fault)."""
    from hild.daemon.commands import Mailbox
    from hild.daemon.remote import RemoteControl

    audits: list[tuple[str, str, str]] = []
    box = Mailbox()
    plane = ControlPlane(box, lambda c, d: None, dict, lambda: "READY", lambda *a: audits.append(a))
    rc = RemoteControl.__new__(RemoteControl)
    rc.plane, rc.rig, rc.prefix, rc.refused, rc.answered = plane, "rig1", "hild", 0, 0
    for command, key in [("hydraulics", "level"), ("jog", "step"), ("mode", "mode"), ("zero", "channel")]:
        r = rc._answer("op1", FakeQuery(f"hild/rig1/ctl/op1/{command}"), plane.clock())
        assert not r["accepted"] and r["reason"] == f"{command}: name the {key} to {command}", r
        assert audits[-1] == ("cert CN op1 (zenoh)", command, r["reason"])
    assert box.submitted == 0 and box.poll() is None
    # a command that needs none is still the key's command: submitted (nobody polls here, so withdrawn at once)
    r = rc._answer("op1", FakeQuery("hild/rig1/ctl/op1/abort"), plane.clock() - 0.74)
    assert box.submitted == 1 and "did not take the command" in r["reason"]
