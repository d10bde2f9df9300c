"""A specimen between the rod and a reaction frame: a spring and damper in parallel (Kelvin-Voigt), optionally
softening, whose stiffness degrades with its cycles and collapses when it fails. The load cell in series reads
its force.

With x = y - y_0 the specimen's displacement from where it was mounted unloaded::

    x_s  = clip(x, -x_c, x_c),  x_c = x_ref / (2 alpha)            (x_c = inf without softening)
    F_s  = h(N) (k_s x_s (1 - alpha |x_s| / x_ref) + c_s y')         (enters eq. 4 beside F_L)
    h(N) = 1 - d min(N / N_ref, 1)   before failure,   h = r   after (latched)

``alpha`` = 0 is the linear spring ``F = k_s x + c_s y'``; with 0 < alpha <= 1 the tangent stiffness falls
linearly to 0 at |x| = x_c, beyond which the spring force stays at its peak k_s x_ref / (4 alpha) (the specimen
yields). ``d`` is the stiffness fraction lost over ``N_ref`` cycles (Miner-like linear damage). N counts
cycles as half the displacement reversals, a reversal being a move back from the last extreme by more than the
hysteresis (so noise and numerical wiggles count none). The specimen fails, latched, when |F_s| reaches the
failure force or N the failure cycles; its stiffness and damping then drop to the residual fraction ``r``.

Damage, cycle count and failure change only between integration steps (:meth:`SpecimenState.after_step`): within
a step the health is held, as the command and the load are.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from hild.model.ops import Scalar


#: The largest sqrt(k_s / m) h and c_s h / m of a specimen on an integration step h: at 0.5 an RK4 step is within
#: 0.05 % of a 64x finer one on the specimen's force (a 5 Hz drive; its stability limit is 2.8).
MAX_OMEGA_H = 0.5


def step_problems(k: float, c: float, m: float, h: float) -> list[str]:
    """Why a specimen of stiffness ``k`` [N/m] and damping ``c`` [N s/m] on a mass ``m`` [kg] is not resolved by
    an integration step ``h`` [s] (empty if it is), naming the key, the value and the limit."""
    out = []
    k_max, c_max = m * (MAX_OMEGA_H / h) ** 2, MAX_OMEGA_H * m / h
    if k > k_max:
        out.append(
            f"specimen.k = {k!r}: too stiff for an integration step of {h:g} s on m = {m:g} kg, expected "
            f"<= {k_max:.4g} N/m (sqrt(k/m) h <= {MAX_OMEGA_H}); raise the rate, substeps or integration_rate"
        )
    if c > c_max:
        out.append(
            f"specimen.c = {c!r}: too much damping for an integration step of {h:g} s on m = {m:g} kg, expected "
            f"<= {c_max:.4g} N s/m (c h / m <= {MAX_OMEGA_H})"
        )
    return out


@dataclass(frozen=True)
class SpecimenParams:
    """The specimen's parameters (SI); see the module docstring for the law."""

    k: float  # N/m, initial stiffness k_s0
    c: float = 0.0  # N s/m, damping c_s
    y0: float = 0.0  # m, rod position where the specimen is mounted unloaded
    softening: float = 0.0  # alpha, 0..1
    x_ref: float = 0.01  # m, displacement the softening is referred to
    damage: float = 0.0  # d, stiffness fraction lost over damage_cycles
    damage_cycles: float = 1e6  # N_ref
    hysteresis: float = 1e-5  # m, a reversal is a move back by more than this
    failure_force: float = math.inf  # N, |F_s| at which it fails
    failure_cycles: float = math.inf  # cycles at which it fails
    residual: float = 0.0  # r, fraction of k_s and c_s left after failure

    @property
    def a(self) -> float:
        """alpha / x_ref [1/m]."""
        return self.softening / self.x_ref

    @property
    def x_c(self) -> float:
        """Displacement of the force's peak [m] (inf without softening)."""
        return self.x_ref / (2.0 * self.softening) if self.softening > 0.0 else math.inf

    def force(self, y: Scalar, v: Scalar, health: Scalar = 1.0) -> Scalar:
        """F_s [N] at position ``y`` [m], velocity ``v`` [m/s] and ``health`` (floats or arrays)."""
        xc = self.x_c
        if isinstance(y, np.ndarray) or isinstance(health, np.ndarray):
            xa = np.clip(np.asarray(y) - self.y0, -xc, xc)
            return health * (self.k * xa * (1.0 - self.a * np.abs(xa)) + self.c * v)
        x = y - self.y0
        x = -xc if x < -xc else (xc if x > xc else x)
        return health * (self.k * x * (1.0 - self.a * abs(x)) + self.c * v)


class SpecimenState:
    """The specimen's cycle count, damage and failure, for one plant (floats) or many (arrays); updated in place.

    Attributes
    ----------
    reversals : int or array
        Displacement reversals counted so far (cycles = reversals / 2).
    failed : bool or array
    health : float or array
        The factor h on k_s and c_s now.
    """

    __slots__ = ("_array", "_consts", "_static", "direction", "extreme", "failed", "health", "params", "reversals")

    def __init__(self, params: SpecimenParams, y: Scalar, array: bool, count: bool = True) -> None:
        self.params = params
        self._array = array
        # count=False: a batch that reads no cycles (a tuning batch on an identified specimen, which can neither
        # damage nor fail) skips the count, 14% of its step
        self._static = (
            not count
            and params.damage == 0.0
            and params.failure_force == math.inf
            and params.failure_cycles == math.inf
        )
        # the scalar step's constants, looked up once: y0, hysteresis, k, c, alpha/x_ref, x_c, failure force, and
        # whether there is one
        f_fail = params.failure_force
        p = params
        self._consts = (p.y0, p.hysteresis, p.k, p.c, p.a, p.x_c, f_fail, f_fail < math.inf)
        x = y - params.y0
        if array:
            x = np.asarray(x, dtype=float)
            self.extreme = x.copy()
            self.direction = np.zeros(x.shape)
            self.reversals = np.zeros(x.shape, dtype=np.int64)
            self.failed = np.zeros(x.shape, dtype=bool)
            self.health = np.ones(x.shape)
        else:
            self.extreme = float(x)
            self.direction = 0  # 0 undecided, +1 rising, -1 falling
            self.reversals = 0
            self.failed = False
            self.health = 1.0

    @property
    def cycles(self) -> Scalar:
        return self.reversals / 2.0

    def after_step(self, y: Scalar, v: Scalar) -> bool:
        """Count a reversal, damage and failure at the new state; True if the health changed.

        On arrays made with ``count=False``, a specimen that can neither damage nor fail counts nothing: its
        health cannot change, and the batch that made it reads no cycles."""
        if self._array:
            return False if self._static else self._array_step(y, v)
        return self._float_step(y, v)

    def _float_step(self, y: float, v: float) -> bool:
        y0, hyst, k, c, a, xc, f_fail, by_force = self._consts
        x = y - y0
        d = self.direction
        ext = self.extreme
        counted = False
        if d > 0:
            if x > ext:
                self.extreme = x
            elif ext - x > hyst:
                self.reversals += 1
                self.direction, self.extreme, counted = -1, x, True
        elif d < 0:
            if x < ext:
                self.extreme = x
            elif x - ext > hyst:
                self.reversals += 1
                self.direction, self.extreme, counted = 1, x, True
        elif abs(x - ext) > hyst:
            self.direction, self.extreme = (1 if x > ext else -1), x
        if self.failed:
            return False
        if by_force:
            xs = -xc if x < -xc else (xc if x > xc else x)
            f = self.health * (k * xs * (1.0 - a * abs(xs)) + c * v)
            if f >= f_fail or -f >= f_fail:
                self.failed = True
                self.health = self.params.residual
                return True
        if not counted:
            return False
        p = self.params
        n = self.reversals * 0.5
        if n >= p.failure_cycles:
            self.failed = True
            self.health = p.residual
            return True
        if p.damage:
            self.health = 1.0 - p.damage * min(n / p.damage_cycles, 1.0)
            return True
        return False

    def _array_step(self, y: np.ndarray, v: np.ndarray) -> bool:
        p = self.params
        x = y - p.y0
        d, ext, hyst = self.direction, self.extreme, p.hysteresis
        rising, falling, undecided = d > 0, d < 0, d == 0
        rev_down = rising & (ext - x > hyst)
        rev_up = falling & (x - ext > hyst)
        start = undecided & (np.abs(x - ext) > hyst)
        counted = rev_down | rev_up
        self.reversals = self.reversals + counted
        new_d = np.where(rev_down, -1.0, np.where(rev_up, 1.0, np.where(start, np.sign(x - ext), d)))
        grow = (rising & (x > ext)) | (falling & (x < ext)) | counted | start
        self.extreme = np.where(grow, x, ext)
        self.direction = new_d
        n = self.reversals * 0.5
        fails = ~self.failed & ((n >= p.failure_cycles) | (np.abs(p.force(y, v, self.health)) >= p.failure_force))
        self.failed = self.failed | fails
        health = np.where(self.failed, p.residual, 1.0 - p.damage * np.minimum(n / p.damage_cycles, 1.0))
        changed = bool(np.any(health != self.health))
        self.health = health
        return changed
