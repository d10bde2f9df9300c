"""Checks on every message the viewer receives over Zenoh, before any of it is used; rejections counted by cause.

Anyone on the Zenoh network can put on a rig's keys, so a batch, an event, a status or a query reply is data
from outside: it is checked whole before anything is logged from it, and a message that fails is dropped and
counted under one of a fixed, small set of causes (:class:`Cause`). Nothing here recurses on the input, and
every bound is a module constant documented in ``docs/telemetry.md`` (*What a receiver accepts*):

* JSON (events, status, query replies): at most :data:`MAX_JSON_BYTES` bytes, nesting at most
  :data:`MAX_JSON_DEPTH` (measured on the bytes before parsing, without recursion, so a 10^5-deep document
  never reaches the parser), strings at most :data:`MAX_STRING_CHARS` characters, integers within int64,
  no NaN / Infinity / number that overflows a float (1e400).
* Batches: at most :data:`~hild.telemetry.schema.MAX_BATCH_ROWS` rows, every ``cycle`` and the header's
  sequence numbers below 2^63, every ``t`` finite within [0, :data:`MAX_TIME_S`] s.
* Rig names: ``[A-Za-z0-9_-]{1,64}``, the one of the key the message came on; at most :data:`MAX_RIGS` rigs.

:class:`RejectLog` logs the first rejection of each cause with an example, then a summary of the counts every
``summary_s``; its memory is one counter per cause whatever arrives.
"""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Callable
from enum import StrEnum
from typing import Any

import numpy as np

from hild.telemetry.errors import MessageError, SchemaError
from hild.telemetry.schema import FIELD_NAMES, SCHEMA_VERSION, check_rig_name

log = logging.getLogger(__name__)

#: Largest JSON document accepted (a daemon's status is ~1 kB; a query reply ~4 kB plus the run summary).
MAX_JSON_BYTES = 64 * 1024
#: Deepest nesting of arrays and objects accepted (a query reply nests 4 deep).
MAX_JSON_DEPTH = 16
#: Longest string (key or value) accepted in a JSON document, in characters.
MAX_STRING_CHARS = 4096
#: Latest time accepted, in seconds since loop start (Rerun's duration timeline holds int64 ns: ~292 years).
MAX_TIME_S = 1e9
#: Rigs one viewer keeps; messages naming further rigs are rejected.
MAX_RIGS = 64
#: Exclusive bound of every integer received (int64, what Rerun's timelines hold).
INT_LIMIT = 2**63
_CLIP = 120


class Cause(StrEnum):
    """Why a message was rejected: the fixed set of kinds rejections are counted and logged under."""

    MALFORMED_BATCH = "malformed batch"  # bad magic, shorter than its header, length not that of its rows
    OTHER_SCHEMA = "another schema"  # version, schema id or row size not this decoder's
    BATCH_TOO_LARGE = "batch too large"  # more rows than MAX_BATCH_ROWS
    BAD_RIG = "bad rig name"  # not [A-Za-z0-9_-]{1,64}, or not the rig of the key it came on
    TOO_MANY_RIGS = "too many rigs"  # a rig beyond MAX_RIGS
    CYCLE_RANGE = "cycle out of range"  # a cycle or sequence number >= 2^63
    TIME_RANGE = "time non-finite or out of range"  # t NaN, infinite, negative or > MAX_TIME_S
    JSON_TOO_LARGE = "JSON too large"  # more than MAX_JSON_BYTES
    JSON_TOO_DEEP = "JSON too deep"  # nesting beyond MAX_JSON_DEPTH
    JSON_SYNTAX = "not a JSON object"  # not UTF-8, not JSON, or JSON but not an object
    JSON_NUMBER = "JSON number non-finite or out of range"  # NaN, Infinity, 1e400, an integer beyond int64
    BAD_FIELD = "bad field"  # a field of the wrong type, a string too long, a key missing


def clip(value: object, n: int = _CLIP) -> str:
    """``repr(value)`` cut to about ``n`` characters, for messages about data from outside."""
    r = repr(value[: n + 1] if isinstance(value, str | bytes | bytearray) else value)
    return r if len(r) <= n else r[:n] + "..."


def check_rig(rig: str, key_rig: str | None = None) -> str:
    """``rig`` if it is a valid rig name (and ``key_rig``'s, when given), else :class:`MessageError` BAD_RIG."""
    try:
        check_rig_name(rig)
    except SchemaError as err:
        raise MessageError(Cause.BAD_RIG, f"rig name {clip(rig)}: expected 1-64 characters of A-Z a-z 0-9 _ -") from err
    if key_rig is not None and rig != key_rig:
        raise MessageError(Cause.BAD_RIG, f"message names rig {clip(rig)} but came on the key of rig {clip(key_rig)}")
    return rig


# ----- JSON ---------------------------------------------------------------------------------------------------
def json_depth(payload: bytes) -> int:
    """Deepest nesting of ``[``/``{`` outside strings in ``payload``, computed without recursion or parsing.

    Vectorised: a quote counts unless preceded by an odd run of backslashes; brackets between an odd and the
    next even count of quotes are inside a string. Exact for valid JSON; for invalid JSON it is at least the
    depth a parser reaches before the first error, so a document it passes cannot make the parser recurse
    deeper than it says.
    """
    if not (b"[" in payload or b"{" in payload):
        return 0
    b = np.frombuffer(payload, dtype=np.uint8)
    it: Any = np.int32 if len(b) < 2**31 else np.int64
    idx = np.arange(len(b), dtype=it)
    last_plain = np.maximum.accumulate(np.where(b == 0x5C, it(-1), idx))  # last non-backslash at or before i
    run: np.ndarray = np.zeros(len(b), dtype=it)
    np.subtract(idx[:-1], last_plain[:-1], out=run[1:])  # backslashes just before i
    del idx, last_plain
    quote = (b == 0x22) & ((run & 1) == 0)
    del run
    counted: np.ndarray = np.cumsum(quote, dtype=it)
    outside = (counted & 1) == 0
    step = (((b == 0x5B) | (b == 0x7B)) & outside).astype(np.int8)
    step -= (((b == 0x5D) | (b == 0x7D)) & outside).astype(np.int8)
    return int(np.cumsum(step, dtype=it).max())


def _parse_float(s: str) -> float:
    v = float(s)
    if not math.isfinite(v):
        raise MessageError(Cause.JSON_NUMBER, f"number {clip(s, 40)}: does not fit a finite float")
    return v


def _parse_int(s: str) -> int:
    if len(s) > 20:  # before int(): its cost grows with the digits
        raise MessageError(Cause.JSON_NUMBER, f"integer {clip(s, 40)}: beyond int64 (+-2^63)")
    v = int(s)
    if not -INT_LIMIT <= v < INT_LIMIT:
        raise MessageError(Cause.JSON_NUMBER, f"integer {s}: beyond int64 (+-2^63)")
    return v


def _parse_constant(s: str) -> float:
    raise MessageError(Cause.JSON_NUMBER, f"number {s}: not finite")


def parse_json(payload: bytes, what: str = "message") -> dict[str, object]:
    """Parse a JSON object from outside within every bound of this module; :class:`MessageError` otherwise."""
    if len(payload) > MAX_JSON_BYTES:
        raise MessageError(Cause.JSON_TOO_LARGE, f"{what}: {len(payload)} bytes, more than {MAX_JSON_BYTES}")
    n_open = payload.count(b"[") + payload.count(b"{")  # a bound on the depth, at C speed: scan only beyond it
    if n_open > MAX_JSON_DEPTH and (depth := json_depth(payload)) > MAX_JSON_DEPTH:
        raise MessageError(Cause.JSON_TOO_DEEP, f"{what}: nested {depth} deep, more than {MAX_JSON_DEPTH}")
    try:
        text = payload.decode()
        doc = json.loads(text, parse_float=_parse_float, parse_int=_parse_int, parse_constant=_parse_constant)
    except UnicodeDecodeError as err:
        raise MessageError(Cause.JSON_SYNTAX, f"{what}: not UTF-8 ({err.reason} at byte {err.start})") from err
    except ValueError as err:
        if isinstance(err, MessageError):
            raise
        raise MessageError(Cause.JSON_SYNTAX, f"{what}: not JSON ({clip(str(err), 80)})") from err
    if not isinstance(doc, dict):
        raise MessageError(Cause.JSON_SYNTAX, f"{what}: a JSON {type(doc).__name__}, expected an object")
    _check_strings(doc, what)
    return doc


def _check_strings(doc: dict[str, Any], what: str) -> None:
    """Every key and string value at most MAX_STRING_CHARS long (an explicit stack: no recursion)."""
    stack: list[Any] = [doc]
    while stack:
        node = stack.pop()
        items = node.items() if isinstance(node, dict) else enumerate(node)
        for k, v in items:
            if isinstance(k, str) and len(k) > MAX_STRING_CHARS:
                raise MessageError(
                    Cause.BAD_FIELD, f"{what}: a key of {len(k)} characters, more than {MAX_STRING_CHARS}"
                )
            if isinstance(v, str):
                if len(v) > MAX_STRING_CHARS:
                    raise MessageError(
                        Cause.BAD_FIELD, f"{what}: {clip(k)} is {len(v)} characters, more than {MAX_STRING_CHARS}"
                    )
            elif isinstance(v, dict | list):
                stack.append(v)


def _field(doc: dict[str, Any], key: str, types: type | tuple[type, ...], what: str, required: bool = False) -> Any:
    """``doc[key]`` if of one of ``types`` (a JSON true is no number), None if absent and not ``required``."""
    if key not in doc:
        if required:
            raise MessageError(Cause.BAD_FIELD, f"{what}: no {key!r}")
        return None
    v = doc[key]
    tt = types if isinstance(types, tuple) else (types,)
    if not isinstance(v, tt) or (isinstance(v, bool) and bool not in tt):
        names = " or ".join(t.__name__ for t in tt)
        raise MessageError(Cause.BAD_FIELD, f"{what}: {key!r} = {clip(v)}, expected {names}")
    return v


def check_time(t: float, what: str) -> float:
    """``t`` [s] if finite within [0, MAX_TIME_S], else :class:`MessageError` TIME_RANGE."""
    if not (math.isfinite(t) and 0.0 <= t <= MAX_TIME_S):
        raise MessageError(Cause.TIME_RANGE, f"{what}: t = {t!r} s, expected finite within [0, {MAX_TIME_S:g}]")
    return float(t)


def check_cycle(cycle: int, what: str) -> int:
    """``cycle`` if within [0, 2^63), else :class:`MessageError` CYCLE_RANGE."""
    if not 0 <= cycle < INT_LIMIT:
        raise MessageError(Cause.CYCLE_RANGE, f"{what}: {cycle}, expected 0 to 2^63 - 1")
    return int(cycle)


def check_event(doc: dict[str, object], key_rig: str) -> dict[str, object]:
    """An event (``hild/<rig>/events``) checked field by field: ``kind``, ``reason``, ``state``, ``previous``,
    ``fault`` strings; ``t`` a time, ``cycle`` and ``mono_ns`` in range; ``rig`` the key's. Returns ``doc``."""
    what = "event"
    for key in ("kind", "reason", "state", "previous", "fault"):
        _field(doc, key, str, what)
    rig = _field(doc, "rig", str, what)
    if rig is not None:
        check_rig(rig, key_rig)
    t = _field(doc, "t", (int, float), what)
    if t is not None:
        check_time(float(t), "event")
    for key in ("cycle", "mono_ns"):
        v = _field(doc, key, int, what)
        if v is not None:
            check_cycle(v, f"event {key}")
    return doc


def check_status(doc: dict[str, object], key_rig: str) -> dict[str, object]:
    """A status document (``hild/<rig>/status``): ``rig`` the key's, ``state`` a name or a state number,
    ``fault`` and ``reason`` strings, ``cycles`` and ``mono_ns`` in range, ``telemetry`` and ``bus`` objects."""
    what = "status"
    rig = _field(doc, "rig", str, what)
    if rig is not None:
        check_rig(rig, key_rig)
    _field(doc, "state", (str, int), what)
    for key in ("fault", "reason"):
        _field(doc, key, str, what)
    for key in ("cycles", "mono_ns", "overruns"):
        v = _field(doc, key, int, what)
        if v is not None:
            check_cycle(v, f"status {key}")
    for key in ("telemetry", "bus"):
        _field(doc, key, dict, what)
    return doc


#: The keys of a query reply, and of its ``schema`` (``hild.telemetry.schema.describe()``), with their types.
QUERY_KEYS: dict[str, type] = {"rig": str, "status": dict, "config": dict, "info": dict, "schema": dict}
SCHEMA_KEYS: dict[str, type | tuple[type, ...]] = {
    "version": int,
    "schema_id": int,
    "magic": str,
    "row_format": str,
    "row_size": int,
    "header_format": str,
    "header_size": int,
    "max_batch_rows": int,
    "fields": list,
    "states": dict,
}
FIELD_KEYS: dict[str, type] = {"name": str, "code": str, "offset": int, "unit": str, "doc": str}


def check_query_reply(payload: bytes, key_rig: str | None = None) -> dict[str, object]:
    """Parse and check the reply of ``hild/<rig>/query``: every key of :data:`QUERY_KEYS`, the ``schema``
    with every key of :data:`SCHEMA_KEYS` and a field list of :data:`FIELD_KEYS`, the status as
    :func:`check_status` checks it. Returns the document; :class:`MessageError` names what is wrong."""
    what = "query reply"
    doc = parse_json(payload, what)
    for key, typ in QUERY_KEYS.items():
        _field(doc, key, typ, what, required=True)
    rig = check_rig(doc["rig"], key_rig)
    check_status(doc["status"], rig)
    schema = doc["schema"]
    for key, types in SCHEMA_KEYS.items():
        _field(schema, key, types, "query reply schema", required=True)
    fields = schema["fields"]
    if len(fields) > 4 * len(FIELD_NAMES) + 64:
        raise MessageError(Cause.BAD_FIELD, f"query reply schema: {len(fields)} fields")
    for i, f in enumerate(fields):
        if not isinstance(f, dict):
            raise MessageError(Cause.BAD_FIELD, f"query reply schema field {i}: {clip(f)}, expected an object")
        for key, typ in FIELD_KEYS.items():
            _field(f, key, typ, f"query reply schema field {i}", required=True)
    for name, value in schema["states"].items():
        if isinstance(value, bool) or not isinstance(value, int):
            raise MessageError(Cause.BAD_FIELD, f"query reply schema state {clip(name)} = {clip(value)}: expected int")
    return doc


# ----- batches ------------------------------------------------------------------------------------------------
_SCHEMA_PREFIXES = ("batch schema version", "batch schema id", "batch row size")


def batch_cause(err: SchemaError) -> Cause:
    """The cause a batch the schema decoder refused is counted under."""
    text = str(err)
    if text.startswith(_SCHEMA_PREFIXES):
        return Cause.OTHER_SCHEMA
    if text.startswith("batch count"):
        return Cause.BATCH_TOO_LARGE
    if text.startswith("batch rig name"):
        return Cause.BAD_RIG
    return Cause.MALFORMED_BATCH


def check_rows(first_seq: int, first_cycle: int, rows: np.ndarray) -> None:
    """The header's sequence and cycle below 2^63, every row's ``cycle`` too, every ``t`` a time; vectorised."""
    check_cycle(first_seq, "batch first_seq")
    check_cycle(first_cycle, "batch first_cycle")
    if len(rows) == 0:
        return
    cmax = int(rows["cycle"].max())
    if cmax >= INT_LIMIT:
        raise MessageError(Cause.CYCLE_RANGE, f"batch row cycle {cmax}, expected 0 to 2^63 - 1")
    t = rows["t"]
    ok = np.isfinite(t) & (t >= 0.0) & (t <= MAX_TIME_S)
    if not ok.all():
        bad = float(t[np.argmin(ok)])
        raise MessageError(Cause.TIME_RANGE, f"batch row t = {bad!r} s, expected finite within [0, {MAX_TIME_S:g}]")


# ----- counting and logging rejections ----------------------------------------------------------------------
class RejectLog:
    """Counts rejections by :class:`Cause`; logs the first of each cause with its example, then a summary.

    Memory is two counters per cause (in all, and since the last summary) whatever arrives; nothing of a
    rejected message is kept. ``tick()`` logs, at most every ``summary_s`` of ``clock``, the rejections since
    the last summary (nothing if none).
    """

    def __init__(self, clock: Callable[[], float], summary_s: float = 10.0) -> None:
        self._clock = clock
        self.summary_s = summary_s
        self.counts: dict[Cause, int] = dict.fromkeys(Cause, 0)
        self._since: dict[Cause, int] = dict.fromkeys(Cause, 0)
        self._last_summary = clock()
        self.total = 0

    def note(self, err: MessageError, rig: str | None, kind: str) -> None:
        """Count one rejected message of ``kind`` (telemetry, event, status...) that came on ``rig``'s key."""
        cause = Cause(err.cause)
        self.total += 1
        self.counts[cause] += 1
        self._since[cause] += 1
        if self.counts[cause] == 1:
            theirs = f", this viewer reads schema version {SCHEMA_VERSION}" if cause is Cause.OTHER_SCHEMA else ""
            log.warning(
                "rig %s: %s rejected (%s%s): %s [further ones of this cause are counted, summarised every %g s]",
                clip(rig or "?", 70), kind, cause.value, theirs, err, self.summary_s,
            )  # fmt: skip

    def tick(self) -> None:
        """Log the rejections since the last summary, if ``summary_s`` has passed and there were any."""
        now = self._clock()
        if now - self._last_summary < self.summary_s:
            return
        n = sum(self._since.values())
        if n:
            parts = ", ".join(f"{c.value}: {k}" for c, k in self._since.items() if k)
            log.warning("%d messages rejected in the last %.0f s (%s)", n, now - self._last_summary, parts)
            self._since = dict.fromkeys(Cause, 0)
        self._last_summary = now

    def by_cause(self) -> dict[str, int]:
        """The non-zero counts, by cause name."""
        return {c.value: k for c, k in self.counts.items() if k}
