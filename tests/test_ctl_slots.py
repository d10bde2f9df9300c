"""Control slots: idle clients are closed on the (injected) clock, a full socket makes room for a new client, watch
clients are bounded apart, accepts are rate-bounded, and no number of clients or a slow program check keeps an
``abort`` or a ``status`` from its answer. Deadlines: a request its client will no longer wait for is withdrawn,
never carried out later."""

from __future__ import annotations

import json
import select
import selectors
import socket
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest

from hild.daemon.commands import Command, Mailbox, OpState, Reply, Request, decide
from hild.daemon.ctlsocket import ControlPlane, ControlSocket, request

WALL_S = 20.0


class Clock:
    def __init__(self) -> None:
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now


@dataclass
class Served:
    ctl: ControlSocket
    box: Mailbox
    clock: Clock
    release: threading.Event
    entered: threading.Event
    taken: list[Command] = field(default_factory=list)
    state: str = "RUNNING"
    refused: list[tuple[str, str, str]] = field(default_factory=list)


@pytest.fixture
def served(tmp_path: Path) -> Iterator[Served]:
    clock = Clock()
    box = Mailbox()  # deadlines on the wall clock: the fake loop below answers at once
    release, entered = threading.Event(), threading.Event()
    s = Served(None, box, clock, release, entered)  # type: ignore[arg-type]

    def validate(cmd: Command, doc: dict[str, Any]) -> Any:
        if doc.get("program") == "slow":  # a check that takes as long as the test says
            entered.set()
            assert release.wait(WALL_S)
        return doc.get("program")

    plane = ControlPlane(box, validate, lambda: {"cycles": 1}, lambda: s.state, lambda *a: s.refused.append(a))
    s.ctl = ControlSocket(tmp_path / "rig.sock", plane, clock=clock, idle_timeout_s=10.0, accepts_per_s=100.0)
    s.ctl.start()
    stop = threading.Event()

    def loop() -> None:
        while not stop.is_set():
            req = box.poll()
            if req is not None:
                s.taken.append(req.command)
                why = decide(req.command, OpState.RUNNING)
                req.answer(Reply(why is None, why or f"{req.command.value} done", "RUNNING"))
            stop.wait(0.001)

    t = threading.Thread(target=loop)
    t.start()
    try:
        yield s
    finally:
        release.set()
        # the socket closed while the fake loop still answers: requests a test left queued behind a check are
        # decided, and the socket's threads end at once (with the loop gone first, the check thread waits on
        # an answer that never comes, until close gives up on it after 2 s)
        s.ctl.close()
        stop.set()
        t.join()


def _client(path: Path, data: bytes = b"") -> socket.socket:
    c = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    c.settimeout(WALL_S)
    c.connect(str(path))
    if data:
        c.sendall(data)
    return c


def _closed_with(c: socket.socket) -> dict[str, Any]:
    """The last word the daemon sent before closing ``c`` (waits for it)."""
    f = c.makefile("rb")
    line = f.readline()
    assert line, "closed without a word"
    assert f.readline() == b"", "still open"
    return json.loads(line)


def _still_open(c: socket.socket) -> bool:
    """Nothing to read on ``c`` now: no word from the daemon and no end of the connection."""
    readable, _, _ = select.select([c], [], [], 0)
    return not readable


def _round_trip(s: Served) -> None:
    """One status round trip: the IO thread has looked at its clients (and the clock) since the last change."""
    assert request(s.ctl.path, {"command": "status"})["accepted"]
    assert request(s.ctl.path, {"command": "status"})["accepted"]


def test_idle_clients_are_closed_on_the_clock_and_watchers_are_not(served: Served) -> None:
    s = served
    partial = _client(s.ctl.path, b'{"command": "ab')
    silent = _client(s.ctl.path)
    drip = _client(s.ctl.path, b"{")
    watcher = _client(s.ctl.path, b'{"command": "watch"}\n')
    assert json.loads(watcher.makefile("rb").readline())["watching"]
    _round_trip(s)
    s.clock.now += 6.0
    drip.sendall(b'"co')  # a byte now and then does not keep a slot: the time is to a complete request
    _round_trip(s)
    s.clock.now += 3.9
    _round_trip(s)
    assert _still_open(partial) and _still_open(silent) and _still_open(drip)
    s.clock.now += 0.2  # 10.1 s since each connected
    assert _closed_with(partial)["reason"] == "closed: a partial request for 10 s"
    assert _closed_with(silent)["reason"] == "closed: no request for 10 s"
    assert _closed_with(drip)["reason"] == "closed: a partial request for 10 s"
    s.clock.now += 1000.0
    _round_trip(s)
    assert _still_open(watcher)
    assert s.ctl.timed_out == 3
    # a client that keeps sending requests keeps its slot: the time counts from its last answer
    busy = _client(s.ctl.path)
    f = busy.makefile("rb")
    for _ in range(3):
        s.clock.now += 9.0
        busy.sendall(b'{"command": "status"}\n')
        assert json.loads(f.readline())["accepted"]
    for c in (watcher, busy):
        c.close()


def test_sixteen_idle_clients_and_eight_watchers_do_not_lock_out_abort(served: Served) -> None:
    s = served
    idle = [_client(s.ctl.path, b'{"command": "st') for _ in range(16)]
    watchers = [_client(s.ctl.path, b'{"command": "watch"}\n') for _ in range(8)]
    for w in watchers:
        assert json.loads(w.makefile("rb").readline())["watching"]
    extra = _client(s.ctl.path, b'{"command": "watch"}\n')
    assert _closed_with(extra)["reason"] == "too many watch clients (8): try again later"
    r = request(s.ctl.path, {"command": "abort"})
    assert r["accepted"] and r["reason"] == "abort done" and s.taken == [Command.ABORT]
    # a new connection with 16 clients open took the place of the one idle the longest, oldest first (a
    # connection counts as a client until its first line says watch, so how many were pushed out is the timing's)
    assert request(s.ctl.path, {"command": "status"})["accepted"]
    n = s.ctl.evicted
    assert 1 <= n <= 16
    for c in idle[:n]:
        assert "this one was idle the longest" in _closed_with(c)["reason"]
    assert all(_still_open(c) for c in idle[n:]) and all(_still_open(w) for w in watchers)
    for c in idle + watchers:
        c.close()


def test_a_slow_program_check_does_not_delay_abort_or_status(served: Served) -> None:
    s = served
    s.state = "READY"  # a program is checked only where the table allows it
    slow: list[dict[str, Any]] = []
    t = threading.Thread(target=lambda: slow.append(request(s.ctl.path, {"command": "load", "program": "slow"}, 15)))
    t.start()
    assert s.entered.wait(WALL_S)  # the worker is in the check
    r = request(s.ctl.path, {"command": "abort"}, timeout_s=5.0)
    assert r["accepted"] and not slow, r  # answered while the check still runs
    assert request(s.ctl.path, {"command": "status"}, timeout_s=5.0)["accepted"]
    assert not slow
    s.release.set()
    t.join(WALL_S)
    assert slow and slow[0]["accepted"] is False  # the fake loop's table is RUNNING's: load refused there
    assert s.taken == [Command.ABORT, Command.LOAD]


def test_sixteen_clients_waiting_for_program_checks_do_not_lock_out_abort(served: Served) -> None:
    """Every slot held by a client whose request waits (a slow check in READY): those beyond the worker's queue
    are refused as busy at once, so a slot can always be made for an abort."""
    s = served
    s.state = "READY"
    loads = [_client(s.ctl.path, b'{"command": "load", "program": "slow", "timeout_s": 30}\n') for _ in range(16)]
    assert s.entered.wait(WALL_S)
    r = request(s.ctl.path, {"command": "abort"}, timeout_s=5.0)
    assert r["accepted"] and Command.ABORT in s.taken
    assert s.ctl.refused_busy >= 16 - 1 - 4 - 1  # one in the check, four queued (one slot may have been made)
    s.release.set()
    for c in loads:
        c.close()


def test_an_accept_storm_is_taken_at_a_bounded_rate_and_never_reaches_the_loop(served: Served) -> None:
    s = served
    storm = []
    for _ in range(200):  # the kernel's backlog holds what the daemon has not taken
        c = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        c.setblocking(False)
        try:
            c.connect(str(s.ctl.path))
        except (BlockingIOError, ConnectionRefusedError):
            c.close()
            continue
        storm.append(c)
    c0 = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)  # one more, after the burst is spent
    c0.settimeout(0.5)
    assert s.ctl.accepted <= 64 + 1  # the burst, on a clock that did not move
    ticking = threading.Event()

    def tick() -> None:  # time goes on (0.1 s per 10 ms): tokens again, the backlog is taken at the bounded rate
        while not ticking.wait(0.01):
            s.clock.now += 0.1

    t = threading.Thread(target=tick)
    t.start()
    try:
        r = request(s.ctl.path, {"command": "abort"})
    finally:
        ticking.set()
        t.join()
    assert r["accepted"]
    assert s.box.submitted == 1 and s.taken == [Command.ABORT]  # the loop saw one request: the abort
    for c in storm:
        c.close()
    c0.close()


# ----- deadlines ---------------------------------------------------------------------------------------------------
def test_a_request_the_loop_did_not_take_by_its_deadline_is_withdrawn_on_both_sides() -> None:
    clock = Clock()
    box = Mailbox(clock=clock)
    out: list[Reply] = []
    req = Request(Command.START, "op")
    t = threading.Thread(target=lambda: out.append(box.submit(req, timeout_s=WALL_S, state="READY")))
    t.start()
    while not box._q:
        pass
    clock.now += WALL_S + 0.001  # the client's time is up before the loop looked
    assert box.poll() is None  # the loop does not act on it
    t.join(WALL_S)
    assert out and not out[0].accepted and "withdrawn" in out[0].reason and box.timed_out == 1
    assert req.withdrawn and req.reply is None
    # one the loop takes in time is acted on and answered
    req2 = Request(Command.STOP, "op")
    t = threading.Thread(target=lambda: out.append(box.submit(req2, timeout_s=WALL_S)))
    t.start()
    while not box._q:
        pass
    clock.now += WALL_S - 0.001
    taken = box.poll()
    assert taken is req2
    taken.answer(Reply(True, "stopping", "STOPPING"))
    t.join(WALL_S)
    assert out[1].accepted


def test_a_check_that_outlasts_the_clients_timeout_is_not_carried_out() -> None:
    clock = Clock()
    box = Mailbox(clock=clock)
    audits: list[tuple[str, str, str]] = []

    def slow_check(cmd: Command, doc: dict[str, Any]) -> Any:
        clock.now += 2.0  # the check took 2 s
        return "checked"

    plane = ControlPlane(box, slow_check, dict, lambda: "READY", lambda *a: audits.append(a))
    r = plane.handle({"command": "start", "program": "demo", "timeout_s": 1.0}, "op", received=clock())
    assert not r["accepted"] and r["reason"].startswith("withdrawn, nothing done: checking the request took 2.0 s")
    assert box.submitted == 0 and audits and audits[0][2] == r["reason"]
    # with time enough, the same request reaches the mailbox with what is left of its deadline
    plane2 = ControlPlane(box, slow_check, dict, lambda: "READY")
    done: list[dict[str, Any]] = []
    t0 = clock()
    t = threading.Thread(
        target=lambda: done.append(plane2.handle({"command": "start", "program": "d", "timeout_s": 5}, "op", t0))
    )
    t.start()
    while not box._q:
        pass
    req = box._q[0]
    assert req.deadline == pytest.approx(t0 + 5 - 0.25)  # the client's timeout less the reply's margin
    assert req.argument == "checked"
    clock.now = req.deadline + 0.01
    assert box.poll() is None
    t.join(WALL_S)
    assert not done[0]["accepted"] and "withdrawn" in done[0]["reason"]


def test_hild_ctl_tells_the_daemon_its_timeout(tmp_path: Path) -> None:
    """``request`` sends ``timeout_s`` (its own wait) with every request: the daemon's deadline is under it."""
    seen: list[dict[str, Any]] = []
    box = Mailbox()

    def validate(cmd: Command, doc: dict[str, Any]) -> Any:
        seen.append(doc)

    plane = ControlPlane(box, validate, dict, lambda: "READY")
    ctl = ControlSocket(tmp_path / "x.sock", plane).start()
    try:
        r = request(ctl.path, {"command": "hold"}, timeout_s=0.4)  # nobody polls: withdrawn, and said so in time
    finally:
        ctl.close()
    assert seen[0]["timeout_s"] == 0.4
    assert not r["accepted"] and "withdrawn" in r["reason"] and box.poll() is None


def test_a_reply_for_a_client_that_reset_does_not_take_the_slot_of_the_next_one_on_its_descriptor(
    served: Served,
) -> None:
    """A client resets its connection while its request is in a check; the next connection is given the same
    descriptor number; the late reply is for the client that is gone, and must not close or orphan the new one."""
    s = served
    s.state = "READY"
    gone = _client(s.ctl.path, b'{"command": "status"}\n{"command": "load", "program": "slow", "timeout_s": 30}\n')
    assert s.entered.wait(WALL_S)  # the load is in the check; the status's reply waits unread in `gone`
    (fd,) = s.ctl._clients
    gone.close()  # unread data: the daemon's side reads ECONNRESET and drops the client, its request in the worker
    deadline = time.monotonic() + WALL_S
    while len(s.ctl._clients) and time.monotonic() < deadline:
        time.sleep(0.005)
    assert not s.ctl._clients, "the reset client was not dropped"
    fresh = _client(s.ctl.path)
    while not s.ctl._clients and time.monotonic() < deadline:
        time.sleep(0.005)
    assert list(s.ctl._clients) == [fd]  # the kernel gives the lowest free descriptor: the one of `gone`
    s.release.set()  # the check ends: its reply is for the client that reset
    while Command.LOAD not in s.taken and time.monotonic() < deadline:
        time.sleep(0.005)
    _round_trip(s)  # the IO thread has delivered (or dropped) the late reply
    fresh.sendall(b'{"command": "status"}\n')
    f = fresh.makefile("rb")
    assert json.loads(f.readline())["accepted"]
    assert list(s.ctl._clients) == [fd]
    fresh.close()


def test_an_event_for_a_client_evicted_earlier_in_the_same_batch_does_not_drop_the_one_given_its_number(
    tmp_path: Path,
) -> None:
    """One pass of the IO thread: the accept evicts the idle client whose input is also in the batch, and the new
    connection is given its descriptor number. The evicted client's event is then stale: it must not drop or
    orphan the new client (which would never get its answer). Driven by hand, one step at a time, no thread."""
    box = Mailbox()
    plane = ControlPlane(box, lambda cmd, doc: None, lambda: {}, lambda: "RUNNING", lambda *a: None)
    ctl = ControlSocket(tmp_path / "rig.sock", plane, clock=Clock(), max_clients=15)
    try:
        idle = [_client(ctl.path, b'{"command": "st') for _ in range(15)]
        ctl._accept()
        first = next(iter(ctl._clients.values()))
        watchers = [_client(ctl.path, b'{"command": "watch"}\n') for _ in range(2)]
        # the first watcher evicts the client idle the longest; the second is given its number
        ctl._accept()
        assert ctl.evicted == 2 and ctl._clients[first.fd] is not first
        new = ctl._clients[first.fd]
        ctl._read(first)  # the evicted client's input event, from the same select batch
        assert ctl._clients.get(first.fd) is new
        for c in list(ctl._clients.values()):
            ctl._read(c)
        for w in watchers:
            assert json.loads(w.makefile("rb").readline())["watching"]
        for c in idle + watchers:
            c.close()
    finally:
        ctl.close()


def test_requests_sent_together_before_the_client_half_closes_are_all_answered(tmp_path: Path) -> None:
    """``printf 'status\\nabort\\n' | socat - UNIX:...``: both lines, then the end of the client's input, before the
    first is answered. The first reply must not close the connection with the second request unread: it was
    never carried out nor answered (an abort, say). Driven by hand, one step at a time, no thread."""
    box = Mailbox()
    plane = ControlPlane(box, lambda cmd, doc: None, lambda: {}, lambda: "RUNNING", lambda *a: None)
    ctl = ControlSocket(tmp_path / "rig.sock", plane, clock=Clock())
    lane = ctl._queues["reserved"]
    try:
        c = _client(ctl.path, b'{"command": "status"}\n{"command": "status", "timeout_s": 2}\n')
        c.shutdown(socket.SHUT_WR)
        ctl._accept()
        (sc,) = ctl._clients.values()
        ctl._read(sc)  # both lines: the first is taken, the second waits behind it
        ctl._read(sc)  # the end of the client's input
        answered = []
        while not lane.empty():
            client, doc, received = lane.get_nowait()
            answered.append(doc)
            ctl._done.append((client, plane.handle(doc, client.who, received)))
            ctl._deliver()
        assert answered == [{"command": "status"}, {"command": "status", "timeout_s": 2}]
        f = c.makefile("rb")
        assert json.loads(f.readline())["accepted"] and json.loads(f.readline())["accepted"]
        assert f.readline() == b"" and not ctl._clients  # then closed, nothing left behind
        c.close()
    finally:
        ctl.close()


def test_hild_ctl_watch_refused_by_the_daemon_exits_1_and_says_why(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The daemon's first line to a watch is ``watching`` or a refusal (too many watch clients); a refusal is
    exit 1 with its reason, as for any other command, not exit 0 without a word."""
    from hild.cli import main

    plane = ControlPlane(Mailbox(), lambda cmd, doc: None, dict, lambda: "READY", lambda *a: None)
    ctl = ControlSocket(tmp_path / "rig.sock", plane, max_watchers=0).start()
    try:
        code = main(["ctl", "--socket", str(ctl.path), "--timeout", "5", "watch"])
    finally:
        ctl.close()
    out = capsys.readouterr()
    assert code == 1, (code, out)
    assert "too many watch clients (0): try again later" in out.out + out.err


def test_a_flood_of_bad_lines_in_one_read_is_not_answered_line_by_line_on_the_io_thread(tmp_path: Path) -> None:
    """64 KiB of newlines is 65536 requests refused at once, each with its reply and audit: seconds of the one IO
    thread's time (every other client, an abort's included, waits behind it), and megabytes of replies for a
    client that reads none. Bad lines refused in a row are bounded; then the client is told why and closed."""
    from hild.daemon.ctlsocket import MAX_LINE, MAX_REFUSED_IN_A_ROW

    audits: list[tuple[str, str, str]] = []
    plane = ControlPlane(Mailbox(), lambda cmd, doc: None, dict, lambda: "RUNNING", lambda *a: audits.append(a))
    ctl = ControlSocket(tmp_path / "rig.sock", plane, clock=Clock())
    try:
        c = _client(ctl.path, b"\n" * MAX_LINE)
        ctl._accept()
        (sc,) = ctl._clients.values()
        ctl._read(sc)
        assert len(audits) == MAX_REFUSED_IN_A_ROW + 1, len(audits)
        lines = c.makefile("rb").read().splitlines()
        assert len(lines) == MAX_REFUSED_IN_A_ROW + 1 and not ctl._clients
        assert all("not JSON" in json.loads(line)["reason"] for line in lines[:-1])
        assert json.loads(lines[-1])["reason"] == (
            f"closed: {MAX_REFUSED_IN_A_ROW} requests in a row refused at once; the rest is not read"
        )
        c.close()
    finally:
        ctl.close()


def _io_pass(ctl: ControlSocket) -> None:
    """One pass of the IO thread's loop (``ControlSocket._serve``), by hand: what the selector reports, then the
    workers' replies and the clock's work."""
    for key, mask in ctl._sel.select(0):
        if key.data == "listen":
            ctl._accept()
        elif key.data != "wake":
            if mask & selectors.EVENT_READ and ctl._live(key.data):
                ctl._read(key.data)
            if mask & selectors.EVENT_WRITE and ctl._live(key.data):
                ctl._flush(key.data)
    ctl._deliver()
    ctl._expire()


def _push(c: socket.socket, data: bytes) -> int:
    """Send what ``c`` takes of ``data`` without blocking; the bytes sent."""
    try:
        return c.send(data)
    except BlockingIOError:
        return 0


def test_a_client_sending_while_its_request_is_answered_is_not_read_without_bound(tmp_path: Path) -> None:
    """While a request is answered (a program check, a wait for the loop: up to a minute) the client's further
    input is kept for after it; a client that streams meanwhile must be held back by the kernel's buffers, not
    grow the daemon's memory without bound. Driven by hand: the passes of the IO thread are the test's."""
    from hild.daemon.ctlsocket import MAX_LINE

    plane = ControlPlane(Mailbox(), lambda cmd, doc: None, dict, lambda: "RUNNING", lambda *a: None)
    ctl = ControlSocket(tmp_path / "rig.sock", plane, clock=Clock())
    try:
        ctl._listen(True)
        c = _client(ctl.path, b'{"command": "load", "program": "p"}\n')
        c.setblocking(False)
        _io_pass(ctl)
        _io_pass(ctl)
        (sc,) = ctl._clients.values()
        assert sc.busy  # its load waits for the worker
        for _ in range(100):
            _push(c, b"x" * (1 << 16))
            _io_pass(ctl)
        assert len(sc.inbuf) <= 2 * (MAX_LINE + 1), len(sc.inbuf)
        client, doc, received = ctl._queues["work"].get_nowait()  # the load is answered: then the rest is read
        ctl._done.append((client, plane.handle(doc, client.who, received)))
        for _ in range(100):
            _io_pass(ctl)
        c.setblocking(True)
        first, last = c.makefile("rb").read().splitlines()
        assert json.loads(first)["reason"] == "a program is running: stop or hold it first"
        assert json.loads(last)["reason"] == f"request of more than {MAX_LINE} bytes is longer than {MAX_LINE}"
        assert not ctl._clients
        c.close()
    finally:
        ctl.close()


def test_a_client_that_reads_no_replies_is_not_answered_without_bound(tmp_path: Path) -> None:
    """A client streaming requests and reading none of the replies: they wait in the kernel, then in the daemon;
    past a bound the daemon takes no more of its requests until it reads, and then answers every one."""
    from hild.daemon.ctlsocket import MAX_LINE

    plane = ControlPlane(Mailbox(), lambda cmd, doc: None, lambda: {"pad": "x" * 4000}, lambda: "READY")
    ctl = ControlSocket(tmp_path / "rig.sock", plane, clock=Clock())
    lane = ctl._queues["reserved"]

    def worker() -> None:
        while not lane.empty():
            client, doc, received = lane.get_nowait()
            ctl._done.append((client, plane.handle(doc, client.who, received)))

    try:
        ctl._listen(True)
        c = _client(ctl.path)
        c.setblocking(False)
        line = b'{"command": "status"}\n'
        pending, sent = line * 2000, 0
        for _ in range(400):
            n = _push(c, pending)
            sent, pending = sent + n, pending[n:]
            _io_pass(ctl)
            worker()
            _io_pass(ctl)
        (sc,) = ctl._clients.values()
        assert len(sc.outbuf) <= 2 * MAX_LINE, len(sc.outbuf)
        # the client reads now (and sends the rest of its requests): every one is answered, its end not waited for
        got, replies = bytearray(), 0
        for _ in range(100000):
            n = _push(c, pending) if pending else 0
            sent, pending = sent + n, pending[n:]
            try:
                data = c.recv(1 << 20)
            except BlockingIOError:
                data = b""
            got += data
            replies += data.count(b"\n")
            if replies == 2000:
                break
            _io_pass(ctl)
            worker()
        assert sent == 2000 * len(line) and got.count(b"\n") == 2000
        c.shutdown(socket.SHUT_WR)
        for _ in range(100):
            _io_pass(ctl)
        assert all(json.loads(x)["accepted"] for x in got.splitlines()) and not ctl._clients
        c.close()
    finally:
        ctl.close()


def test_a_client_closed_whose_last_words_are_never_read_is_let_go(tmp_path: Path) -> None:
    """A client that reads nothing is closed when idle, but its last word cannot be sent (its buffers are full):
    it must not stay a client for ever (a descriptor and a slot each; enough of them and the daemon can open
    no connection at all). Given the idle time once more to read, it is dropped."""
    clock = Clock()
    plane = ControlPlane(Mailbox(), lambda cmd, doc: None, lambda: {"pad": "x" * 4000}, lambda: "READY")
    ctl = ControlSocket(tmp_path / "rig.sock", plane, clock=clock, idle_timeout_s=10.0)
    lane = ctl._queues["reserved"]
    try:
        ctl._listen(True)
        c = _client(ctl.path)
        c.setblocking(False)
        pending = b'{"command": "status"}\n' * 2000
        for _ in range(400):
            pending = pending[_push(c, pending) :]
            _io_pass(ctl)
            while not lane.empty():
                client, doc, received = lane.get_nowait()
                ctl._done.append((client, plane.handle(doc, client.who, received)))
            _io_pass(ctl)
        (sc,) = ctl._clients.values()
        assert sc.outbuf and not sc.busy  # what it does not read waits in the daemon
        clock.now += 10.5
        _io_pass(ctl)
        assert ctl.timed_out == 1 and sc.eof and sc.outbuf  # closed, its last word not sent: it reads nothing
        clock.now += 10.5
        _io_pass(ctl)
        assert not ctl._clients and sc.conn.fileno() == -1
        c.close()
    finally:
        ctl.close()


def test_an_accept_that_fails_for_want_of_descriptors_is_not_tried_again_in_a_busy_loop(tmp_path: Path) -> None:
    """When the daemon is out of descriptors (EMFILE) the listening socket stays readable and every accept fails:
    the IO thread must not spin on it (a core, and the GIL the control loop needs) but try again at the accept
    rate. The clock stands still here: one try, however many passes."""
    import errno

    class Listener:  # the real listening socket, whose accept fails as when no descriptor is left
        def __init__(self, sock: socket.socket) -> None:
            self.sock, self.tries = sock, 0

        def fileno(self) -> int:
            return self.sock.fileno()

        def accept(self) -> Any:
            self.tries += 1
            raise OSError(errno.EMFILE, "Too many open files")

        def close(self) -> None:
            self.sock.close()

    clock = Clock()
    plane = ControlPlane(Mailbox(), lambda cmd, doc: None, dict, lambda: "READY")
    ctl = ControlSocket(tmp_path / "rig.sock", plane, clock=clock)
    listener = ctl.sock = Listener(ctl.sock)  # type: ignore[assignment]
    try:
        ctl._listen(True)
        c = _client(ctl.path)  # in the backlog: the listening socket is readable
        for _ in range(50):
            _io_pass(ctl)
        assert listener.tries == 1, listener.tries
        clock.now += 1.0  # the accept rate's time: tried again
        for _ in range(5):
            _io_pass(ctl)
        assert listener.tries == 2, listener.tries
        c.close()
    finally:
        ctl.close()


def test_hild_ctl_watch_says_why_it_could_not_connect(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """As for every other command: a daemon whose backlog stays full (an accept storm) and a socket the user may
    not open (not in group hild) are exit 3 with the reason, not a traceback."""
    from hild.cli import main

    path = tmp_path / "full.sock"
    full = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    full.bind(str(path))
    full.listen(0)  # nobody accepts: the backlog fills
    queued = []
    try:
        while True:
            q = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            q.setblocking(False)
            queued.append(q)
            q.connect(str(path))
    except BlockingIOError:
        pass
    try:
        assert main(["ctl", "--socket", str(path), "--timeout", "0.3", "watch"]) == 3
        assert "took no connection: its backlog stayed full" in capsys.readouterr().err
    finally:
        for q in queued:
            q.close()
        full.close()

    def denied(self: socket.socket, address: Any) -> None:
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(socket.socket, "connect", denied)
    assert main(["ctl", "--socket", str(path), "watch"]) == 3
    assert "permission denied (are you in group hild?)" in capsys.readouterr().err


def test_hild_ctl_status_refused_prints_the_reason_not_an_empty_status(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A status the daemon refuses (busy, withdrawn, a status that could not be read) carries no status document:
    hild ctl must say why, not render an empty one ('0 cycles, 0 overruns') as if the daemon had said so."""
    from hild.cli import main

    def status() -> dict[str, Any]:
        raise RuntimeError("no status yet")

    plane = ControlPlane(Mailbox(), lambda cmd, doc: None, status, lambda: "INIT", lambda *a: None)
    ctl = ControlSocket(tmp_path / "rig.sock", plane).start()
    try:
        code = main(["ctl", "--socket", str(ctl.path), "status"])
    finally:
        ctl.close()
    out = capsys.readouterr().out
    assert code == 1
    assert "status: refused: the request could not be checked: RuntimeError: no status yet (state INIT)" in out
    assert "0 cycles" not in out


def test_clients_polling_status_do_not_lock_out_abort(tmp_path: Path) -> None:
    """abort and status share the reserved worker and its queue; clients asking for status faster than it
    answers filled that queue, and an abort arriving then was refused 'busy' (seen with fourteen clients
    polling status: one abort in twelve refused). Status leaves room for aborts. Driven by hand: no worker runs,
    so the queue is as full as the statuses make it."""
    from hild.daemon.ctlsocket import RESERVED_QUEUE

    plane = ControlPlane(Mailbox(), lambda cmd, doc: None, dict, lambda: "RUNNING", lambda *a: None)
    ctl = ControlSocket(tmp_path / "rig.sock", plane, clock=Clock())
    try:
        pollers = [_client(ctl.path, b'{"command": "status"}\n') for _ in range(RESERVED_QUEUE)]
        aborter = _client(ctl.path, b'{"command": "abort"}\n')
        ctl._accept()
        clients = sorted(ctl._clients.values(), key=lambda c: c.fd)  # in the order they connected
        for c in clients:
            ctl._read(c)
        assert clients[-1].busy, "the abort was refused: " + aborter.makefile("rb").readline().decode()
        assert ctl._queues["reserved"].qsize() <= RESERVED_QUEUE
        assert sum(c.busy for c in clients[:-1]) < RESERVED_QUEUE  # some statuses were told busy instead
        for c in pollers + [aborter]:
            c.close()
    finally:
        ctl.close()
