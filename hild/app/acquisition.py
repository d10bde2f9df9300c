"""A run's acquisition: the tables a program's ``[acquisition]`` asks for, computed from the run's rows after
the run ended (on the run recorder's thread, never on the loop's).

Each is a dict of equal-length numpy columns (:func:`tables`), written by :mod:`hild.app.runrecord` beside the
run as ``<stem>.<name>.parquet``:

``peaks``       one row per measured cycle of the controlled quantity (``y`` [m] in position control, ``force``
                [N] in force control), by :class:`hild.model.peakvalley.PeakValleyDetector` per segment, its band
                ``hysteresis`` times the half-range of the segment's reference (a segment whose reference does not
                move has no cycles): ``cycle`` (the test's ``cycle_count`` at the valley), ``segment``, ``peak``,
                ``t_peak``, ``valley``, ``t_valley``
``crossings``   each crossing of each level by the measured position, counted once the position went
                ``crossing_hysteresis`` past the level (noise around it is one crossing): ``t`` (interpolated),
                ``cycle``, ``segment``, ``level``, ``direction`` (``up`` | ``down``)
``decimated``   every ``decimate``-th row, every column
``captures``    the rows within ``[-pre, +post]`` s of each trigger, every column, with ``capture`` (its number),
                ``trigger_cycle`` (the loop cycle of the trigger) and ``trigger`` (``fault``, ``segment N`` or ``end``). The
                trigger ``fault`` is the first row whose ``fault`` is set; ``event`` is each row where the
                program's ``segment`` changes: events and marks go to the event stream, not into the run's rows,
                so a segment's start (a jump, an end, a segment's natural end) is what the record can see.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from hild.model.peakvalley import PeakValleyDetector
from hild.model.segments import MAX_CAPTURES, Acquisition

#: A parabola through 2 FIT + 1 samples refines each turning point (noise on the extreme).
FIT = 10
#: A reference that moves less than this in a segment has no cycles there [m, or N in force control].
MIN_SWING = 1e-9


def tables(rows: np.ndarray, acq: Acquisition, mode: str = "position") -> dict[str, dict[str, np.ndarray]]:
    """The tables ``acq`` asks for, by name, from the run's ``rows`` (:data:`hild.telemetry.schema.DTYPE`)."""
    out: dict[str, dict[str, np.ndarray]] = {}
    if acq.peak_valley:
        out["peaks"] = peaks(rows, acq.hysteresis, mode)
    if acq.level_crossings:
        out["crossings"] = crossings(rows, acq.level_crossings, acq.crossing_hysteresis)
    if acq.decimate is not None:
        out["decimated"] = _columns(rows[:: acq.decimate])
    if acq.captures is not None:
        out["captures"] = captures(rows, acq.captures.on, acq.captures.pre, acq.captures.post)
    return out


def _columns(rows: np.ndarray) -> dict[str, np.ndarray]:
    return {name: np.ascontiguousarray(rows[name]) for name in rows.dtype.names or ()}


def _blocks(segment: np.ndarray) -> list[tuple[int, int]]:
    """``[start, end)`` of each run of equal, non-zero ``segment`` values."""
    if segment.size == 0:
        return []
    cuts = np.flatnonzero(np.diff(segment.astype(np.int64))) + 1
    edges = [0, *cuts.tolist(), int(segment.size)]
    return [(a, b) for a, b in zip(edges[:-1], edges[1:], strict=True) if segment[a] != 0]


def peaks(rows: np.ndarray, hysteresis: float, mode: str = "position") -> dict[str, np.ndarray]:
    """Each cycle's peak and valley of the controlled quantity, segment by segment."""
    measured, reference = ("force", "fd") if mode == "force" else ("y", "yd")
    cols: dict[str, list[float]] = {k: [] for k in ("cycle", "segment", "peak", "t_peak", "valley", "t_valley")}
    for a, b in _blocks(rows["segment"]):
        ref = rows[reference][a:b].astype(np.float64)
        ref = ref[np.isfinite(ref)]
        if ref.size == 0:
            continue
        half = 0.5 * float(ref.max() - ref.min())
        if not half > MIN_SWING:
            continue
        det = PeakValleyDetector(hysteresis * half, fit=FIT)
        t = rows["t"][a:b].tolist()
        x = rows[measured][a:b].astype(np.float64).tolist()
        count = rows["cycle_count"][a:b].tolist()
        seg = int(rows["segment"][a])
        for i, (ti, xi) in enumerate(zip(t, x, strict=True)):
            if det.update(ti, xi if math.isfinite(xi) else math.nan):
                cols["cycle"].append(count[i])
                cols["segment"].append(seg)
                cols["peak"].append(det.peak)
                cols["t_peak"].append(det.t_peak)
                cols["valley"].append(det.valley)
                cols["t_valley"].append(det.t_valley)
    return {
        "cycle": np.asarray(cols["cycle"], dtype=np.uint64),
        "segment": np.asarray(cols["segment"], dtype=np.uint16),
        **{k: np.asarray(cols[k], dtype=np.float64) for k in ("peak", "t_peak", "valley", "t_valley")},
    }


def crossings(rows: np.ndarray, levels: list[float], band: float) -> dict[str, np.ndarray]:
    """Each crossing of each of ``levels`` by the measured position, with a hysteresis of ``band`` [m]."""
    y = rows["y"].astype(np.float64)
    t = rows["t"]
    out: dict[str, list[Any]] = {k: [] for k in ("t", "cycle", "segment", "level", "direction")}
    for level in levels:
        side = np.zeros(y.size, dtype=np.int8)
        side[y > level + band] = 1
        side[y < level - band] = -1  # NaN is neither: not a sample
        known = np.flatnonzero(side)
        if known.size < 2:
            continue
        turns = np.flatnonzero(np.diff(side[known])) + 1  # where the side changes, among the samples known
        for k in turns.tolist():
            i0, i1 = int(known[k - 1]), int(known[k])
            up = side[i1] > 0
            seg = y[i0 : i1 + 1] - level
            hit = np.flatnonzero(seg >= 0.0 if up else seg <= 0.0)
            j = i0 + max(1, int(hit[0])) if hit.size else i1  # first sample at or past the level
            y0, y1 = y[j - 1], y[j]
            frac = (level - y0) / (y1 - y0) if math.isfinite(y0) and y1 != y0 else 1.0
            out["t"].append(float(t[j - 1] + min(1.0, max(0.0, frac)) * (t[j] - t[j - 1])))
            out["cycle"].append(int(rows["cycle_count"][j]))
            out["segment"].append(int(rows["segment"][j]))
            out["level"].append(float(level))
            out["direction"].append("up" if up else "down")
    order = np.argsort(np.asarray(out["t"], dtype=np.float64), kind="stable")
    return {
        "t": np.asarray(out["t"], dtype=np.float64)[order],
        "cycle": np.asarray(out["cycle"], dtype=np.uint64)[order],
        "segment": np.asarray(out["segment"], dtype=np.uint16)[order],
        "level": np.asarray(out["level"], dtype=np.float64)[order],
        "direction": np.asarray(out["direction"], dtype=object)[order] if out["direction"] else np.asarray([], str),
    }


def triggers(rows: np.ndarray, on: str) -> list[tuple[int, str]]:
    """The row index and name of each trigger: the first faulted row, or each change of segment."""
    if rows.size == 0:
        return []
    if on == "fault":
        hit = np.flatnonzero(rows["fault"] != 0)
        return [(int(hit[0]), "fault")] if hit.size else []
    seg = rows["segment"].astype(np.int64)
    return [
        (int(i), f"segment {int(seg[i])}" if seg[i] else "end") for i in (np.flatnonzero(np.diff(seg)) + 1).tolist()
    ]


def captures(rows: np.ndarray, on: str, pre: float, post: float) -> dict[str, np.ndarray]:
    """The rows within ``[-pre, +post]`` s of each trigger (at most :data:`MAX_CAPTURES`), every column."""
    t = rows["t"]
    parts, number, at, names = [], [], [], []
    for k, (i, name) in enumerate(triggers(rows, on)[:MAX_CAPTURES]):
        a = int(np.searchsorted(t, t[i] - pre - 1e-9, side="left"))
        b = int(np.searchsorted(t, t[i] + post + 1e-9, side="right"))
        parts.append(rows[a:b])
        number.append(np.full(b - a, k, dtype=np.uint32))
        at.append(np.full(b - a, rows["cycle"][i], dtype=np.uint64))
        names.append(np.full(b - a, name, dtype=object))
    if not parts:
        return {"capture": np.zeros(0, np.uint32), "trigger_cycle": np.zeros(0, np.uint64),
                "trigger": np.asarray([], str), **_columns(rows[:0])}  # fmt: skip
    return {
        "capture": np.concatenate(number),
        "trigger_cycle": np.concatenate(at),
        "trigger": np.concatenate(names),
        **_columns(np.concatenate(parts)),
    }
