"""Tune a controller's gains on an (identified) model: a scaling search, then a compass search, in log-gains,
over a Monte Carlo cost, each evaluating its points side by side in one vectorised simulation.

The trajectories of the cost are by default a sine, a square and a chirp across the band the rig runs (the
scenario's, 0.1 -> 5 Hz, its sweep fitted into the tuning runs' duration): gains scored on a sine and a square
alone traded the rest of the band for them (tuned ESO-BSMC gains tracked the 0.1-5 Hz chirp 21% worse than
the shipped ones).

The cost of a gain vector, on ``n`` plants drawn around the model (every uncertain parameter uniform within
+-max(spread, its identified 95% half-width)), the same plants and noise seeds at every evaluation (common
random numbers: the cost is a deterministic function of the gains)::

    J = mean over trajectories of  [ p95(mu) / 10 um  +  p95(max_ss) / 100 um  +  p95(chatter) / 50 mV ]
        + 1 per % of samples saturated  +  5 per unstable run (nominal delay, and ``delay`` extra samples)
        + 10 x (worst oscillation with ``delay`` / limit-cycle threshold - 0.5), when positive
        + 5 per % that the median or the p95 of mu on a trajectory is above the starting gains' (keep_tracking)

The scales are the exchange rates a servo engineer signs: 10 um of mean error weighs as much as 100 um of peak
error after the start or 50 mV of command chatter (std of the command's increments, what wears the valve and
what noise-fed observers produce). max_ss is max |e| after 1 s (the start from rest excluded). "Unstable" is
:func:`hild.model.simulate.classify_unstable` (divergence, or a limit cycle above the trajectory's band); the run
with ``delay`` extra samples is the required delay margin, and the last term keeps its stable runs away from
the edge: their error content above the band (what classify_unstable calls a limit cycle past 0.1 mm rms) may
reach half the threshold before it costs, and costs one unstable run at the threshold, so the optimiser does
not park the gains on the stability boundary, where a wider Monte Carlo finds the plant that crosses it.
Unstable runs enter the percentiles at 100x the scales.

A **force law** (``eso-force``, ``pid-force``) is tuned the same way on force references tracked on the model's
specimen (:func:`hild.model.simulate.force_batch_groups`): the scenario's ``[force_trajectories]`` (the band the
rig runs: 1 and 10 Hz on the shipped specimen scenario) and a sine at their geometric mean (``band-mid``), each
plant's specimen stiffness spread like the hydraulic parameters; mu and max in N with scales
:data:`FORCE_WEIGHTS` (5 N of mean error, the load cell's noise, weighs as 50 N of peak error or 50 mV of
chatter), the limit cycle at :data:`~hild.model.simulate.LIMIT_CYCLE_N`.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, TypeVar

import numpy as np

from hild.commission.stack import stack
from hild.errors import ConfigError
from hild.model import controllers
from hild.model.controllers.base import Search
from hild.model.ops import ARRAY
from hild.model.params import PlantParams
from hild.model.scenario import Scenario
from hild.model.force_reference import ForceSine
from hild.model.simulate import (
    LIMIT_CYCLE_MM,
    LIMIT_CYCLE_N,
    BatchResult,
    Group,
    batch_groups,
    force_batch_groups,
)
from hild.model.trajectories import Chirp, Trajectory
from hild.tables import Section

log = logging.getLogger(__name__)

UNSTABLE_CAP = 100.0  # x the scale
#: With the extra delay, oscillation above this fraction of the limit-cycle threshold costs (module doc).
MARGIN = 0.5
#: Most runs (plants x trajectories x gain vectors) in one vectorised simulation: a step's numpy calls cost
#: about the same up to a few hundred entries, so wider is cheaper per run, until the arrays leave the cache.
MAX_WIDTH = 1536


@dataclass(frozen=True)
class Weights:
    """Scales of the cost: each figure is divided by its scale (see the module docstring)."""

    mu_mm: float = 0.01
    max_mm: float = 0.1
    chatter_v: float = 0.05
    saturation: float = 1.0  # per % of samples saturated
    unstable: float = 5.0  # per unstable run
    #: per % that the median or p95 of mu on a trajectory is above the starting gains' (see TuneSpec.keep_tracking)
    regression: float = 5.0


#: A force law's scales: mu 5 N, max 50 N (mu_mm and max_mm hold newtons for a force law).
FORCE_WEIGHTS = Weights(mu_mm=5.0, max_mm=50.0)
#: The generated mid-band force sine of a force law's default cost.
BAND_MID = "band-mid"


def force_trajectories(scenario: Scenario) -> tuple[str, ...]:
    """A force law's default cost: every ``[force_trajectories]`` of the scenario, and :data:`BAND_MID` when
    they span more than a factor of 2 in frequency."""
    names = tuple(scenario.force_trajectories)
    if not names:
        raise ConfigError(
            f"scenario {scenario.name!r} has no [force_trajectories]: a force law is tuned on force references "
            "(use --scenario specimen, or a scenario with a [specimen] and [force_trajectories])"
        )
    freqs = [scenario.force_trajectories[n].frequency for n in names]
    return (*names, BAND_MID) if max(freqs) > 2.0 * min(freqs) else names


def band_mid(scenario: Scenario) -> ForceSine:
    """The force sine at the geometric mean of the scenario's force references' frequencies (the first one's
    mean, amplitude and rise)."""
    refs = list(scenario.force_trajectories.values())
    lo, hi = min(r.frequency for r in refs), max(r.frequency for r in refs)
    return dataclasses.replace(refs[0], frequency=round(math.sqrt(lo * hi), 3), name=BAND_MID)


def spread_specimen(scenario: Scenario, rel: float, n: int, seed: int) -> Scenario:
    """``scenario`` whose specimen has ``n`` stiffnesses uniform within +-``rel`` (at most 0.9) of its own."""
    spec = scenario.specimen
    if spec is None:
        raise ConfigError(f"scenario {scenario.name!r} has no [specimen] to spread")
    rng = np.random.default_rng(seed + 1)
    r = min(max(rel, 0.0), 0.9)
    return scenario.with_overrides(specimen=dataclasses.replace(spec, k=spec.k * rng.uniform(1.0 - r, 1.0 + r, n)))


@dataclass(frozen=True)
class TuneSpec:
    controller: str
    trajectories: tuple[str, ...] = ("sine", "square", "chirp")
    plants: int = 48
    duration: float = 5.0  # s
    delay: int = 2  # samples of extra loop delay the gains must survive
    evaluations: int = 40
    seed: int = 11
    weights: Weights = field(default_factory=Weights)
    #: Tracking may not be traded away: a gain vector whose median or p95 mean error on any trajectory of the
    #: cost is above the starting gains' pays ``weights.regression`` per % above (an unstable run's worth per
    #: %). Without it the cost buys chatter and delay margin with tracking: on the realistic model it lowered
    #: the pressure observer's bandwidth 600 -> 185 rad/s for a 42% worse p95 error on the sine.
    keep_tracking: bool = True


@dataclass
class Evaluation:
    """What one gain vector does on the tuning Monte Carlo."""

    gains: Section
    per_trajectory: dict[str, dict[str, float]]  # p95 mu/max_ss/chatter, saturation %, unstable counts
    unstable: int
    unstable_delayed: int
    #: With the extra delay, the worst stable run's error content above the band over the limit-cycle
    #: threshold of classify_unstable (1 = at the threshold).
    oscillation: float = 0.0
    cost: float = math.nan


#: A gains model, kept as its own class through a change of its values.
G = TypeVar("G", bound=Section)


def get_gain(g: Section, p: Search) -> float:
    """The value of search dimension ``p`` in gains ``g`` (its first gain)."""
    return float(getattr(g, p.gains[0]))


def set_gains(g: G, space: tuple[Search, ...], values: dict[str, float]) -> G:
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
        start: Section,
        spec: TuneSpec,
        plants: PlantParams,
        progress: Callable[[int, float], None] | None = None,
    ) -> None:
        self.sc, self.start, self.spec, self.plants = scenario, start, spec, plants
        self.force = controllers.REGISTRY.mode_of(spec.controller) == "force"
        if self.force and scenario.specimen is None:
            raise ConfigError(
                f"controller {spec.controller!r} is a force law: the model it is tuned on needs a [specimen] "
                f"(scenario {scenario.name!r} has none)"
            )
        self._unit = "_N" if self.force else "_mm"
        self.space = controllers.REGISTRY[spec.controller].search
        if not self.space:
            raise ConfigError(f"controller {spec.controller!r} declares no SEARCH: nothing to tune")
        self._log = np.array([p.log for p in self.space])
        self.progress = progress
        self.history: list[Evaluation] = []
        first = self.evaluate(start)
        first.cost = self._cost(first)
        self.start_eval = first
        self._reference = first.per_trajectory if spec.keep_tracking else None

    # -- parametrisation -------------------------------------------------------------------------------
    # Each dimension is searched in log(value), or in the value itself if its Search says log=False.
    def x_of(self, g: Section) -> np.ndarray:
        v = np.array([get_gain(g, p) for p in self.space])
        return np.where(self._log, np.log(np.where(self._log, v, 1.0)), v)

    def _bound(self, i: int) -> np.ndarray:
        return np.array([math.log(p[i]) if p.log else p[i] for p in self.space])

    def gains_of(self, x: np.ndarray) -> Section:
        lo, hi = self._bound(1), self._bound(2)
        xs = np.clip(x, lo, hi)
        vals = {p.name: float(np.exp(xi) if p.log else xi) for p, xi in zip(self.space, xs, strict=True)}
        return set_gains(self.start, self.space, vals)

    # -- evaluation ------------------------------------------------------------------------------------
    def trajectory(self, name: str) -> Trajectory:
        """A trajectory of the cost: the scenario's, a chirp's sweep shortened to the tuning runs' duration so
        that the whole band is in the cost; for a force law a force reference (or :data:`BAND_MID`)."""
        if self.force:
            return band_mid(self.sc) if name == BAND_MID else self.sc.force_trajectory_named(name)
        traj = self.sc.trajectory_named(name)
        # A scenario's trajectory is a one-piece program playing the plain trajectory (hild.model.program).
        pieces = getattr(traj, "pieces", ())
        inner = getattr(pieces[0], "ref", None) if len(pieces) == 1 else traj
        if isinstance(inner, Chirp) and inner.sweep > self.spec.duration:
            return dataclasses.replace(inner, sweep=self.spec.duration)
        return traj

    def _groups(self) -> list[Group]:
        groups = [Group(self.trajectory(t), 0) for t in self.spec.trajectories]
        if self.spec.delay:
            groups.append(Group(self.trajectory(self.spec.trajectories[0]), self.spec.delay))
        return groups

    def evaluate(self, g: Section) -> Evaluation:
        return self.evaluate_many([g])[0]

    def evaluate_many(self, gains: list[Section]) -> list[Evaluation]:
        """What each gain vector does on the tuning Monte Carlo; the runs of several vectors (every trajectory
        and the delayed run of each) in one vectorised simulation (:func:`batch_groups`), at most
        :data:`MAX_WIDTH` runs wide."""
        groups = self._groups()
        m = int(np.asarray(self.plants.m).shape[0])
        per_batch = max(1, MAX_WIDTH // (m * len(groups)))
        out: list[Evaluation] = []
        for i in range(0, len(gains), per_batch):
            chunk = gains[i : i + per_batch]
            ctrl = stack(
                [controllers.make(self.spec.controller, g, self.sc.nominal, 1.0 / self.sc.rate, ARRAY) for g in chunk],
                m * len(groups),
            )
            run = force_batch_groups if self.force else batch_groups
            res = run(
                self.sc,
                groups * len(chunk),
                ctrl,  # type: ignore[arg-type]
                self.plants,
                seed=self.spec.seed,
                duration=self.spec.duration,
            )
            for j, g in enumerate(chunk):
                out.append(self._evaluation(g, res[j * len(groups) : (j + 1) * len(groups)]))
        return out

    def _evaluation(self, g: Section, runs: list[BatchResult]) -> Evaluation:
        per: dict[str, dict[str, float]] = {}
        unstable = 0
        w = self.spec.weights
        u = self._unit
        for traj, res in zip(self.spec.trajectories, runs, strict=False):
            m = res.metrics
            per[traj] = {
                "mu_p95": _p95(m["mu" + u], res.unstable, UNSTABLE_CAP * w.mu_mm),
                "mu_p50": _p95(m["mu" + u], res.unstable, UNSTABLE_CAP * w.mu_mm, 50),
                "max_p95": _p95(m["max_ss" + u], res.unstable, UNSTABLE_CAP * w.max_mm),
                "chatter_p95": _p95(m["chatter"], res.unstable, UNSTABLE_CAP * w.chatter_v),
                "saturation_pct": float(np.nanmean(np.nan_to_num(m["saturation"], nan=1.0)) * 100.0),
                "unstable": int(res.unstable.sum()),
            }
            unstable += int(res.unstable.sum())
        if not self.spec.delay:
            return Evaluation(g, per, unstable, 0)
        delayed = runs[-1]
        hf = np.where(delayed.unstable, 0.0, np.nan_to_num(delayed.metrics["hf" + u], nan=0.0))
        limit = LIMIT_CYCLE_N if self.force else LIMIT_CYCLE_MM
        return Evaluation(g, per, unstable, int(delayed.unstable.sum()), float(np.max(hf)) / limit)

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
        regression = 0.0
        ref = getattr(self, "_reference", None)  # None while the start itself is evaluated
        if ref is not None:
            for traj, v in ev.per_trajectory.items():
                for key in ("mu_p50", "mu_p95"):
                    regression += max(0.0, v[key] / ref[traj][key] - 1.0) * 100.0 if ref[traj][key] > 0 else 0.0
        return (
            perf / n
            + w.saturation * sat / n
            + w.unstable * (ev.unstable + ev.unstable_delayed)
            + margin
            + w.regression * regression
        )

    def cost(self, x: np.ndarray) -> float:
        return self.costs([x])[0]

    def costs(self, xs: list[np.ndarray]) -> list[float]:
        """The costs of several points, evaluated side by side (:meth:`evaluate_many`)."""
        evs = self.evaluate_many([self.gains_of(x) for x in xs])
        for ev in evs:
            ev.cost = self._cost(ev)
            self.history.append(ev)
            if self.progress is not None:
                self.progress(len(self.history), ev.cost)
            log.debug("evaluation %d: cost %.4f", len(self.history), ev.cost)
        return [ev.cost for ev in evs]

    def run(self) -> Evaluation:
        """A coarse search along the uniform scaling of every log-searched gain, then a compass search from the
        best point; returns the best evaluation (the start if nothing beat it).

        Both search in batches of points evaluated side by side (one vectorised simulation: the cost of a batch
        is little more than that of one point). The scaling search tries x1/4, x1/2, x2, x4 at once and goes on
        by two more factors of 2 while the best is the last one, within a third of the budget. The compass
        search tries +-step along each dimension (x1.6 on a log dimension, a tenth of the range on a linear one)
        and the last successful move once more; it moves to the best point that improves, and halves the step
        when none does, until the step is below 1% (log) or the budget is spent.
        """
        x0 = self.x_of(self.start)
        lo, hi = self._bound(1), self._bound(2)
        best_x, best_c = x0, self.start_eval.cost
        budget = self.spec.evaluations
        direction = np.where(self._log, math.log(2.0), 0.0)
        if direction.any():
            factors = [-2, -1, 1, 2]
            while factors and len(self.history) < min(budget, max(2, budget // 3)):
                factors = factors[: min(budget, max(2, budget // 3)) - len(self.history)]
                xs = [np.clip(x0 + f * direction, lo, hi) for f in factors]
                cs = self.costs(xs)
                i = int(np.argmin(cs))
                if cs[i] >= best_c:
                    break
                best_x, best_c = xs[i], cs[i]
                edge = factors[i] in (min(factors), max(factors)) and abs(factors[i]) == max(abs(f) for f in factors)
                if not edge:
                    break
                sign = 1 if factors[i] > 0 else -1
                factors = [factors[i] + sign, factors[i] + 2 * sign]
        step = np.where(self._log, math.log(1.6), 0.1 * (hi - lo))
        floor = np.where(self._log, 0.01, 0.001 * (hi - lo))
        moved: np.ndarray | None = None
        while len(self.history) < budget and np.any(step > floor):
            xs = []
            for i in range(len(x0)):
                for sgn in (1.0, -1.0):
                    x = best_x.copy()
                    x[i] += sgn * step[i]
                    xs.append(np.clip(x, lo, hi))
            if moved is not None:
                xs.insert(0, np.clip(best_x + moved, lo, hi))
            xs = [x for x in xs if not np.allclose(x, best_x)]
            xs = xs[: budget - len(self.history)]
            if not xs:
                break
            cs = self.costs(xs)
            i = int(np.argmin(cs))
            if cs[i] < best_c:
                moved = xs[i] - best_x
                best_x, best_c = xs[i], cs[i]
            else:
                moved = None
                step = 0.5 * step
        best = min(self.history, key=lambda e: e.cost, default=self.start_eval)
        return best if best.cost < self.start_eval.cost else self.start_eval


def _p95(x: np.ndarray, unstable: np.ndarray, cap: float, q: float = 95) -> float:
    """p95 (or the ``q`` percentile) over plants, with unstable or non-finite runs (and anything above it)
    counted as ``cap``."""
    x = np.asarray(x, dtype=float)
    ok = np.isfinite(x) & ~unstable
    return float(np.percentile(np.where(ok, np.minimum(x, cap), cap), q))
