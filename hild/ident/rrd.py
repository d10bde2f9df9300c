"""A recording from a Rerun ``.rrd`` file of the daemon's telemetry.

The reader is driven by a *layout*: for each recording signal, the entity path, the index of the series within
that entity's ``Scalars`` and the unit it is logged in. :data:`TELEMETRY_LAYOUT` is the daemon's telemetry
(``rigs/<rig>/tracking`` = [yd, y, ...] in mm, ``command`` = [u] in V, ``pressure`` = [p1, p2, ...] in MPa, on
the ``t`` duration timeline); another layout can be passed. Chunks are read with
:class:`rerun.chunk.RrdReader`, every signal is sorted by time, and the samples common to all signals (same
time stamp) make the recording.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hild.errors import RecordingError
from hild.ident.recording import REQUIRED, SIGNALS, UNITS, Recording

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Series:
    """Where one signal lives in the ``.rrd``: ``{rig}`` in the path is replaced by the rig's name."""

    entity: str
    index: int
    unit: str


TELEMETRY_LAYOUT: dict[str, Series] = {
    "yd": Series("rigs/{rig}/tracking", 0, "mm"),
    "y": Series("rigs/{rig}/tracking", 1, "mm"),
    "u": Series("rigs/{rig}/command", 0, "V"),
    "p1": Series("rigs/{rig}/pressure", 0, "MPa"),
    "p2": Series("rigs/{rig}/pressure", 1, "MPa"),
}
TIMELINE = "t"
SCALARS = "Scalars:scalars"


def _chunks(path: Path) -> dict[str, list[tuple[np.ndarray, list[list[float]]]]]:
    """entity path (no leading slash) -> [(time [s], rows of scalars)] over the chunks on the timeline."""
    from rerun.chunk import RrdReader

    try:
        reader = RrdReader(path)
        chunks = list(reader.stream())
    except Exception as err:
        raise RecordingError(f"{path}: not a readable .rrd: {err}") from err
    out: dict[str, list[tuple[np.ndarray, list[list[float]]]]] = {}
    for ch in chunks:
        if TIMELINE not in ch.timeline_names:
            continue
        batch = ch.to_record_batch()
        if SCALARS not in batch.schema.names:
            continue
        t = batch.column(TIMELINE).cast("int64").to_numpy() * 1e-9
        out.setdefault(ch.entity_path.lstrip("/"), []).append((t, batch.column(SCALARS).to_pylist()))
    return out


def rigs_in(path: str | Path) -> list[str]:
    """Names of the rigs whose telemetry the file holds."""
    names = {e.split("/")[1] for e in _chunks(Path(path)) if e.startswith("rigs/") and e.count("/") >= 2}
    return sorted(names)


def read_rrd(path: str | Path, rig: str | None = None, layout: dict[str, Series] | None = None) -> Recording:
    """Read the signals of ``layout`` for ``rig`` (the only rig in the file if None)."""
    p = Path(path)
    layout = TELEMETRY_LAYOUT if layout is None else layout
    entities = _chunks(p)
    if rig is None and any("{rig}" in s.entity for s in layout.values()):
        rigs = sorted({e.split("/")[1] for e in entities if e.startswith("rigs/") and e.count("/") >= 2})
        if len(rigs) != 1:
            raise RecordingError(
                f"{p}: {'no rig' if not rigs else 'rigs ' + ', '.join(rigs)} in the file: name one (rig=)"
            )
        rig = rigs[0]
    series: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for name, s in layout.items():
        entity = s.entity.format(rig=rig)
        if entity not in entities:
            if name in REQUIRED:
                raise RecordingError(
                    f"{p}: no entity {entity!r} (for {name}); entities with scalars on timeline "
                    f"{TIMELINE!r}: {', '.join(sorted(entities)) or 'none'}"
                )
            continue
        if s.unit not in UNITS[SIGNALS[name]]:
            raise RecordingError(f"layout: {name} in {s.unit!r}, expected one of {', '.join(UNITS[SIGNALS[name]])}")
        ts, vals = [], []
        for t, rows in entities[entity]:
            if any(len(r) <= s.index for r in rows):
                raise RecordingError(f"{p}: {entity} has fewer than {s.index + 1} series (for {name})")
            ts.append(t)
            vals.append(np.array([r[s.index] for r in rows], dtype=float))
        t_all, v_all = np.concatenate(ts), np.concatenate(vals)
        order = np.argsort(t_all, kind="stable")
        series[name] = (t_all[order], v_all[order] * UNITS[SIGNALS[name]][s.unit])
    common = series["u"][0]
    for t, _ in series.values():
        common = np.intersect1d(common, t)
    if common.size < 2:
        raise RecordingError(f"{p}: the signals share {common.size} time stamp(s): they must be logged per cycle")
    cols = {}
    for name, (t, v) in series.items():
        _, first = np.unique(t, return_index=True)
        t_u, v_u = t[first], v[first]
        cols[name] = v_u[np.searchsorted(t_u, common)]
    return Recording(
        common - common[0],
        cols["u"],
        cols["y"],
        cols["p1"],
        cols["p2"],
        cols.get("yd"),
        str(p),
        {"rrd_rig": rig or "", "rrd_t0_s": f"{common[0]:.9g}"},
    )
