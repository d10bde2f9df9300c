"""A test's cycle counters, laid out per piece of its compiled program so the loop counts with a few lookups.

A cyclic segment given in cycles counts its periods; everything else (holds, ramps, drives, a cyclic segment
given in seconds) counts none. For piece ``i`` of a :class:`~hild.model.reference.ProgramReference`, at program
time ``s`` inside it, the test's cumulative count is::

    before[i] + min(cycles[i], floor((s - start[i]) * rate[i]))      (rate[i] = 1 / period, 0: not counted)

``before`` is absolute over the test: a test resumed after a fault runs the rest of its program
(:meth:`~hild.model.reference.ProgramReference.resumed`), whose counts keep the numbering of the whole program,
so its rows, status and record carry the test's count, not the run's. The same holds per top-level segment
(``seg_before``) and per play of a top-level repeat block (``play`` of ``plays``, ``play_before``).

A play of a repeat block is found from the pieces' labels (a play begins where the block's first piece follows its
last one): exact for a block of pieces that all last, approximate inside nested blocks (the outer play).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any


class Counts:
    """Per piece: ``cycles``, ``rate``, ``before``, ``seg`` (top-level segment from 1), ``seg_before``, ``play``
    (from 1, 0 outside a repeat block), ``plays``, ``play_before`` and ``origin`` (the piece's index in the whole
    program); per top-level segment: its first count and its cycles (``segments``); ``total``."""

    __slots__ = (
        "before", "cycles", "origin", "play", "play_before", "plays", "rate", "seg", "seg_before", "segments", "total",
    )  # fmt: skip

    def __init__(self, **fields: object) -> None:
        for k in self.__slots__:
            setattr(self, k, fields[k])

    @classmethod
    def of(cls, pieces: Sequence[Any]) -> Counts:
        """The counts of a whole program's pieces (``segment``, ``label``, ``cycles``, ``period`` each)."""
        n = len(pieces)
        cycles = tuple(int(p.cycles) if p.cycles and p.period > 0.0 else 0 for p in pieces)
        rate = tuple(1.0 / p.period if c else 0.0 for p, c in zip(pieces, cycles, strict=True))
        before, seg_before, play, plays, play_before = [0] * n, [0] * n, [0] * n, [0] * n, [0] * n
        segments: dict[int, list[int]] = {}
        total = 0
        i = 0
        while i < n:  # one top-level segment at a time
            seg = pieces[i].segment
            j = i
            while j < n and pieces[j].segment == seg:
                j += 1
            labels = [pieces[k].label for k in range(i, j)]
            block = ".segments[" in labels[0] and " (repeat)." in labels[0]
            starts = [0] + [k for k in range(1, len(labels)) if labels[k] == labels[0] and labels[k - 1] == labels[-1]]
            segments[seg] = [total, 0]
            in_seg = in_play = 0
            p = 0
            for k in range(i, j):
                if block and p < len(starts) and k - i == starts[p]:
                    p += 1
                    in_play = 0
                before[k], seg_before[k], play_before[k] = total, in_seg, in_play
                play[k], plays[k] = (p, len(starts)) if block else (0, 0)
                total += cycles[k]
                in_seg += cycles[k]
                in_play += cycles[k]
            segments[seg][1] = in_seg
            i = j
        return cls(
            before=tuple(before), cycles=cycles, origin=tuple(range(n)), play=tuple(play),
            play_before=tuple(play_before), plays=tuple(plays), rate=rate, seg=tuple(p.segment + 1 for p in pieces),
            seg_before=tuple(seg_before), segments={k: (a, b) for k, (a, b) in segments.items()}, total=total,
        )  # fmt: skip

    def rest(self, first: int, done: int, prefix: int) -> Counts:
        """The counts of the rest of the program from piece ``first`` with ``done`` of its cycles counted, after
        ``prefix`` uncounted pieces (the approach from where the actuator is), numbered as the whole program."""
        idx = [first] * prefix + list(range(first, len(self.cycles)))
        out = {k: [getattr(self, k)[i] for i in idx] for k in self.__slots__ if k not in ("segments", "total")}
        for k in range(prefix + 1):  # the approach, then the piece begun: its cycles done are counted before it
            for key in ("before", "seg_before", "play_before"):
                out[key][k] += done
            out["cycles"][k] = self.cycles[first] - done if k == prefix else 0
            if k < prefix:
                out["rate"][k] = 0.0
        return Counts(**{k: tuple(v) for k, v in out.items()}, segments=self.segments, total=self.total)

    def at(self, i: int, s: float, start: float) -> int:
        """The count at program time ``s`` in piece ``i`` that starts at ``start`` (the loop's sum, as a call)."""
        k = self.before[i]
        if self.rate[i]:
            done = math.floor((s - start) * self.rate[i] + 1e-9)
            k += min(self.cycles[i], max(0, done))
        return k

    def summary(self, i: int, count: int) -> dict[str, object]:
        """The counters at piece ``i`` with the test's ``count``: for status, events and the run record."""
        in_piece = count - self.before[i]
        _, seg_cycles = self.segments.get(self.seg[i] - 1, (0, 0))
        out: dict[str, Any] = {
            "total_cycles": count,
            "programmed_cycles": self.total,
            "segment": self.seg[i],
            "segment_cycles": self.seg_before[i] + in_piece,
            "segment_programmed": seg_cycles,
            "block_play": self.play[i],
            "block_plays": self.plays[i],
            "block_cycles": self.play_before[i] + in_piece if self.play[i] else 0,
            "piece": self.origin[i],
        }
        return out

    def per_segment(self, count: int) -> list[dict[str, int]]:
        """Cycles done of each top-level segment that counts any, at the test's ``count``."""
        return [
            {"segment": seg + 1, "cycles": min(max(count - first, 0), n), "programmed": n}
            for seg, (first, n) in sorted(self.segments.items())
            if n
        ]
