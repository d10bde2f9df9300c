"""Operator commands as data: the documented table is the one the code uses, the mailbox between threads, the
local control socket (parsing, limits, peer identity, a dead or stalled daemon)."""

from __future__ import annotations

import json
import os
import re
import socket
import threading
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

from hild.daemon import commands
from hild.daemon.commands import TABLE, Command, Mailbox, OpState, Reply, Request, decide
from hild.daemon.ctlsocket import MAX_LINE, ControlPlane, ControlSocket, parse_request, request
from hild.errors import ConfigError


def test_the_docstring_table_is_the_table() -> None:
    """The table in the module's docstring (and docs/operating.md) is parsed back and compared cell by cell."""
    names = "|".join(c.value for c in Command)
    lines = [ln for ln in commands.__doc__.splitlines() if re.match(rf"^\s{{4}}({names})\s", ln)]
    header = next(ln for ln in commands.__doc__.splitlines() if "INIT" in ln and "STOPPED" in ln and "READY" in ln)
    states = [OpState(s) for s in header.split()]
    assert len(lines) == len(Command)
    for ln in lines:
        name, *cells = ln.split()
        for state, cell in zip(states, cells, strict=True):
            got = decide(Command(name), state)
            assert (cell == "A") == (got is None), (name, state, cell, got)


def test_operating_doc_has_the_same_table() -> None:
    doc = (Path(__file__).resolve().parents[1] / "docs" / "operating.md").read_text()
    for cmd in Command:
        row = next(ln for ln in doc.splitlines() if ln.startswith(f"| `{cmd.value}`"))
        cells = [c.strip() for c in row.strip("|").split("|")][1:]
        for state, cell in zip(OpState, cells, strict=True):
            assert (cell == "accepted") == (decide(cmd, state) is None), (cmd, state, cell)


def test_operating_doc_has_the_rows_a_tripped_detector_changes() -> None:
    """docs/operating.md's second table (a detector tripped), cell by cell, with its text, against decide()."""
    doc = (Path(__file__).resolve().parents[1] / "docs" / "operating.md").read_text()
    start = doc.index("| command (a detector tripped) |")
    rows = [ln for ln in doc[start:].splitlines()[2:] if ln.startswith("| `")][:4]
    assert [r.split("`")[1] for r in rows] == ["start", "resume", "resume-test", "reset"]
    for row in rows:
        cmd = Command(row.split("`")[1])
        cells = [c.strip() for c in row.strip("|").split("|")][1:]
        for state, cell in zip(OpState, cells, strict=True):
            got = decide(cmd, state, standing="'NAME' (ACTION)", tripped=True)
            assert (cell == "accepted") == (got is None) and (got is None or cell == got), (cmd, state, cell, got)
    gated = {Command.START, Command.RESUME, Command.RESUME_TEST, Command.RESET}
    for cmd in set(Command) - gated:  # the other rows do not change
        for state in OpState:
            assert decide(cmd, state, standing="'x' (hold)", tripped=True) == decide(cmd, state)
    # a tripped detector of indicate alone (nothing standing) refuses nothing, and reset still never leaves STOPPED
    assert decide(Command.START, OpState.READY, tripped=True) is None
    assert decide(Command.RESET, OpState.STOPPED, tripped=True) == decide(Command.RESET, OpState.STOPPED)
    assert decide(Command.RESET, OpState.READY) is not None  # nothing tripped: the table as it was


def test_every_cell_is_decided_and_the_safety_cells_hold() -> None:
    assert len(TABLE) == len(Command) * len(OpState)
    # nothing but reset leaves FAULT (status reads it; hydraulics is taken there only to go off: its handler)
    for cmd in Command:
        if cmd not in (Command.RESET, Command.STATUS, Command.HYDRAULICS):
            assert decide(cmd, OpState.FAULT) is not None
        if cmd is not Command.STATUS:
            assert decide(cmd, OpState.STOPPED) is not None
    assert [s for s in OpState if decide(Command.RESET, s) is None] == [OpState.FAULT]
    # motion starts only from READY or HOLDING (the loop closed at a setpoint); abort is taken wherever the valve
    # could be live; a jog only moves a holding setpoint
    assert [s for s in OpState if decide(Command.START, s) is None] == [OpState.READY, OpState.HOLDING]
    assert [s for s in OpState if decide(Command.JOG, s) is None] == [OpState.HOLDING]
    assert all(decide(Command.ABORT, s) is None for s in OpState if s not in (OpState.FAULT, OpState.STOPPED))


def test_mailbox_hands_a_request_to_the_loop_and_its_answer_back() -> None:
    box = Mailbox(capacity=2)
    assert box.poll() is None

    def loop() -> None:
        while (req := box.poll()) is None:
            pass
        req.answer(Reply(True, f"did {req.command.value}", "RUNNING"))

    t = threading.Thread(target=loop)
    t.start()
    reply = box.submit(Request(Command.START, "test"), timeout_s=5.0, state="READY")
    t.join()
    assert reply == Reply(True, "did start", "RUNNING")


def test_a_request_the_loop_did_not_take_in_time_is_withdrawn_and_never_acted_on() -> None:
    box = Mailbox()
    reply = box.submit(Request(Command.START, "test"), timeout_s=0.01, state="READY")
    assert not reply.accepted and "did not take the command within 0.01 s" in reply.reason
    assert box.poll() is None  # the late loop must not start what the operator was told failed
    assert box.timed_out == 1


def test_a_full_mailbox_refuses_at_once() -> None:
    box = Mailbox(capacity=1)
    box._q.append(Request(Command.HOLD, "other"))
    reply = box.submit(Request(Command.START, "test"), timeout_s=5.0)
    assert not reply.accepted and reply.reason.startswith("busy") and box.refused_full == 1


@given(st.binary(max_size=300))
def test_any_bytes_parse_to_a_request_or_a_clear_error(line: bytes) -> None:
    try:
        doc = parse_request(line)
    except ValueError as err:
        assert str(err)
    else:
        assert doc["command"] in [c.value for c in Command] + ["watch"]


@pytest.mark.parametrize(
    ("line", "message"),
    [
        (b"x" * (MAX_LINE + 1), "longer than"),
        (b"[" * 100000 + b"]" * 100000, "not JSON|longer than"),
        (b'{"command": "start", "x": ' + b"[" * 20 + b"]" * 20 + b"}", "nests deeper"),
        (b'"start"', "JSON object"),
        (b'{"command": "fly"}', "is not one of"),
        (b"\xff\xfe", "not JSON"),
    ],
)
def test_bad_requests_are_named(line: bytes, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        parse_request(line)


@pytest.fixture
def served(tmp_path: Path):
    box = Mailbox()
    refused: list[tuple[str, str, str]] = []

    def validate(cmd: Command, doc: dict) -> object:
        if cmd is Command.LOAD and doc.get("program") != "good":
            raise ConfigError(f"program {doc.get('program')!r}: no such program")
        return doc.get("program")

    plane = ControlPlane(
        box, validate, status=lambda: {"cycles": 7}, state=lambda: "READY", on_refused=lambda *a: refused.append(a)
    )
    ctl = ControlSocket(tmp_path / "rig.sock", plane).start()
    stop = threading.Event()

    def loop() -> None:  # a loop that answers every request from the table
        while not stop.is_set():
            req = box.poll()
            if req is not None:
                why = decide(req.command, OpState.READY)
                req.answer(Reply(why is None, why or f"{req.text} accepted", "READY", {"argument": req.argument}))
            stop.wait(0.001)

    t = threading.Thread(target=loop)
    t.start()
    yield ctl, refused
    stop.set()
    t.join()
    ctl.close()


def test_the_socket_serves_commands_with_the_peers_identity(served) -> None:
    ctl, refused = served
    assert (os.stat(ctl.path).st_mode & 0o777) == 0o660
    who = f"uid {os.getuid()} "
    r = request(ctl.path, {"command": "load", "program": "good"})
    assert r["accepted"] and r["argument"] == "good" and r["who"].startswith(who) and f"pid {os.getpid()}" in r["who"]
    r = request(ctl.path, {"command": "hold"})
    assert not r["accepted"] and r["reason"] == "nothing is moving"
    r = request(ctl.path, {"command": "load", "program": "../etc/passwd"})
    assert not r["accepted"] and "no such program" in r["reason"]
    assert refused == [(r["who"], "load", "program '../etc/passwd': no such program")]
    r = request(ctl.path, {"command": "status"})
    assert r["accepted"] and r["status"] == {"cycles": 7} and r["state"] == "READY"


def test_watch_follows_events(served) -> None:
    ctl, _ = served
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(5.0)
        s.connect(str(ctl.path))
        s.sendall(b'{"command": "watch"}\n')
        f = s.makefile("rb")
        assert json.loads(f.readline())["watching"] is True
        ctl.publish({"event": "state", "to": "ACTIVE"})
        assert json.loads(f.readline()) == {"event": "state", "to": "ACTIVE"}


def test_no_daemon_and_a_stalled_daemon_are_clear_errors_within_a_second(tmp_path: Path) -> None:
    with pytest.raises(ConnectionError, match="does not exist"):
        request(tmp_path / "none.sock", {"command": "status"})
    stale = tmp_path / "stale.sock"
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.bind(str(stale))
    s.close()  # a socket file nobody listens on: a crashed daemon
    with pytest.raises(ConnectionError, match="no daemon listens"):
        request(stale, {"command": "status"})
    stalled = tmp_path / "stalled.sock"
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as srv:
        srv.bind(str(stalled))
        srv.listen(1)  # accepts (in the kernel) but never answers
        with pytest.raises(TimeoutError, match=r"did not answer within 0\.2 s"):
            request(stalled, {"command": "status"}, timeout_s=0.2)


def test_a_second_daemon_on_the_same_socket_is_refused_and_a_stale_one_replaced(served, tmp_path: Path) -> None:
    ctl, _ = served
    plane = ControlPlane(Mailbox(), lambda c, d: None, dict, lambda: "INIT")
    with pytest.raises(ConfigError, match="another daemon is serving it"):
        ControlSocket(ctl.path, plane)
    stale = tmp_path / "stale.sock"
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.bind(str(stale))
    s.close()
    second = ControlSocket(stale, plane).start()
    first_inode = os.stat(stale).st_ino
    stale.unlink()
    third = ControlSocket(stale, plane).start()  # bound after the second's file was replaced
    second.close()  # must not remove the third's socket
    assert stale.exists() and os.stat(stale).st_ino != first_inode
    third.close()
    assert not stale.exists()


def test_a_socket_path_that_is_not_a_socket_is_refused(tmp_path: Path) -> None:
    (tmp_path / "x.sock").write_text("data")
    with pytest.raises(ConfigError, match="exists and is not a socket"):
        ControlSocket(tmp_path / "x.sock", ControlPlane(Mailbox(), lambda c, d: None, dict, lambda: "INIT"))
    with pytest.raises(ConfigError, match="does not exist"):
        ControlSocket(tmp_path / "no" / "x.sock", ControlPlane(Mailbox(), lambda c, d: None, dict, lambda: "INIT"))


def test_a_standing_detector_refuses_start_and_resume_but_not_the_jog_off_its_bound() -> None:
    standing = "'over' (hold)"
    assert decide(Command.START, OpState.READY, standing, True) == (
        f"detector {standing} is tripped: reset it first (reset never moves anything)"
    )
    assert decide(Command.RESUME, OpState.HELD, standing, True) is not None
    assert decide(Command.JOG, OpState.HOLDING, standing, True) is None  # the way back off the bound
    assert decide(Command.JOG, OpState.FAULT, standing, True) == decide(Command.JOG, OpState.FAULT)


def test_a_run_named_with_its_json_suffix_is_looked_up_as_the_record_it_names(tmp_path: Path) -> None:
    """``run`` is a run record's name "with or without .json" (its check takes both); the argument the resumer
    was given was the request's text, not the check's name, so ``NAME.json`` was looked up as ``NAME.json.json``:
    'no such run record' for a record that is there."""
    from hild.app.resume import Resumer
    from hild.errors import RunRecordError

    (tmp_path / "rig1-demo-20260101T120000Z.json").write_bytes(b"\xff{" * 1000)  # there, and not a record
    resumer = Resumer(tmp_path, checker=None)  # type: ignore[arg-type]
    for name in ("rig1-demo-20260101T120000Z", "rig1-demo-20260101T120000Z.json"):
        doc = parse_request(json.dumps({"command": "resume-test", "run": name}).encode())
        with pytest.raises(RunRecordError, match="not a run record"):
            resumer(doc["run"], 0.0)


def test_a_step_too_large_for_a_float_is_refused_naming_it_and_the_socket_serves_on(served) -> None:
    """A JSON integer of 400 digits parses (Python's limit is 4300) but is no float: the jog's check raised
    OverflowError, which is no ValueError, out of the IO thread, and the socket answered no one after it."""
    ctl, refused = served
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(5.0)
        s.connect(str(ctl.path))
        s.sendall(b'{"command": "jog", "step": 1' + b"0" * 400 + b"}\n")
        reply = json.loads(s.makefile("rb").readline() or b"null")
    assert reply is not None and not reply["accepted"] and reply["reason"].startswith("step = 1000"), reply
    assert "expected a finite step" in reply["reason"] and len(reply["reason"]) < 200
    assert request(ctl.path, {"command": "status"})["accepted"]


def test_whatever_an_arguments_check_raises_is_a_refusal_and_the_socket_serves_on(
    served, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The checks of the table raise ValueError naming the key; one that fails otherwise is refused all the same
    (naming the failure), never the end of the IO thread."""
    import dataclasses

    def boom(value: object) -> object:
        raise TypeError("unsupported operand")

    spec = commands.SPECS[Command.JOG]
    assert spec.argument is not None
    monkeypatch.setitem(commands.SPECS, Command.JOG, dataclasses.replace(spec, argument=dataclasses.replace(
        spec.argument, check=boom)))  # fmt: skip
    ctl, _ = served
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(5.0)
        s.connect(str(ctl.path))
        s.sendall(b'{"command": "jog", "step": 0.001}\n')
        reply = json.loads(s.makefile("rb").readline() or b"null")
    assert reply is not None and not reply["accepted"], reply
    assert reply["reason"] == "the request could not be checked: TypeError: unsupported operand"
    assert request(ctl.path, {"command": "status"})["accepted"]
