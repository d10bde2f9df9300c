"""Identify the plant from a recording: checks, equation error, output error, noise, fit quality.

What a recording of y, P_L = p1 - p2 and u can tell (A, the piston area, is geometry and is taken as known):

* the motion equation ``m y'' = A P_L - B y' - K y - F_0`` gives A/m, B/m, K/m: with A known, **m, B and K**
  (``mass`` given: m is fixed and B, K are fitted), and the constant load F_0 as a nuisance; * the pressure
  equation ``V_t/(4 beta_e) P_L' = k_q u_v sqrt(P_s - sign(u_v) P_L) - A y' - C_t P_L`` gives ``4 beta_e/V_t``
  (from the A y' term, A known), then the **flow gain** ``k_q = C_d w k_sv / sqrt(rho)``, **C_t**, the **valve
  lag** tau (the phase between command and flow) and a valve null offset; * p1 + p2 gives the **supply
  pressure** (symmetric, critically lapped valve), the spectra the **sensor noises** and the pressure
  equation's residual the **input noise**.

Not separable from these signals: C_d, w, k_sv and rho (only k_q), beta_e and V_t (only their ratio). Without
A, one scale is free: (A, m, B, K, k_q, C_t) x s with beta_e/V_t / s leaves every signal unchanged.

Methods (``method``): ``ee`` both equations by equation error (:mod:`hild.commission.equation_error`); ``oe`` every
parameter by output error from the EE start (:mod:`hild.commission.output_error`); ``combined`` (default) the
motion equation by equation error and the pressure parameters by output error. The motion equation has no
process noise, so EE is consistent there and tighter than OE; the pressure equation carries the unmeasured
input noise and the measured velocity's noise in its regressors, which bias EE (beta_e/V_t by tens of percent
at the realistic noise) but not OE. ``benchmarks/bench_commissioning.py`` measures all three.

Refused with :class:`~hild.errors.RecordingError`: a recording that fails
:func:`~hild.commission.checks.check_recording`, a motion equation whose mass is far from any plausible one
(units), and a model whose simulated position misses the recording by more than ``max_nrmse_y`` (an
unmeasured load that changed during the run does that: keep the load constant while the excitation runs; a
constant one is identified as ``load_offset``).
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from hild.commission.checks import MIN_SNR, check_recording
from hild.commission.equation_error import equation_error, input_noise
from hild.commission.estimate import Estimate, to_params
from hild.commission.noise import sensor_noise
from hild.commission.output_error import output_error
from hild.commission.recording import Recording
from hild.commission.segments import TAU_MIN, Response, SegmentSimulator, values_vector
from hild.commission.specimen_fit import SpecimenFit, fit_specimen
from hild.errors import RecordingError
from hild.model.params import PlantParams
from hild.model.specimen import SpecimenParams, step_problems

log = logging.getLogger(__name__)

METHODS = ("combined", "ee", "oe")
MOTION = ("m", "B", "K", "load_offset")
PRESSURE = ("flow_gain", "beta_over_vt", "C_t", "valve_tau", "valve_offset")


@dataclass(frozen=True)
class IdentifyOptions:
    method: str = "combined"
    mass: float | None = None  # kg; None: identified
    supply_pressure: float | None = None  # Pa; None: median of p1 + p2
    segment_s: float = 1.0
    cutoff_motion: float = 15.0  # Hz
    cutoff_pressure: float = 40.0  # Hz
    max_nfev: int = 40
    min_snr: float = MIN_SNR
    #: Above this normalised rms position misfit the model does not explain the recording (None: accept any).
    max_nrmse_y: float | None = 0.2


@dataclass
class Identification:
    """The result: lumped estimates, noise levels, fit quality, and the parameter set they make."""

    estimates: dict[str, Estimate]
    noise: dict[str, Estimate]
    params: PlantParams
    method: str
    fit: dict[str, dict[str, float]]  # method -> {"nrmse_y", "nrmse_p_l"} on the simulated response
    snr: dict[str, tuple[float, float]]
    response: Response
    source: str
    samples: int
    rate: float
    wall_s: float = 0.0
    ee: dict[str, Estimate] = field(default_factory=dict)  # the equation-error estimates, for comparison
    #: the specimen, when the recording has a force column
    specimen: SpecimenFit | None = None

    def values(self) -> dict[str, float]:
        return {k: e.value for k, e in self.estimates.items()}


def _supply(rec: Recording, given: float | None) -> Estimate:
    if given is not None:
        return Estimate.fixed(given, "given")
    s = rec.p1 + rec.p2
    per_block = np.array([float(np.mean(s[i : i + 1000])) for i in range(0, rec.n - 999, 1000)])
    std = float(np.std(per_block, ddof=1) / math.sqrt(per_block.size)) if per_block.size > 1 else 0.0
    return Estimate.normal(float(np.median(s)), std, "spread over blocks")


def identify(
    rec: Recording,
    base: PlantParams,
    options: IdentifyOptions = IdentifyOptions(),
    progress: Callable[[str], None] | None = None,
) -> Identification:
    """Identify ``rec``; ``base`` supplies A and what the recording cannot separate (V_t, rho, w, k_sv)."""
    if options.method not in METHODS:
        raise ValueError(f"method {options.method!r}: expected one of {', '.join(METHODS)}")
    t0 = time.perf_counter()

    def say(what: str) -> None:
        log.info(what)
        if progress is not None:
            progress(what)

    snr = check_recording(rec, float(base.u_max), min_snr=options.min_snr)
    area = float(base.A)
    p_s = _supply(rec, options.supply_pressure)
    noise = sensor_noise(rec)
    say("equation error")
    ee = equation_error(
        rec, area, p_s.value, options.mass, options.cutoff_motion, options.cutoff_pressure, block_s=0.5
    ).estimates
    _plausible(ee, base, rec.source)
    ee_values = {k: e.value for k, e in ee.items()}
    spec_fit = None
    spec_params = None
    if rec.f is not None:
        say("specimen")
        spec_fit = fit_specimen(rec)
        spec_params = specimen_params(spec_fit)
        bad = step_problems(spec_params.k, spec_params.c, ee_values["m"], 1.0 / (rec.rate * SUBSTEPS))
        if bad:
            raise RecordingError(
                f"{rec.source or 'recording'}: the identified specimen is stiffer than a model at the recording's "
                f"{rec.rate:g} Hz resolves: " + "; ".join(bad)
            )
    sim = SegmentSimulator(
        rec,
        base,
        p_s.value,
        options.segment_s,
        substeps=SUBSTEPS,
        specimen=spec_params,
        force_offset=spec_fit.estimates["force_offset"].value if spec_fit is not None else 0.0,
    )
    fit = {"ee": _quality(sim, ee_values)}
    estimates = dict(ee)
    if options.method != "ee":
        start = dict(ee_values)
        start["valve_tau"] = min(max(start["valve_tau"], 1e-3), 0.02)
        free: tuple[str, ...]
        if options.method == "combined":
            free = PRESSURE
        else:
            free = tuple(k for k in (*MOTION, *PRESSURE) if not (k == "m" and options.mass is not None))
        oe = output_error(sim, start, free, options.max_nfev, progress=lambda i: say(f"output error, Jacobian {i}"))
        estimates.update(oe.estimates)
        fit[options.method] = _quality(sim, {k: e.value for k, e in estimates.items()})
    estimates["P_s"] = p_s
    values = {k: e.value for k, e in estimates.items()}
    say("input noise")
    noise["input"] = input_noise(
        rec,
        values,
        area,
        p_s.value,
        noise["position"].value,
        noise["pressure"].value,
        options.cutoff_pressure,
    )
    tau = values["valve_tau"]
    if tau < 0.5 / rec.rate:
        # A lag under half a sample period is below what the loop resolves, and a plant model with one would
        # need a finer integration step than the loop's: the model gets none.
        values["valve_tau"] = 0.0
    params = to_params(values, base)
    response = sim.response(values_vector(values))
    nrmse_y = fit[options.method]["nrmse_y"]
    if options.max_nrmse_y is not None and not nrmse_y <= options.max_nrmse_y:
        raise RecordingError(
            f"{rec.source or 'recording'}: the identified model does not explain the recording: position "
            f"nrmse {nrmse_y:.3g} on the simulated response, above {options.max_nrmse_y:g} (a good fit is "
            f"below 0.1): an unmeasured load that changed during the run, a nonlinearity the model lacks "
            f"(friction, end stops) or a sensor fault; the model is refused"
        )
    return Identification(
        estimates,
        noise,
        params,
        options.method,
        fit,
        snr,
        response,
        rec.source,
        rec.n,
        rec.rate,
        time.perf_counter() - t0,
        ee,
        spec_fit,
    )


def specimen_params(fit: SpecimenFit) -> SpecimenParams:
    """The identified specimen as the model's (what the model file's [specimen] holds)."""
    return SpecimenParams(k=fit.k, c=fit.c, y0=fit.y0, softening=fit.softening, x_ref=max(fit.x_ref, 1e-6))


#: Integration steps per sample of the simulated response (the segment simulator's default).
SUBSTEPS = 2

#: An identified mass this far from the nominal one is a unit or area error, not a plant.
IMPLAUSIBLE = 30.0


def _plausible(ee: dict[str, Estimate], base: PlantParams, source: str) -> None:
    """Refuse a recording whose motion equation gives a mass no cylinder of this class has."""
    m, m0 = ee["m"].value, float(base.m)
    if not (m > 0 and math.isfinite(m)) or not (1.0 / IMPLAUSIBLE < m / m0 < IMPLAUSIBLE):
        raise RecordingError(
            f"{source or 'recording'}: the motion equation gives a moving mass of {m:.4g} kg, "
            f"{m / m0:.3g} x the nominal {m0:g} kg: check the units of y (m; mm gives 1/1000) and of p1, "
            f"p2 (Pa), and the piston area A = {float(base.A):g} m^2"
        )


def _quality(sim: SegmentSimulator, values: dict[str, float]) -> dict[str, float]:
    v = dict(values)
    v["valve_tau"] = max(v.get("valve_tau", TAU_MIN), TAU_MIN)
    r = sim.response(values_vector(v))
    return {"nrmse_y": r.nrmse_y, "nrmse_p_l": r.nrmse_p_l}
