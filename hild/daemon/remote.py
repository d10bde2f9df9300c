"""Remote control over Zenoh: the rig's ctl queryables, answered by the same :class:`ControlPlane` as the socket.

With ``[remote] enabled = true`` one queryable per operator, ``<p>/<rig>/ctl/<cn>/*``, is declared on the rig's
mutual-TLS session (:mod:`hild.telemetry.remote` builds it: only certificate CN ``<cn>`` may query under its own
key). The CN the daemon records is the one its queryable was declared for, never something the request says;
the key of each query is checked against it again.

A query's payload is a request as the socket takes it (``{"command": "start", "program": "demo"}``, JSON, same
limits; empty means ``{"command": <the key's command>}``), and its command must be the key's. Zenoh's callback
only hands the query to a small bounded queue; a worker thread (never the loop) parses it, calls
:meth:`ControlPlane.handle` (which submits to the loop's mailbox and waits for the answer) and replies with the
same JSON the socket would send. As on the socket, ``abort`` and ``status`` have a queue and a worker of their
own: never behind a program check. ``watch`` is not a query: viewers subscribe to ``<p>/<rig>/events``.

This module lives in :mod:`hild.daemon` because it needs the control plane (``hild.daemon.ctlsocket``); the
Zenoh configs it uses come from :mod:`hild.telemetry.remote`, below it.
"""

from __future__ import annotations

import contextlib
import json
import logging
import queue
import threading
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from hild.daemon.commands import Command, Reply
from hild.daemon.ctlsocket import MAX_LINE, RESERVED, ControlPlane, describe, parse_request, put_leaving_room
from hild.errors import ConfigError
from hild.telemetry.errors import TransportError
from hild.telemetry.publisher import TelemetryPublisher
from hild.telemetry.remote import CTL_LEAF, RemoteConfig, check_common_name, rig_overrides, rig_zenoh_config

if TYPE_CHECKING:
    import zenoh

log = logging.getLogger(__name__)

#: Queries waiting for each worker beyond this are answered "busy" at once (the mailbox holds 8).
QUEUE = 16
_COMMANDS = frozenset(c.value for c in Command)
_RESERVED = frozenset(c.value for c in RESERVED)


def who_of(cn: str) -> str:
    """How a remote operator is named in replies, events and the audit log."""
    return f"cert CN {cn} (zenoh)"


class RemoteControl:
    """The ctl queryables of one rig and the threads that answer them; :meth:`close` undeclares them.

    ``session`` is the rig's Zenoh session (opened with :func:`hild.telemetry.remote.with_remote` or
    :func:`~hild.telemetry.remote.rig_zenoh_config`); with ``owns_session`` :meth:`close` closes it too."""

    def __init__(
        self,
        session: zenoh.Session,
        rig: str,
        operators: tuple[str, ...],
        plane: ControlPlane,
        prefix: str = "hild",
        owns_session: bool = False,
        close_timeout_s: float = 2.0,
    ) -> None:
        self.session = session
        self.plane = plane
        self.rig = rig
        self.prefix = prefix
        self._owns = owns_session
        self._close_timeout_s = close_timeout_s
        self._q: queue.Queue[tuple[str, zenoh.Query, float] | None] = queue.Queue(QUEUE)
        self._reserved: queue.Queue[tuple[str, zenoh.Query, float] | None] = queue.Queue(QUEUE)  # abort, status
        self._put = threading.Lock()  # Zenoh's threads put: a status's look at the room and its put are one
        self.answered = 0
        self.refused = 0
        self._queryables: list[Any] = []
        self._threads = [
            threading.Thread(target=self._work, args=(q,), name=f"hild-remote-ctl{name}", daemon=True)
            for q, name in ((self._q, ""), (self._reserved, "-reserved"))
        ]
        for t in self._threads:
            t.start()
        try:
            for cn in operators:
                check_common_name(cn)
                key = f"{prefix}/{rig}/{CTL_LEAF}/{cn}/*"
                self._queryables.append(session.declare_queryable(key, self._callback(cn)))
        except Exception:
            self.close()
            raise
        log.info("remote control for rig %r: operators %s", rig, ", ".join(operators))

    def _callback(self, cn: str) -> Callable[[zenoh.Query], None]:
        def on_query(query: zenoh.Query) -> None:  # on a Zenoh thread: hand over, never wait
            command = str(query.key_expr).rpartition("/")[2]
            lane = self._reserved if command in _RESERVED else self._q
            try:
                with self._put:
                    put_leaving_room(lane, (cn, query, self.plane.clock()), command)
            except queue.Full:
                busy = f"busy: {lane.qsize()} remote commands are already waiting"
                self._reply(query, self._refuse(cn, "?", busy))

        return on_query

    def _work(self, q: queue.Queue[tuple[str, zenoh.Query, float] | None]) -> None:
        while (item := q.get()) is not None:
            cn, query, received = item
            try:
                reply = self._answer(cn, query, received)
            except Exception as err:  # a malformed query must never end the worker, and is answered
                log.warning("remote ctl query from CN %s failed: %s", cn, err)
                reply = self._refuse(cn, "?", describe(err))
            self._reply(query, reply)

    def _answer(self, cn: str, query: zenoh.Query, received: float) -> dict[str, Any]:
        who = who_of(cn)
        key = str(query.key_expr)
        own = f"{self.prefix}/{self.rig}/{CTL_LEAF}/{cn}/"
        command = key[len(own) :] if key.startswith(own) else ""
        if command == "watch":
            return self._refuse(cn, command, f"watch is not a query: subscribe to {self.prefix}/{self.rig}/events")
        if command not in _COMMANDS:
            return self._refuse(cn, "?", f"key {key[:120]!r} is not {own}<command> with a command of the table")
        payload = query.payload
        size = 0 if payload is None else len(payload)
        if size > MAX_LINE:  # refused before it is copied out of Zenoh
            return self._refuse(cn, command, f"request of {size} bytes is longer than {MAX_LINE}")
        line = payload.to_bytes() if size else json.dumps({"command": command}).encode()
        try:  # an empty payload is the key's command alone, checked as such (one that needs an argument refused)
            doc = parse_request(line)
        except ValueError as err:
            return self._refuse(cn, command, str(err))
        if doc["command"] != command:
            return self._refuse(cn, command, f"the request says {doc['command']!r} but the key says {command!r}")
        reply = self.plane.handle(doc, who, received)
        self.answered += 1
        return reply

    def _refuse(self, cn: str, command: str, reason: str) -> dict[str, Any]:
        self.refused += 1
        who = who_of(cn)
        self.plane.refused(who, command, reason)
        return Reply(False, reason, self.plane.state(), {"who": who}).as_dict()

    @staticmethod
    def _reply(query: zenoh.Query, reply: dict[str, Any]) -> None:
        try:
            with query:  # the end of the query: the operator's get completes with this one reply
                query.reply(query.key_expr, json.dumps(reply, default=str))
        except Exception as err:  # the operator went away: nothing to do, the loop's event records the command
            log.info("remote ctl reply not sent: %s", err)

    def close(self) -> None:
        """Undeclare the queryables, end the worker (queries still waiting get no reply), close an own session."""
        for q in self._queryables:
            with contextlib.suppress(Exception):
                q.undeclare()
        self._queryables.clear()
        for q in (self._q, self._reserved):
            while True:  # drop what waits; the workers finish the ones they have
                try:
                    item = q.get_nowait()
                except queue.Empty:
                    break
                if item is not None:
                    with contextlib.suppress(Exception):
                        item[1].drop()
            with contextlib.suppress(queue.Full):
                q.put_nowait(None)
        t_end = time.monotonic() + self._close_timeout_s  # both workers within it, as the one was
        for t in self._threads:
            if t.is_alive():
                t.join(max(0.0, t_end - time.monotonic()))
        if self._owns:
            done = threading.Event()

            def _close() -> None:
                with contextlib.suppress(Exception):
                    self.session.close()
                done.set()

            threading.Thread(target=_close, name="hild-remote-close", daemon=True).start()
            if not done.wait(self._close_timeout_s):
                log.warning("remote-control session did not close within %.1f s", self._close_timeout_s)
            self._owns = False


def open_remote_control(
    cfg: RemoteConfig,
    rig: str,
    plane: ControlPlane,
    telemetry: TelemetryPublisher | None = None,
    prefix: str = "hild",
) -> RemoteControl | None:
    """Serve remote control for ``rig`` when ``cfg.enabled``, else None (no ctl queryable exists at all).

    ``telemetry`` is the rig's publisher when telemetry is on: its session must have been opened with
    :func:`hild.telemetry.remote.with_remote` of this ``cfg`` (one session: viewers read telemetry over the same
    TLS), which is checked, so ctl queryables never go on a session without mutual TLS and the access control.
    Without one, a session of its own is opened with :func:`hild.telemetry.remote.rig_zenoh_config`."""
    if not cfg.enabled:
        return None
    if telemetry is not None:
        tel = telemetry.cfg
        wanted = rig_overrides(cfg, rig, prefix)
        if tel.listen != cfg.listen or any(tel.extra.get(k) != v for k, v in wanted.items()) or tel.rig != rig:
            raise ConfigError(
                f"remote control for rig {rig!r}: the telemetry session was not opened with remote.listen, the "
                "rig's TLS and the access control (build its config with hild.telemetry.remote.with_remote)"
            )
        return RemoteControl(telemetry.session, rig, cfg.operators, plane, prefix)
    import zenoh

    try:
        own = zenoh.open(rig_zenoh_config(cfg, rig, prefix))
    except zenoh.ZError as err:
        raise TransportError(
            f"remote.listen = {list(cfg.listen)}: the remote-control session of rig {rig!r} did not open: {err}"
        ) from err
    return RemoteControl(own, rig, cfg.operators, plane, prefix, owns_session=True)
