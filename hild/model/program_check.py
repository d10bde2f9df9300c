"""The check before a program is armed: every distinct segment on the nominal model against the supervisor's
envelope and the plant's capability.

``limits`` is a :class:`hild.model.envelope.Limits` (the daemon's ``[safety]`` through :func:`program_limits`);
the check is the one ``hild excite`` runs (exact tracking on the nominal model: position with allowance,
velocity, load pressure, command, slew, each with the margin), plus the plant's capability in plain numbers
(velocity from the flow at supply pressure, acceleration from the force). It is work off the loop: the daemon
runs it in a bounded process of its own (:mod:`hild.app.programs`).
"""

from __future__ import annotations

import itertools
import math
import re
from dataclasses import dataclass

import numpy as np

from hild.errors import ProgramError, ProgramLimitError
from hild.model.envelope import (
    Limits,
    Prediction,
    SafetyLimits,
    acceleration_capability,
    limit_problems,
    predict_tracking,
    supervisor_limits,
    velocity_capability,
)
from hild.model.params import PlantParams
from hild.model.reference import ProgramReference, _Piece
from hild.model.segments import POSITION_BOUND

#: Samples the check evaluates, over the distinct segments (a repeat block that ends where it starts is checked
#: once): 8 million, about 2.2 hours of distinct segments at 1 kHz; at about 1 us a sample in the checking
#: process, some 10 s of its CPU. The check samples a segment in blocks of CHECK_BLOCK, so its memory does not
#: grow with the program's length.
MAX_CHECK_SAMPLES = 8_000_000
CHECK_BLOCK = 65_536
_NUMBER = re.compile(r"[-+]?\d[\d.]*(?:e[-+]?\d+)?")

# -- the check before it is armed ------------------------------------------------------------------------------


def program_limits(
    safety: SafetyLimits, nominal: PlantParams, source: str = "", margin: float = 1.5, position_allowance: float = 0.002
) -> Limits:
    """The envelope a program is checked against: the supervisor's ``[safety]`` limits alone (each labelled
    ``safety.<key> of <source>``), with ``margin`` on the predicted peaks and ``position_allowance`` [m] on each
    side of the position limits; velocity is bounded by what the plant can do (:func:`check_program`)."""
    # The base is the widest each [safety] key may be, labelled with that key, so every limit carries the
    # key it came from whether or not the rig's value is tighter than the bound.
    where = f" of {source}" if source else ""
    base = Limits(
        position_min=-POSITION_BOUND,
        position_max=POSITION_BOUND,
        pressure_max=40e6,
        command_max=10.0,
        velocity_max=10.0,
        margin=margin,
        position_allowance=position_allowance,
        labels=tuple(
            (name, f"safety.{key}{where}")
            for name, key in (
                ("command_max", "command_limit"),
                ("command_rate_max", "command_rate_limit"),
                ("position_max", "position_max"),
                ("position_min", "position_min"),
                ("pressure_max", "pressure_max"),
            )
        ),
    )
    return supervisor_limits(safety, nominal, base, source)


@dataclass(frozen=True)
class SegmentCheck:
    """What a segment takes on the nominal model: its label, program time span and predicted peaks."""

    label: str
    start: float
    end: float
    velocity: float  # peak |y'| m/s
    acceleration: float  # peak |y''| m/s^2
    pressure: float  # peak |P_L| Pa
    command: float  # peak |u| V


def piece_samples(piece: _Piece, rate: float) -> int:
    """Samples :func:`sample_piece` takes of ``piece`` at ``rate`` (its end included)."""
    return max(1, math.ceil(piece.duration * rate - 1e-9)) + 1


def sample_piece(
    piece: _Piece, rate: float, first: int = 0, count: int | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """``(tau, ref)`` of a piece at ``rate`` [Hz], its end included (ref rows ``(y, y', y'', y''')``); with
    ``first``/``count``, those samples only (the check takes a long piece in blocks)."""
    n = piece_samples(piece, rate)
    stop = n if count is None else min(n, first + count)
    tau = np.minimum(np.arange(first, stop) / rate, piece.duration)
    flat = np.fromiter(itertools.chain.from_iterable(map(piece.eval, tau.tolist())), float, 4 * tau.size)
    return tau, flat.reshape(-1, 4)


def _predict_blocks(piece: _Piece, nominal: PlantParams, rate: float) -> tuple[Prediction, float]:
    """The prediction of a piece and its peak |acceleration|, block by block (a sample of overlap, so the slew
    across a block's edge is seen): memory bounded by :data:`CHECK_BLOCK`, not by the piece's length."""
    n = piece_samples(piece, rate)
    pred: Prediction | None = None
    acc = 0.0
    first = 0
    while True:
        tau, rows = sample_piece(piece, rate, first, CHECK_BLOCK)
        part = predict_tracking(tau, rows, nominal, rate)
        acc = max(acc, float(np.max(np.abs(rows[:, 2]))))
        pred = part if pred is None else _worse(pred, part)
        if first + tau.size >= n:
            return pred, acc
        first += tau.size - 1


def _worse(a: Prediction, b: Prediction) -> Prediction:
    """The envelope of two predictions: each peak the larger, with its time."""
    pressure, t_pressure = max((a.pressure, a.t_pressure), (b.pressure, b.t_pressure), key=lambda x: x[0])
    command, t_command = max((a.command, a.t_command), (b.command, b.t_command), key=lambda x: x[0])
    slew, t_slew = max((a.slew, a.t_slew), (b.slew, b.t_slew), key=lambda x: x[0])
    return Prediction(
        (min(a.position[0], b.position[0]), max(a.position[1], b.position[1])),
        max(a.velocity, b.velocity),
        pressure,
        command,
        t_pressure,
        t_command,
        slew,
        t_slew,
    )


def _say_once(
    problems: list[str], repeats: dict[tuple[str, str], int], label: str, t0: float, lines: list[str]
) -> None:
    """A segment's problem ``lines`` added to ``problems``, each once per distinct problem however often the
    segment is repeated (its numbers aside): the repeats are counted in ``repeats``."""
    for line in lines:
        key = (label, _NUMBER.sub("#", line))
        if key in repeats:
            repeats[key] += 1
            continue
        repeats[key] = 1
        problems.append(f"{label} (starts at t = {t0:.3f} s; times are from its start): {line}")


#: The share of ``[safety] force_max`` a force segment's reference keeps clear of it on each side: the measured
#: force follows the reference within the law's error and the cell's noise, and the cell's reading beyond
#: force_max latches FORCE_LIMIT (the force's counterpart of the position allowance).
FORCE_ALLOWANCE = 0.02


@dataclass(frozen=True)
class ForceLimits:
    """What a program's force segments are checked against: ``[safety] force_max`` [N] (its label names the
    key), and why the rig cannot play them at all (``""``: it can; else the reason, e.g. no force law)."""

    force_max: float = math.inf
    label: str = "safety.force_max"
    refused: str = "this rig has no force law ([control] force_controller is not set)"


def check_program(
    ref: ProgramReference, limits: Limits, nominal: PlantParams, rate: float, force: ForceLimits | None = None
) -> list[SegmentCheck]:
    """Refuse a program that leaves ``limits`` or the plant's capability on the nominal model.

    Each distinct segment is sampled at ``rate`` and checked like an ``hild excite`` profile (exact tracking:
    position with allowance, velocity, load pressure, command and slew, with the margin), and against what the
    plant can do at all (velocity from the flow at supply pressure, acceleration from the force); so are the
    program's stop (``stop_velocity``, ``acceleration``) and its home. A force segment (``mode = "force"``) is
    refused on a rig whose ``force`` says it cannot play one (default: none can), and its reference must stay
    within ``force_max`` less :data:`FORCE_ALLOWANCE` of it; the way into each run of segments after a change
    of mode (its level, and for a position run its ramp's velocity and acceleration) is checked as a stop is.
    Raises :class:`ProgramLimitError` listing every problem with the segment named; returns the per-segment
    peaks when it fits."""
    force = force if force is not None else ForceLimits()
    m = limits.margin
    v_cap = velocity_capability(nominal, limits)
    a_cap = acceleration_capability(nominal, limits)
    u_cap = min(limits.command_max, float(nominal.u_max))
    p_cap = min(limits.pressure_max, float(nominal.P_s))
    v_why = f"the no-load flow at P_s = {float(nominal.P_s) / 1e6:g} MPa with {u_cap:g} V, over A"
    a_why = f"A x {p_cap / 1e6:.3g} MPa over m = {float(nominal.m):g} kg"
    problems: list[str] = []
    out: list[SegmentCheck] = []
    seen: dict[int, tuple[float, float, float, float, list[str]]] = {}
    distinct = {id(p): p for p in ref.pieces}
    samples = sum(piece_samples(q, rate) for p in distinct.values() for q in (p.checked or (p,)))
    if samples > MAX_CHECK_SAMPLES:
        raise ProgramError(
            f"program {ref.program!r}: its {len(distinct)} distinct segment(s) take {samples} samples to check at "
            f"{rate:g} Hz ({samples / rate:.0f} s), above the bound of {MAX_CHECK_SAMPLES} "
            f"({MAX_CHECK_SAMPLES / rate:.0f} s at this rate; a repeat block that ends where it starts counts once)"
        )
    repeats: dict[tuple[str, str], int] = {}
    f_lim = force.force_max * (1.0 - FORCE_ALLOWANCE)
    said_refused: set[str] = set()
    for piece, t0 in zip(ref.pieces, ref.starts, strict=True):
        found = seen.get(id(piece))
        if found is None and piece.mode == "force":  # in newtons: the force envelope, not the position model's
            lines = []
            head = piece.label.split(" (entry")[0]
            if force.refused:
                if head not in said_refused:
                    said_refused.add(head)
                    problems.append(f"{head}: mode = 'force': {force.refused}")
            else:
                low = min([piece.low] + [q.low for q in piece.checked])
                high = max([piece.high] + [q.high for q in piece.checked])
                if high > f_lim or low < -f_lim:
                    lines.append(
                        f"force {low:+.1f} .. {high:+.1f} N leaves {force.label} = {force.force_max:g} N less "
                        f"{FORCE_ALLOWANCE * 100:g} %: {-f_lim:+.1f} .. {f_lim:+.1f} N"
                    )
            found = (piece.velocity_bound, 0.0, 0.0, 0.0, lines)
            seen[id(piece)] = found
            _say_once(problems, repeats, piece.label, t0, lines)
        if found is None:
            # a compensated sine: its worst case (the compensator's bounds) in its stead
            pred, acc = _predict_blocks(piece.checked[0] if piece.checked else piece, nominal, rate)
            for worst in piece.checked[1:]:
                more, acc_more = _predict_blocks(worst, nominal, rate)
                pred, acc = _worse(pred, more), max(acc, acc_more)
            lines = limit_problems(pred, limits, nominal)
            if pred.velocity * m > v_cap:
                lines.append(
                    f"velocity {pred.velocity:.4g} m/s x margin {m:g} exceeds what the plant can do, "
                    f"{v_cap:.4g} m/s ({v_why})"
                )
            if acc * m > a_cap:
                lines.append(
                    f"acceleration {acc:.4g} m/s^2 x margin {m:g} exceeds what the plant can do, "
                    f"{a_cap:.4g} m/s^2 ({a_why})"
                )
            found = (pred.velocity, acc, pred.pressure, pred.command, lines)
            seen[id(piece)] = found
            _say_once(problems, repeats, piece.label, t0, lines)
        out.append(SegmentCheck(piece.label, t0, t0 + piece.duration, *found[:4]))
    lo, hi = limits.position_min + limits.position_allowance, limits.position_max - limits.position_allowance
    for k, entry in sorted(ref.entries.items()):
        label = ref.pieces[k].label if k < len(ref.pieces) else "the end"
        where = f"{label}: the way in after the change to {entry.mode} control"
        if entry.mode == "force":
            if not force.refused and math.isfinite(entry.level) and abs(entry.level) > f_lim:
                problems.append(f"{where} goes to {entry.level:+.1f} N, beyond {force.label} = "
                                f"{force.force_max:g} N less {FORCE_ALLOWANCE * 100:g} %")  # fmt: skip
            continue
        if math.isfinite(entry.level) and not lo <= entry.level <= hi:
            problems.append(
                f"{where} goes to {entry.level * 1e3:+.2f} mm, outside {limits.label('position_min')} .. "
                f"{limits.label('position_max')} less the allowance: {lo * 1e3:+.2f} .. {hi * 1e3:+.2f} mm"
            )
        if entry.velocity * m > min(v_cap, limits.velocity_max):
            problems.append(f"{where}: velocity {entry.velocity:g} m/s x margin {m:g} exceeds "
                            f"{min(v_cap, limits.velocity_max):.4g} m/s")  # fmt: skip
        if entry.acceleration * m > a_cap:
            problems.append(f"{where}: acceleration {entry.acceleration:g} m/s^2 x margin {m:g} exceeds "
                            f"{a_cap:.4g} m/s^2 ({a_why})")  # fmt: skip
    h_v, h_a = ref.stop_velocity, ref.acceleration
    if h_v * m > min(v_cap, limits.velocity_max):
        why = v_why if v_cap <= limits.velocity_max else limits.label("velocity_max")
        problems.append(
            f"program.stop_velocity = {h_v:g} m/s x margin {m:g} exceeds {min(v_cap, limits.velocity_max):.4g} m/s "
            f"({why})"
        )
    if h_a * m > a_cap:
        problems.append(f"program.acceleration = {h_a:g} m/s^2 x margin {m:g} exceeds {a_cap:.4g} m/s^2 ({a_why})")
    if not lo <= ref.home <= hi:
        problems.append(
            f"program.home = {ref.home * 1e3:+.2f} mm is outside {limits.label('position_min')} .. "
            f"{limits.label('position_max')} less the allowance: {lo * 1e3:+.2f} .. {hi * 1e3:+.2f} mm"
        )
    if problems:
        more = sum(n - 1 for n in repeats.values())
        tail = f"\n  (and {more} more of the same kind in the repeats of these segments)" if more else ""
        raise ProgramLimitError(
            f"program {ref.program!r} leaves the limits on the nominal model:\n  " + "\n  ".join(problems) + tail
        )
    return out
