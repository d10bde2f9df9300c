"""Peak/valley compensation offline: the feedback's peak and valley error per cycle, with and without it.

A sine of ``amplitude`` around 0 at 10 and 20 Hz is played by a controller (PID and ESO-BSMC, tuned gains) on a
scenario's plant (default ``realistic``: model mismatch, 2 ms valve lag, load, sensor and input noise) in a small
closed loop that steps :class:`~hild.model.plant.Plant` and the controller as ``closed_loop`` does (same sample
order and noise draws), because the compensator must see the measured position every sample and a
``Trajectory`` handed to ``closed_loop`` sees only time. Each sample the detector is fed the measured position
and the reference; each completed cycle updates the compensator, whose mean and amplitude the
:class:`~hild.model.peakvalley.CompensatedSine` blends in over the next period.

The error is that of the *true* position's peak and valley per cycle (a second, noise-free detector), in percent
of the target amplitude: (P - P*)/a* and (V - V*)/a*. Printed per configuration: the error at chosen cycles with
and without compensation, the first cycle after which every |error| stays within 0.5 %, and the mean and max
|error| after cycle 20. Then the per-cycle cost of detector + compensator against a bare function call, measured
interleaved in the same run (only the ratio is meant to be compared; the machine is shared).

Usage::

    python -m benchmarks.pvc_offline [--scenario realistic] [--cycles 60] [--seed 1] [--noise-free]
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import statistics
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from hild.model.gains import load_gains
from hild.model.peakvalley import CompensatedSine, PeakValleyCompensator, PeakValleyDetector
from hild.model.plant import Plant
from hild.model.scenario import Noise, Scenario, load_scenario
from hild.model.simulate import build_controller

#: (controller, frequency Hz, amplitude m, max_factor) of the table: PID at 20 Hz keeps ~22 % of its command's
#: amplitude, so its command must reach ~4.5x the target.
CASES: tuple[tuple[str, float, float, float], ...] = (
    ("pid", 10.0, 1.0e-3, 2.0),
    ("pid", 20.0, 0.25e-3, 6.0),
    ("eso-bsmc", 10.0, 1.0e-3, 2.0),
    ("eso-bsmc", 20.0, 0.25e-3, 2.0),
)
SHOWN = (1, 2, 3, 5, 10, 15, 20, 30, 40, 50, 60)
BAND = 0.005  # % of amplitude: the Done-when band is 0.5 %


@dataclass
class Run:
    peak_err: list[float]  # % of the target amplitude, per cycle of the true position
    valley_err: list[float]
    amplitude_cmd: list[float]  # the compensator's amplitude after each cycle [m]
    limited: int  # cycles on which a bound (not the step) held
    measured_err: list[float] = dataclasses.field(default_factory=list)  # the detector's peak error [%]
    mean_cmd: list[float] = dataclasses.field(default_factory=list)  # the compensator's mean after each cycle [m]


def run(
    scenario: Scenario,
    controller: str,
    frequency: float,
    amplitude: float,
    cycles: int,
    *,
    compensate: bool,
    seed: int = 1,
    max_factor: float = 2.0,
    gain: float = 0.5,
    mean_gain: float | None = None,
    max_step: float = 0.5,
    limit: float = 0.02,
    fit_fraction: float = 0.1,
) -> Run:
    """``cycles`` periods of the sine in closed loop; the compensator's envelope is +-``limit`` m."""
    rate = scenario.rate
    ts = 1.0 / rate
    ctl = build_controller(controller, load_gains("tuned"), scenario, rate)
    plant = Plant(scenario.truth)
    plant.reset(0.0)
    ctl.reset(plant.y, plant.p_l)
    n = round((cycles + 1.5) * rate / frequency)
    rng = np.random.default_rng(seed)
    nz = scenario.noise
    pos_noise = (rng.standard_normal(n) * nz.position).tolist()
    in_noise = (rng.standard_normal(n) * nz.input).tolist()
    p1 = rng.standard_normal(n) * nz.pressure
    pl_noise = (p1 - rng.standard_normal(n) * nz.pressure).tolist()
    load = scenario.load.force
    sub = scenario.substeps_at(rate)
    # The band: above the averaged noise's peak-to-peak, below the smallest feedback swing expected.
    samples = rate / frequency
    fit = max(2, round(samples * fit_fraction))
    sigma = nz.position / math.sqrt(2 * fit + 1)
    band = max(8.0 * sigma, 0.05 * amplitude)
    det = PeakValleyDetector(band, fit=fit)
    truth = PeakValleyDetector(0.05 * amplitude, fit=2)  # the vertex: a raw sample misses a crest by <= 0.2 %
    comp = PeakValleyCompensator(
        amplitude,
        -amplitude,
        lower=-limit,
        upper=limit,
        gain=gain,
        mean_gain=mean_gain,
        max_step=max_step,
        max_factor=max_factor,
        enabled=compensate,
    )
    ref = CompensatedSine(amplitude, frequency, 0.0)
    out = Run([], [], [], 0)
    step, pstep, update, tupdate, eval_ = ctl.step, plant.step, det.update, truth.update, ref.eval
    for k in range(n):
        t = k * ts
        yd, yd1, yd2, yd3 = eval_(t)
        y_true = plant.y
        y_meas = y_true + pos_noise[k]
        u = step(y_meas, plant.p_l + pl_noise[k], yd, yd1, yd2, yd3)
        if update(t, y_meas, yd):
            comp.update(det.peak, det.valley)
            out.limited += comp.limited
            out.amplitude_cmd.append(comp.amplitude)
            out.measured_err.append((det.peak - amplitude) / amplitude * 100.0)
            out.mean_cmd.append(comp.mean)
            ref.retarget(t, comp.mean, comp.amplitude)
        if tupdate(t, y_true):
            out.peak_err.append((truth.peak - amplitude) / amplitude * 100.0)
            out.valley_err.append((truth.valley + amplitude) / amplitude * 100.0)
        pstep(u + in_noise[k], load(t), ts, sub)
    return out


def worst(run_: Run) -> list[float]:
    """max(|peak error|, |valley error|) per cycle [%]."""
    return [max(abs(p), abs(v)) for p, v in zip(run_.peak_err, run_.valley_err, strict=False)]


def settled_at(errors: Sequence[float], band_pct: float = BAND * 100) -> int | None:
    """The first cycle (1-based) from which every later error stays within ``band_pct``."""
    for i in range(len(errors)):
        if all(w <= band_pct for w in errors[i:]):
            return i + 1
    return None


def cost_ratio(rounds: int = 200, calls: int = 200, scenario: Scenario | None = None) -> dict[str, float]:
    """ns per sample of ``detector.update`` with a reference (+ ``compensator.update`` once per cycle, 100 samples
    a cycle, fit window 21 samples) against a bare call of a function of the same arity, and, for scale, against
    one PID step; interleaved rounds (order rotating), medians."""
    det = PeakValleyDetector(1e-4, fit=10)
    comp = PeakValleyCompensator(1e-3, -1e-3, lower=-0.02, upper=0.02)
    sc = scenario if scenario is not None else load_scenario("realistic")
    pid = build_controller("pid", load_gains("tuned"), sc, sc.rate)
    pid.reset(0.0, 0.0)
    ys = [1e-3 * math.sin(2.0 * math.pi * i / 100.0) for i in range(rounds * calls)]

    def bare(t: float, y: float, r: float) -> bool:
        return False

    def pvc(chunk: list[float]) -> None:
        up, cu = det.update, comp.update
        for i, y in enumerate(chunk):
            if up(i * 1e-3, y, y):
                cu(det.peak, det.valley)

    def base(chunk: list[float]) -> None:
        for i, y in enumerate(chunk):
            if bare(i * 1e-3, y, y):
                pass

    def ctl(chunk: list[float]) -> None:
        step = pid.step
        for i, y in enumerate(chunk):
            if step(y, 0.0, y, 0.0, 0.0, i * 0.0):
                pass

    clock = time.perf_counter_ns
    kinds = (pvc, base, ctl)
    ns: list[list[float]] = [[], [], []]
    for r in range(rounds):
        chunk = ys[r * calls : (r + 1) * calls]
        for j in range(3):
            which = (r + j) % 3
            t0 = clock()
            kinds[which](chunk)
            ns[which].append((clock() - t0) / calls)
    pv, b, c = (statistics.median(x) for x in ns)
    return {"pvc_ns": pv, "bare_ns": b, "pid_ns": c, "ratio": pv / b, "ratio_pid": pv / c}


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.pvc_offline", description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="realistic")
    ap.add_argument("--cycles", type=int, default=60)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--noise-free", action="store_true", help="the scenario without sensor and input noise")
    ap.add_argument("--rounds", type=int, default=200)
    args = ap.parse_args(argv)
    sc = load_scenario(args.scenario)
    if args.noise_free:
        sc = dataclasses.replace(sc, noise=Noise(position=0.0, input=0.0, pressure=0.0))
    shown = [c for c in SHOWN if c <= args.cycles]
    steps = [t for t, _ in sc.load.steps]
    print(f"scenario {sc.name}{' (noise off)' if args.noise_free else ''}, seed {args.seed}, {args.cycles} cycles")
    print("(load steps at " + ", ".join(f"{t:g} s" for t in steps) + "); errors of the true position's peak / valley,")
    print("% of the target amplitude. settled: first cycle from which every cycle before the load step is within")
    print("0.5 %; back: cycles after the step until every later one is; bias / std: mean signed peak error and its")
    print("spread over the cycles after 20 (before the step)")
    print()
    head = " | ".join(f"c{c}" for c in shown)
    print(f"| controller | f Hz | a mm | PVC | {head} | settled | back | bias / std |")
    print("|---|---|---|---|" + "---|" * len(shown) + "---|---|---|")
    runs: list[tuple[str, float, float, str, Run]] = []
    for name, f, a, factor in CASES:
        for on in (False, True):
            r = run(sc, name, f, a, args.cycles, compensate=on, seed=args.seed, max_factor=factor)
            pvc = f"on (<= {factor:g}x)" if on else "off"
            runs.append((name, f, a, pvc, r))
            cells = [
                f"{r.peak_err[c - 1]:+.2f}/{r.valley_err[c - 1]:+.2f}" if c <= len(r.peak_err) else "-" for c in shown
            ]
            w = worst(r)
            cut = min([len(w)] + [int(t * f) - 1 for t in steps if t * f < len(w)])  # the cycle with the step out
            s_before = settled_at(w[:cut])
            s_after = settled_at(w[cut:]) if cut < len(w) else None
            after = r.peak_err[20:cut]
            stats = f"{statistics.mean(after):+.2f} / {statistics.pstdev(after):.2f}" if len(after) > 1 else "-"
            back = "-" if cut >= len(w) else (str(s_after) if s_after else "never")
            print(
                f"| {name} | {f:g} | {a * 1e3:g} | {pvc} | " + " | ".join(cells)
                + f" | {s_before if s_before else 'never'} | {back} | {stats} |"
            )
    blocks = [(lo, min(lo + 9, args.cycles)) for lo in range(1, args.cycles + 1, 10)]
    print()
    print("mean peak / valley error [%] over blocks of cycles (the noise's scatter averaged out)")
    print()
    print("| controller | f Hz | a mm | PVC | " + " | ".join(f"c{lo}-{hi}" for lo, hi in blocks) + " |")
    print("|---|---|---|---|" + "---|" * len(blocks))
    for name, f, a, pvc, r in runs:
        cells = []
        for lo, hi in blocks:
            pk, vl = r.peak_err[lo - 1 : hi], r.valley_err[lo - 1 : hi]
            cells.append(f"{statistics.mean(pk):+.2f}/{statistics.mean(vl):+.2f}" if pk else "-")
        print(f"| {name} | {f:g} | {a * 1e3:g} | {pvc} | " + " | ".join(cells) + " |")
    c = cost_ratio(rounds=args.rounds, scenario=sc)
    print()
    print(
        f"per sample: detector + compensator {c['pvc_ns']:.0f} ns, bare call {c['bare_ns']:.0f} ns, "
        f"ratio {c['ratio']:.2f}; against one PID step ({c['pid_ns']:.0f} ns) {c['ratio_pid']:.2f} "
        f"(medians of {args.rounds} interleaved rounds of 200 samples)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
