"""A daemon on the simulated clock behind its real control socket: the loop in a thread, held between cycles by a
gate the test opens cycle by cycle, so what a request did is asserted on cycles, not on wall-clock time."""

from __future__ import annotations

import json
import queue
import socket
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hild.daemon.commands import Mailbox, OpState
from hild.daemon.ctlsocket import ControlPlane, ControlSocket
from hild.daemon.loop import Daemon
from tests.daemon_support import SimRun, run_sim

WALL_S = 30.0  # a bound on any one wait of the test (the VM stalls, a broken daemon must not hang the suite)


class Gate:
    """The loop's ``on_cycle`` hook: free-running, or held until the test grants cycles; ``hold_when`` holds it
    by itself on the first cycle its predicate is true (a short-lived state caught as it begins)."""

    def __init__(self) -> None:
        self.cv = threading.Condition()
        self.daemon: Daemon | None = None
        self.free = False
        self.credit = 0
        self.hold_when: Callable[[Daemon], bool] | None = None
        self.closed = False
        self.blocked = False  # the loop waits in the hook, at the start of a cycle

    def __call__(self, daemon: Daemon, now_ns: int) -> None:
        with self.cv:
            self.daemon = daemon
            if self.free and self.hold_when is not None and self.hold_when(daemon):
                self.free, self.hold_when = False, None
            self.blocked = True
            self.cv.notify_all()
            while not (self.free or self.credit > 0 or self.closed):
                self.cv.wait(WALL_S)
            self.blocked = False
            if not self.free and self.credit > 0:
                self.credit -= 1
            self.cv.notify_all()

    def cycles(self, n: int) -> None:
        """Let the loop run exactly ``n`` cycles and wait until it has (held again afterwards)."""
        with self.cv:
            self.free = False
            self.credit += n
            self.cv.notify_all()
            if not self.cv.wait_for(lambda: self.credit == 0 and self.blocked, WALL_S):
                raise TimeoutError(f"the loop did not run {n} cycles within {WALL_S} s")

    def until(self, pred: Callable[[Daemon], bool], limit: int = 20000, step: int = 20) -> None:
        """Run the loop until ``pred(daemon)`` (checked every ``step`` cycles), at most ``limit`` cycles."""
        for _ in range(0, limit, step):
            assert self.daemon is not None
            if pred(self.daemon):
                return
            self.cycles(step)
        raise AssertionError(f"not reached in {limit} cycles (state {self.daemon.op_state() if self.daemon else '?'})")

    def run_free(self, hold_when: Callable[[Daemon], bool] | None = None) -> None:
        with self.cv:
            self.hold_when = hold_when
            self.free = True
            self.cv.notify_all()

    def wait_held(self) -> None:
        with self.cv:
            if not self.cv.wait_for(lambda: not self.free and self.blocked, WALL_S):
                raise TimeoutError("the loop was not held")

    def close(self) -> None:
        with self.cv:
            self.closed = True
            self.cv.notify_all()


class Watcher:
    """A ``watch`` client on the socket: every event it is sent, in a queue."""

    def __init__(self, path: Path) -> None:
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self.sock.settimeout(WALL_S)
        self.sock.connect(str(path))
        self.sock.sendall(b'{"command": "watch"}\n')
        self.file = self.sock.makefile("rb")
        first = json.loads(self.file.readline())
        assert first["watching"] is True, first
        self.events: queue.Queue[dict[str, Any]] = queue.Queue()
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self) -> None:
        try:
            for line in self.file:
                self.events.put(json.loads(line))
        except (OSError, ValueError):
            return

    def next_command_event(self, reason: str) -> dict[str, Any]:
        """The next ``command`` event with ``reason`` (other events skipped)."""
        while True:
            ev = self.events.get(timeout=WALL_S)
            if ev.get("event") == "command" and ev.get("reason") == reason:
                return ev

    def close(self) -> None:
        self.sock.close()


def send_line(path: Path, line: bytes, end: bytes = b"\n") -> dict[str, Any]:
    """One raw request line on a connection of its own (as ``hild ctl`` makes one), and the reply."""
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(WALL_S)
        s.connect(str(path))
        s.sendall(line + end)
        if not end:
            s.shutdown(socket.SHUT_WR)
        reply = s.makefile("rb").readline()
    assert reply, f"no reply to {line[:60]!r}"
    return json.loads(reply)


@dataclass
class Rig:
    daemon: Daemon
    gate: Gate
    ctl: ControlSocket
    watcher: Watcher
    path: Path
    result: list[SimRun] = field(default_factory=list)


@contextmanager
def served_daemon(
    cfg: Any, path: Path, plane_of: Callable[[Daemon], ControlPlane], **socket_args: Any
) -> Iterator[Rig]:
    """The daemon of ``cfg`` (lock-step emulator, fake clock) in a thread, held at its first cycle, serving
    ``path`` with the plane ``plane_of(daemon)``; stopped and joined on the way out."""
    gate = Gate()
    out: list[SimRun] = []
    errors: list[BaseException] = []

    def run() -> None:
        try:
            out.append(run_sim(cfg, on_cycle=gate, mailbox=Mailbox()))
        except BaseException as err:  # the test fails on it below
            errors.append(err)

    t = threading.Thread(target=run, name="test-loop")
    t.start()
    with gate.cv:
        assert gate.cv.wait_for(lambda: gate.daemon is not None, WALL_S)
    daemon = gate.daemon
    assert daemon is not None
    ctl = ControlSocket(path, plane_of(daemon), **socket_args).start()
    daemon.operator.listeners.append(ctl.publish)
    watcher = Watcher(path)
    rig = Rig(daemon, gate, ctl, watcher, path, out)
    try:
        yield rig
    finally:
        daemon.request_stop()
        gate.run_free()
        gate.close()
        t.join(WALL_S)
        watcher.close()
        ctl.close()
    assert not t.is_alive(), "the loop did not stop"
    assert not errors, errors


def held_in(rig: Rig, state: OpState) -> None:
    assert rig.daemon.op_state() is state, rig.daemon.op_state()


class Payload:
    """A Zenoh payload's stand-in: its length and its bytes."""

    def __init__(self, b: bytes) -> None:
        self.b = b

    def __len__(self) -> int:
        return len(self.b)

    def to_bytes(self) -> bytes:
        return self.b


class FakeQuery:
    """A query as Zenoh's callback hands it (no network): its replies, and ``done`` once it was answered."""

    def __init__(self, key: str, payload: bytes | None = None) -> None:
        self.key_expr = key
        self.payload = None if payload is None else Payload(payload)
        self.replies: list[dict[str, Any]] = []
        self.done = threading.Event()

    def __enter__(self) -> FakeQuery:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.done.set()

    def reply(self, key: str, payload: str) -> None:
        self.replies.append(json.loads(payload))


class FakeSession:
    """A session that keeps the queryables' callbacks, for a test to call as Zenoh would."""

    def __init__(self) -> None:
        self.callbacks: dict[str, Any] = {}

    def declare_queryable(self, key: str, callback: Any) -> Any:
        self.callbacks[key] = callback
        return type("Queryable", (), {"undeclare": lambda self: None})()
