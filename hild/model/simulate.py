"""Offline closed-loop simulation: one plant on plain floats, or hundreds at once on numpy arrays.

The sample order matches the real-time loop: at t_k the sensors are sampled (noise added), the controller
computes u_k from them and the reference at t_k, and u_k (plus input noise) is held on the plant over
[t_k, t_k+1) while RK4 integrates it (``substeps`` steps per period, more at low rates:
:meth:`~hild.model.scenario.Scenario.substeps_at`). ``delay`` extra samples of loop delay can
be added (for robustness margins). The error is measured on the *true* position.

:func:`force_loop` runs a force law (a :class:`~hild.model.controllers.base.ForceController`) the same way on a
scenario with a specimen: the load cell reads the specimen's force with the scenario's force noise, the law
tracks a force reference, and the error is the *true* specimen force's, in newtons.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from hild.errors import ScenarioError
from hild.model import controllers
from hild.model.controllers.base import Controller, ForceController
from hild.model.gains import GainSet
from hild.model.force_reference import ForceSine
from hild.model.metrics import ForceMetrics, Metrics, compute, force_compute, hf_cutoff, metric_arrays
from hild.model.ops import ARRAY, FLOAT
from hild.model.params import PlantParams
from hild.model.plant import Plant
from hild.model.scenario import Scenario
from hild.model.specimen import step_problems
from hild.model.trajectories import Trajectory

Progress = Callable[[int, int], None]


@dataclass
class Traces:
    """Per-sample signals of one run (arrays of length n)."""

    t: np.ndarray
    yd: np.ndarray
    y: np.ndarray  # true position, m
    y_meas: np.ndarray
    v: np.ndarray
    p_l: np.ndarray
    u: np.ndarray  # commanded, V
    u_valve: np.ndarray  # the valve's effective input (lagged, with input noise), V
    f_load: np.ndarray
    v_hat: np.ndarray
    d2_hat: np.ndarray
    d3_hat: np.ndarray
    d2_true: np.ndarray = field(default_factory=lambda: np.empty(0))
    d3_true: np.ndarray = field(default_factory=lambda: np.empty(0))
    #: with a specimen: its force F_s [N] (what the load cell feels) and the load cell's reading (noise added)
    force: np.ndarray = field(default_factory=lambda: np.empty(0))
    force_meas: np.ndarray = field(default_factory=lambda: np.empty(0))


@dataclass
class RunResult:
    scenario: str
    trajectory: str
    controller: str
    gains: str
    seed: int
    rate: float
    duration: float
    metrics: Metrics | ForceMetrics
    traces: Traces | None = None
    wall_s: float = 0.0
    mode: str = "position"  # "force": metrics in N (ForceMetrics)
    specimen_failed: bool = False  # the specimen failed during the run


def build_controller(name: str, gains: GainSet, scenario: Scenario, rate: float, vector: bool = False) -> Controller:
    """Controller ``name`` with its gains from ``gains`` on the scenario's nominal model."""
    return controllers.make(name, gains.for_controller(name), scenario.nominal, 1.0 / rate, ARRAY if vector else FLOAT)


def _timing(scenario: Scenario, rate: float | None, duration: float | None) -> tuple[float, float, float]:
    """A run's rate, duration (the scenario's where not given) and period."""
    rate = scenario.rate if rate is None else rate
    duration = scenario.duration if duration is None else duration
    return rate, duration, 1.0 / rate


def _draws(
    scenario: Scenario, controller: Controller, rate: float | None, duration: float | None, seed: int
) -> tuple[float, float, int, np.random.Generator, list[float], list[float], list[float]]:
    """A run's rate, period, samples and its noise draws in their order (position, input, load pressure), and
    the generator for any drawn after them; the controller must be built for the rate."""
    rate, duration, ts = _timing(scenario, rate, duration)
    if abs(controller.ts - ts) > 1e-12:
        raise ValueError(f"controller built for ts = {controller.ts} s, run at {ts} s")
    n = round(duration * rate) + 1
    rng = np.random.default_rng(seed)
    nz = scenario.noise
    pos_noise = (rng.standard_normal(n) * nz.position).tolist()
    in_noise = (rng.standard_normal(n) * nz.input).tolist()
    p1_noise = rng.standard_normal(n) * nz.pressure
    pl_noise = (p1_noise - rng.standard_normal(n) * nz.pressure).tolist()
    return rate, ts, n, rng, pos_noise, in_noise, pl_noise


def closed_loop(
    scenario: Scenario,
    trajectory: str | Trajectory,
    controller: Controller,
    *,
    seed: int,
    rate: float | None = None,
    duration: float | None = None,
    truth: PlantParams | None = None,
    delay: int = 0,
    record: bool = False,
    gains_name: str = "",
) -> RunResult:
    """Simulate one closed-loop run on plain floats; ``controller`` must be built for the same rate.

    ``trajectory`` names one of the scenario's, or is a :class:`Trajectory` itself (a test program's
    :class:`~hild.model.reference.ProgramReference`, say)."""
    traj = trajectory if isinstance(trajectory, Trajectory) else scenario.trajectory_named(trajectory)
    rate, ts, n, rng, pos_noise, in_noise, pl_noise = _draws(scenario, controller, rate, duration, seed)
    nz = scenario.noise
    spec = scenario.specimen
    # drawn after the others, and only with a specimen: a scenario without one draws what it always drew
    f_noise = rng.standard_normal(n) * nz.force if spec is not None else None
    plant, load, sub = _plant_of(scenario, truth, rate, ts)
    controller.reset(plant.y, plant.p_l)
    e = [0.0] * n
    us = [0.0] * n
    rec = _Recorder(n, spec is not None) if record else None
    pending = [0.0] * delay
    step = controller.step
    pstep = plant.step
    t0 = time.perf_counter()
    for k in range(n):
        t = k * ts
        yd, yd1, yd2, yd3 = traj.eval(t)
        y_true = plant.y
        y_meas = y_true + pos_noise[k]
        u = step(y_meas, plant.p_l + pl_noise[k], yd, yd1, yd2, yd3)
        e[k] = y_true - yd
        us[k] = u
        if delay:
            pending.append(u)
            u = pending.pop(0)
        f = load(t) if load is not None else 0.0
        if rec is not None:
            rec.sample(k, t, yd, plant, y_meas, us[k], f, controller)
        pstep(u + in_noise[k], f, ts, sub)
    wall = time.perf_counter() - t0
    tt = np.arange(n) * ts
    metrics = compute(tt, np.array(e), np.array(us), controller.u_max, hf_cutoff(traj.top_frequency))
    traces = rec.finish(scenario, u_valve_noise=np.array(in_noise), force_noise=f_noise) if rec is not None else None
    return RunResult(
        scenario.name,
        traj.name if isinstance(trajectory, Trajectory) else trajectory,
        controller.name,
        gains_name,
        seed,
        rate,
        duration,
        metrics,
        traces,
        wall,
    )


def force_loop(
    scenario: Scenario,
    trajectory: str | ForceSine,
    controller: ForceController,
    *,
    seed: int,
    rate: float | None = None,
    duration: float | None = None,
    truth: PlantParams | None = None,
    delay: int = 0,
    gains_name: str = "",
) -> RunResult:
    """Simulate one closed-loop force run on plain floats: a force law on a scenario with a specimen, tracking
    the force reference ``trajectory`` (a name of the scenario's ``[force_trajectories]`` or a
    :class:`ForceSine`). The sample order, the noise draws and the plant are :func:`closed_loop`'s; the load
    cell reads the specimen's force plus the scenario's ``noise.force``. Metrics in newtons."""
    spec = scenario.specimen
    if spec is None:
        raise ScenarioError(f"scenario {scenario.name!r} has no [specimen]: nothing for a force law to load")
    if not isinstance(controller, ForceController):
        raise TypeError(f"force_loop needs a force law, got {type(controller).__name__} ({controller.mode})")
    traj = trajectory if isinstance(trajectory, ForceSine) else scenario.force_trajectory_named(trajectory)
    rate, ts, n, rng, pos_noise, in_noise, pl_noise = _draws(scenario, controller, rate, duration, seed)
    nz = scenario.noise
    f_noise = (rng.standard_normal(n) * nz.force).tolist()
    plant, load, sub = _plant_of(scenario, truth, rate, ts)
    controller.reset(plant.y, plant.p_l, plant.specimen_force(), 0.0)
    e = [0.0] * n
    us = [0.0] * n
    pending = [0.0] * delay
    step = controller.step
    pstep = plant.step
    force = plant.specimen_force
    t0 = time.perf_counter()
    for k in range(n):
        t = k * ts
        fd, fd1, fd2, fd3 = traj.eval(t)
        f_true = force()
        u = step(plant.y + pos_noise[k], plant.p_l + pl_noise[k], f_true + f_noise[k], fd, fd1, fd2, fd3)
        e[k] = f_true - fd
        us[k] = u
        if delay:
            pending.append(u)
            u = pending.pop(0)
        pstep(u + in_noise[k], load(t) if load is not None else 0.0, ts, sub)
    wall = time.perf_counter() - t0
    tt = np.arange(n) * ts
    metrics = force_compute(tt, np.array(e), np.array(us), controller.u_max, hf_cutoff(traj.top_frequency))
    st = plant.specimen_state
    failed = bool(st is not None and st.failed)
    return RunResult(scenario.name, traj.name, controller.name, gains_name, seed, rate, duration, metrics, None, wall,
                     "force", failed)  # fmt: skip


def _plant_of(
    scenario: Scenario, truth: PlantParams | None, rate: float, ts: float
) -> tuple[Plant, Callable[[float], float] | None, int]:
    """One run's plant (``truth``, default the scenario's, with its specimen) at rest at the initial position,
    the load force of time (None: no load) and the substeps per sample; the specimen checked at that step."""
    plant = Plant(truth if truth is not None else scenario.truth, specimen=scenario.specimen)
    plant.reset(scenario.initial_position)
    load = scenario.load.force if not scenario.load.is_zero else None
    sub = scenario.substeps_at(rate)
    _check_specimen_step(scenario, plant.params, ts / sub)
    return plant, load, sub


def _check_specimen_step(scenario: Scenario, plants: PlantParams, h: float) -> None:
    """A scenario's specimen checked again at the step of this run (a rate other than the scenario's)."""
    sp = scenario.specimen
    if sp is not None:
        # a batch's specimens may differ in stiffness (arrays): the stiffest must be resolved
        bad = step_problems(float(np.max(sp.k)), float(np.max(sp.c)), float(np.min(plants.m)), h)
        if bad:
            raise ScenarioError(f"scenario {scenario.name!r} at this rate: " + "; ".join(bad))


class _Recorder:
    """Collects per-sample signals (off the fast path: only when a run is recorded)."""

    def __init__(self, n: int, specimen: bool = False) -> None:
        skip = ("d2_true", "d3_true") if specimen else ("d2_true", "d3_true", "force")
        self.cols = {k: np.zeros(n) for k in Traces.__dataclass_fields__ if k not in (*skip, "force_meas")}

    def sample(
        self, k: int, t: float, yd: float, plant: Plant, y_meas: float, u: float, f: float, c: Controller
    ) -> None:
        c_ = self.cols
        c_["t"][k] = t
        c_["yd"][k] = yd
        c_["y"][k] = plant.y
        c_["y_meas"][k] = y_meas
        c_["v"][k] = plant.v
        c_["p_l"][k] = plant.p_l
        c_["u"][k] = u
        c_["u_valve"][k] = plant.u_v if plant.has_lag else math.nan
        c_["f_load"][k] = f
        c_["v_hat"][k] = c.signal("v_hat")
        c_["d2_hat"][k] = c.signal("d2_hat")
        c_["d3_hat"][k] = c.signal("d3_hat")
        if "force" in c_:
            c_["force"][k] = plant.specimen_force()

    def finish(self, scenario: Scenario, u_valve_noise: np.ndarray, force_noise: np.ndarray | None = None) -> Traces:
        tr = Traces(**self.cols)
        if force_noise is not None:
            tr.force_meas = tr.force + force_noise
        if not np.isfinite(tr.u_valve).any():
            tr.u_valve = tr.u + u_valve_noise
        tr.d2_true, tr.d3_true = true_disturbances(scenario.nominal, scenario.truth, tr)
        return tr


def true_disturbances(nominal: PlantParams, truth: PlantParams, tr: Traces) -> tuple[np.ndarray, np.ndarray]:
    """The lumped disturbances the ESOs estimate, from the true state (paper eq. 6 in the nominal x3 = A P_L/m).

    d2 = y'' - (x3 + f2_nominal(y, v)); d3 = x3' - (g3_nominal(P_L, u) u + f3_nominal(v, x3)).
    """
    p = nominal
    true_plant = Plant(truth, ARRAY)
    f_load = tr.f_load + tr.force if tr.force.size else tr.f_load  # a specimen's force is a load to the position
    _, dv, dp, _ = true_plant.derivatives(tr.y, tr.v, tr.p_l, tr.u_valve, tr.u, f_load)
    am = p.A / p.m
    x3 = am * tr.p_l
    d2 = dv - (x3 - p.B / p.m * tr.v - p.K / p.m * tr.y)
    rad = np.where(tr.u >= 0.0, p.P_s - tr.p_l, p.P_s + tr.p_l)
    g3 = 4.0 * p.beta_e * p.A * p.flow_gain / (p.m * p.V_t) * np.sqrt(np.maximum(rad, 0.05 * p.P_s))
    f3 = -4.0 * p.beta_e * p.A**2 / (p.m * p.V_t) * tr.v - 4.0 * p.beta_e * p.C_t / p.V_t * x3
    d3 = am * dp - (g3 * tr.u + f3)
    return d2, d3


# -- vectorised runs ------------------------------------------------------------------------------------------


@dataclass
class BatchResult:
    """Metric arrays (one entry per plant) of a vectorised run."""

    metrics: dict[str, np.ndarray]
    plants: PlantParams
    unstable: np.ndarray  # bool per plant
    saturated: np.ndarray  # bool per plant
    wall_s: float

    @property
    def n(self) -> int:
        return int(self.unstable.shape[0])


#: A run counts as saturated when the command sits at its limit for more than this fraction of samples.
SATURATED_FRACTION = 0.01
#: A run counts as unstable when its error above the trajectory's band exceeds this rms [mm] and half its mean
#: error (the error is a limit cycle, not tracking lag or harmonics of a fast reference) ...
LIMIT_CYCLE_MM = 0.1
#: ... or when its error after the first second exceeds this many times the trajectory's peak (divergence).
DIVERGED_PEAKS = 2.0


def classify_unstable(mets: dict[str, np.ndarray], peak_m: float) -> np.ndarray:
    """True per run that diverged, went non-finite, or fell into a limit cycle."""
    finite = np.isfinite(mets["mu_mm"]) & np.isfinite(mets["max_ss_mm"]) & np.isfinite(mets["hf_mm"])
    with np.errstate(invalid="ignore"):
        cycle = (mets["hf_mm"] > LIMIT_CYCLE_MM) & (mets["hf_mm"] > 0.5 * mets["mu_mm"])
        bad = (mets["max_ss_mm"] > DIVERGED_PEAKS * peak_m * 1e3) | cycle
    return ~finite | bad


def batch(
    scenario: Scenario,
    trajectory: str,
    controller: Controller,
    plants: PlantParams,
    *,
    seed: int,
    rate: float | None = None,
    duration: float | None = None,
    delay: int = 0,
    progress: Progress | None = None,
) -> BatchResult:
    """Simulate every plant of a vectorised :class:`PlantParams` against one controller built with ``ARRAY``."""
    rate, duration, ts = _timing(scenario, rate, duration)
    traj = scenario.trajectory_named(trajectory)
    n = round(duration * rate) + 1
    m = int(np.asarray(plants.m).shape[0])
    rng = np.random.default_rng(seed)
    nz = scenario.noise
    plant = Plant(plants, ARRAY, specimen=scenario.specimen)
    plant.reset(np.full(m, scenario.initial_position))
    controller.reset(plant.y.copy(), plant.p_l.copy())
    load = scenario.load
    e = np.empty((m, n))
    us = np.empty((m, n))
    pending = [np.zeros(m)] * delay
    sub = scenario.substeps_at(rate)
    _check_specimen_step(scenario, plants, ts / sub)
    every = max(1, n // 100)
    t0 = time.perf_counter()
    with np.errstate(all="ignore"):
        for k in range(n):
            t = k * ts
            yd, yd1, yd2, yd3 = traj.eval(t)
            y_true = plant.y
            y_meas = y_true + rng.standard_normal(m) * nz.position if nz.position else y_true
            p_l = (
                plant.p_l + (rng.standard_normal(m) - rng.standard_normal(m)) * nz.pressure
                if nz.pressure
                else plant.p_l
            )
            u = controller.step(y_meas, p_l, yd, yd1, yd2, yd3)
            e[:, k] = y_true - yd
            us[:, k] = u
            if delay:
                pending.append(u)
                u = pending.pop(0)
            if nz.input:
                u = u + rng.standard_normal(m) * nz.input
            plant.step(u, load.force(t), ts, sub)
            if progress is not None and k % every == 0:
                progress(k, n)
        tt = np.arange(n) * ts
        mets = metric_arrays(tt, e, us, controller.u_max, hf_cutoff(traj.top_frequency))
    unstable = classify_unstable(mets, traj.peak)
    saturated = mets["saturation"] > SATURATED_FRACTION
    if progress is not None:
        progress(n, n)
    return BatchResult(mets, plants, unstable, saturated, time.perf_counter() - t0)


@dataclass(frozen=True)
class Group:
    """One slice of a grouped batch (:func:`batch_groups`): every plant run on ``trajectory`` with ``delay`` extra
    samples of loop delay."""

    trajectory: str | Trajectory
    delay: int = 0


def tile_plants(plants: PlantParams, count: int) -> PlantParams:
    """``plants`` repeated ``count`` times end to end (the layout of :func:`batch_groups`)."""
    values: dict[str, Any] = {}
    for f in dataclasses.fields(plants):
        v = np.asarray(getattr(plants, f.name))
        values[f.name] = np.tile(v, count) if v.ndim else v
    return PlantParams(**values)


def batch_groups(
    scenario: Scenario,
    groups: list[Group],
    controller: Controller,
    plants: PlantParams,
    *,
    seed: int,
    rate: float | None = None,
    duration: float | None = None,
) -> list[BatchResult]:
    """Several batches as one: the ``m`` plants of ``plants`` run once per group, all groups side by side in one
    vectorised simulation of ``len(groups) * m`` runs; ``controller`` (built with ``ARRAY``) covers them all, in
    that order (group 0's m runs, then group 1's, ...). Returns one :class:`BatchResult` per group, equal to
    what :func:`batch` gives for that group alone with the same seed: every group sees the noise :func:`batch`
    draws for ``m`` plants.

    Its purpose is speed: a vectorised step costs mostly its numpy calls, nearly independent of the width up to
    a few hundred entries, so G groups at once cost little more than one."""
    rate, duration, ts = _timing(scenario, rate, duration)
    trajs = [
        g.trajectory if isinstance(g.trajectory, Trajectory) else scenario.trajectory_named(g.trajectory)
        for g in groups
    ]
    n = round(duration * rate) + 1
    m = int(np.asarray(plants.m).shape[0])
    width = m * len(groups)
    plant = Plant(tile_plants(plants, len(groups)), ARRAY, specimen=scenario.specimen)
    plant.reset(np.full(width, scenario.initial_position))
    controller.reset(plant.y.copy(), plant.p_l.copy())
    load = scenario.load
    # sample-major: a step writes one contiguous row (a column of a (width, n) array is a cache line per run)
    e = np.empty((n, width))
    us = np.empty((n, width))
    run = _GroupedRun(groups, trajs, m, seed, scenario.noise)
    sub = scenario.substeps_at(rate)
    _check_specimen_step(scenario, plants, ts / sub)
    t0 = time.perf_counter()
    with np.errstate(all="ignore"):
        for k in range(n):
            t = k * ts
            yd, yd1, yd2, yd3 = run.references(t)
            y_true = plant.y
            y_meas, p_l = run.sensors(plant)
            u = controller.step(y_meas, p_l, yd, yd1, yd2, yd3)
            np.subtract(y_true, yd, out=e[k])
            us[k] = u
            plant.step(run.applied(u), load.force(t), ts, sub)
        tt = np.arange(n) * ts
        out = []
        wall = time.perf_counter() - t0
        for tr, e_g, u_g in run.per_group(e, us):
            mets = metric_arrays(tt, e_g, u_g, controller.u_max, hf_cutoff(tr.top_frequency))
            unstable = classify_unstable(mets, tr.peak)
            out.append(BatchResult(mets, plants, unstable, mets["saturation"] > SATURATED_FRACTION, wall))
    return out


class _GroupedRun:
    """What :func:`batch_groups` and :func:`force_batch_groups` share, per sample: the groups' references (each
    distinct one evaluated once), the sensor and input noise (drawn for the ``m`` plants as :func:`batch` draws
    it, the same for every group) and each group's loop delay."""

    def __init__(self, groups: list[Group], trajs: list[Any], m: int, seed: int, noise: Any) -> None:
        self.trajs = trajs
        self.distinct: list[Any] = list({id(t): t for t in trajs}.values())
        self.index = np.array([next(i for i, d in enumerate(self.distinct) if d is t) for t in trajs])
        self.refs = np.empty((4, len(self.distinct)))
        self.m = m
        self.count = len(groups)
        self.rng = np.random.default_rng(seed)
        self.nz = noise
        delays = np.repeat(np.array([g.delay for g in groups], dtype=int), m)
        self.steps = sorted({int(d) for d in delays if d > 0})
        self.masks = {d: delays == d for d in self.steps}
        self.history = [np.zeros(m * self.count)] * (self.steps[-1] if self.steps else 0)

    def references(self, t: float) -> np.ndarray:
        """The reference and its three derivatives at ``t``, one column per run (4 rows)."""
        refs = self.refs
        for j, tr in enumerate(self.distinct):
            refs[:, j] = tr.eval(t)
        return np.repeat(refs[:, self.index], self.m, axis=1)

    def tiled(self, scale: float) -> np.ndarray:
        """One draw for the ``m`` plants, the same for every group, times ``scale``."""
        return np.tile(self.rng.standard_normal(self.m), self.count) * scale

    def sensors(self, plant: Plant) -> tuple[np.ndarray, np.ndarray]:
        """The position and load pressure as measured (noise added where the scenario has it)."""
        nz, rng, m = self.nz, self.rng, self.m
        y_meas = plant.y + self.tiled(nz.position) if nz.position else plant.y
        p_l = (
            plant.p_l + np.tile(rng.standard_normal(m) - rng.standard_normal(m), self.count) * nz.pressure
            if nz.pressure
            else plant.p_l
        )
        return y_meas, p_l

    def applied(self, u: np.ndarray) -> np.ndarray:
        """The command the valves get this sample: each group's delayed by its ``delay``, input noise added."""
        history = self.history
        if history:
            applied = u.copy()
            for d in self.steps:
                np.copyto(applied, history[-d], where=self.masks[d])
            history.append(u)
            history.pop(0)
            u = applied
        if self.nz.input:
            u = u + self.tiled(self.nz.input)
        return u

    def per_group(self, e: np.ndarray, us: np.ndarray) -> Iterator[tuple[Any, np.ndarray, np.ndarray]]:
        """Each group's reference with its error and command, one row per run."""
        m = self.m
        for i, tr in enumerate(self.trajs):
            sl = slice(i * m, (i + 1) * m)
            # contiguous per run, as batch() has them: the sums then add in the same order, bit for bit
            yield tr, np.ascontiguousarray(e[:, sl].T), np.ascontiguousarray(us[:, sl].T)


#: A force run counts as unstable when its error above the reference's band exceeds this rms [N] and half its
#: mean error (four times a 100 kN class load cell's noise: the loop's own oscillation, not the cell's) ...
LIMIT_CYCLE_N = 20.0


def classify_unstable_force(mets: dict[str, np.ndarray], peak_n: float) -> np.ndarray:
    """:func:`classify_unstable` for force runs (metrics in N): divergence past twice the reference's peak, a
    limit cycle above :data:`LIMIT_CYCLE_N`, or non-finite."""
    finite = np.isfinite(mets["mu_N"]) & np.isfinite(mets["max_ss_N"]) & np.isfinite(mets["hf_N"])
    with np.errstate(invalid="ignore"):
        cycle = (mets["hf_N"] > LIMIT_CYCLE_N) & (mets["hf_N"] > 0.5 * mets["mu_N"])
        bad = (mets["max_ss_N"] > DIVERGED_PEAKS * peak_n) | cycle
    return ~finite | bad


def force_batch_groups(
    scenario: Scenario,
    groups: list[Group],
    controller: ForceController,
    plants: PlantParams,
    *,
    seed: int,
    rate: float | None = None,
    duration: float | None = None,
) -> list[BatchResult]:
    """:func:`batch_groups` for a force law (built with ``ARRAY``): every group's force reference (a
    :class:`ForceSine` or a name of the scenario's ``[force_trajectories]``) tracked on the scenario's specimen
    (whose ``k`` may be an array of one stiffness per plant), the load cell reading its force with the
    scenario's ``noise.force``; the error is the true specimen force's. Metrics in N (``mu_N``, ``max_ss_N``,
    ``hf_N``, ...; chatter and saturation as for position runs)."""
    spec = scenario.specimen
    if spec is None:
        raise ScenarioError(f"scenario {scenario.name!r} has no [specimen]: nothing for a force law to load")
    rate, duration, ts = _timing(scenario, rate, duration)
    trajs = [
        g.trajectory if isinstance(g.trajectory, ForceSine) else scenario.force_trajectory_named(str(g.trajectory))
        for g in groups
    ]
    n = round(duration * rate) + 1
    m = int(np.asarray(plants.m).shape[0])
    count = len(groups)
    width = m * count
    if np.ndim(spec.k):
        spec = dataclasses.replace(spec, k=np.tile(np.asarray(spec.k, dtype=float), count))
    nz = scenario.noise
    plant = Plant(tile_plants(plants, count), ARRAY, specimen=spec, count_cycles=False)
    plant.reset(np.full(width, scenario.initial_position))
    controller.reset(plant.y.copy(), plant.p_l.copy(), plant.specimen_force(), 0.0)
    load = scenario.load
    e = np.empty((n, width))
    us = np.empty((n, width))
    run = _GroupedRun(groups, trajs, m, seed, nz)
    sub = scenario.substeps_at(rate)
    _check_specimen_step(dataclasses.replace(scenario, specimen=spec), plants, ts / sub)
    t0 = time.perf_counter()
    with np.errstate(all="ignore"):
        for k in range(n):
            t = k * ts
            fd, fd1, fd2, fd3 = run.references(t)
            y_meas, p_l = run.sensors(plant)
            f_true = plant.specimen_force()
            f_meas = f_true + run.tiled(nz.force) if nz.force else f_true
            u = controller.step(y_meas, p_l, f_meas, fd, fd1, fd2, fd3)
            np.subtract(f_true, fd, out=e[k])
            us[k] = u
            plant.step(run.applied(u), load.force(t), ts, sub)
        tt = np.arange(n) * ts
        out = []
        wall = time.perf_counter() - t0
        for tr, e_g, u_g in run.per_group(e, us):
            # metric_arrays reads metres and gives mm: the force in kN gives N
            raw = metric_arrays(tt, e_g * 1e-3, u_g, controller.u_max, hf_cutoff(tr.top_frequency))
            mets = {k.replace("_mm", "_N"): v for k, v in raw.items()}
            unstable = classify_unstable_force(mets, tr.peak)
            out.append(BatchResult(mets, plants, unstable, mets["saturation"] > SATURATED_FRACTION, wall))
    return out


def spread_plants(scenario: Scenario, n: int, spread: float | None = None, seed: int | None = None) -> PlantParams:
    """``n`` plants drawn uniformly within +-spread of the nominal value of each Monte Carlo parameter; every other
    field (valve lag, supply pressure, ...) is the scenario's truth."""
    mc = scenario.monte_carlo
    spread = mc.spread if spread is None else spread
    rng = np.random.default_rng(mc.seed if seed is None else seed)
    base = scenario.truth.replace(**{k: getattr(scenario.nominal, k) for k in mc.parameters})
    return base.spread(rng, n, spread, mc.parameters)


def summarize_batch(res: BatchResult) -> dict[str, object]:
    """p50/p95/max of mu over the stable runs, and the counts of unstable and saturated runs."""
    mu = res.metrics["mu_mm"]
    ok = ~res.unstable
    vals = mu[ok] if ok.any() else np.array([math.nan])
    return {
        "n": res.n,
        "mu_p50_mm": float(np.percentile(vals, 50)),
        "mu_p95_mm": float(np.percentile(vals, 95)),
        "mu_max_mm": float(np.max(vals)),
        "unstable": int(res.unstable.sum()),
        "saturated": int(res.saturated.sum()),
        "wall_s": res.wall_s,
        "plant_runs_per_s": res.n / res.wall_s if res.wall_s > 0 else math.inf,
    }
