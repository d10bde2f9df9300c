"""Zenoh publication of a rig's telemetry, driven by the control loop itself, without threads.

Key expressions, all under ``hild/<rig>/`` (``hild`` is the configurable ``prefix``):

``hild/<rig>/telemetry``  batches of rows (:mod:`hild.telemetry.schema`), congestion control DROP by default
``hild/<rig>/status``     JSON object: the daemon's status dict plus ``telemetry`` counters, a few Hz
``hild/<rig>/events``     JSON object per state change or fault: ``kind``, ``reason`` and the caller's fields
``hild/<rig>/query``      queryable: replies with JSON ``rig``, ``status``, ``config``, ``info``, ``schema``

The loop writes one row per cycle into :attr:`TelemetryPublisher.ring` and calls :meth:`service` once per
cycle after the command is sent. :meth:`service` does at most one Zenoh operation (a batch, an event, a
status or one query reply), so its cost is bounded and spread. Queries are taken with ``try_recv`` from a
ring channel of 8, so no Python callback thread ever runs in the loop's process. Nothing received over Zenoh
changes anything: a query only reads. A failed put is counted, never raised. :meth:`close` is for after the
valve is safe: it flushes, then closes the session in a daemon thread joined for at most ``close_timeout_s``.
"""

from __future__ import annotations

import collections
import json
import logging
import math
import threading
import time
from collections.abc import Callable, Mapping
from typing import TYPE_CHECKING, Any

from hild.telemetry import schema as _schema
from hild.telemetry.config import TelemetryConfig, zenoh_config_for
from hild.telemetry.errors import TransportError
from hild.telemetry.ring import TelemetryRing
from hild.telemetry.schema import ROW_SIZE, describe, encode_batch

if TYPE_CHECKING:
    import zenoh

log = logging.getLogger(__name__)

#: Cycles between two polls of the queryable (replies within 10 ms at 1 kHz).
QUERY_POLL_CYCLES = 10
#: Time a cycle must still have before its next wake-up for :meth:`TelemetryPublisher.service` to work
#: (a batch put measured p99 ~250 us here; see benchmarks/bench_telemetry.py).
WORK_BUDGET_NS = 300_000
#: Events kept while waiting to be sent; older ones are dropped (and counted) beyond this.
EVENT_QUEUE = 256
#: Largest ``lost`` a batch header holds (u32); a producer that lost more says this much (stats() has the count).
MAX_HEADER_LOST = 0xFFFF_FFFF


def key(rig: str, leaf: str, prefix: str = "hild") -> str:
    """The key expression ``<prefix>/<rig>/<leaf>`` (prefix ``hild`` by default)."""
    return f"{prefix}/{rig}/{leaf}"


class TelemetryPublisher:
    """Publishes the rows of a ring, status, events and query replies for one rig.

    Parameters
    ----------
    cfg : telemetry settings (rig name, endpoints, batch size, congestion control, close timeout).
    ring : the ring the loop writes into; a new private ring of ``cfg.ring_cycles`` rows by default.
    clock : monotonic clock in ns (injected in tests), used for event and status stamps.
    clock_ns : the loop's clock in ns, against which ``service(until_ns)`` is read (``perf_counter_ns``).
    """

    def __init__(
        self,
        cfg: TelemetryConfig,
        ring: TelemetryRing | None = None,
        clock: Callable[[], int] = time.monotonic_ns,
        clock_ns: Callable[[], int] = time.perf_counter_ns,
    ) -> None:
        import zenoh

        self.cfg = cfg
        self.ring = ring if ring is not None else TelemetryRing(cfg.ring_cycles)
        self._reader = self.ring.reader(from_start=True)
        self._clock = clock
        self.clock_ns = clock_ns
        self._batch = cfg.batch_cycles
        self._tick = 0
        self._events: collections.deque[dict[str, Any]] = collections.deque(maxlen=EVENT_QUEUE)
        self._status: dict[str, Any] = {}
        self._status_due = False
        self._info: dict[str, Any] = {}
        self.rows_sent = 0
        self.rows_failed = 0  # rows taken from the ring whose put failed
        self.batches_sent = 0
        self.bytes_sent = 0
        self.put_errors = 0
        self.events_sent = 0
        self.events_dropped = 0
        self.queries_answered = 0
        self.last_error = ""
        cc = zenoh.CongestionControl.DROP if cfg.congestion == "drop" else zenoh.CongestionControl.BLOCK
        try:
            self._session = zenoh.open(zenoh_config_for(cfg))
            self._pub = self._session.declare_publisher(
                key(cfg.rig, "telemetry", cfg.prefix), congestion_control=cc, priority=zenoh.Priority.DATA
            )
            self._status_pub = self._session.declare_publisher(
                key(cfg.rig, "status", cfg.prefix),
                congestion_control=zenoh.CongestionControl.DROP,
                priority=zenoh.Priority.DATA_LOW,
            )
            self._event_pub = self._session.declare_publisher(
                key(cfg.rig, "events", cfg.prefix),
                congestion_control=zenoh.CongestionControl.DROP,
                priority=zenoh.Priority.DATA_HIGH,
            )
            self._query_key = key(cfg.rig, "query", cfg.prefix)
            self._queryable = self._session.declare_queryable(self._query_key, zenoh.handlers.RingChannel(8))
        except zenoh.ZError as err:
            raise TransportError(
                f"telemetry session for rig {cfg.rig!r} (listen {list(cfg.listen)}, connect "
                f"{list(cfg.connect)}) could not be opened: {err}"
            ) from err
        self._closed = False
        log.info("telemetry for rig %r: listen %s connect %s", cfg.rig, list(cfg.listen), list(cfg.connect))

    @property
    def session(self) -> zenoh.Session:
        """The Zenoh session, for what shares it off the loop (the remote-control queryables of ``hild.daemon``)."""
        return self._session

    # ----- called from the loop -------------------------------------------------------------------------
    def service(self, until_ns: int = 0) -> None:
        """Do at most one bounded piece of publishing work; call once per cycle after the command is sent.

        ``until_ns`` (optional) is the loop's next wake-up time on :attr:`clock_ns`; if less than
        :data:`WORK_BUDGET_NS` remain before it, nothing is done this cycle (rows wait in the ring).
        """
        self._tick += 1
        if until_ns and until_ns - self.clock_ns() < WORK_BUDGET_NS:
            return
        if self._reader.pending() >= self._batch:
            self._send_rows()
        elif self._events:
            self._send_event(self._events.popleft())
        elif self._status_due:
            self._send_status()
        elif self._tick % QUERY_POLL_CYCLES == 0:
            self.poll_query()

    def status(self, status: Mapping[str, object]) -> None:
        """Hand over the daemon's status (state, fault, loop and bus statistics); sent at a next service."""
        self._status = dict(status)
        self._status_due = True

    def event(self, kind: str, reason: str, **fields: object) -> None:
        """Queue an event (a state change, a fault) with its reason and any JSON-able fields.

        Unless given, ``cycle`` and ``t`` are those of the last row written, so viewers place the event on
        the rows' timeline.
        """
        if len(self._events) == EVENT_QUEUE:
            self.events_dropped += 1
        last = self.ring.last()
        where = {"cycle": last[0], "t": last[1]} if last is not None else {}
        self._events.append({"kind": kind, "reason": reason, "mono_ns": self._clock(), **where, **fields})

    def set_info(self, info: Mapping[str, object]) -> None:
        """Set the configuration summary returned by the query key (controller, period, limits...)."""
        self._info = dict(info)

    # ----- the pieces of work -----------------------------------------------------------------------------
    def _send_rows(self) -> None:
        first_seq, rows, _lost = self._reader.take(_schema.MAX_BATCH_ROWS)  # a backlog goes in several
        if not rows:
            return
        payload = encode_batch(self.cfg.rig, first_seq, rows, min(self._reader.lost, MAX_HEADER_LOST))
        try:
            self._pub.put(payload)
        except Exception as err:  # a telemetry failure must never reach the loop
            self._failed(err)
            self.rows_failed += len(rows) // ROW_SIZE
            return
        self.rows_sent += len(rows) // ROW_SIZE
        self.batches_sent += 1
        self.bytes_sent += len(payload)

    def _send_event(self, ev: dict[str, Any]) -> None:
        try:
            self._event_pub.put(_json({"rig": self.cfg.rig, **ev}))
            self.events_sent += 1
        except Exception as err:
            self._failed(err)

    def _send_status(self) -> None:
        self._status_due = False
        try:
            self._status_pub.put(_json(self._status_doc()))
        except Exception as err:
            self._failed(err)

    def poll_query(self) -> bool:
        """Answer one pending query, if any; return whether one was answered."""
        try:
            query = self._queryable.try_recv()
            if query is None:
                return False
            with query:
                query.reply(self._query_key, _json(self.query_doc()))
        except Exception as err:
            self._failed(err)
            return False
        self.queries_answered += 1
        return True

    def _failed(self, err: Exception) -> None:
        self.put_errors += 1
        self.last_error = f"{type(err).__name__}: {err}"

    def has_subscribers(self) -> bool:
        """Whether a subscriber matches the telemetry key now (a Zenoh call: for set-up and status only)."""
        return _matching(self._pub)

    def subscribers_ready(self) -> bool:
        """Whether subscribers match both the events and the telemetry key now (set-up only): what
        ``--wait-subscriber`` waits for, so that a viewer sees the first state changes as well as every row."""
        return _matching(self._event_pub) and _matching(self._pub)

    # ----- documents --------------------------------------------------------------------------------------
    def stats(self) -> dict[str, object]:
        """Counters of this publisher (also sent inside every status under ``telemetry``)."""
        return {
            "rows_written": self._reader.written(),
            "rows_sent": self.rows_sent,
            "rows_lost": self._reader.lost,
            "rows_failed": self.rows_failed,
            "rows_clamped": self.ring.bad_rows,
            "batches_sent": self.batches_sent,
            "bytes_sent": self.bytes_sent,
            "put_errors": self.put_errors,
            "events_sent": self.events_sent,
            "events_dropped": self.events_dropped,
            "queries_answered": self.queries_answered,
            "last_error": self.last_error,
        }

    def _status_doc(self) -> dict[str, Any]:
        tel = self.stats()
        try:
            tel["subscribers"] = self.has_subscribers()
        except Exception as err:  # a closed session: the status still goes out (or fails and is counted)
            tel["subscribers"] = f"unknown: {err}"
        return {"rig": self.cfg.rig, "mono_ns": self._clock(), **self._status, "telemetry": tel}

    def query_doc(self) -> dict[str, object]:
        """The reply to a query: current status, configuration summaries and the row schema."""
        return {
            "rig": self.cfg.rig,
            "status": self._status_doc(),
            "config": self.cfg.summary(),
            "info": self._info,
            "schema": describe(),
        }

    # ----- after the loop -----------------------------------------------------------------------------------
    def flush(self) -> None:
        """Send every pending row and event and the last status now (after the loop, before :meth:`close`)."""
        while self._reader.pending() > 0:
            before = self._reader.seq
            self._send_rows()
            if self._reader.seq == before:
                break
        while self._events:
            self._send_event(self._events.popleft())
        if self._status_due:
            self._send_status()

    def close(self, timeout_s: float | None = None) -> bool:
        """Flush, then close the session, waiting at most ``timeout_s`` (default ``cfg.close_timeout_s``).

        Zenoh's close can block for seconds when a peer is unreachable, so it runs in a daemon thread: if it
        has not returned in time this returns False and leaves it to finish (or to die with the process).
        Call it only once the valve is safe. Idempotent.
        """
        if self._closed:
            return True
        self._closed = True
        self.flush()
        timeout = self.cfg.close_timeout_s if timeout_s is None else timeout_s
        done = threading.Event()

        def _close() -> None:
            try:
                self._session.close()
            except Exception as err:
                log.warning("telemetry session close failed: %s", err)
            done.set()

        threading.Thread(target=_close, name="hild-telemetry-close", daemon=True).start()
        if not done.wait(timeout):
            log.warning("telemetry session did not close within %.1f s; leaving it to the process exit", timeout)
            return False
        return True


def _json(doc: Mapping[str, Any]) -> str:
    """``doc`` as JSON; a NaN or an infinity (a sensor that has not sent yet) goes as null, since JSON has no
    such number and every receiver's check (:mod:`hild.telemetry.guard`) refuses the ``NaN`` json writes."""
    try:
        return json.dumps(doc, default=str, allow_nan=False)
    except ValueError:
        return json.dumps(_finite(doc), default=str)


def _finite(v: Any) -> Any:
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, Mapping):
        return {k: _finite(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_finite(x) for x in v]
    return v


def _matching(publisher: Any) -> bool:
    st = publisher.matching_status
    return bool(getattr(st, "matching", st))
