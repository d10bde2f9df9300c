"""A recording from a candump log of the control bus, decoded with the DBC.

python-can's :class:`can.LogReader` reads the candump ``.log`` (``(timestamp) iface ID#DATA``); cantools
decodes the frames with the DBC (the project's ``configs/hild.dbc`` when it is installed, or ``dbc=``). One
sample per valve-command frame: the loop sends the command right after it has read the sensors, so the latest
position and pressure frames before a command are the measurement it was computed from (the recording's sample
order).

Bus timestamps scatter by up to a millisecond (software timestamps of the logging host), while the loop runs
on absolute deadlines, so samples are snapped to the grid ``t0 + k T`` (T fitted to the frames' times); up to
:data:`MAX_FILL` missing cycles in a row are filled (sensors interpolated, command held), longer holes stay
NaN and the recording checks name them. Frames are decoded without E2E checks (CRC, alive counter).
"""

from __future__ import annotations

import itertools
import logging
import math
from pathlib import Path
from typing import Any

import numpy as np

from hild import paths
from hild.errors import RecordingError
from hild.ident.recording import SIGNALS, UNITS, Recording

log = logging.getLogger(__name__)

#: Recording signal -> (message, signal) of the project's DBC.
DEFAULT_SIGNALS: dict[str, tuple[str, str]] = {
    "u": ("VALVE_COMMAND", "VALVE_Command"),
    "y": ("SENSOR_POSITION", "POS_Position"),
    "p1": ("SENSOR_PRESSURE", "PRES_P1"),
    "p2": ("SENSOR_PRESSURE", "PRES_P2"),
}
MAX_FILL = 5
DBC_NAME = "hild.dbc"


def default_dbc() -> Path | None:
    p = paths.config_dir() / DBC_NAME
    return p if p.is_file() else None


def _database(dbc: str | Path | None) -> Any:
    import cantools

    path = Path(dbc) if dbc is not None else default_dbc()
    if path is None:
        raise RecordingError(f"a candump log needs the DBC: give dbc= / --dbc (no {DBC_NAME} in the configs)")
    try:
        return cantools.database.load_file(str(path))
    except (OSError, cantools.database.UnsupportedDatabaseFormatError) as err:
        raise RecordingError(f"{path}: cannot load the DBC: {err}") from err


def _signal_plan(db: Any, signals: dict[str, tuple[str, str]], source: str) -> dict[int, list[tuple[str, str, float]]]:
    """frame id -> [(recording signal, DBC signal, factor to SI)], with units checked against the DBC."""
    plan: dict[int, list[tuple[str, str, float]]] = {}
    for name, (msg_name, sig_name) in signals.items():
        try:
            msg = db.get_message_by_name(msg_name)
            sig = msg.get_signal_by_name(sig_name)
        except KeyError as err:
            raise RecordingError(f"{source}: the DBC has no {msg_name}.{sig_name} for {name}") from err
        si = SIGNALS[name]
        unit = (sig.unit or "").strip()
        if unit not in UNITS[si]:
            raise RecordingError(
                f"{source}: {msg_name}.{sig_name} is in {unit!r}; {name} needs one of {', '.join(UNITS[si])}"
            )
        plan.setdefault(msg.frame_id, []).append((name, sig_name, UNITS[si][unit]))
    return plan


def read_candump(
    path: str | Path, dbc: str | Path | None = None, signals: dict[str, tuple[str, str]] | None = None
) -> Recording:
    """Read a candump ``.log`` into a :class:`Recording` (see the module docstring)."""
    import can

    source = str(path)
    db = _database(dbc)
    signals = dict(DEFAULT_SIGNALS if signals is None else signals)
    missing = [s for s in ("u", "y", "p1", "p2") if s not in signals]
    if missing:
        raise RecordingError(f"{source}: no CAN signal given for {', '.join(missing)}")
    plan = _signal_plan(db, signals, source)
    cmd_id = db.get_message_by_name(signals["u"][0]).frame_id
    latest: dict[str, float] = {}
    rows: list[tuple[float, float, float, float, float]] = []
    undecodable = 0
    try:
        for msg in can.LogReader(str(path)):
            entries = plan.get(msg.arbitration_id)
            if entries is None or msg.is_error_frame or msg.is_remote_frame:
                continue
            try:
                decoded = db.decode_message(msg.arbitration_id, msg.data, decode_choices=False)
            except Exception:
                undecodable += 1
                continue
            for name, sig, factor in entries:
                latest[name] = float(decoded[sig]) * factor
            if msg.arbitration_id == cmd_id and all(k in latest for k in ("y", "p1", "p2")):
                rows.append((msg.timestamp, latest["u"], latest["y"], latest["p1"], latest["p2"]))
    except (OSError, ValueError) as err:
        raise RecordingError(f"{source}: not a readable candump log: {err}") from err
    if undecodable:
        log.warning("%s: %d frame(s) could not be decoded and were skipped", source, undecodable)
    if len(rows) < 2:
        raise RecordingError(
            f"{source}: {len(rows)} valve-command frame(s) after the first sensor frames; "
            f"a recording needs the loop's frames {', '.join(f'{m}.{s}' for m, s in signals.values())}"
        )
    return _on_grid(np.array(rows), source, undecodable)


def _on_grid(rows: np.ndarray, source: str, undecodable: int) -> Recording:
    t = rows[:, 0]
    period = float(np.median(np.diff(t)))
    if not period > 0:
        raise RecordingError(f"{source}: command frames do not advance in time")
    # Cycle index of each frame by its step from the previous one (robust to dropped frames and to jitter
    # below half a period), then the period fitted over all of them.
    k = np.concatenate([[0], np.cumsum(np.rint(np.diff(t) / period).astype(int))])
    period = float(np.polyfit(k, t - t[0], 1)[0])
    if np.any(np.diff(k) <= 0):
        i = int(np.argmax(np.diff(k) <= 0))
        raise RecordingError(
            f"{source}: two command frames in one cycle at t = {t[i] - t[0]:.6f} s: timestamps jitter "
            f"by more than half the {period * 1e3:.3g} ms period"
        )
    n = int(k[-1]) + 1
    grid = np.full((n, 4), math.nan)
    grid[k] = rows[:, 1:]
    have = np.zeros(n, dtype=bool)
    have[k] = True
    _fill(grid, have)
    meta = {"candump_period_s": f"{period:.9g}", "candump_frames": str(len(rows))}
    if undecodable:
        meta["candump_undecodable"] = str(undecodable)
    tt = np.arange(n) * period
    return Recording(tt, grid[:, 0], grid[:, 1], grid[:, 2], grid[:, 3], None, source, meta)


def _fill(grid: np.ndarray, have: np.ndarray) -> None:
    """Fill holes of up to MAX_FILL cycles in place: sensors (columns 1-3) linearly, the command held."""
    idx = np.flatnonzero(have)
    for a, b in itertools.pairwise(idx):
        gap = b - a - 1
        if 0 < gap <= MAX_FILL:
            w = np.arange(1, gap + 1) / (gap + 1)
            grid[a + 1 : b, 0] = grid[a, 0]
            grid[a + 1 : b, 1:] = grid[a, 1:] + np.outer(w, grid[b, 1:] - grid[a, 1:])
