"""Tune a controller's gains on an (identified) model: a scaling search, then Nelder-Mead, in log-gains, over
a Monte Carlo cost.

The cost of a gain vector, on ``n`` plants drawn around the model (every uncertain parameter uniform within
+-max(spread, its identified 95% half-width)), the same plants and noise seeds at every evaluation (common
random numbers: the cost is a deterministic function of the gains)::

    J = mean over trajectories of  [ p95(mu) / 10 um  +  p95(max_ss) / 100 um  +  p95(chatter) / 50 mV ]
        + 1 per % of samples saturated  +  5 per unstable run (nominal delay, and ``delay`` extra samples)
        + 10 x (worst oscillation with ``delay`` / limit-cycle threshold - 0.5), when positive

The scales are the exchange rates a servo engineer signs: 10 um of mean error weighs as much as 100 um of peak
error after the start or 50 mV of command chatter (std of the command's increments, what wears the valve and
what noise-fed observers produce). max_ss is max |e| after 1 s (the start from rest excluded). "Unstable" is
:func:`hild.model.simulate.classify_unstable` (divergence, or a limit cycle above the trajectory's band); the run
with ``delay`` extra samples is the required delay margin, and the last term keeps its stable runs away from
the edge: their error content above the band (what classify_unstable calls a limit cycle past 0.1 mm rms) may
reach half the threshold before it costs, and costs one unstable run at the threshold, so the optimiser does
not park the gains on the stability boundary, where a wider Monte Carlo finds the plant that crosses it.
Unstable runs enter the percentiles at 100x the scales.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.optimize import minimize

from hild.errors import ConfigError
from hild.model import controllers
from hild.model.controllers.base import Search
from hild.model.ops import ARRAY
from hild.model.params import PlantParams
from hild.model.scenario import Scenario
from hild.model.simulate import LIMIT_CYCLE_MM, batch

log = logging.getLogger(__name__)

UNSTABLE_CAP = 100.0  # x the scale
#: With the extra delay, oscillation above this fraction of the limit-cycle threshold costs (module doc).
MARGIN = 0.5


@dataclass(frozen=True)
class Weights:
    """Scales of the cost: each figure is divided by its scale (see the module docstring)."""

    mu_mm: float = 0.01
    max_mm: float = 0.1
    chatter_v: float = 0.05
    saturation: float = 1.0  # per % of samples saturated
    unstable: float = 5.0  # per unstable run


@dataclass(frozen=True)
class TuneSpec:
    controller: str
    trajectories: tuple[str, ...] = ("sine", "square")
    plants: int = 48
    duration: float = 5.0  # s
    delay: int = 2  # samples of extra loop delay the gains must survive
    evaluations: int = 40
    seed: int = 11
    weights: Weights = field(default_factory=Weights)


@dataclass
class Evaluation:
    """What one gain vector does on the tuning Monte Carlo."""

    gains: Any
    per_trajectory: dict[str, dict[str, float]]  # p95 mu/max_ss/chatter, saturation %, unstable counts
    unstable: int
    unstable_delayed: int
    #: With the extra delay, the worst stable run's error content above the band over the limit-cycle
    #: threshold of classify_unstable (1 = at the threshold).
    oscillation: float = 0.0
    cost: float = math.nan


def get_gain(g: Any, p: Search) -> float:
    """The value of search dimension ``p`` in gains ``g`` (its first gain)."""
    return float(getattr(g, p.gains[0]))


def set_gains(g: Any, space: tuple[Search, ...], values: dict[str, float]) -> Any:
    """``g`` with the dimensions of ``space`` named in ``values`` set (each sets all of its gains)."""
    by_name = {p.name: p for p in space}
    return g.replace(**{k: v for name, v in values.items() for k in by_name[name].gains})


def tuning_plants(
    nominal: PlantParams,
    uncertainty: dict[str, float],
    spread: float,
    names: tuple[str, ...],
    n: int,
    seed: int,
) -> PlantParams:
    """``n`` plants around ``nominal``: each of ``names`` uniform within +-max(spread, uncertainty[name])."""
    rng = np.random.default_rng(seed)
    values: dict[str, Any] = {}
    for f in dataclasses.fields(nominal):
        base = float(getattr(nominal, f.name))
        if f.name in names and base > 0:
            rel = min(max(spread, uncertainty.get(f.name, 0.0)), 0.9)
            values[f.name] = base * rng.uniform(1.0 - rel, 1.0 + rel, n)
        else:
            values[f.name] = np.full(n, base)
    return PlantParams(**values)


class Tuner:
    """The cost function over one controller's gains on one tuning scenario and one set of plants."""

    def __init__(
        self,
        scenario: Scenario,
        start: Any,
        spec: TuneSpec,
        plants: PlantParams,
        progress: Callable[[int, float], None] | None = None,
    ) -> None:
        self.sc, self.start, self.spec, self.plants = scenario, start, spec, plants
        self.space = controllers.REGISTRY[spec.controller].search
        if not self.space:
            raise ConfigError(f"controller {spec.controller!r} declares no SEARCH: nothing to tune")
        self._log = np.array([p.log for p in self.space])
        self.progress = progress
        self.history: list[Evaluation] = []
        first = self.evaluate(start)
        first.cost = self._cost(first)
        self.start_eval = first

    # -- parametrisation -------------------------------------------------------------------------------
    # Each dimension is searched in log(value), or in the value itself if its Search says log=False.
    def x_of(self, g: Any) -> np.ndarray:
        v = np.array([get_gain(g, p) for p in self.space])
        return np.where(self._log, np.log(np.where(self._log, v, 1.0)), v)

    def _bound(self, i: int) -> np.ndarray:
        return np.array([math.log(p[i]) if p.log else p[i] for p in self.space])

    def gains_of(self, x: np.ndarray) -> Any:
        lo, hi = self._bound(1), self._bound(2)
        xs = np.clip(x, lo, hi)
        vals = {p.name: float(np.exp(xi) if p.log else xi) for p, xi in zip(self.space, xs, strict=True)}
        return set_gains(self.start, self.space, vals)

    # -- evaluation ------------------------------------------------------------------------------------
    def _run(self, g: Any, trajectory: str, delay: int) -> Any:
        ctrl = controllers.make(self.spec.controller, g, self.sc.nominal, 1.0 / self.sc.rate, ARRAY)
        return batch(
            self.sc,
            trajectory,
            ctrl,
            self.plants,
            seed=self.spec.seed,
            duration=self.spec.duration,
            delay=delay,
        )

    def evaluate(self, g: Any) -> Evaluation:
        per: dict[str, dict[str, float]] = {}
        unstable = 0
        for traj in self.spec.trajectories:
            res = self._run(g, traj, 0)
            m = res.metrics
            w = self.spec.weights
            per[traj] = {
                "mu_p95": _p95(m["mu_mm"], res.unstable, UNSTABLE_CAP * w.mu_mm),
                "max_p95": _p95(m["max_ss_mm"], res.unstable, UNSTABLE_CAP * w.max_mm),
                "chatter_p95": _p95(m["chatter"], res.unstable, UNSTABLE_CAP * w.chatter_v),
                "saturation_pct": float(np.nanmean(np.nan_to_num(m["saturation"], nan=1.0)) * 100.0),
                "unstable": int(res.unstable.sum()),
            }
            unstable += int(res.unstable.sum())
        if not self.spec.delay:
            return Evaluation(g, per, unstable, 0)
        delayed = self._run(g, self.spec.trajectories[0], self.spec.delay)
        hf = np.where(delayed.unstable, 0.0, np.nan_to_num(delayed.metrics["hf_mm"], nan=0.0))
        return Evaluation(g, per, unstable, int(delayed.unstable.sum()), float(np.max(hf)) / LIMIT_CYCLE_MM)

    def _cost(self, ev: Evaluation) -> float:
        w = self.spec.weights
        perf = 0.0
        sat = 0.0
        for v in ev.per_trajectory.values():
            perf += v["mu_p95"] / w.mu_mm + v["max_p95"] / w.max_mm + v["chatter_p95"] / w.chatter_v
            sat += v["saturation_pct"]
        n = len(ev.per_trajectory)
        # One unstable run's worth at the threshold.
        margin = w.unstable * 2.0 * max(0.0, ev.oscillation - MARGIN)
        return perf / n + w.saturation * sat / n + w.unstable * (ev.unstable + ev.unstable_delayed) + margin

    def cost(self, x: np.ndarray) -> float:
        ev = self.evaluate(self.gains_of(x))
        ev.cost = self._cost(ev)
        self.history.append(ev)
        if self.progress is not None:
            self.progress(len(self.history), ev.cost)
        log.debug("evaluation %d: cost %.4f", len(self.history), ev.cost)
        return ev.cost

    def run(self) -> Evaluation:
        """A coarse search along the uniform scaling of every log-searched gain (x2 steps while it improves),
        then Nelder-Mead from the best point (its first simplex x1.6 on a log dimension, a tenth of the range on
        a linear one); returns the best evaluation (the start if nothing beat it)."""
        x0 = self.x_of(self.start)
        lo, hi = self._bound(1), self._bound(2)
        simplex_step = np.where(self._log, math.log(1.6), 0.1 * (hi - lo))
        best_x, best_c = x0, self.start_eval.cost
        budget = self.spec.evaluations
        for direction in (math.log(2.0), -math.log(2.0)):
            x = x0
            direction = np.where(self._log, direction, 0.0)
            moved = False
            while len(self.history) < min(budget, max(2, budget // 3)):
                x = np.clip(x + direction, lo, hi)
                c = self.cost(x)
                if c >= best_c:
                    break
                best_x, best_c, moved = x, c, True
            if moved:
                break
        left = budget - len(self.history)
        if left > len(x0) + 1:
            simplex = np.vstack([best_x] + [best_x + simplex_step[i] * np.eye(len(x0))[i] for i in range(len(x0))])
            minimize(
                self.cost,
                best_x,
                method="Nelder-Mead",
                bounds=list(zip(lo, hi, strict=True)),
                options={
                    "maxfev": left,
                    "initial_simplex": np.clip(simplex, lo, hi),
                    "xatol": 0.01,
                    "fatol": 1e-3,
                },
            )
        best = min(self.history, key=lambda e: e.cost, default=self.start_eval)
        return best if best.cost < self.start_eval.cost else self.start_eval


def _p95(x: np.ndarray, unstable: np.ndarray, cap: float) -> float:
    """p95 over plants, with unstable or non-finite runs (and anything above it) counted as ``cap``."""
    x = np.asarray(x, dtype=float)
    ok = np.isfinite(x) & ~unstable
    return float(np.percentile(np.where(ok, np.minimum(x, cap), cap), 95))
