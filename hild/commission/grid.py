"""Samples of a loop put on its cycle grid, with short holes filled: shared by the readers of the daemon's rows
and of candump logs, so both give a recording of the same shape from the same run.

A hole is a cycle without a sample: the loop skipped it (an overrun) or its command frame was lost or
rejected. Up to :data:`MAX_FILL` missing cycles in a row are filled, the sensors linearly and the command held
(what the amplifier did: it kept the last command it had); longer holes stay NaN, and
:func:`hild.commission.checks.check_recording` names them.
"""

from __future__ import annotations

import itertools
import math

import numpy as np

#: Longest run of missing cycles that is filled [cycles].
MAX_FILL = 5


def on_grid(k: np.ndarray, values: np.ndarray, n: int | None = None) -> tuple[np.ndarray, int]:
    """Place the rows of ``values`` (rows x columns: the command first, then sensors) at cycle indices ``k``
    (strictly increasing, >= 0); return the first ``n`` cycles of the grid (default all, ``k[-1] + 1``) with
    holes filled, and the number of them filled. Rows past ``n`` only serve to fill the holes before it."""
    size = int(k[-1]) + 1
    grid = np.full((size, values.shape[1]), math.nan)
    grid[k] = values
    have = np.zeros(size, dtype=bool)
    have[k] = True
    fill(grid, have)
    n = size if n is None else n
    return grid[:n], int(np.count_nonzero(~have[:n] & np.isfinite(grid[:n, 0])))


def fill(grid: np.ndarray, have: np.ndarray) -> None:
    """Fill holes of up to MAX_FILL rows in place: column 0 (the command) held, the others linearly."""
    for a, b in itertools.pairwise(np.flatnonzero(have)):
        gap = int(b - a - 1)
        if 0 < gap <= MAX_FILL:
            w = np.arange(1, gap + 1) / (gap + 1)
            grid[a + 1 : b, 0] = grid[a, 0]
            grid[a + 1 : b, 1:] = grid[a, 1:] + np.outer(w, grid[b, 1:] - grid[a, 1:])
