"""Peak/valley detection and compensation: turning points against noise, the compensator's bounds, its
configuration refused with the key, value and limit, and compensation closing the gap offline."""

from __future__ import annotations

import dataclasses
import math
import random

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hild.errors import CompensationError, ConfigError
from hild.model.peakvalley import CompensatedSine, PeakValleyCompensator, PeakValleyDetector


def _noisy_sine(
    amplitude: float, samples: int, periods: int, offset: float, eps: float, seed: int, tail: int = 0
) -> list[tuple[float, float]]:
    """(t, y) of ``periods`` periods of ``samples`` samples (1 ms each) starting at phase 0, then a quarter period
    and ``tail`` samples more; uniform noise within +-eps."""
    rng = random.Random(seed)
    n = periods * samples + samples // 4 + tail
    return [
        (k * 1e-3, offset + amplitude * math.sin(2.0 * math.pi * k / samples) + rng.uniform(-eps, eps))
        for k in range(n)
    ]


def _feed(det: PeakValleyDetector, series: list[tuple[float, float]]) -> list[tuple[int, float, float]]:
    """Feed ``series``; (turn, value, instant) of every reported turning point."""
    turns: list[tuple[int, float, float]] = []
    last_p = math.nan
    for t, y in series:
        done = det.update(t, y)
        if det.turn > 0:
            last_p = t
            turns.append((1, math.nan, t))
        elif det.turn < 0:
            turns.append((-1, math.nan, t))
        if done:
            assert det.t_peak <= det.t_valley <= t
            assert last_p <= t
    return turns


sine_cases = st.fixed_dictionaries(
    {
        "amplitude": st.floats(1e-4, 1e-1),
        "samples": st.integers(20, 200),
        "periods": st.integers(1, 6),
        "offset_frac": st.floats(-50.0, 50.0),
        "noise_frac": st.floats(0.0, 0.45),  # eps / band: noise peak-to-peak below the band
        "band_frac": st.floats(0.05, 0.4),  # band / amplitude: with the noise, the rise from the start must pass it
        "fit_frac": st.sampled_from([0.0, 0.05, 0.1]),
        "seed": st.integers(0, 2**32 - 1),
    }
)


def _case(c: dict) -> tuple[float, float, float, int, list[tuple[float, float]]]:
    a = c["amplitude"]
    band = c["band_frac"] * a
    eps = c["noise_frac"] * band
    fit = round(c["fit_frac"] * c["samples"])
    return a, band, eps, fit, _noisy_sine(a, c["samples"], c["periods"], c["offset_frac"] * a, eps, c["seed"], fit)


@settings(max_examples=150)
@given(sine_cases)
def test_a_noisy_sine_gives_one_peak_and_one_valley_per_period(c: dict) -> None:
    a, band, eps, fit, series = _case(c)
    det = PeakValleyDetector(band, fit=fit)
    turns = _feed(det, series)
    n, period = c["periods"], c["samples"] * 1e-3
    assert det.cycles == n
    assert [k for k, _, _ in turns] == [1, -1] * n
    # Each peak is reported in its own period, after its crest and before the next crest; the same for valleys.
    for i, (kind, _, t) in enumerate(turns):
        crest = (i // 2 + (0.25 if kind > 0 else 0.75)) * period
        assert crest <= t + 1e-12 < crest + period / 2 + fit * 1e-3 + 1e-9


@settings(max_examples=100)
@given(sine_cases)
def test_a_dc_offset_shifts_the_extremes_and_changes_nothing_else(c: dict) -> None:
    a, band, eps, fit, series = _case(c)
    shift = 0.3 + 7.0 * a
    d0, d1 = PeakValleyDetector(band, fit=fit), PeakValleyDetector(band, fit=fit)
    out0, out1 = [], []
    for t, y in series:
        if d0.update(t, y):
            out0.append((d0.cycles, d0.peak, d0.valley, d0.t_peak, d0.t_valley))
        if d1.update(t, y + shift):
            out1.append((d1.cycles, d1.peak - shift, d1.valley - shift, d1.t_peak, d1.t_valley))
    assert len(out0) == len(out1) == c["periods"]
    # Two samples equal to rounding may swap as the extreme under the shift: one sample apart in time, and then
    # the same value (raw) or the vertex of a window one sample over (fit).
    for r0, r1 in zip(out0, out1, strict=True):
        assert r0[0] == r1[0]
        assert r1[1] == pytest.approx(r0[1], abs=1e-4 * a + 1e-9 * abs(shift))
        assert r1[2] == pytest.approx(r0[2], abs=1e-4 * a + 1e-9 * abs(shift))
        assert r1[3] == pytest.approx(r0[3], abs=1e-3 + 1e-9)
        assert r1[4] == pytest.approx(r0[4], abs=1e-3 + 1e-9)


@settings(max_examples=150)
@given(
    level=st.floats(-1e3, 1e3),
    band=st.floats(1e-6, 10.0),
    noise_frac=st.floats(0.0, 0.499),
    fit=st.sampled_from([0, 1, 5, 20]),
    drift_frac=st.floats(-1.0, 1.0),
    seed=st.integers(0, 2**32 - 1),
)
def test_noise_below_the_band_makes_no_turning_point(
    level: float, band: float, noise_frac: float, fit: int, drift_frac: float, seed: int
) -> None:
    """A constant, or a monotonic drift, under noise of a peak-to-peak below the band: no turning point."""
    rng = random.Random(seed)
    eps = noise_frac * band
    det = PeakValleyDetector(band, fit=fit)
    for k in range(2000):
        y = level + drift_frac * band * k / 100.0 + rng.uniform(-eps, eps)
        assert det.update(k * 1e-3, y) is False
        assert det.turn == 0
    assert det.cycles == 0


@settings(max_examples=60)
@given(
    sine_cases,
    st.lists(st.tuples(st.integers(0, 10**6), st.sampled_from([math.nan, math.inf, -math.inf, 1e300])), max_size=20),
)
def test_non_finite_samples_are_rejected_and_change_nothing(c: dict, bad: list[tuple[int, float]]) -> None:
    """A NaN, an infinity or an absurd value among the samples is counted and skipped: the cycles, peaks and
    valleys are those of the stream without it (the moving sum stays clean)."""
    a, band, eps, fit, series = _case(c)
    dirty = list(series)
    for pos, v in bad:
        i = pos % (len(dirty) + 1)
        dirty.insert(i, (dirty[i - 1][0] if i else 0.0, v))
    d0, d1 = PeakValleyDetector(band, fit=fit), PeakValleyDetector(band, fit=fit)
    out0 = [(d0.peak, d0.valley) for t, y in series if d0.update(t, y)]
    out1 = [(d1.peak, d1.valley) for t, y in dirty if d1.update(t, y, y)]
    assert out1 == out0
    assert d1.rejected == len(bad) and d0.rejected == 0


def test_the_parabola_removes_the_noise_bias_of_the_raw_extreme() -> None:
    """Gaussian noise of 4 % of the amplitude, 100 samples a period: the raw maximum sits over 1 sigma high; the fitted
    vertex is within 0.5 % on average and its own error is below the noise sigma per cycle."""
    rng = random.Random(7)
    a, sigma, samples = 1e-3, 4e-5, 100
    fitted, raw = PeakValleyDetector(8 * sigma / math.sqrt(21), fit=10), PeakValleyDetector(8 * sigma)
    pk_fit, pk_raw = [], []
    for k in range(60 * samples):
        y = a * math.sin(2.0 * math.pi * k / samples) + rng.gauss(0.0, sigma)
        if fitted.update(k * 1e-3, y):
            pk_fit.append(fitted.peak)
        if raw.update(k * 1e-3, y):
            pk_raw.append(raw.peak)
    mean_fit = sum(pk_fit) / len(pk_fit)
    mean_raw = sum(pk_raw) / len(pk_raw)
    assert len(pk_fit) >= 58
    assert abs(mean_fit - a) < 0.005 * a
    assert mean_raw - a > 1.0 * sigma  # the bias the fit removes (1.3 sigma here)
    assert math.sqrt(sum((p - a) ** 2 for p in pk_fit) / len(pk_fit)) < sigma


def test_a_clean_sine_is_measured_exactly_and_the_reference_alongside() -> None:
    a, m, samples = 2e-3, 5e-3, 80
    det = PeakValleyDetector(0.1 * a, fit=6, ref_hysteresis=0.05 * a)
    for k in range(10 * samples):
        t = k * 1e-3
        # The feedback lags the reference by 30 degrees and has 90 % of its amplitude.
        y = m + 0.9 * a * math.sin(2.0 * math.pi * k / samples - math.pi / 6)
        r = m + a * math.sin(2.0 * math.pi * k / samples)
        if det.update(t, y, r) and det.cycles >= 2:
            # A parabola through +-theta of a sine's crest is low by theta^4/280 of the amplitude (theta = 0.47).
            assert det.peak == pytest.approx(m + 0.9 * a, abs=3e-4 * a)
            assert det.valley == pytest.approx(m - 0.9 * a, abs=3e-4 * a)
            assert det.ref_peak == pytest.approx(m + a, rel=1e-5)
            assert det.ref_valley == pytest.approx(m - a, rel=1e-5)
            # The crest of sin(wt - pi/6) is at 1/4 + 1/12 period: the vertex finds it between samples.
            assert (det.t_peak / (samples * 1e-3)) % 1.0 == pytest.approx(1 / 4 + 1 / 12, abs=2e-3)
    assert det.cycles == 10  # the crests at 1/3 + k periods, the troughs at 5/6 + k: ten of each
    det.reset()
    assert det.cycles == 0 and math.isnan(det.peak)


# -- the compensator ---------------------------------------------------------------------------------------------


def _loop(comp: PeakValleyCompensator, gain: float, bias: float, cycles: int) -> list[tuple[float, float]]:
    """A loop that plays the command's amplitude at ``gain`` and its mean shifted by ``bias``: (peak, valley)."""
    out = []
    for _ in range(cycles):
        p = comp.mean + bias + gain * comp.amplitude
        v = comp.mean + bias - gain * comp.amplitude
        out.append((p, v))
        comp.update(p, v)
    return out


@pytest.mark.parametrize("gain", [0.22, 0.6, 1.0, 1.15, 1.9])
def test_the_compensator_brings_peak_and_valley_to_their_targets(gain: float) -> None:
    comp = PeakValleyCompensator(
        6e-3, 2e-3, lower=-0.05, upper=0.05, max_factor=6.0, max_step=0.5, mean_bound=1.0
    )
    out = _loop(comp, gain, -4e-4, 30)
    a = comp.target_amplitude
    for p, v in out[20:]:
        assert abs(p - 6e-3) < 0.005 * a and abs(v - 2e-3) < 0.005 * a
    assert comp.updates == 29  # the first cycle is skipped
    assert comp.error_peak == pytest.approx(out[-1][0] - 6e-3)


def test_the_compensator_holds_its_bounds_and_the_envelope() -> None:
    comp = PeakValleyCompensator(1e-3, -1e-3, lower=-1.5e-3, upper=1.2e-3, max_factor=2.0, max_step=0.1, skip=0)
    prev = comp.amplitude
    for _ in range(50):  # a loop that barely moves: the command grows to its bounds
        comp.update(1e-5, -1e-5)
        assert abs(comp.amplitude - prev) <= 0.1 * 1e-3 + 1e-15 or comp.limited
        prev = comp.amplitude
        assert comp.mean + comp.amplitude <= 1.2e-3 + 1e-15
        assert comp.mean - comp.amplitude >= -1.5e-3 - 1e-15
        assert comp.amplitude <= 2e-3
    assert comp.limited
    # A loop that overshoots wildly: the amplitude stops at a*/max_factor.
    for _ in range(50):
        comp.update(1e-2, -1e-2)
    assert comp.amplitude == pytest.approx(0.5e-3)


@settings(max_examples=200)
@given(
    st.lists(
        st.tuples(st.floats(-1.0, 1.0), st.floats(-1.0, 1.0)) | st.just((math.nan, 0.0)) | st.just((math.inf, 0.0)),
        min_size=1,
        max_size=40,
    ),
    st.floats(0.01, 1.0),
    st.floats(1.0, 10.0),
)
def test_no_measurement_drives_the_command_past_its_bounds(
    meas: list[tuple[float, float]], gain: float, factor: float
) -> None:
    comp = PeakValleyCompensator(
        4e-3, -2e-3, lower=-5e-3, upper=6e-3, gain=gain, max_factor=factor, max_step=1.0, mean_bound=2.0, skip=0
    )
    for p, v in meas:
        comp.update(p, v)
        assert math.isfinite(comp.amplitude) and math.isfinite(comp.mean)
        assert comp.mean + comp.amplitude <= 6e-3 + 1e-12
        assert comp.mean - comp.amplitude >= -5e-3 - 1e-12
        assert comp.amplitude <= factor * 3e-3 + 1e-12
        assert abs(comp.mean - 1e-3) <= 2.0 * 3e-3 + 1e-12
    assert comp.skipped == sum(1 for p, v in meas if not (math.isfinite(p) and math.isfinite(v)))


def test_off_plays_the_targets_and_reset_forgets() -> None:
    comp = PeakValleyCompensator(1e-3, -1e-3, lower=-0.01, upper=0.01, enabled=False, skip=0)
    _loop(comp, 0.5, 0.0, 5)
    assert (comp.amplitude, comp.mean, comp.updates) == (1e-3, 0.0, 0)
    assert comp.error_peak == pytest.approx(-0.5e-3)
    comp.set_enabled(True)
    _loop(comp, 0.5, 0.0, 5)
    assert comp.amplitude > 1.2e-3
    comp.set_enabled(False)
    assert comp.amplitude == 1e-3
    comp.set_enabled(True)
    assert comp.amplitude > 1.2e-3  # the learnt command is kept while off
    comp.reset()
    assert (comp.amplitude, comp.mean, comp.updates) == (1e-3, 0.0, 0)
    with pytest.raises(CompensationError, match="enabled = 1"):
        comp.set_enabled(1)  # type: ignore[arg-type]


# -- hostile configuration ---------------------------------------------------------------------------------------

GOOD = {"peak": 1e-3, "valley": -1e-3, "lower": -0.01, "upper": 0.01}
BAD_NUMBERS = [math.nan, math.inf, -math.inf, "1", None, True, [1.0], {"a": 1}, 1e300, complex(1, 0)]


@pytest.mark.parametrize(
    "key", ["peak", "valley", "lower", "upper", "gain", "mean_gain", "max_step", "max_factor", "mean_bound"]
)
@pytest.mark.parametrize("value", BAD_NUMBERS)
def test_a_bad_number_is_refused_naming_the_key_and_value(key: str, value: object) -> None:
    if key == "mean_gain" and value is None:  # None is its default: the amplitude's gain
        assert PeakValleyCompensator(**GOOD, gain=0.3, mean_gain=None).mean_gain == 0.3
        return
    with pytest.raises(CompensationError) as err:
        PeakValleyCompensator(**{**GOOD, key: value})  # type: ignore[arg-type]
    msg = str(err.value)
    assert isinstance(err.value, ConfigError)
    assert key in msg and "expected" in msg


@pytest.mark.parametrize(
    ("changes", "words"),
    [
        ({"peak": -1e-3, "valley": 1e-3}, ["amplitude", "peak = -0.001", "valley = 0.001", "> 0"]),
        ({"peak": 1e-3, "valley": 1e-3}, ["amplitude", "= 0", "> 0"]),
        ({"lower": 0.01, "upper": -0.01}, ["lower = 0.01", "upper = -0.01", "lower < upper"]),
        ({"upper": 5e-4}, ["peak = 0.001", "upper = 0.0005", "envelope"]),
        ({"lower": -5e-4}, ["valley = -0.001", "lower = -0.0005", "envelope"]),
        ({"gain": 0.0}, ["gain = 0.0", "(0, 1]"]),
        ({"gain": 1.5}, ["gain = 1.5", "(0, 1]"]),
        ({"mean_gain": 0.0}, ["mean_gain = 0.0", "(0, 1]"]),
        ({"max_step": -0.1}, ["max_step = -0.1", "(0, 1]"]),
        ({"max_factor": 0.5}, ["max_factor = 0.5", "[1, 10]"]),
        ({"max_factor": 11}, ["max_factor = 11", "[1, 10]"]),
        ({"mean_bound": -1.0}, ["mean_bound = -1.0", "[0, 10]"]),
        ({"skip": -1}, ["skip = -1", "[0, 1000]"]),
        ({"skip": 1.5}, ["skip = 1.5", "integer"]),
        ({"enabled": "yes"}, ["enabled = 'yes'", "true or false"]),
    ],
)
def test_inconsistent_settings_are_refused_with_the_limit(changes: dict, words: list[str]) -> None:
    with pytest.raises(CompensationError) as err:
        PeakValleyCompensator(**{**GOOD, **changes})
    for w in words:
        assert w in str(err.value)


@pytest.mark.parametrize(
    ("kwargs", "words"),
    [
        ({"hysteresis": 0.0}, ["hysteresis = 0.0", "(0, "]),
        ({"hysteresis": -1.0}, ["hysteresis = -1.0"]),
        ({"hysteresis": math.nan}, ["hysteresis = nan"]),
        ({"hysteresis": "0.1"}, ["hysteresis = '0.1' (str)"]),
        ({"hysteresis": 0.1, "fit": -1}, ["fit = -1", "[0, 1000]"]),
        ({"hysteresis": 0.1, "fit": 10**6}, ["fit = 1000000", "[0, 1000]"]),
        ({"hysteresis": 0.1, "fit": 2.0}, ["fit = 2.0 (float)", "integer"]),
        ({"hysteresis": 0.1, "fit": True}, ["fit = True (bool)"]),
        ({"hysteresis": 0.1, "ref_hysteresis": math.inf}, ["ref_hysteresis = inf"]),
    ],
)
def test_a_bad_detector_setting_is_refused(kwargs: dict, words: list[str]) -> None:
    with pytest.raises(CompensationError) as err:
        PeakValleyDetector(**kwargs)
    for w in words:
        assert w in str(err.value)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"amplitude": 0.0, "frequency": 1.0},
        {"amplitude": 1e-3, "frequency": -1.0},
        {"amplitude": 1e-3, "frequency": math.nan},
        {"amplitude": 1e-3, "frequency": 1.0, "mean": math.inf},
        {"amplitude": 1e-3, "frequency": 1.0, "blend": 0.0},
    ],
)
def test_a_bad_compensated_sine_is_refused(kwargs: dict) -> None:
    with pytest.raises(CompensationError, match="compensated sine: "):
        CompensatedSine(**kwargs)


# -- the reference ---------------------------------------------------------------------------------------------


def test_the_compensated_sine_blends_with_consistent_derivatives() -> None:
    ref = CompensatedSine(1e-3, 10.0, 0.0, blend=0.5)
    assert ref.eval(0.013) == pytest.approx((1e-3 * math.sin(2 * math.pi * 0.13), *ref.eval(0.013)[1:]))
    before = ref.eval(0.1)
    ref.retarget(0.1, 2e-4, 1.8e-3)
    assert ref.eval(0.1) == pytest.approx(before, abs=1e-12)  # bumpless, up to the third derivative
    ref.retarget(0.12, -1e-4, 1.5e-3)  # a retarget within a blend starts from where the blend is
    h = 1e-6
    for t in (0.121, 0.13, 0.14, 0.169, 0.2):
        lo, mid, hi = ref.eval(t - h), ref.eval(t), ref.eval(t + h)
        for i in range(3):
            d = (hi[i] - lo[i]) / (2 * h)
            assert d == pytest.approx(mid[i + 1], rel=1e-5, abs=1e-9 * 10 ** (2 * i))
    assert ref.eval(0.25)[0] == pytest.approx(-1e-4 + 1.5e-3 * math.sin(2 * math.pi * 2.5), abs=1e-15)


# -- offline, in closed loop -------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def noise_free() -> object:
    from hild.model.scenario import Noise, load_scenario

    return dataclasses.replace(load_scenario("realistic"), noise=Noise())


@pytest.mark.parametrize(
    ("controller", "f", "a", "factor", "bound"),
    [
        ("pid", 10.0, 1e-3, 2.0, 0.5),
        ("eso-bsmc", 20.0, 2.5e-4, 2.0, 0.5),
        # The mean PID needs at 20 Hz follows the 0.25 Hz load like a ramp: an integral's lag (docs/control.md).
        ("pid", 20.0, 2.5e-4, 6.0, 0.8),
    ],
)
def test_compensation_brings_the_peaks_within_half_a_percent(
    noise_free: object, controller: str, f: float, a: float, factor: float, bound: float
) -> None:
    """The realistic plant (mismatch, valve lag, load) without noise: uncompensated the peaks miss by > 5 %;
    compensated every cycle from the 20th to the load step at 4 s is within 0.5 % (PID at 20 Hz: 0.8 %)."""
    from benchmarks.pvc_offline import run, worst

    cycles = int(4.0 * f) - 1
    off = run(noise_free, controller, f, a, cycles, compensate=False, max_factor=factor)  # type: ignore[arg-type]
    on = run(noise_free, controller, f, a, cycles, compensate=True, max_factor=factor)  # type: ignore[arg-type]
    assert min(worst(off)[5:cycles]) > 5.0
    assert max(worst(on)[19:cycles]) < bound


def test_the_benchmark_prints_its_tables_and_the_cost_ratio(capsys: pytest.CaptureFixture[str]) -> None:
    from benchmarks import pvc_offline

    assert pvc_offline.main(["--cycles", "6", "--rounds", "4"]) == 0
    out = capsys.readouterr().out
    assert out.count("| pid |") == 8 and out.count("| eso-bsmc |") == 8
    assert "ratio" in out
