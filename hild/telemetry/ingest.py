"""Turning received telemetry messages into Rerun columns: decoding, per-rig buffering, loss accounting.

:class:`Ingest` is fed raw messages (``feed_batch``, ``feed_event``, ``feed_status``) and sends the decoded
rows to a recording in blocks (at most every ``flush_s`` seconds of wall time per rig, or when
``max_rows`` are buffered), since one ``send_columns`` call per entity costs the same for 50 rows as for
2000. It is used by ``hild view`` (live) and by :func:`write_rrd` (after a run).

Every message is checked whole by :mod:`hild.telemetry.guard` before anything is logged from it; one that
fails is dropped and counted by cause (:attr:`Ingest.rejects`), and the next is taken as if it had not come.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import rerun as rr

from hild.telemetry import guard
from hild.telemetry.errors import MessageError, SchemaError, ViewerError
from hild.telemetry.guard import MAX_RIGS, Cause, RejectLog
from hild.telemetry.rerun_log import RigLog, blueprint
from hild.telemetry.schema import (
    DTYPE,
    HEADER_SIZE,
    MAX_BATCH_ROWS,
    ROW_SIZE,
    SCHEMA_VERSION,
    check_rig_name,
    decode_batch,
    rows_to_array,
)

log = logging.getLogger(__name__)


@dataclass
class RigState:
    """What the viewer knows about one rig."""

    log: RigLog
    pending: list[np.ndarray] = field(default_factory=list)
    pending_rows: int = 0
    next_seq: int | None = None
    rows: int = 0
    batches: int = 0
    missing: int = 0  # rows the viewer never received (sequence gaps)
    producer_lost: int = 0  # rows the producer's ring lost (from the batch header), summed over its restarts
    lost_before: int = 0  # of which before the producer's last restart (its header counts from 0 again)
    restarts: int = 0
    last_flush: float = 0.0
    last_cycle: int = 0


class Ingest:
    """Decode batches for any number of rigs and log them to ``rec``.

    Parameters
    ----------
    rec : the Rerun recording stream to log to.
    flush_s : longest wall time rows wait before they are sent (per rig).
    max_rows : rows buffered per rig that force a send.
    clock : monotonic clock in seconds (injected in tests).
    send_blueprint : send the layout when a rig is first seen (one tab per rig).
    window_s : seconds the scrolling plots show.
    max_rigs : rigs kept; a message naming one more is rejected (``too many rigs``).
    summary_s : how often the rejections since the last summary are logged (the first of each cause at once).
    """

    def __init__(
        self,
        rec: rr.RecordingStream,
        flush_s: float = 0.1,
        max_rows: int = 5000,
        clock: Callable[[], float] = time.monotonic,
        send_blueprint: bool = True,
        window_s: float | None = 10.0,
        max_rigs: int = MAX_RIGS,
        summary_s: float = 10.0,
    ) -> None:
        self.rec = rec
        self.flush_s, self.max_rows = flush_s, max_rows
        self._clock = clock
        self._send_bp = send_blueprint
        self._window_s = window_s
        self.rigs: dict[str, RigState] = {}
        self.max_rigs = max_rigs
        self.rejects = RejectLog(clock, summary_s)

    @property
    def rejected(self) -> int:
        """Messages rejected so far, every cause."""
        return self.rejects.total

    def _rig(self, rig: str) -> RigState:
        st = self.rigs.get(rig)
        if st is None:
            if len(self.rigs) >= self.max_rigs:
                raise MessageError(Cause.TOO_MANY_RIGS, f"rig {guard.clip(rig)}: already {len(self.rigs)} rigs")
            st = self.rigs[rig] = RigState(RigLog(self.rec, rig), last_flush=self._clock())
            if self._send_bp:
                self.rec.send_blueprint(blueprint(self.rigs, self._window_s), make_active=True, make_default=True)
            log.info("telemetry from rig %r", rig)
        return st

    def feed_batch(self, payload: bytes, key_rig: str | None = None) -> int:
        """Check and decode one telemetry message; return the rows taken (0 if rejected: counted by cause)."""
        try:
            if len(payload) > _MAX_BATCH_BYTES:
                raise MessageError(
                    Cause.BATCH_TOO_LARGE, f"batch of {len(payload)} bytes: more than {MAX_BATCH_ROWS} rows can take"
                )
            try:
                header, rows = decode_batch(payload)
            except SchemaError as err:
                raise MessageError(guard.batch_cause(err), str(err)) from err
            guard.check_rig(header.rig, key_rig)
            guard.check_rows(header.first_seq, header.first_cycle, rows)
            st = self._rig(header.rig)
        except MessageError as err:
            self.rejects.note(err, key_rig, "telemetry")
            return 0
        if st.next_seq is not None and header.first_seq != st.next_seq:
            if header.first_seq < st.next_seq:
                st.restarts += 1
                st.lost_before = st.producer_lost
            else:
                st.missing += header.first_seq - st.next_seq
        st.next_seq = header.first_seq + header.count
        st.producer_lost = st.lost_before + header.lost
        if header.count:
            st.pending.append(rows)
            st.pending_rows += header.count
            st.rows += header.count
            st.last_cycle = int(rows["cycle"][-1])
        st.batches += 1
        if st.pending_rows >= self.max_rows:
            self._flush_rig(st)
        return header.count

    def feed_event(self, payload: bytes, rig: str) -> bool:
        """Check and log one event message of ``rig`` (JSON object); return whether it was taken."""
        try:
            guard.check_rig(rig)
            doc = guard.check_event(guard.parse_json(payload, "event"), rig)
            st = self._rig(rig)
        except MessageError as err:
            self.rejects.note(err, rig, "event")
            return False
        st.log.log_event(doc)
        return True

    def feed_status(self, payload: bytes, rig: str) -> bool:
        """Check and log one status message of ``rig`` (JSON object); return whether it was taken."""
        try:
            guard.check_rig(rig)
            doc = guard.check_status(guard.parse_json(payload, "status"), rig)
            st = self._rig(rig)
        except MessageError as err:
            self.rejects.note(err, rig, "status")
            return False
        st.log.log_status(doc)
        return True

    def tick(self) -> None:
        """Send the rows of every rig whose oldest buffered rows waited ``flush_s``; summarise rejections."""
        self.rejects.tick()
        now = self._clock()
        for st in self.rigs.values():
            if st.pending_rows and now - st.last_flush >= self.flush_s:
                self._flush_rig(st)

    def flush(self) -> None:
        """Send everything buffered now."""
        for st in self.rigs.values():
            if st.pending_rows:
                self._flush_rig(st)

    def _flush_rig(self, st: RigState) -> None:
        rows = st.pending[0] if len(st.pending) == 1 else np.concatenate(st.pending)
        st.pending, st.pending_rows = [], 0
        st.last_flush = self._clock()
        st.log.log_rows(rows)
        st.log.log_link(float(rows["t"][-1]), st.last_cycle, st.producer_lost, st.missing)

    def stats(self) -> dict[str, object]:
        """Per-rig counters: rows, batches, missing, producer_lost, restarts; rejected messages, by cause."""
        per = {
            r: {
                "rows": s.rows,
                "batches": s.batches,
                "missing": s.missing,
                "producer_lost": s.producer_lost,
                "restarts": s.restarts,
                "logged": s.log.rows_logged,
            }
            for r, s in self.rigs.items()
        }
        return {"rigs": per, "rejected": self.rejected, "rejected_by_cause": self.rejects.by_cause()}


#: The longest batch message (a 64-character rig name and MAX_BATCH_ROWS rows); longer ones are not decoded.
_MAX_BATCH_BYTES = HEADER_SIZE + 64 + MAX_BATCH_ROWS * ROW_SIZE


def write_rrd(
    path: str | Path,
    source: np.ndarray | bytes | bytearray | Iterable[bytes],
    rig: str = "rig",
    *,
    chunk_rows: int = 10_000,
    window_s: float | None = None,
    application_id: str = "hild",
) -> dict[str, object]:
    """Write a recording of a finished run to an ``.rrd`` file, with the blueprint; return the counters.

    ``source`` is a structured array of the row dtype, raw rows (bytes, a multiple of the row size), or an
    iterable of batch messages (which carry their own rig names; ``rig`` is then unused). Runs after the
    loop has ended (e.g. by ``hild sim --record``); it never touches a live loop.
    """
    rec = rr.RecordingStream(application_id, make_default=False, make_thread_default=False)
    try:
        rec.save(str(path))
    except Exception as err:
        raise ViewerError(f"cannot write the recording {str(path)!r}: {err}") from err
    ing = Ingest(rec, flush_s=float("inf"), max_rows=chunk_rows, window_s=window_s)
    if isinstance(source, bytes | bytearray):
        source = rows_to_array(source)
    if isinstance(source, np.ndarray):
        if source.dtype != DTYPE:
            raise SchemaError(f"rows have dtype {source.dtype}, expected the row dtype of schema v{SCHEMA_VERSION}")
        check_rig_name(rig)
        st = ing._rig(rig)
        for i in range(0, len(source), chunk_rows):
            part = source[i : i + chunk_rows]
            try:
                guard.check_rows(0, 0, part)
            except MessageError as err:
                raise SchemaError(f"rows {i}..{i + len(part) - 1}: {err}") from err
            st.pending.append(part)
            st.pending_rows += len(part)
            st.rows += len(part)
            st.last_cycle = int(part["cycle"][-1])
            ing._flush_rig(st)
    else:
        for payload in source:
            ing.feed_batch(payload)
    ing.flush()
    rec.flush()
    rec.disconnect()
    return ing.stats()
