"""A recording from a candump log of the control bus, decoded by the project's codec with its E2E checks.

python-can's :class:`can.LogReader` reads the candump ``.log`` (``(timestamp) iface ID#DATA``). Every frame
of the messages a recording takes (position, pressures, the command, and the load cell's force where the log
has it) goes through the codec generated from the DBC
(:class:`drivers.codec.Protocol`) and one :class:`drivers.e2e.E2EReceiver` per message, exactly as the daemon's
driver receives them: a frame with a wrong DLC, a bad CRC, a repeated alive counter (a frozen sender), a counter
jump beyond the DBC's ``E2EMaxLostFrames`` or a value out of range is dropped, and so is a sensor frame whose
status reports a sensor fault; the drops are counted by kind (``meta["candump_dropped"]``) and logged.

One sample per accepted valve-command frame: the loop sends the command right after it has read the sensors,
so the latest accepted position and pressure frames before a command are the measurement it was computed from
(the daemon's own sample order; a rejected sensor frame leaves the previous sample, as the driver does). The
samples are those of the longest run of consecutive command frames with ``VALVE_Enable = 1``: the controlled
part of one run (the daemon sends enable off in INIT and READY, while re-arming, and on every way out).

Bus timestamps scatter (software timestamps of the logging host, and a loop on a busy host sends late now
and then), while the loop runs on absolute deadlines: samples are put on the grid ``t0 + k T`` by
:func:`cycles_of` (T fitted to the frames' times) and short holes filled (:mod:`hild.commission.grid`).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from drivers.codec import FrameStatus, MessageCodec, Protocol
from drivers.e2e import E2EReceiver
from drivers.errors import ProtocolError
from drivers.signals import INPUTS, Input, ProtocolMap
from hild.commission.grid import on_grid
from hild.commission.recording import UNITS, Recording
from hild.errors import RecordingError
from hild.paths import shipped_dbc

TWO_PI = 2.0 * math.pi

log = logging.getLogger(__name__)

#: The valve command, the one output a recording takes (its signals in ``pack`` order).
COMMAND = "VALVE_COMMAND"
#: Recording signal -> (input of the protocol map, or the command; field or signal; SI unit).
SIGNALS: dict[str, tuple[str, str, str]] = {
    "u": (COMMAND, "VALVE_Command", "V"),
    "y": ("position", "y", "m"),
    "p1": ("pressure", "p1", "Pa"),
    "p2": ("pressure", "p2", "Pa"),
    "f": ("force", "f", "N"),
}
#: Latest timestamp a log line may carry [s since the epoch, or since the log's start]: year 2286.
MAX_TIMESTAMP_S = 1e10
_DROPS = ("wrong_dlc", "bad_crc", "repeated", "jumps", "out_of_range")


def _protocol_map(dbc: str | Path | None, source: str, inputs: tuple[Input, ...] = INPUTS) -> ProtocolMap:
    try:
        proto = Protocol.load(dbc if dbc is not None else shipped_dbc())
    except ProtocolError as err:
        raise RecordingError(f"a candump log needs the project's DBC: {err}") from err
    try:
        return ProtocolMap(proto, inputs, user="a recording")
    except ProtocolError as err:
        raise RecordingError(f"{source}: {err}") from err


def _factors(pmap: ProtocolMap, source: str) -> tuple[dict[str, int], dict[str, float]]:
    """Each recording signal's index in its message and factor to SI, its unit checked."""
    index: dict[str, int] = {}
    factors: dict[str, float] = {}
    for sig, (name, field, si) in SIGNALS.items():
        codec, i = pmap.field(name, field)
        unit = codec.units[i].strip()
        if unit not in UNITS[si]:
            raise RecordingError(
                f"{source}: {codec.name}.{codec.signal_names[i]} is in {unit!r}; "
                f"{sig} needs one of {', '.join(UNITS[si])}"
            )
        index[sig], factors[sig] = i, UNITS[si][unit]
    return index, factors


def input_frames(
    path: str | Path, dbc: str | Path | None = None, inputs: tuple[Input, ...] = INPUTS
) -> Iterator[tuple[float, str, list[Any]]]:
    """Every frame of a candump ``.log`` that the protocol map's receivers accept, in bus order, as the daemon's
    driver takes them: ``(bus time [s], input name or the command, values in the message's signal order)``.
    An input frame whose sensor reports a fault (a ``sensor`` field not 0) is yielded with name ``"sensor_fault"``.
    The values list is the receiver's own, overwritten by the next frame of that message. Last comes
    ``(nan, "dropped", [{name: {kind: frames}}])``: the frames each receiver dropped, by kind."""
    import can

    source = str(path)
    pmap = _protocol_map(dbc, source, inputs)
    rx: dict[int, tuple[str, E2EReceiver, int]] = {}
    for name in (*(inp.name for inp in inputs), COMMAND):
        codec, sensor = pmap.field(name, "sensor" if name != COMMAND else None)
        rx[codec.frame_id] = (name, E2EReceiver(codec), sensor)
    bad_times = 0
    try:
        for msg in can.LogReader(source):
            r = rx.get(msg.arbitration_id)
            if r is None or msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
                continue
            if not 0.0 <= msg.timestamp <= MAX_TIMESTAMP_S:  # NaN, inf, negative: not a time of this run
                bad_times += 1
                continue
            name, receiver, sensor = r
            if receiver.receive(bytes(msg.data)) is FrameStatus.OK:
                v = receiver.values
                yield msg.timestamp, ("sensor_fault" if sensor >= 0 and v[sensor] else name), v
    except (OSError, ValueError) as err:
        raise RecordingError(f"{source}: not a readable candump log: {err}") from err
    drops = {name: {k: getattr(r, k) for k in _DROPS} for name, r, _ in rx.values()}
    yield math.nan, "dropped", [drops, bad_times]


def read_candump(path: str | Path, dbc: str | Path | None = None) -> Recording:
    """Read a candump ``.log`` into a :class:`Recording` (see the module docstring); ``dbc``: default the
    shipped one."""
    source = str(path)
    i, f = _factors(_protocol_map(dbc, source), source)
    y = p1 = p2 = force = math.nan
    sensor_faults = 0
    drops: dict[str, dict[str, int]] = {}
    bad_times = 0
    rows: list[tuple[float, float, float, float, float, bool, float]] = []
    for t, name, v in input_frames(path, dbc):
        if name == "position":
            y = v[i["y"]] * f["y"]
        elif name == "pressure":
            p1, p2 = v[i["p1"]] * f["p1"], v[i["p2"]] * f["p2"]
        elif name == "force":
            force = v[i["f"]] * f["f"]
        elif name == COMMAND:
            if not (math.isnan(y) or math.isnan(p1)):  # a command, after the first sensor samples
                rows.append((t, v[i["u"]] * f["u"], y, p1, p2, bool(v[1]), force))
        elif name == "sensor_fault":
            sensor_faults += 1
        elif name == "dropped":
            drops, bad_times = v
    dropped = {k: sum(drops[n][k] for n in ("position", "pressure", "force", COMMAND)) for k in _DROPS}
    dropped["sensor_fault"] = sensor_faults
    dropped["bad_timestamp"] = bad_times
    if any(dropped.values()):
        log.warning(
            "%s: dropped %s", source, ", ".join(f"{n} {k.replace('_', ' ')}" for k, n in dropped.items() if n)
        )
    data = _longest_enabled(np.array(rows, dtype=float).reshape(-1, 7))
    # the load cell's force, where the log has its frames: from the first enabled command after the first of them
    loaded = np.flatnonzero(np.isfinite(data[:, 6]))
    if loaded.size:
        data = data[loaded[0] :]
    if data.shape[0] < 2:
        raise RecordingError(
            f"{source}: {data.shape[0]} accepted valve-command frame(s) with VALVE_Enable = 1 after the first "
            f"sensor frames; a recording needs the loop's VALVE_COMMAND, SENSOR_POSITION and SENSOR_PRESSURE frames"
        )
    meta = {"candump_dropped": ", ".join(f"{k} {n}" for k, n in dropped.items())}
    return _on_grid(data[:, [0, 1, 2, 3, 4, 6]] if loaded.size else data[:, :5], source, meta)


#: Columns of :func:`valve_commands`.
COMMAND_COLUMNS = ("t", "u", "enable", "e2e_ok")


def valve_commands(path: str | Path, dbc: str | Path | None = None) -> np.ndarray:
    """Every ``VALVE_COMMAND`` frame of a candump ``.log`` with a good DLC and CRC, in bus order: an ``(n, 4)``
    array of :data:`COMMAND_COLUMNS` (bus time [s], command [V], ``VALVE_Enable``, 1 if the E2E check passed).

    For asking what the bus carried when, e.g. whether any command was enabled between two instants (a daemon
    restarted after a crash, before an operator's start): a frame whose alive counter repeats or jumps (a
    second sender, a restarted one) is kept with ``e2e_ok = 0``, not dropped, so no enable bit goes unseen.
    """
    import can

    source = str(path)
    pmap = _protocol_map(dbc, source)
    _, f = _factors(pmap, source)
    codec: MessageCodec = pmap.outputs[COMMAND]
    rx = E2EReceiver(codec)
    decoded = (FrameStatus.OK, FrameStatus.REPEATED_COUNTER, FrameStatus.COUNTER_JUMP, FrameStatus.OUT_OF_RANGE)
    rows: list[tuple[float, float, float, float]] = []
    try:
        for msg in can.LogReader(source):
            if msg.arbitration_id != codec.frame_id or msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
                continue
            status = rx.receive(bytes(msg.data))
            if status in decoded:
                v = rx.values
                rows.append((msg.timestamp, v[0] * f["u"], float(v[1]), float(status is FrameStatus.OK)))
    except (OSError, ValueError) as err:
        raise RecordingError(f"{source}: not a readable candump log: {err}") from err
    return np.array(rows, dtype=float).reshape(-1, len(COMMAND_COLUMNS))


def _longest_enabled(data: np.ndarray) -> np.ndarray:
    """The longest run of consecutive rows whose enable column (5) is set."""
    on = np.concatenate([[0], data[:, 5] > 0, [0]]).astype(np.int8)
    edges = np.flatnonzero(np.diff(on))
    if edges.size == 0:
        return data[:0]
    starts, stops = edges[0::2], edges[1::2]
    i = int(np.argmax(stops - starts))
    return data[starts[i] : stops[i]]


def cycles_of(t: np.ndarray, source: str = "") -> tuple[np.ndarray, float]:
    """Cycle index of each command frame from its timestamp [s] (from 0), and the loop period [s].

    The loop sends on absolute deadlines and each frame leaves *after* its deadline, late by the wake-up and
    the cycle's work: usually a fraction of a period, now and then several (a stalled host), while skipped
    cycles leave gaps. The period is the one that lines the frames up best in their cycles (the largest
    ``|mean(exp(2 pi i t / T))|``, searched around the median step over a window of frames that doubles until
    it holds them all, so it does not drift over a long log); each frame then goes to the last cycle that
    started at or before it, the cycle taken to start 0.4 period before the typical frame (frames up to 0.6
    period later than the typical one land right), and a frame that lands in the same cycle as the next one
    is moved back (it was the late one: the loop sends one command per cycle).

    A frame so late that the loop skipped the next cycle cannot be told by its timestamp from the next
    cycle's frame: it lands one cycle late (one sample off, its own cycle a filled hole).
    """
    x = t - t[0]
    n = x.size
    period = float(np.median(np.diff(x))) if n > 1 else 0.0
    if not period > 0:
        raise RecordingError(f"{source}: command frames do not advance in time")
    m = min(n, 32)
    while True:
        span = 2.0 / m
        trial = period * (1.0 + np.linspace(-span, span, 41))
        lined_up = np.abs(np.mean(np.exp(1j * TWO_PI * x[:m, None] / trial[None, :]), axis=0))
        period = float(trial[int(np.argmax(lined_up))])
        if m == n:
            break
        m = min(n, 2 * m)
    ramp = np.arange(n)
    for _ in range(2):
        phase = period / TWO_PI * float(np.angle(np.mean(np.exp(1j * TWO_PI / period * x))))
        start = phase - 0.4 * period
        k = np.floor((x - start) / period).astype(np.int64)
        k = np.minimum.accumulate((k - ramp)[::-1])[::-1] + ramp  # one frame per cycle: the late one moves back
        late = x - (start + k * period)
        typical = (late >= 0.1 * period) & (late < 0.7 * period)
        if np.count_nonzero(typical) >= 2:
            period = float(np.polyfit(k[typical], x[typical], 1)[0])
    return k - k[0], period


def _on_grid(rows: np.ndarray, source: str, meta: dict[str, Any]) -> Recording:
    k, period = cycles_of(rows[:, 0], source)
    grid, filled = on_grid(k, rows[:, 1:])
    meta = {
        **meta,
        "candump_period_s": f"{period:.9g}",
        "candump_frames": str(rows.shape[0]),
        "cycles_filled": str(filled),
    }
    tt = np.arange(grid.shape[0]) * period
    force = grid[:, 4] if grid.shape[1] > 4 else None
    return Recording(tt, grid[:, 0], grid[:, 1], grid[:, 2], grid[:, 3], None, source, meta, f=force)
