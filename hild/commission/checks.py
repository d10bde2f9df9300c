"""Is a recording usable for identification? Every check names what is missing or wrong.

:func:`check_recording` raises :class:`~hild.errors.RecordingError` with one line per problem: columns of
different lengths, NaN or infinite samples, time that does not increase, gaps or jitter, a run too short,
values that do not fit their unit (position in mm labelled m, pressures in bar or MPa labelled Pa, the command
in mV, time in ms), a saturated command, and frequency bands without excitation. The band check is what tells
a user which parameters a recording cannot give: each band of :data:`BANDS` carries the parameters it informs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import signal as sps

from hild.commission.recording import Recording
from hild.errors import RecordingError


@dataclass(frozen=True)
class Band:
    name: str
    f_lo: float  # Hz
    f_hi: float  # Hz
    informs: str


#: Bands identification needs, and what each informs (for the messages).
BANDS = (
    Band("low", 0.2, 1.0, "K (the spring dominates there)"),
    Band("mid", 1.0, 5.0, "B and the flow gain"),
    Band("high", 5.0, 25.0, "m, beta_e/V_t, C_t and the valve lag (the hydraulic resonance and its damping)"),
)

MIN_SAMPLES = 2000
MIN_DURATION = 5.0  # s
MIN_SNR = 10.0  # band power over the noise floor's power in the same band
SATURATED_FRACTION = 0.005
MAX_POSITION = 0.5  # m, no servo cylinder of this class is longer
MIN_SUPPLY = 1.0e5  # Pa, p1 + p2 below 1 bar is not a pressurised axis
MAX_PRESSURE = 1.0e8  # Pa (1000 bar)


def _first_bad(t: np.ndarray, mask: np.ndarray) -> str:
    i = int(np.argmax(mask))
    return (
        f"first at sample {i} (t = {t[i]:.6g} s)" if t.shape[0] > i and math.isfinite(t[i]) else f"first at sample {i}"
    )


def basic_problems(rec: Recording, u_max: float) -> list[str]:
    """Checks that do not need a spectrum: shape, finiteness, time base, units, saturation, length."""
    cols = rec.columns()
    lengths = {k: int(v.shape[0]) for k, v in cols.items()}
    if len(set(lengths.values())) > 1:
        return ["columns have different lengths: " + ", ".join(f"{k} {n}" for k, n in lengths.items())]
    problems = []
    for name, v in cols.items():
        bad = ~np.isfinite(v)
        if bad.any():
            problems.append(f"{name}: {int(bad.sum())} NaN or infinite sample(s), {_first_bad(rec.t, bad)}")
    if problems:
        return problems
    t = rec.t
    if rec.n < 2:
        return [f"only {rec.n} sample(s)"]
    dt = np.diff(t)
    if (dt <= 0).any():
        i = int(np.argmax(dt <= 0))
        problems.append(f"t: time does not increase at sample {i + 1} (t = {t[i]:.6g} s then {t[i + 1]:.6g} s)")
        return problems
    period = float(np.median(dt))
    if period >= 0.02:
        hint = " (is t in ms?)" if rec.units.get("t", "s") == "s" and 0.05 <= period <= 20.0 else ""
        problems.append(f"t: sample period {period:.6g} s is above 20 ms (50 Hz){hint}; identification needs >= 200 Hz")
    elif period > 0.005:
        problems.append(f"t: sample period {period * 1e3:.3g} ms (below 200 Hz); identification needs >= 200 Hz")
    gaps = dt > 5.0 * period
    if gaps.any():
        i = int(np.argmax(dt))
        problems.append(
            f"t: {int(gaps.sum())} gap(s) over 5 sample periods, the longest {dt[i]:.6g} s at t = {t[i]:.6g} s"
        )
    jitter = np.abs(dt / period - 1.0)
    if np.percentile(jitter, 99) > 0.25:
        problems.append(
            f"t: sampling is not uniform (1% of periods are off by more than "
            f"{np.percentile(jitter, 99) * 100:.0f}%); resample it (hild.commission.checks.resample_uniform)"
        )
    if rec.n < MIN_SAMPLES or rec.duration < MIN_DURATION:
        problems.append(
            f"too short: {rec.n} samples over {rec.duration:.3g} s; identification needs at least "
            f"{MIN_SAMPLES} samples and {MIN_DURATION:g} s"
        )
    problems.extend(_unit_problems(rec, u_max))
    sat = np.abs(rec.u) >= u_max * (1.0 - 1e-3)
    if sat.mean() > SATURATED_FRACTION:
        problems.append(
            f"u: command saturated at +-{u_max:g} V on {sat.mean() * 100:.1f}% of samples (limit "
            f"{SATURATED_FRACTION * 100:g}%); the valve did not get what was recorded: lower the amplitude"
        )
    return problems


def _unit_problems(rec: Recording, u_max: float) -> list[str]:
    out = []
    yu, pu, uu = rec.units.get("y", "m"), rec.units.get("p1", "Pa"), rec.units.get("u", "V")
    ymax = float(np.max(np.abs(rec.y)))
    if ymax > MAX_POSITION:
        hint = " (is it in mm?)" if yu == "m" and ymax < 500.0 else ""
        out.append(f"y: |position| reaches {ymax:.6g} m, above {MAX_POSITION:g} m for column unit {yu!r}{hint}")
    supply = float(np.median(rec.p1 + rec.p2))
    if supply < MIN_SUPPLY:
        raw = supply / {"Pa": 1.0, "kPa": 1e3, "MPa": 1e6, "bar": 1e5}.get(pu, 1.0)
        hint = " (is it in bar or MPa?)" if pu == "Pa" else ""
        out.append(f"p1, p2: median p1 + p2 = {raw:.6g} {pu}, below 1 bar: not a pressurised axis in unit {pu!r}{hint}")
    pmax = float(max(np.max(rec.p1), np.max(rec.p2)))
    if pmax > MAX_PRESSURE:
        out.append(f"p1, p2: pressure reaches {pmax:.6g} Pa, above {MAX_PRESSURE:g} Pa (1000 bar): wrong unit?")
    umax = float(np.max(np.abs(rec.u)))
    if umax > 1.05 * u_max:
        hint = " (is it in mV?)" if uu == "V" and umax > 100.0 else ""
        out.append(f"u: |command| reaches {umax:.6g} V, beyond the amplifier range +-{u_max:g} V{hint}")
    return out


def band_snr(rec: Recording, bands: tuple[Band, ...] = BANDS) -> dict[str, tuple[float, float]]:
    """Per band: (position SNR, load-pressure SNR), each the band's power over what the signal's noise floor
    (its median spectral density over 60-95% of Nyquist) gives across the band."""
    fs = rec.rate
    nper = int(min(rec.n, round(4.0 * fs)))
    out = {}
    spectra = []
    for x in (rec.y, rec.p_l):
        f, pxx = sps.welch(x - np.mean(x), fs=fs, nperseg=nper, detrend="linear")
        hi = (f > 0.6 * fs / 2) & (f < 0.95 * fs / 2)
        floor = float(np.median(pxx[hi])) if hi.any() else 0.0
        spectra.append((f, pxx, max(floor, 1e-300)))
    for b in bands:
        snrs = []
        for f, pxx, floor in spectra:
            sel = (f >= b.f_lo) & (f <= b.f_hi)
            snrs.append(float(np.mean(pxx[sel]) / floor) if sel.any() else 0.0)
        out[b.name] = (snrs[0], snrs[1])
    return out


def check_recording(
    rec: Recording, u_max: float = 10.0, bands: tuple[Band, ...] = BANDS, min_snr: float = MIN_SNR
) -> dict[str, tuple[float, float]]:
    """Raise :class:`RecordingError` listing every problem of ``rec``; return the band SNRs if usable."""
    problems = basic_problems(rec, u_max)
    if problems:
        raise RecordingError(f"{rec.source or 'recording'}: unusable for identification:\n  " + "\n  ".join(problems))
    usable = tuple(b for b in bands if b.f_lo < 0.45 * rec.rate and b.f_lo * rec.duration >= 2.0)
    snr = band_snr(rec, usable)
    missing = []
    for b in usable:
        s_y, s_p = snr[b.name]
        if max(s_y, s_p) < min_snr:
            missing.append(
                f"no excitation in the {b.name} band {b.f_lo:g}-{b.f_hi:g} Hz (SNR position {s_y:.3g}, "
                f"load pressure {s_p:.3g}; need >= {min_snr:g}): {b.informs} cannot be identified"
            )
    for b in bands:
        if b not in usable:
            missing.append(
                f"the {b.name} band {b.f_lo:g}-{b.f_hi:g} Hz is not covered: the recording is "
                f"{rec.duration:.3g} s at {rec.rate:.4g} Hz: {b.informs} cannot be identified"
            )
    if missing:
        raise RecordingError(
            f"{rec.source or 'recording'}: not excited enough for identification:\n  " + "\n  ".join(missing)
        )
    return snr


def resample_uniform(rec: Recording, rate: float) -> Recording:
    """Resample onto ``t0 + k / rate``: sensors linearly interpolated, the command held (zero-order)."""
    t = rec.t[0] + np.arange(math.floor(rec.duration * rate) + 1) / rate
    idx = np.clip(np.searchsorted(rec.t, t, side="right") - 1, 0, rec.n - 1)
    yd = np.interp(t, rec.t, rec.yd) if rec.yd is not None else None
    return Recording(
        t,
        rec.u[idx],
        np.interp(t, rec.t, rec.y),
        np.interp(t, rec.t, rec.p1),
        np.interp(t, rec.t, rec.p2),
        yd,
        rec.source,
        {**rec.meta, "resampled_Hz": f"{rate:g}"},
        dict(rec.units),
    )
