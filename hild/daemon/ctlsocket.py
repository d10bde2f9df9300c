"""The local control socket: line-delimited JSON over a Unix-domain socket, served off the loop's thread.

One request per line, one reply per line::

    -> {"command": "start", "program": "demo"}
    <- {"accepted": true, "reason": "started demo", "state": "RUNNING", "who": "uid 1000 (alice) pid 4242"}
    -> {"command": "status"}
    <- {"accepted": true, "reason": "", "state": "READY", "status": {...}}
    -> {"command": "watch"}
    <- {"event": ...}   one line per event until the client closes

Requests are parsed and validated here (size, JSON depth, known command, its argument; a program is loaded and
checked by the daemon's ``validate`` callback) and only then submitted to the loop's :class:`Mailbox`.
The peer's identity comes from the kernel (``SO_PEERCRED``), not from the request. The socket file is created
with mode 0660 (group ``hild`` when that group exists) in the runtime directory.
"""

from __future__ import annotations

import contextlib
import grp
import json
import logging
import os
import pwd
import queue
import socket
import struct
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

from hild.daemon.commands import Command, Mailbox, Reply, Request
from hild.errors import ConfigError

log = logging.getLogger(__name__)

MAX_LINE = 64 * 1024
MAX_CLIENTS = 16
MAX_DEPTH = 8
#: How long a request waits for the loop (a loop that runs takes it within a cycle or two).
LOOP_TIMEOUT_S = 0.5
_EVENTS_PER_WATCHER = 1024

Validate = Callable[[Command, dict[str, Any]], Any]


def peer_name(conn: socket.socket) -> str:
    """``uid N (name) pid P`` of the process at the other end, from the kernel."""
    try:
        creds = conn.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED, struct.calcsize("3i"))
        pid, uid, _gid = struct.unpack("3i", creds)
    except OSError:
        return "unknown peer"
    try:
        name = pwd.getpwuid(uid).pw_name
    except KeyError:
        name = "?"
    return f"uid {uid} ({name}) pid {pid}"


def _depth(value: Any) -> int:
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


def parse_request(line: bytes) -> dict[str, Any]:
    """A request line as a dict with a known ``command``; ``ValueError`` naming what is wrong."""
    if len(line) > MAX_LINE:
        raise ValueError(f"request of {len(line)} bytes is longer than {MAX_LINE}")
    try:
        doc = json.loads(line)
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as err:
        raise ValueError(f"request is not JSON: {err.__class__.__name__}") from err
    if not isinstance(doc, dict):
        raise ValueError("request must be a JSON object with a 'command'")
    if _depth(doc) > MAX_DEPTH:
        raise ValueError(f"request nests deeper than {MAX_DEPTH} levels")
    name = doc.get("command")
    known = [c.value for c in Command] + ["watch"]
    if name not in known:
        raise ValueError(f"command {str(name)[:40]!r} is not one of {', '.join(known)}")
    return doc


class ControlPlane:
    """The transport-independent half of the control plane: a parsed request and who sent it in, a reply out.

    ``validate(command, request)`` loads and checks the command's argument (a program) off the loop and returns
    it, or raises ``ConfigError``/``ValueError`` naming what is wrong; ``on_refused(who, command, reason)``
    records a request refused before it reached the loop (the loop records the ones it decides)."""

    def __init__(
        self,
        mailbox: Mailbox,
        validate: Validate,
        status: Callable[[], dict[str, Any]],
        state: Callable[[], str],
        on_refused: Callable[[str, str, str], None] | None = None,
    ) -> None:
        self.mailbox = mailbox
        self._validate = validate
        self._status = status
        self.state = state
        self._on_refused = on_refused

    def handle(self, doc: dict[str, Any], who: str) -> dict[str, Any]:
        """Answer one request (already through :func:`parse_request`; not ``watch``)."""
        state = self.state()
        command = Command(doc["command"])
        if command is Command.STATUS:
            return Reply(True, "", state, {"who": who, "status": self._status()}).as_dict()
        try:
            argument = self._validate(command, doc)
        except (ConfigError, ValueError) as err:
            self.refused(who, command.value, str(err))
            return Reply(False, str(err), state, {"who": who}).as_dict()
        text = command.value + (f" {doc['program']}" if isinstance(doc.get("program"), str) else "")
        reply = self.mailbox.submit(Request(command, who, argument, text), LOOP_TIMEOUT_S, state)
        return {**reply.as_dict(), "who": who}

    def refused(self, who: str, command: str, reason: str) -> None:
        if self._on_refused is not None:
            self._on_refused(who, command, reason)


class ControlSocket:
    """Serves the control socket on its own threads; :meth:`close` stops them and removes the socket file."""

    def __init__(self, path: Path, plane: ControlPlane, group: str = "hild") -> None:
        self.path = Path(path)
        self.plane = plane
        self._watchers: list[queue.Queue[dict[str, Any] | None]] = []
        self._lock = threading.Lock()
        self._clients = threading.BoundedSemaphore(MAX_CLIENTS)
        self._closing = threading.Event()
        self.sock = self._bind(group)
        self._thread = threading.Thread(target=self._accept, name="hild-ctl", daemon=True)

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
        sock.listen(MAX_CLIENTS)
        self._inode = os.stat(p).st_ino
        return sock

    def start(self) -> ControlSocket:
        self._thread.start()
        return self

    def close(self) -> None:
        self._closing.set()
        with contextlib.suppress(OSError):
            self.sock.shutdown(socket.SHUT_RDWR)
        self.sock.close()
        with self._lock:
            for w in self._watchers:
                with contextlib.suppress(queue.Full):
                    w.put_nowait(None)
        if self._thread.is_alive():
            self._thread.join(2.0)
        with contextlib.suppress(FileNotFoundError):
            if os.stat(self.path).st_ino == self._inode:  # ours still: not one a later daemon bound there
                self.path.unlink()

    def publish(self, event: dict[str, Any]) -> None:
        """Hand an event to every ``watch`` client (dropped for a client that does not keep up)."""
        with self._lock:
            for w in self._watchers:
                with contextlib.suppress(queue.Full):
                    w.put_nowait(event)

    # -- serving -------------------------------------------------------------------------------------------
    def _accept(self) -> None:
        while not self._closing.is_set():
            try:
                conn, _ = self.sock.accept()
            except OSError:
                return
            if not self._clients.acquire(blocking=False):
                with contextlib.suppress(OSError):
                    conn.sendall(b'{"accepted": false, "reason": "too many control clients"}\n')
                conn.close()
                continue
            threading.Thread(target=self._serve, args=(conn,), name="hild-ctl-client", daemon=True).start()

    def _serve(self, conn: socket.socket) -> None:
        who = peer_name(conn)
        try:
            conn.settimeout(60.0)
            reader = conn.makefile("rb")
            while not self._closing.is_set():
                line = reader.readline(MAX_LINE + 1)
                if not line:
                    return
                reply = self._handle(line, who, conn)
                if reply is None:  # a watch ended
                    return
                conn.sendall(json.dumps(reply).encode() + b"\n")
                if len(line) > MAX_LINE:  # the rest of an oversized line is not a request
                    return
        except (OSError, ValueError):
            return
        finally:
            conn.close()
            self._clients.release()

    def _handle(self, line: bytes, who: str, conn: socket.socket) -> dict[str, Any] | None:
        try:
            doc = parse_request(line)
        except ValueError as err:
            self.plane.refused(who, "?", str(err))
            return Reply(False, str(err), self.plane.state(), {"who": who}).as_dict()
        if doc["command"] == "watch":
            self._watch(conn)
            return None
        return self.plane.handle(doc, who)

    def _watch(self, conn: socket.socket) -> None:
        q: queue.Queue[dict[str, Any] | None] = queue.Queue(_EVENTS_PER_WATCHER)
        with self._lock:
            self._watchers.append(q)
        try:
            conn.sendall(json.dumps({"watching": True, "state": self.plane.state()}).encode() + b"\n")
            while not self._closing.is_set():
                try:
                    ev = q.get(timeout=1.0)
                except queue.Empty:
                    continue
                if ev is None:
                    return
                conn.sendall(json.dumps(ev).encode() + b"\n")
        except OSError:
            return
        finally:
            with self._lock:
                self._watchers.remove(q)


def request(path: Path, doc: dict[str, Any], timeout_s: float = 1.0) -> dict[str, Any]:
    """One request to a control socket and its reply (the client side of ``hild ctl``).

    ``ConnectionError`` with a clear message when no daemon listens, ``TimeoutError`` when it does not answer
    within ``timeout_s``."""
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(timeout_s)
        try:
            s.connect(str(path))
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
    if not line:
        raise ConnectionError(f"the daemon on {path} closed the connection without an answer")
    reply = json.loads(line)
    if not isinstance(reply, dict):
        raise ConnectionError(f"the daemon on {path} answered with something that is not a reply")
    return reply
