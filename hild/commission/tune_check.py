"""The tuning scenario, and the full check that compares gain sets after tuning.

:func:`tuning_scenario` turns a scenario and an identified model into what the tuner optimises on: the model
is both the controllers' nominal model and the plant; the scenario gives the trajectories, the load, the rate
and the Monte Carlo spread; the model's identified noise replaces the scenario's. :func:`check` then runs, per
variant (a gain set on a nominal model) and trajectory: the scalar closed loop on an evaluation plant (mean of
seeds: mu, max after 1 s, chatter) and a full-length Monte Carlo around the model at the nominal delay and
with the required extra delay (p95 of mu over stable runs, unstable and saturated counts).

A force law's check (:func:`force_check`) is the same on the force references, in N: the scalar force loop on
the scenario's true plant and specimen, and the Monte Carlo on the tuning specimen.
"""

from __future__ import annotations

import functools
import statistics
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np

from hild.commission.model import Model
from hild.commission.tune import BAND_MID, band_mid, tuning_plants
from hild.model import controllers
from hild.model.ops import ARRAY
from hild.model.params import PlantParams
from hild.model.scenario import Noise, Scenario
from hild.model.simulate import (
    Group,
    batch,
    closed_loop,
    force_batch_groups,
    force_loop,
    summarize_batch,
)
from hild.tables import Section

#: Plant parameters the Monte Carlo spreads (the valve lag joins them when the plant has one).
SPREAD = ("m", "K", "B", "C_t", "C_d", "beta_e")


@dataclass(frozen=True)
class Variant:
    """A gain set on a nominal model, as it would be run."""

    label: str
    controller: str
    gains: Section
    nominal: PlantParams


def tuning_scenario(sc: Scenario, model: Model | None) -> Scenario:
    """The scenario the tuner works on: the model as nominal and as plant, with its noise and its specimen if it
    has one (see module doc)."""
    if model is None:
        return sc
    nz = model.noise
    noise = Noise(
        position=nz.get("position", 0.0),
        input=nz.get("input", 0.0),
        pressure=nz.get("pressure", 0.0),
        force=sc.noise.force,  # the load cell's noise is not identified: the scenario's
    )
    over: dict[str, Any] = {"nominal": model.nominal, "truth": model.nominal, "noise": noise}
    if model.specimen is not None:
        over["specimen"] = model.specimen
    return sc.with_overrides(**over)


def spread_names(p: PlantParams) -> tuple[str, ...]:
    return (*SPREAD, "valve_tau") if float(p.valve_tau) > 0 else SPREAD


def monte_carlo_plants(sc: Scenario, model: Model | None, n: int, spread: float, seed: int) -> PlantParams:
    """Plants around the model (without one: around the scenario's nominal, its truth's other fields)."""
    if model is not None:
        return tuning_plants(model.nominal, model.uncertainty, spread, spread_names(model.nominal), n, seed)
    base = sc.truth.replace(**{k: getattr(sc.nominal, k) for k in SPREAD})
    return tuning_plants(base, {}, spread, spread_names(base), n, seed)


def check(
    variants: list[Variant],
    sc_eval: Scenario,
    sc_mc: Scenario,
    plants: PlantParams,
    trajectories: tuple[str, ...],
    *,
    seeds: tuple[int, ...] = (1, 2, 3),
    delay: int = 2,
    mc_seed: int = 5,
    progress: Callable[[str], None] | None = None,
) -> list[dict[str, object]]:
    """One row per variant x trajectory; see the module docstring."""
    rows = []
    for v, traj in _each(variants, trajectories, progress):
        row = _seed_means(v, traj, sc_eval, traj, seeds, ("mu_mm", "max_ss_mm", "chatter", "hf_mm"), closed_loop)
        for d, tag in ((0, ""), (delay, "_delayed")):
            c = controllers.make(v.controller, v.gains, v.nominal, 1.0 / sc_mc.rate, ARRAY)
            s = summarize_batch(batch(sc_mc, traj, c, plants, seed=mc_seed, delay=d))
            row["mc_p95" + tag] = s["mu_p95_mm"]
            row["mc_unstable" + tag] = s["unstable"]
            row["mc_saturated" + tag] = s["saturated"]
        row["mc_n"] = s["n"]
        rows.append(row)
    return rows


def _each(
    variants: list[Variant], trajectories: tuple[str, ...], progress: Callable[[str], None] | None
) -> Iterator[tuple[Variant, str]]:
    """Every variant with every trajectory, in the rows' order, each told to ``progress`` as it starts."""
    for v in variants:
        for traj in trajectories:
            if progress is not None:
                progress(f"{v.label} {traj}")
            yield v, traj


def _seed_means(
    v: Variant, traj: str, sc_eval: Scenario, ref: Any, seeds: tuple[int, ...], keys: tuple[str, ...], run: Any
) -> dict[str, Any]:
    """A row's scalar columns: the mean over ``seeds`` of each metric in ``keys`` of ``run`` (:func:`closed_loop`
    or :func:`force_loop`) of the variant's law, built anew per seed, on ``sc_eval`` tracking ``ref``."""
    runs = []
    for seed in seeds:
        c = controllers.make(v.controller, v.gains, v.nominal, 1.0 / sc_eval.rate)
        runs.append(run(sc_eval, ref, c, seed=seed).metrics)
    row: dict[str, Any] = {"variant": v.label, "controller": v.controller, "trajectory": traj}
    for key in keys:
        row[key] = statistics.fmean(getattr(m, key) for m in runs)
    return row


COLUMNS = (
    ("variant", "gains / model", "{}"),
    ("trajectory", "trajectory", "{}"),
    ("mu_mm", "mu mm", "{:.4f}"),
    ("max_ss_mm", "max>=1s mm", "{:.3f}"),
    ("chatter", "chatter V", "{:.4f}"),
    ("mc_p95", "MC p95 mu", "{:.4f}"),
    ("mc_unstable", "MC unstable", "{}"),
    ("mc_unstable_delayed", "unstable +delay", "{}"),
    ("mc_saturated", "MC saturated", "{}"),
)


def _force_ref(sc: Scenario, name: str) -> Any:
    return band_mid(sc) if name == BAND_MID else sc.force_trajectory_named(name)


def force_check(
    variants: list[Variant],
    sc_eval: Scenario,
    sc_mc: Scenario,
    plants: PlantParams,
    trajectories: tuple[str, ...],
    *,
    seeds: tuple[int, ...] = (1, 2, 3),
    delay: int = 2,
    mc_seed: int = 5,
    duration: float | None = None,
    progress: Callable[[str], None] | None = None,
) -> list[dict[str, object]]:
    """:func:`check` for force laws: one row per variant x force reference, errors in N (``mu_N``, ...)."""
    rows = []
    scalar = functools.partial(force_loop, duration=duration)
    for v, traj in _each(variants, trajectories, progress):
        ref = _force_ref(sc_eval, traj)
        row = _seed_means(v, traj, sc_eval, ref, seeds, ("mu_N", "max_ss_N", "chatter", "hf_N"), scalar)
        c = controllers.make(v.controller, v.gains, v.nominal, 1.0 / sc_mc.rate, ARRAY)
        mc_ref = _force_ref(sc_mc, traj)
        groups = [Group(mc_ref), Group(mc_ref, delay)]
        fc: Any = c  # a force law (built from a force law's name)
        res = force_batch_groups(sc_mc, groups, fc, plants, seed=mc_seed, duration=duration)
        for r, tag in zip(res, ("", "_delayed"), strict=True):
            ok = ~r.unstable
            mu = r.metrics["mu_N"][ok]
            row["mc_p95" + tag] = float(np.percentile(mu, 95)) if mu.size else float("nan")
            row["mc_unstable" + tag] = int(r.unstable.sum())
            row["mc_saturated" + tag] = int(r.saturated.sum())
        row["mc_n"] = res[0].n
        rows.append(row)
    return rows


FORCE_COLUMNS = (
    ("variant", "gains / model", "{}"),
    ("trajectory", "force reference", "{}"),
    ("mu_N", "mu N", "{:.2f}"),
    ("max_ss_N", "max>=1s N", "{:.1f}"),
    ("chatter", "chatter V", "{:.4f}"),
    ("mc_p95", "MC p95 mu N", "{:.2f}"),
    ("mc_unstable", "MC unstable", "{}"),
    ("mc_unstable_delayed", "unstable +delay", "{}"),
    ("mc_saturated", "MC saturated", "{}"),
)
