"""A recording from a Rerun ``.rrd`` file of the daemon's telemetry (``hild sim --record``, ``hild view --save``).

The reader is driven by a *layout*: for each recording signal, the entity path, the index of the series within
that entity's ``Scalars`` and the unit it is logged in. :data:`TELEMETRY_LAYOUT` is what
:mod:`hild.telemetry.rerun_log` writes for every rig under ``rigs/<rig>/``, on the ``t`` duration timeline (the
cycle's scheduled time): ``tracking`` = [yd, y, truth y] in mm, ``command`` = [u] in V, ``pressure`` =
[p1, p2, p1 - p2] in MPa, ``force`` = [fd, force] in N (the load cell's force, optional: a recording
has ``f`` when every sample of it is finite), ``state`` = [state, enable]; another layout can be passed.
Chunks are read with :class:`rerun.chunk.RrdReader`, every signal is sorted by time, and the samples common to
all signals (same time stamp) make the recording.

A daemon run records every cycle, also those without control: INIT and READY before it, the re-arm cycles, a
FAULT, the last STOPPED cycle (no reference there, the valve off). Identification needs the controlled part, so
by default the recording is the longest stretch of consecutive samples in state ACTIVE with the valve enabled
and a reference (``rrd_window`` in the metadata says which); ``control_only=False`` keeps every sample. A file
with two runs of the same rig (its time stamps repeat) is refused: record one run per file.

Time is the run's: the recording's ``t`` is the ``t`` timeline as logged (the cycle's scheduled time since the
run's start), the origin the CSV of ``hild sim --recording`` of the same run has, so that a time named by the
checks (a gap, a bad sample) is the same whichever file of the run was read, and is the time the viewer shows.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from hild.commission.recording import REQUIRED, SIGNALS, UNITS, Recording
from hild.errors import RecordingError
from hild.telemetry.schema import LoopState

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
    "f": Series("rigs/{rig}/force", 1, "N"),
}
#: The loop's state and the valve enable sent (``rigs/<rig>/state`` = [state, enable]), to find the controlled part.
STATE = Series("rigs/{rig}/state", 0, "")
ENABLE = Series("rigs/{rig}/state", 1, "")
TIMELINE = "t"
SCALARS = "Scalars:scalars"

Chunks = dict[str, list[tuple[np.ndarray, np.ndarray]]]


def _chunks(path: Path) -> Chunks:
    """entity path (no leading slash) -> [(time [s], scalars: rows x series)] over the chunks on the timeline."""
    from rerun.chunk import RrdReader

    try:
        chunks = list(RrdReader(path).stream())
    except Exception as err:
        raise RecordingError(f"{path}: not a readable .rrd: {err}") from err
    out: Chunks = {}
    for ch in chunks:
        if TIMELINE not in ch.timeline_names:
            continue
        batch = ch.to_record_batch()
        if SCALARS not in batch.schema.names:
            continue
        t = batch.column(TIMELINE).cast("int64").to_numpy() * 1e-9
        out.setdefault(ch.entity_path.lstrip("/"), []).append((t, _matrix(batch.column(SCALARS))))
    return out


def _matrix(column: Any) -> np.ndarray:
    """A list<double> column as rows x series (NaN where a row has fewer series than the widest)."""
    lengths = column.value_lengths().to_numpy(zero_copy_only=False)
    n = len(lengths)
    k = int(lengths.max()) if n else 0
    flat = column.flatten().to_numpy(zero_copy_only=False).astype(float)
    if n and np.all(lengths == k):
        return flat.reshape(n, k)
    out = np.full((n, k), np.nan)
    starts = np.concatenate(([0], np.cumsum(lengths)[:-1]))
    for i, (s, m) in enumerate(zip(starts, lengths, strict=True)):
        out[i, :m] = flat[s : s + m]
    return out


def _rigs(entities: Chunks) -> list[str]:
    return sorted({e.split("/")[1] for e in entities if e.startswith("rigs/") and e.count("/") >= 2})


def rigs_in(path: str | Path) -> list[str]:
    """Names of the rigs whose telemetry the file holds."""
    return _rigs(_chunks(Path(path)))


def _series(p: Path, entities: Chunks, entity: str, s: Series, name: str) -> tuple[np.ndarray, np.ndarray]:
    """(time, value in the logged unit) of one series, sorted by time; repeated time stamps are refused."""
    ts, vals = [], []
    for t, m in entities[entity]:
        if m.shape[1] <= s.index:
            raise RecordingError(f"{p}: {entity} has fewer than {s.index + 1} series (for {name})")
        ts.append(t)
        vals.append(m[:, s.index])
    t_all, v_all = np.concatenate(ts), np.concatenate(vals)
    order = np.argsort(t_all, kind="stable")
    t_all, v_all = t_all[order], v_all[order]
    if t_all.size > 1 and np.any(np.diff(t_all) == 0):
        k = int(np.flatnonzero(np.diff(t_all) == 0)[0])
        raise RecordingError(
            f"{p}: {entity}: time stamp t = {t_all[k]:.6g} s appears more than once: the file holds more than "
            "one run of this rig (record one run per file)"
        )
    return t_all, v_all


def read_rrd(
    path: str | Path,
    rig: str | None = None,
    layout: dict[str, Series] | None = None,
    control_only: bool = True,
) -> Recording:
    """Read the signals of ``layout`` for ``rig`` (the only rig in the file if None).

    With ``control_only`` (default) keep the longest stretch of samples in state ACTIVE with the valve enabled
    and a reference, when the file has the ``state`` entity (and a finite reference, when it has ``yd``).
    """
    p = Path(path)
    layout = TELEMETRY_LAYOUT if layout is None else layout
    entities = _chunks(p)
    if rig is None and any("{rig}" in s.entity for s in layout.values()):
        rigs = _rigs(entities)
        if len(rigs) != 1:
            raise RecordingError(
                f"{p}: {'no rig' if not rigs else 'rigs ' + ', '.join(rigs)} in the file: name one (rig=)"
            )
        rig = rigs[0]
    series: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    extra = {"state": STATE, "enable": ENABLE} if control_only else {}
    for name, s in {**layout, **extra}.items():
        entity = s.entity.format(rig=rig)
        if entity not in entities:
            if name in REQUIRED:
                raise RecordingError(
                    f"{p}: no entity {entity!r} (for {name}); entities with scalars on timeline "
                    f"{TIMELINE!r}: {', '.join(sorted(entities)) or 'none'}"
                )
            continue
        if name in SIGNALS and s.unit not in UNITS[SIGNALS[name]]:
            raise RecordingError(f"layout: {name} in {s.unit!r}, expected one of {', '.join(UNITS[SIGNALS[name]])}")
        t, v = _series(p, entities, entity, s, name)
        series[name] = (t, v * UNITS[SIGNALS[name]][s.unit] if name in SIGNALS else v)
    common = series["u"][0]
    for t, _ in series.values():
        common = np.intersect1d(common, t, assume_unique=True)
    if common.size < 2:
        raise RecordingError(f"{p}: the signals share {common.size} time stamp(s): they must be logged per cycle")
    cols = {name: v[np.searchsorted(t, common)] for name, (t, v) in series.items()}
    meta = {"rrd_rig": rig or ""}
    if control_only and ("state" in cols or "yd" in cols):
        lo, hi = _controlled(cols)
        if hi - lo < 2:
            raise RecordingError(
                f"{p}: rig {rig!r}: no stretch of samples in state ACTIVE with the valve enabled and a reference "
                "(a run that never controlled?); control_only=False reads every sample"
            )
        meta["rrd_window"] = f"samples {lo}..{hi - 1} of {common.size} (t {common[lo]:.6g}..{common[hi - 1]:.6g} s)"
        common = common[lo:hi]
        cols = {k: v[lo:hi] for k, v in cols.items()}
    meta["rrd_t0_s"] = f"{common[0]:.9g}"
    force = cols.get("f")
    if force is not None and not np.isfinite(force).all():  # a rig without a load cell logs NaN: no force
        meta["rrd_force"] = f"not used: {int(np.count_nonzero(~np.isfinite(force)))} samples not finite"
        force = None
    return Recording(common, cols["u"], cols["y"], cols["p1"], cols["p2"], cols.get("yd"), str(p), meta, f=force)


def _controlled(cols: dict[str, np.ndarray]) -> tuple[int, int]:
    """``[lo, hi)`` of the longest run of samples in ACTIVE with the valve enabled and a finite reference."""
    ok = np.ones(cols["u"].shape[0], dtype=bool)
    if "state" in cols:
        ok &= cols["state"] == float(LoopState.ACTIVE)
    if "enable" in cols:
        ok &= cols["enable"] == 1.0
    if "yd" in cols:
        ok &= np.isfinite(cols["yd"])
    edges = np.flatnonzero(np.diff(np.concatenate(([0], ok.view(np.int8), [0]))))
    if edges.size == 0:
        return 0, 0
    starts, ends = edges[::2], edges[1::2]
    k = int(np.argmax(ends - starts))
    return int(starts[k]), int(ends[k])
