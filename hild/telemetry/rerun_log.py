"""Telemetry rows into Rerun: entity paths, columns, series styles and the servo engineer's blueprint.

Every rig's signals live under ``rigs/<rig>/`` (positions in mm, pressures in MPa, times in us), on two
timelines: ``t`` (duration, the cycle's scheduled time since loop start) and ``cycle`` (sequence). Rows are
sent as columns with ``send_columns``, one call per entity for a whole block of rows. This module runs in
the viewer process or after a run, never inside the control loop's process while it runs.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from hild.telemetry.schema import LoopState

Rows = np.ndarray
_MM, _MPA = 1e3, 1e-6


@dataclass(frozen=True)
class Entity:
    """One entity under ``rigs/<rig>/``: its series names and how to compute them from rows."""

    path: str
    names: tuple[str, ...]
    values: Callable[[Rows], list[np.ndarray]]
    colors: tuple[tuple[int, int, int], ...] = ()


def _f(rows: Rows, name: str, scale: float = 1.0) -> np.ndarray:
    return rows[name].astype(np.float64) * scale


BLUE, ORANGE, GREEN, RED, PURPLE, GREY = (
    (31, 119, 180),
    (255, 127, 14),
    (44, 160, 44),
    (214, 39, 40),
    (148, 103, 189),
    (127, 127, 127),
)

#: The entities logged for every rig, in blueprint order.
ENTITIES: tuple[Entity, ...] = (
    Entity(
        "tracking",
        ("yd [mm]", "y [mm]", "truth y [mm]"),
        lambda r: [_f(r, "yd", _MM), _f(r, "y", _MM), _f(r, "truth_y", _MM)],
        (GREY, BLUE, GREEN),
    ),
    Entity(
        "velocity",
        ("yd1 [mm/s]", "v_hat [mm/s]"),
        lambda r: [_f(r, "yd1", _MM), _f(r, "v_hat", _MM)],
        (GREY, ORANGE),
    ),
    Entity(
        "error",
        ("yd - y [mm]", "yd - truth y [mm]", "y_hat - y [mm]"),
        lambda r: [
            (_f(r, "yd") - _f(r, "y")) * _MM,
            (_f(r, "yd") - _f(r, "truth_y")) * _MM,
            (_f(r, "y_hat") - _f(r, "y")) * _MM,
        ],
        (RED, GREEN, PURPLE),
    ),
    Entity("command", ("u [V]",), lambda r: [_f(r, "u")], (BLUE,)),
    Entity(
        "pid",
        ("P [V]", "I [V]", "D [V]"),
        lambda r: [_f(r, "p_term"), _f(r, "i_term"), _f(r, "d_term")],
        (ORANGE, GREEN, PURPLE),
    ),
    Entity(
        "pressure",
        ("p1 [MPa]", "p2 [MPa]", "p1 - p2 [MPa]"),
        lambda r: [_f(r, "p1", _MPA), _f(r, "p2", _MPA), (_f(r, "p1") - _f(r, "p2")) * _MPA],
        (BLUE, ORANGE, GREY),
    ),
    Entity("force", ("fd [N]", "force [N]"), lambda r: [_f(r, "fd"), _f(r, "force")], (GREY, BLUE)),
    Entity("disturbance/d2_hat", ("d2_hat [m/s²]",), lambda r: [_f(r, "d2_hat")], (RED,)),
    Entity("disturbance/d3_hat", ("d3_hat [m/s³]",), lambda r: [_f(r, "d3_hat")], (PURPLE,)),
    Entity("sliding/s1", ("s1 [m]",), lambda r: [_f(r, "s1")], (BLUE,)),
    Entity("sliding/s2", ("s2 [m/s]",), lambda r: [_f(r, "s2")], (ORANGE,)),
    Entity("sliding/s3", ("s3 [m/s²]",), lambda r: [_f(r, "s3")], (GREEN,)),
    Entity(
        "timing",
        ("lateness [us]", "compute [us]"),
        lambda r: [_f(r, "lateness_us"), _f(r, "compute_us")],
        (RED, BLUE),
    ),
    Entity(
        "state",
        ("state (0 INIT 1 READY 2 ACTIVE 3 FAULT 4 STOPPED)", "enable"),
        lambda r: [_f(r, "state"), _f(r, "enable")],
        (BLUE, GREEN),
    ),
    Entity("fault", ("fault code",), lambda r: [_f(r, "fault")], (RED,)),
    Entity(
        "counters",
        ("overruns", "E2E errors", "stale"),
        lambda r: [_f(r, "overruns"), _f(r, "e2e_errors"), _f(r, "stale")],
        (RED, ORANGE, PURPLE),
    ),
)

LINK = Entity("link", ("rows lost at the producer", "rows missing at the viewer"), lambda r: [], (RED, ORANGE))


def rig_path(rig: str, leaf: str = "") -> str:
    """``rigs/<rig>/<leaf>``."""
    return f"rigs/{rig}/{leaf}" if leaf else f"rigs/{rig}"


class RigLog:
    """Sends blocks of one rig's rows to a recording; styles are logged once, statically."""

    def __init__(self, rec: rr.RecordingStream, rig: str) -> None:
        self.rec, self.rig = rec, rig
        self.rows_logged = 0
        self.last_t = 0.0
        for ent in (*ENTITIES, LINK):
            colors = list(ent.colors) if ent.colors else None
            rec.log(rig_path(rig, ent.path), rr.SeriesLines(names=list(ent.names), colors=colors), static=True)

    def log_rows(self, rows: Rows) -> None:
        """Send ``rows`` (structured array of the row dtype, by cycle) as one column block per entity."""
        n = len(rows)
        if n == 0:
            return
        t = rows["t"].astype(np.float64)
        indexes = [
            rr.TimeColumn("t", duration=t),
            rr.TimeColumn("cycle", sequence=rows["cycle"].astype(np.int64)),
        ]
        for ent in ENTITIES:
            self._send(ent.path, indexes, ent.values(rows), n)
        self.rows_logged += n
        self.last_t = float(t[-1])

    def log_link(self, t: float, cycle: int, producer_lost: int, viewer_missing: int) -> None:
        """Log the loss counters of the link at one instant."""
        indexes = [rr.TimeColumn("t", duration=np.array([t])), rr.TimeColumn("cycle", sequence=[cycle])]
        self._send(LINK.path, indexes, [np.array([float(producer_lost)]), np.array([float(viewer_missing)])], 1)

    def _send(self, leaf: str, indexes: list[Any], series: list[np.ndarray], n: int) -> None:
        k = len(series)
        flat = np.column_stack(series).ravel() if k > 1 else series[0]
        cols = rr.Scalars.columns(scalars=flat).partition([k] * n)
        rr.send_columns(rig_path(self.rig, leaf), indexes=indexes, columns=cols, recording=self.rec)

    def log_event(self, doc: Mapping[str, object]) -> None:
        """Log an event (JSON object from ``hild/<rig>/events``) as a text log line at its time."""
        t = doc.get("t", self.last_t)
        self.rec.set_time("t", duration=float(t) if isinstance(t, int | float) else self.last_t)
        level = "ERROR" if str(doc.get("kind", "")).lower() in ("fault", "error") else "INFO"
        fields = {k: v for k, v in doc.items() if k not in ("kind", "reason", "rig", "mono_ns")}
        text = f"{doc.get('kind', '?')}: {doc.get('reason', '')}" + (f"  {json.dumps(fields)}" if fields else "")
        self.rec.log(rig_path(self.rig, "events"), rr.TextLog(text, level=level))

    def log_status(self, doc: Mapping[str, object]) -> None:
        """Log the latest status document (JSON from ``hild/<rig>/status``) as a text document."""
        self.rec.set_time("t", duration=self.last_t)
        state = doc.get("state")
        if isinstance(state, int) and state in LoopState._value2member_map_:
            doc = {**doc, "state": f"{state} {LoopState(state).name}"}
        body = "\n".join(f"{k}: {json.dumps(v)}" for k, v in doc.items())
        self.rec.log(rig_path(self.rig, "status"), rr.TextDocument(body))


def _ts(name: str, origin: str, contents: Any = "$origin/**", window_s: float | None = 10.0) -> rrb.TimeSeriesView:
    ranges = None
    if window_s is not None:
        ranges = rrb.VisibleTimeRange(
            "t",
            start=rrb.TimeRangeBoundary.cursor_relative(seconds=-window_s),
            end=rrb.TimeRangeBoundary.cursor_relative(),
        )
    return rrb.TimeSeriesView(
        name=name,
        origin=origin,
        contents=contents,
        time_ranges=ranges,
        plot_legend=rrb.PlotLegend(visible=True),
    )


def rig_layout(rig: str, window_s: float | None = 10.0) -> rrb.Container:
    """One rig's screen: tracking and command | pressures, estimates, surfaces | timing, state, events."""
    p = rig_path(rig)

    def ts(name: str, leaf: str, contents: Any = "$origin/**") -> rrb.TimeSeriesView:
        return _ts(name, f"{p}/{leaf}", contents, window_s)

    return rrb.Horizontal(
        rrb.Vertical(
            ts("Tracking [mm]", "tracking"),
            ts("Tracking error [mm]", "error"),
            ts("Command u and PID terms [V]", "command", [f"{p}/command/**", f"{p}/pid/**"]),
            ts("Velocity [mm/s]", "velocity"),
            row_shares=[3, 2, 2, 1],
        ),
        rrb.Vertical(
            ts("Pressures [MPa]", "pressure"),
            ts("Force: reference and load cell [N]", "force"),
            rrb.Horizontal(ts("d2_hat [m/s²]", "disturbance/d2_hat"), ts("d3_hat [m/s³]", "disturbance/d3_hat")),
            rrb.Horizontal(ts("s1 [m]", "sliding/s1"), ts("s2 [m/s]", "sliding/s2"), ts("s3 [m/s²]", "sliding/s3")),
        ),
        rrb.Vertical(
            ts("Timing [us]", "timing"),
            ts("State / enable", "state"),
            ts("Fault code, counters, link", "fault", [f"{p}/fault/**", f"{p}/counters/**", f"{p}/link/**"]),
            rrb.TextLogView(name="Events", origin=f"{p}/events"),
        ),
        column_shares=[3, 3, 2],
        name=rig,
    )


def blueprint(rigs: Iterable[str], window_s: float | None = 10.0) -> rrb.Blueprint:
    """The blueprint for these rigs: one tab per rig, side panels collapsed."""
    layouts = [rig_layout(r, window_s) for r in sorted(rigs)]
    root = layouts[0] if len(layouts) == 1 else rrb.Tabs(*layouts)
    return rrb.Blueprint(root, auto_views=False, collapse_panels=True)
