"""The local control socket: line-delimited JSON over a Unix-domain socket, served off the loop's thread.

One request per line, one reply per line::

    -> {"command": "start", "program": "demo", "timeout_s": 5}
    <- {"accepted": true, "reason": "started demo", "state": "RUNNING", "who": "uid 1000 (alice) pid 4242"}
    -> {"command": "status"}
    <- {"accepted": true, "reason": "", "state": "READY", "status": {...}}
    -> {"command": "watch"}
    <- {"event": ...}   one line per event until the client closes

Requests are parsed and validated here (size, JSON depth, known keys and command, the argument's type, all from
the command table :data:`~hild.daemon.commands.SPECS`; a program is loaded and checked by the operator's
``validate``, with the :class:`~hild.daemon.operator.ProgramChecker` the daemon was given) and only then submitted
to the loop's :class:`Mailbox`. Every request refused on the way (whatever the reason, an exception of the check
included) gets its reply and an audit event; nothing a client sends ends the daemon. The peer's identity comes from the
kernel (``SO_PEERCRED``), not from the request. The socket file is created with mode 0660 (group ``hild`` when
that group exists) in the runtime directory.

Serving: one thread does all the socket IO with a selector (accepting at a bounded rate, reading lines,
writing replies and ``watch`` events; a connection costs no thread), and two workers answer requests: one for
``abort`` and ``status`` alone, one for the rest (a program check runs there), so no check and no number of
clients delays an abort. A client that sends no complete request within ``idle_timeout_s`` is closed; when
``max_clients`` connections are open, a new one closes the one idle the longest (never one whose request is being
answered); ``watch`` clients are exempt from the idle timeout and bounded on their own (``max_watchers``).
"""

from __future__ import annotations

import contextlib
import functools
import grp
import json
import logging
import math
import os
import pwd
import queue
import selectors
import socket
import struct
import threading
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

from hild.daemon.commands import ARGUMENT_KEYS, SPECS, Command, Mailbox, OpState, Reply, Request, decide
from hild.errors import ConfigError, HildError

log = logging.getLogger(__name__)

MAX_LINE = 64 * 1024
MAX_CLIENTS = 16
MAX_WATCHERS = 8
MAX_DEPTH = 8
#: Requests of one client refused at once in a row (bad lines) before it is closed: one read is bounded work.
MAX_REFUSED_IN_A_ROW = 16
#: A client that sends no complete request for this long is closed (``watch`` clients excepted) [s].
IDLE_TIMEOUT_S = 10.0
#: New connections taken per second at most (and at once), so a storm of them is work bounded in time.
ACCEPTS_PER_S = 500.0
ACCEPT_BURST = 64
#: Connections the kernel holds for the daemon beyond those (``hild ctl`` tries again while it is full).
BACKLOG = 64
#: What a request may take from its arrival to the loop taking it, when it does not say (``timeout_s``) [s].
DEFAULT_TIMEOUT_S = 1.0
#: The client's ``timeout_s`` less this is the daemon's deadline: the reply reaches it before it gives up [s].
REPLY_MARGIN_S = 0.25
TIMEOUT_RANGE_S = (0.05, 60.0)
#: What ``hild ctl`` waits for an answer by default: a program check included [s].
CLIENT_TIMEOUT_S = 5.0
#: Commands answered by the reserved worker: never queued behind a program check.
RESERVED = frozenset(c for c, spec in SPECS.items() if spec.reserved)
#: Requests waiting for each worker at most (the rest are refused as busy at once).
RESERVED_QUEUE = 8
WORK_QUEUE = 4
#: Places of the reserved queue a ``status`` may not take: an ``abort`` finds one however many poll the status.
ABORT_ROOM = 2
_KEYS = ("command", *ARGUMENT_KEYS, "timeout_s")
_WATCH_BUFFER = 1 << 20  # bytes of events a slow watch client may have pending before events are dropped
_TICK_S = 0.05  # the IO thread looks at idle clients at least this often [s, wall]

Validate = Callable[[Command, dict[str, Any]], Any]


def peer_name(conn: socket.socket) -> str:
    """``uid N (name) pid P`` of the process at the other end, from the kernel."""
    try:
        creds = conn.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED, struct.calcsize("3i"))
        pid, uid, _gid = struct.unpack("3i", creds)
    except OSError:
        return "unknown peer"
    return f"uid {uid} ({_user(uid)}) pid {pid}"


@functools.lru_cache(maxsize=64)
def _user(uid: int) -> str:
    try:
        return pwd.getpwuid(uid).pw_name
    except KeyError:
        return "?"


def _depth(value: object) -> int:
    """Nesting depth of parsed JSON, without recursion."""
    deepest, stack = 0, [(value, 1)]
    while stack:
        v, d = stack.pop()
        deepest = max(deepest, d)
        if isinstance(v, dict):
            stack.extend((x, d + 1) for x in v.values())
        elif isinstance(v, list):
            stack.extend((x, d + 1) for x in v)
    return deepest


def _listening(path: Path) -> bool:
    """Whether a process accepts connections on the socket at ``path``."""
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(0.5)
        try:
            s.connect(str(path))
        except OSError:
            return False
        return True


def _no_constant(name: str) -> Any:
    raise ValueError(f"{name} is not a number a request may carry")


def parse_request(line: bytes) -> dict[str, object]:
    """A request line as a dict with a known ``command`` and well-typed fields; ``ValueError`` naming what is
    wrong (never echoing more than a few characters of it)."""
    if len(line) > MAX_LINE:
        raise ValueError(f"request of {len(line)} bytes is longer than {MAX_LINE}")
    try:
        doc = json.loads(line, parse_constant=_no_constant)
    except RecursionError as err:
        raise ValueError(f"request is not JSON it can take: nests deeper than {MAX_DEPTH} levels") from err
    except UnicodeDecodeError as err:
        raise ValueError("request is not JSON: not UTF-8") from err
    except json.JSONDecodeError as err:
        raise ValueError(f"request is not JSON: {err.msg} at character {err.pos}") from err
    except ValueError as err:  # NaN/Infinity, an integer of more than 4300 digits
        raise ValueError(f"request is not JSON it can take: {str(err)[:80]}") from err
    if not isinstance(doc, dict):
        raise ValueError("request must be a JSON object with a 'command'")
    if _depth(doc) > MAX_DEPTH:
        raise ValueError(f"request nests deeper than {MAX_DEPTH} levels")
    unknown = [k for k in doc if k not in _KEYS]
    if unknown:
        raise ValueError(f"request key {unknown[0][:40]!r} is not one of {', '.join(_KEYS)}")
    name = doc.get("command")
    known = [c.value for c in Command] + ["watch"]
    if not isinstance(name, str) or name not in known:
        shown = repr(name[:40]) if isinstance(name, str) else f"of type {type(name).__name__}"
        raise ValueError(f"command {shown} is not one of {', '.join(known)}")
    spec = SPECS.get(Command(name)) if name != "watch" else None
    arg = spec.argument if spec is not None else None
    for key in ARGUMENT_KEYS:
        if key in doc and (arg is None or arg.key != key):
            raise ValueError(f"{name} takes no {key}")
    if arg is not None and arg.key in doc:
        doc[arg.key] = arg.check(doc[arg.key])  # as its check reads it (a run's name without .json, a step a float)
    elif spec is not None and spec.required:
        raise ValueError(f"{name}: name the {arg.key if arg else 'argument'} to {name}")
    if "timeout_s" in doc:
        t = doc["timeout_s"]
        lo, hi = TIMEOUT_RANGE_S
        if isinstance(t, bool) or not isinstance(t, int | float) or not lo <= t <= hi:
            raise ValueError(f"timeout_s: a number of seconds in [{lo:g}, {hi:g}]")
    return doc


T = TypeVar("T")


def put_leaving_room(q: queue.Queue[T], item: T, command: str) -> None:
    """Put ``item`` (a request of ``command``) on ``q`` or raise ``queue.Full``; a ``status`` leaves
    :data:`ABORT_ROOM` places free, so that clients polling the status never fill the reserved queue before an
    abort. The caller makes its look at the room and its put one (one thread, or a lock)."""
    if command == Command.STATUS and q.qsize() >= q.maxsize - ABORT_ROOM:
        raise queue.Full
    q.put_nowait(item)


def describe(err: BaseException) -> str:
    """What a refused request's reply says about an exception of its check: the message of an error that names
    the problem, and the kind of failure for one that does not (a deep nesting, memory, a parser's own error)."""
    if (isinstance(err, HildError) or type(err) is ValueError) and str(err):  # ours: it names the key and limit
        return str(err)[:2000]
    if isinstance(err, RecursionError):
        return "the request's program nests too deeply to be checked (RecursionError)"
    if isinstance(err, MemoryError):
        return "the request's program needs more memory than a check may take (MemoryError)"
    kind = f"{type(err).__module__.split('.')[0]}.{type(err).__name__}".removeprefix("builtins.")
    text = str(err)[:200]
    return f"the request could not be checked: {kind}" + (f": {text}" if text else "")


class ControlPlane:
    """The transport-independent half of the control plane: a parsed request and who sent it in, a reply out.

    ``validate(command, request)`` loads and checks the command's argument (a program) off the loop and returns
    it, or raises naming what is wrong; ``on_refused(who, command, reason)`` records a request refused before it
    reached the loop (the loop records the ones it decides). Whatever ``validate`` raises (a ``csv.Error``, a
    ``RecursionError``, a ``MemoryError``), the request is refused with a reply naming it and an audit.

    A request's deadline is its arrival plus its ``timeout_s`` (what its client waits; ``DEFAULT_TIMEOUT_S``
    without one) less :data:`REPLY_MARGIN_S`: a check that ends after it, or a loop that did not take the request
    by then, withdraws it, and nothing is done that its client was not told. ``clock`` [s] is the deadlines'."""

    def __init__(
        self,
        mailbox: Mailbox,
        validate: Validate,
        status: Callable[[], dict[str, object]],
        state: Callable[[], str],
        on_refused: Callable[[str, str, str], None] | None = None,
        clock: Callable[[], float] | None = None,
    ) -> None:
        self.mailbox = mailbox
        self._validate = validate
        self._status = status
        self.state = state
        self._on_refused = on_refused
        self.clock = clock or mailbox.clock

    def deadline(self, doc: dict[str, object], received: float) -> float:
        t = doc.get("timeout_s", DEFAULT_TIMEOUT_S)
        return received + max(t - REPLY_MARGIN_S, 0.5 * t)

    def handle(self, doc: dict[str, object], who: str, received: float | None = None) -> dict[str, object]:
        """Answer one request (already through :func:`parse_request`; not ``watch``); never raises."""
        name = str(doc.get("command", "?"))
        try:
            return self._handle(doc, who, self.clock() if received is None else received)
        except Exception as err:  # a refused request never stops anything: it is answered and recorded
            log.exception("control request %s from %s failed", name, who)
            return self.refuse(who, name, describe(err))

    def _handle(self, doc: dict[str, Any], who: str, received: float) -> dict[str, Any]:
        state = self.state()
        command = Command(doc["command"])
        if command is Command.STATUS:
            return Reply(True, "", state, {"who": who, "status": self._status()}).as_dict()
        deadline = self.deadline(doc, received)
        arg = SPECS[command].argument
        if arg is not None and arg.checked and arg.key in doc:
            # refused by the table in this state (a fault latched, a program running): said so, nothing checked
            why = decide(command, OpState(state)) if state in OpState.__members__ else None
            if why is not None:
                return self.refuse(who, command.value, why, state)
        try:
            argument = self._validate(command, doc)
        except Exception as err:
            return self.refuse(who, command.value, describe(err), state)
        if self.clock() > deadline:
            took = self.clock() - received
            return self.refuse(
                who,
                command.value,
                f"withdrawn, nothing done: checking the request took {took:.1f} s, longer than it may wait "
                f"(timeout_s {doc.get('timeout_s', DEFAULT_TIMEOUT_S):g})",
                state,
            )
        shown = doc.get(arg.key) if arg is not None else None
        text = command.value + (f" {shown}" if isinstance(shown, str | int | float) else "")
        wait = max(0.0, deadline - self.clock())
        reply = self.mailbox.submit(Request(command, who, argument, text), wait, state)
        return {**reply.as_dict(), "who": who}

    def refuse(self, who: str, command: str, reason: str, state: str | None = None) -> dict[str, object]:
        """The reply to a request refused before the loop, and its audit."""
        self.refused(who, command, reason)
        if state is None:
            try:
                state = self.state()
            except Exception:
                state = "?"
        return Reply(False, reason, state, {"who": who}).as_dict()

    def refused(self, who: str, command: str, reason: str) -> None:
        if self._on_refused is not None:
            try:
                self._on_refused(who, command, reason)
            except Exception:
                log.exception("audit of a refused request failed")


class _Client:
    __slots__ = ("busy", "conn", "dropped", "eof", "fd", "held", "inbuf", "mask", "outbuf", "since", "watch", "who")

    def __init__(self, conn: socket.socket, now: float) -> None:
        self.conn = conn
        self.fd = conn.fileno()
        self.mask = 0  # what the selector watches it for (0: not registered)
        self.inbuf = bytearray()
        self.outbuf = bytearray()
        self.since = now  # the start of the current idle time: the accept, or the last reply
        self.busy = False  # a request of it is being answered
        self.held = False  # its next requests wait until it reads the replies it has pending
        self.watch = False
        self.eof = False
        self.who = ""
        self.dropped = 0


class ControlSocket:
    """Serves the control socket: :meth:`start` starts its threads, :meth:`close` stops them and removes the
    socket file. The socket is bound (and a live daemon on it refused) in the constructor; ``plane`` may be
    given then or set before :meth:`start`. ``clock`` [s] times idle clients and the accept rate."""

    def __init__(
        self,
        path: Path,
        plane: ControlPlane | None = None,
        group: str = "hild",
        *,
        clock: Callable[[], float] = time.monotonic,
        idle_timeout_s: float = IDLE_TIMEOUT_S,
        max_clients: int = MAX_CLIENTS,
        max_watchers: int = MAX_WATCHERS,
        accepts_per_s: float = ACCEPTS_PER_S,
    ) -> None:
        if not (idle_timeout_s > 0 and math.isfinite(idle_timeout_s)) or max_watchers < 0:
            raise ValueError("idle_timeout_s > 0, max_watchers >= 0")
        if max_clients <= RESERVED_QUEUE + WORK_QUEUE + 2:  # one in each worker besides the queues
            raise ValueError(f"max_clients {max_clients}: more than {RESERVED_QUEUE + WORK_QUEUE + 2} needed")
        self.path = Path(path)
        self.plane = plane
        self.clock = clock
        self.idle_timeout_s = idle_timeout_s
        self.max_clients = max_clients
        self.max_watchers = max_watchers
        self._rate = accepts_per_s
        self._tokens = float(ACCEPT_BURST)
        self._refilled = clock()
        self._closing = threading.Event()
        self._clients: dict[int, _Client] = {}
        self._watchers = 0
        self._events: deque[dict[str, Any]] = deque(maxlen=1024)
        self._done: deque[tuple[_Client, dict[str, Any]]] = deque()
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        self._woken = False
        self.accepted = self.evicted = self.timed_out = self.refused_busy = 0
        self.sock = self._bind(group)
        self.sock.setblocking(False)
        self._sel = selectors.DefaultSelector()
        self._listening = False
        # Bounded well under max_clients: requests beyond are refused at once (their clients idle and may be
        # closed for a new one), so clients waiting for answers can never hold every slot.
        self._queues = {"reserved": queue.Queue[Any](RESERVED_QUEUE), "work": queue.Queue[Any](WORK_QUEUE)}
        self._threads = [threading.Thread(target=self._serve, name="hild-ctl", daemon=True)] + [
            threading.Thread(target=self._work, args=(q,), name=f"hild-ctl-{name}", daemon=True)
            for name, q in self._queues.items()
        ]

    def _bind(self, group: str) -> socket.socket:
        p = self.path
        if not p.parent.is_dir():
            raise ConfigError(f"control.socket = {str(p)!r}: the directory {str(p.parent)!r} does not exist")
        if len(os.fsencode(p)) > 107:
            raise ConfigError(f"control.socket = {str(p)!r}: longer than the 107 bytes a Unix socket path may be")
        if p.is_symlink() or p.exists():
            if p.is_symlink() or not p.is_socket():
                raise ConfigError(f"control.socket = {str(p)!r}: exists and is not a socket")
            if _listening(p):
                raise ConfigError(f"control.socket = {str(p)!r}: another daemon is serving it (one daemon per rig)")
            p.unlink()  # a stale socket of a run that ended without removing it
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        old = os.umask(0o117)  # 0660 from the start: no window in which the socket is wider
        try:
            sock.bind(str(p))
        except OSError as err:
            sock.close()
            raise ConfigError(f"control.socket = {str(p)!r}: cannot bind: {err.strerror}") from err
        finally:
            os.umask(old)
        os.chmod(p, 0o660)
        with contextlib.suppress(KeyError, PermissionError):
            os.chown(p, -1, grp.getgrnam(group).gr_gid)
        sock.listen(BACKLOG)
        self._inode = os.stat(p).st_ino
        return sock

    def start(self) -> ControlSocket:
        if self.plane is None:
            raise ValueError("ControlSocket.start: no control plane attached")
        self._sel.register(self._wake_r, selectors.EVENT_READ, "wake")
        self._listen(True)
        for t in self._threads:
            t.start()
        return self

    def close(self) -> None:
        self._closing.set()
        self._wake()
        for q in self._queues.values():
            with contextlib.suppress(queue.Full):
                q.put_nowait(None)
        for t in self._threads:
            if t.is_alive():
                t.join(2.0)
        if not self._threads[0].is_alive():
            for c in list(self._clients.values()):
                self._drop(c)
        self.sock.close()
        self._sel.close()
        self._wake_r.close()
        self._wake_w.close()
        with contextlib.suppress(FileNotFoundError):
            if os.stat(self.path).st_ino == self._inode:  # ours still: not one a later daemon bound there
                self.path.unlink()

    def publish(self, event: dict[str, object]) -> None:
        """Hand an event to every ``watch`` client (the loop's call: a deque append and, at most once until the IO
        thread runs, one byte to wake it; serialised and sent there; dropped for a client that does not keep up)."""
        if self._watchers:
            self._events.append(event)
            self._wake()

    def _wake(self) -> None:
        if not self._woken:
            self._woken = True
            with contextlib.suppress(OSError):
                self._wake_w.send(b"\0")

    # -- the IO thread -----------------------------------------------------------------------------------------
    def _serve(self) -> None:
        try:
            while not self._closing.is_set():
                for key, mask in self._sel.select(_TICK_S):
                    if key.data == "wake":
                        with contextlib.suppress(OSError):
                            self._wake_r.recv(4096)
                        self._woken = False
                    elif key.data == "listen":
                        self._accept()
                    else:
                        c = key.data  # a client dropped earlier in this batch is skipped (its number may be reused)
                        if mask & selectors.EVENT_READ and self._live(c):
                            self._read(c)
                        if mask & selectors.EVENT_WRITE and self._live(c):
                            self._flush(c)
                self._deliver()
                self._expire()
        except Exception:  # never silently: the daemon goes on, an operator sees the socket is gone
            log.exception("control socket %s: its IO thread failed; operator commands are no longer served", self.path)

    def _listen(self, on: bool) -> None:
        if on and not self._listening:
            self._sel.register(self.sock, selectors.EVENT_READ, "listen")
        elif not on and self._listening:
            self._sel.unregister(self.sock)
        self._listening = on

    def _accept(self) -> None:
        now = self.clock()
        self._tokens = min(float(ACCEPT_BURST), self._tokens + (now - self._refilled) * self._rate)
        self._refilled = now
        while self._tokens >= 1.0:
            try:
                conn, _ = self.sock.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError:  # no descriptor left (EMFILE, ENFILE), no memory: tried again at the accept rate
                self._tokens = 0.0
                break
            self._tokens -= 1.0
            self.accepted += 1
            conn.setblocking(False)
            regular = [c for c in self._clients.values() if not c.watch]
            if len(regular) >= self.max_clients:
                idle = [c for c in regular if not c.busy]
                if not idle:
                    self._send_and_close(conn, "too many control clients, every one waiting for an answer")
                    continue
                oldest = min(idle, key=lambda c: c.since)
                self.evicted += 1
                why = f"closed: {self.max_clients} control clients are open and this one was idle the longest"
                self._say(oldest, why, close=True)
            c = _Client(conn, now)
            self._clients[c.fd] = c
            self._interest(c)
        self._listen(False)  # out of tokens: the backlog waits in the kernel until the next tick

    @staticmethod
    def _send_and_close(conn: socket.socket, reason: str) -> None:
        with contextlib.suppress(OSError):
            conn.send(json.dumps({"accepted": False, "reason": reason}).encode() + b"\n")
        conn.close()

    def _read(self, c: _Client) -> None:
        try:
            data = c.conn.recv(MAX_LINE + 1)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            self._drop(c)
            return
        if not data:
            c.eof = True
            self._lines(c)  # a last line without its end of line is refused as such
            if c.busy or c.outbuf:
                self._interest(c)
            else:
                self._drop(c)
            return
        if c.watch:
            return  # a watch client's further input is not read as requests
        c.inbuf += data
        self._lines(c)
        self._interest(c)  # not read further while a request's worth waits or its replies are not read

    def _lines(self, c: _Client) -> None:
        """Take the client's next complete request, if it has none waiting for an answer."""
        refused = 0
        while not c.busy and not c.watch and self._live(c):
            if len(c.outbuf) > MAX_LINE:  # it reads no replies: none more until it does (the IO pass resumes it)
                c.held = True
                return
            nl = c.inbuf.find(b"\n", 0, MAX_LINE + 1)
            if nl < 0:
                if len(c.inbuf) > MAX_LINE:  # the rest of an oversized line is not a request
                    self._refuse(c, f"request of more than {MAX_LINE} bytes is longer than {MAX_LINE}", close=True)
                elif c.eof and c.inbuf:
                    self._refuse(c, "request is not JSON: no end of line before the client closed", close=True)
                return
            if refused >= MAX_REFUSED_IN_A_ROW:  # a flood of bad lines: never one reply each on this thread
                why = f"closed: {MAX_REFUSED_IN_A_ROW} requests in a row refused at once; the rest is not read"
                self._refuse(c, why, close=True)
                return
            line = bytes(c.inbuf[:nl])
            del c.inbuf[: nl + 1]
            self._request(c, line)
            refused += not (c.busy or c.watch)

    def _request(self, c: _Client, line: bytes) -> None:
        assert self.plane is not None
        if not c.who:
            c.who = peer_name(c.conn)
        try:
            doc = parse_request(line)
        except ValueError as err:
            self._refuse(c, str(err))
            return
        except Exception as err:  # a check's own failure: refused all the same, this thread serves on
            log.exception("control request from %s could not be parsed", c.who)
            self._refuse(c, describe(err))
            return
        if doc["command"] == "watch":
            if self._watchers >= self.max_watchers:
                self._refuse(c, f"too many watch clients ({self.max_watchers}): try again later", close=True)
                return
            c.watch = True
            self._watchers += 1
            c.inbuf.clear()
            self._say_doc(c, {"watching": True, "state": self.plane.state()})
            return
        command = Command(doc["command"])
        q = self._queues["reserved" if command in RESERVED else "work"]
        try:  # this thread alone puts
            put_leaving_room(q, (c, doc, self.plane.clock()), command)  # the arrival, on the deadlines' clock
        except queue.Full:
            self.refused_busy += 1
            self._refuse(c, f"busy: {q.qsize()} control requests are already waiting")
            return
        c.busy = True

    def _refuse(self, c: _Client, reason: str, close: bool = False) -> None:
        assert self.plane is not None
        if not c.who:
            c.who = peer_name(c.conn)
        self._say_doc(c, self.plane.refuse(c.who, "?", reason), close)

    def _say(self, c: _Client, reason: str, close: bool = False) -> None:
        self._say_doc(c, {"accepted": False, "reason": reason}, close)

    def _say_doc(self, c: _Client, doc: dict[str, Any], close: bool = False) -> None:
        c.outbuf += json.dumps(doc, default=str).encode() + b"\n"
        c.since = self.clock()
        if close:
            c.eof = True
            c.inbuf.clear()
        self._flush(c)

    def _flush(self, c: _Client) -> None:
        if c.outbuf:
            try:
                sent = c.conn.send(c.outbuf)
            except (BlockingIOError, InterruptedError):
                sent = 0
            except OSError:
                self._drop(c)
                return
            del c.outbuf[:sent]
        if c.eof and not c.busy and not c.outbuf and not c.inbuf:  # requests it sent before its end: answered first
            self._drop(c)
        else:
            self._interest(c)

    def _interest(self, c: _Client) -> None:
        """Watch the client for what it can do next: read (unless it ended) and write (when a reply is pending)."""
        if not self._live(c):
            return
        reading = not c.eof and (c.watch or (len(c.inbuf) <= MAX_LINE and len(c.outbuf) <= MAX_LINE))
        mask = (selectors.EVENT_READ if reading else 0) | (selectors.EVENT_WRITE if c.outbuf else 0)
        if mask == c.mask:
            return
        if c.mask and mask:
            self._sel.modify(c.conn, mask, c)
        elif mask:
            self._sel.register(c.conn, mask, c)
        else:  # it ended, or a request's worth waits behind the one answered: nothing to watch until the answer
            self._sel.unregister(c.conn)
        c.mask = mask

    def _live(self, c: _Client) -> bool:
        """``c`` is still served: the client its descriptor number names, not one closed before whose number a
        later connection was given (a reply of a worker may come for a client dropped meanwhile)."""
        return self._clients.get(c.fd) is c

    def _drop(self, c: _Client) -> None:
        if not self._live(c):
            return
        del self._clients[c.fd]
        if c.mask:
            with contextlib.suppress(KeyError, ValueError):
                self._sel.unregister(c.conn)
            c.mask = 0
        with contextlib.suppress(OSError):  # unread input would make the close a reset, losing our last word
            for _ in range(4):
                if not c.conn.recv(MAX_LINE + 1):
                    break
        c.conn.close()
        if c.watch:
            self._watchers -= 1

    def _deliver(self) -> None:
        """Replies of the workers and events of the loop to their clients."""
        while self._done:
            c, reply = self._done.popleft()
            c.busy = False
            if not self._live(c):
                continue
            self._say_doc(c, reply)
            self._lines(c)  # a request sent behind this one
            self._interest(c)
        if self._events:
            lines = []
            while self._events:
                lines.append(json.dumps(self._events.popleft(), default=str).encode() + b"\n")
            blob = b"".join(lines)
            for c in list(self._clients.values()):
                if c.watch:
                    if len(c.outbuf) + len(blob) > _WATCH_BUFFER:
                        c.dropped += len(lines)
                        continue
                    c.outbuf += blob
                    self._flush(c)

    def _expire(self) -> None:
        now = self.clock()
        if not self._listening and self._tokens + (now - self._refilled) * self._rate >= 1.0:
            self._listen(True)
        for c in list(self._clients.values()):
            if c.held and len(c.outbuf) <= MAX_LINE:  # held back while its replies were not read: they are now
                c.held = False
                self._lines(c)
                self._interest(c)
            if not self._live(c):
                continue
            if not c.watch and not c.busy and not c.eof and now - c.since > self.idle_timeout_s:
                self.timed_out += 1
                what = "a partial request" if c.inbuf else "no request"
                self._say(c, f"closed: {what} for {self.idle_timeout_s:g} s", close=True)
            elif not c.watch and not c.busy and c.eof and now - c.since > self.idle_timeout_s:
                self._drop(c)  # closing, and its last words not read for as long: never a client for ever

    # -- the workers -------------------------------------------------------------------------------------------
    def _work(self, q: queue.Queue[Any]) -> None:
        assert self.plane is not None
        while True:
            try:
                item = q.get(timeout=0.2)
            except queue.Empty:
                if self._closing.is_set():
                    return
                continue
            if item is None:
                return
            c, doc, received = item
            reply = self.plane.handle(doc, c.who, received)
            self._done.append((c, reply))
            self._wake()


def _connect(s: socket.socket, path: Path, deadline: float) -> None:
    """Connect, trying again while the daemon's backlog is full (a storm of connections) until ``deadline``."""
    while True:
        try:
            s.connect(str(path))
            return
        except BlockingIOError as err:
            if time.monotonic() >= deadline:
                raise TimeoutError(f"the daemon on {path} took no connection: its backlog stayed full") from err
            time.sleep(0.01)


def request(path: Path, doc: dict[str, object], timeout_s: float = CLIENT_TIMEOUT_S) -> dict[str, object]:
    """One request to a control socket and its reply (the client side of ``hild ctl``).

    The request carries ``timeout_s`` (how long this waits), so the daemon withdraws it, never acting on it,
    unless its answer can arrive in time. ``ConnectionError`` with a clear message when no daemon listens,
    ``TimeoutError`` when it does not answer within ``timeout_s``."""
    lo, hi = TIMEOUT_RANGE_S
    doc = {**doc, "timeout_s": min(hi, max(lo, float(doc.get("timeout_s", timeout_s))))}
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(timeout_s)
        try:
            _connect(s, path, time.monotonic() + timeout_s)
        except FileNotFoundError as err:
            raise ConnectionError(f"no daemon: {path} does not exist (is hild running for this rig?)") from err
        except ConnectionRefusedError as err:
            raise ConnectionError(f"no daemon listens on {path} (it stopped or crashed)") from err
        except PermissionError as err:
            raise ConnectionError(f"{path}: permission denied (are you in group hild?)") from err
        try:
            s.sendall(json.dumps(doc).encode() + b"\n")
            line = s.makefile("rb").readline(MAX_LINE + 1)
        except TimeoutError as err:
            raise TimeoutError(f"the daemon on {path} did not answer within {timeout_s:g} s (stalled?)") from err
        except ConnectionResetError as err:
            raise ConnectionError(f"the daemon on {path} closed the connection without an answer") from err
    if not line:
        raise ConnectionError(f"the daemon on {path} closed the connection without an answer")
    try:
        reply = json.loads(line)
    except ValueError as err:
        raise ConnectionError(f"the daemon on {path} answered with something that is not JSON") from err
    if not isinstance(reply, dict):
        raise ConnectionError(f"the daemon on {path} answered with something that is not a reply")
    return reply
