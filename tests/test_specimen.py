"""The specimen between the rod and a reaction frame: its force law (spring, damper, softening), its cycles counted
from reversals, its damage and failure; the plant, the offline run, the batch and the emulator (its load cell)
using it; a scenario without one the same to the last bit as before; the [specimen] table's hostile corpus."""

from __future__ import annotations

import hashlib
import math
from typing import Any

import numpy as np
import pytest

from hild.errors import ScenarioError
from hild.model.gains import load_gains
from hild.model.ops import ARRAY
from hild.model.params import PlantParams
from hild.model.plant import Plant
from hild.model.scenario import Noise, load_scenario, scenario_from_dict
from hild.model.simulate import batch, build_controller, closed_loop, spread_plants
from hild.model.specimen import SpecimenParams, SpecimenState
from tests.emu_support import LockStep

# -- a scenario without a specimen is the plant as before, to the last bit -------------------------------------

#: Computed on the tree before the specimen existed (same script, same machine class): the realistic scenario's
#: offline trajectories (3 s, seed 2), a batch of 8 plants' metrics (2 s) and every frame on the bus of 3 s of
#: the emulator in lock-step with a driver writing a 0.5 V sine.
BEFORE = {
    "offline/pid": "a9f66c5a89aa1400",
    "offline/eso-bsmc": "c3e321a7256f4e64",
    "batch": "ddc73d7eee73f1ce",
    "emulator": "caa8ae7c3152f356/9300",
}


def _h(*arrays: Any) -> str:
    d = hashlib.sha256()
    for a in arrays:
        d.update(np.ascontiguousarray(np.asarray(a, dtype=float)).tobytes())
    return d.hexdigest()[:16]


def test_without_a_specimen_the_offline_batch_and_emulator_are_unchanged_bit_for_bit() -> None:
    sc = load_scenario("realistic")
    assert sc.specimen is None
    g = load_gains("tuned")
    got = {}
    for name in ("pid", "eso-bsmc"):
        r = closed_loop(sc, "sine", build_controller(name, g, sc, sc.rate), seed=2, duration=3.0, record=True)
        tr = r.traces
        assert tr is not None and tr.force.size == 0 and tr.force_meas.size == 0
        got[f"offline/{name}"] = _h(tr.y, tr.v, tr.p_l, tr.u, tr.u_valve, tr.y_meas)
    plants = spread_plants(sc, 8, seed=3)
    res = batch(sc, "sine", build_controller("eso-bsmc", g, sc, sc.rate, vector=True), plants, seed=4, duration=2.0)
    got["batch"] = _h(*[res.metrics[k] for k in sorted(res.metrics)])
    with LockStep(sc, monitor=True) as ls:
        d = hashlib.sha256()
        n = 0
        for k in range(3000):
            ls.cycle(0.5 * np.sin(2 * np.pi * k / 1000.0), enable=k > 5, rearm=k == 2)
            for msg in ls.frames():
                d.update(msg.arbitration_id.to_bytes(2, "little") + bytes(msg.data))
                n += 1
        assert 0x112 not in ls.driver.stats.rx_frames or ls.driver.stats.rx_frames[0x112] == 0  # no load cell
    got["emulator"] = f"{d.hexdigest()[:16]}/{n}"
    assert got == BEFORE


# -- the force law ------------------------------------------------------------------------------------------


def test_linear_spring_and_damper() -> None:
    sp = SpecimenParams(k=1e6, c=200.0, y0=0.001)
    assert sp.force(0.004, 0.01) == pytest.approx(1e6 * 0.003 + 2.0)
    assert sp.force(0.001, 0.0) == 0.0 and sp.x_c == math.inf
    assert sp.force(np.array([0.0, 0.002]), np.zeros(2)).tolist() == pytest.approx([-1000.0, 1000.0])


def test_softening_peaks_and_stays_flat_beyond_its_peak_symmetrically() -> None:
    sp = SpecimenParams(k=1e6, softening=0.1, x_ref=0.003)
    assert sp.force(0.003, 0.0) == pytest.approx(1e6 * 0.003 * 0.9)  # 10 % softer at x_ref
    peak = 1e6 * 0.003 / (4 * 0.1)  # k x_ref / (4 alpha) at x_c = x_ref / (2 alpha) = 15 mm
    assert sp.x_c == pytest.approx(0.015)
    assert sp.force(0.015, 0.0) == pytest.approx(peak) and sp.force(0.05, 0.0) == pytest.approx(peak)
    assert sp.force(-0.05, 0.0) == pytest.approx(-peak)
    xs = np.linspace(-0.03, 0.03, 601)
    f = sp.force(xs, np.zeros_like(xs))
    assert np.all(np.diff(f) >= -1e-9)  # never falls with displacement: a spring that yields, not a snap
    assert [sp.force(float(x), 0.0) for x in xs] == pytest.approx(f.tolist())  # float and array agree


def _drive(state: SpecimenState, xs: Any) -> None:
    for x in xs:
        state.after_step(float(x), 0.0)


def test_cycles_are_half_the_reversals_beyond_the_hysteresis() -> None:
    sp = SpecimenParams(k=1e6, hysteresis=1e-4)
    st = SpecimenState(sp, 0.0, array=False)
    t = np.arange(0, 5.0, 1e-3)
    _drive(st, 1e-3 * np.sin(2 * np.pi * t))  # five cycles from rest
    assert st.cycles == pytest.approx(4.5, abs=0.5)
    rng = np.random.default_rng(0)
    quiet = SpecimenState(sp, 0.0, array=False)
    _drive(quiet, rng.uniform(-4e-5, 4e-5, 5000))  # wiggles within the hysteresis count nothing
    assert quiet.reversals == 0
    arr = SpecimenState(sp, np.zeros(3), array=True)
    for x in 1e-3 * np.sin(2 * np.pi * t):
        arr.after_step(np.array([x, 0.5 * x, 1e-5 * x]), np.zeros(3))
    assert arr.reversals.tolist() == [st.reversals, st.reversals, 0]


def test_damage_lowers_the_stiffness_with_cycles_and_failure_latches_at_the_residual() -> None:
    sp = SpecimenParams(k=1e6, damage=0.5, damage_cycles=10.0, hysteresis=1e-4, failure_cycles=20.0, residual=0.05)
    st = SpecimenState(sp, 0.0, array=False)
    t = np.arange(0, 6.0, 1e-3)
    _drive(st, 1e-3 * np.sin(2 * np.pi * t))
    n = st.reversals / 2
    assert st.health == pytest.approx(1.0 - 0.5 * n / 10.0) and not st.failed and 5 <= n <= 6
    _drive(st, 1e-3 * np.sin(2 * np.pi * np.arange(0, 20.0, 1e-3)))
    assert st.failed and st.health == 0.05 and st.cycles >= 20
    by_force = SpecimenState(SpecimenParams(k=1e6, failure_force=800.0, residual=0.0), 0.0, array=False)
    _drive(by_force, np.linspace(0.0, 0.002, 100))
    assert by_force.failed and by_force.health == 0.0
    by_force.after_step(0.0, 0.0)
    assert by_force.failed  # latched


# -- the plant ----------------------------------------------------------------------------------------------


def test_the_specimen_force_enters_the_motion_equation() -> None:
    p = PlantParams()
    sp = SpecimenParams(k=1e6, c=300.0, softening=0.2, x_ref=0.004)
    plant = Plant(p, specimen=sp)
    y, v, p_l = 0.002, 0.05, 2e6
    _, dv, dp, _ = plant.derivatives(y, v, p_l, 0.0, 0.0, 100.0)
    assert dv == pytest.approx((p.A * p_l - p.B * v - p.K * y - 100.0 - sp.force(y, v)) / p.m)
    assert dp == Plant(p).derivatives(y, v, p_l, 0.0, 0.0, 100.0)[2]
    plant = Plant(PlantParams(C_t=0.0), specimen=sp)  # no leakage: a closed valve holds the oil
    plant.reset(0.001)  # at rest where it stands: P_L holds the spring and the specimen
    assert plant.p_l * p.A == pytest.approx(p.K * 0.001 + sp.force(0.001, 0.0))
    y0 = plant.y
    for _ in range(200):
        plant.step(0.0, 0.0, 1e-3)
    assert abs(plant.y - y0) < 1e-6 and plant.specimen_force() == pytest.approx(sp.force(plant.y, plant.v))


def test_float_and_array_plants_with_a_specimen_agree() -> None:
    sp = SpecimenParams(k=1e6, c=200.0, softening=0.1, x_ref=0.003, damage=0.3, damage_cycles=5.0, hysteresis=5e-5)
    p = PlantParams(valve_tau=0.002)
    one = Plant(p, specimen=sp)
    many = Plant(PlantParams(**{f: np.full(3, getattr(p, f)) for f in p.__dataclass_fields__}), ARRAY, specimen=sp)
    one.reset()
    many.reset(np.zeros(3))
    for k in range(3000):
        u = 2.0 * math.sin(2 * math.pi * 3.0 * k * 1e-3)
        one.step(u, 0.0, 1e-3, 2)
        many.step(np.full(3, u), 0.0, 1e-3, 2)
    assert one.specimen_state is not None and many.specimen_state is not None
    assert one.specimen_state.reversals > 10 and one.specimen_state.health < 1.0
    assert many.y.tolist() == pytest.approx([one.y] * 3, rel=1e-9, abs=1e-12)
    assert many.specimen_state.reversals.tolist() == [one.specimen_state.reversals] * 3
    assert many.specimen_force().tolist() == pytest.approx([one.specimen_force()] * 3, rel=1e-9)


# -- the offline simulation and the emulator on the shipped scenario ---------------------------------------


def test_shipped_specimen_scenario_numbers() -> None:
    sc = load_scenario("specimen")
    sp = sc.specimen
    assert sp is not None
    full = float(sc.truth.A * sc.truth.P_s)  # 3140 N at 10 MPa
    assert 2e-3 <= full / sp.k <= 5e-3  # a few mm under the whole supply
    assert sp.failure_force < full and sc.noise.force == 5.0
    assert sp.y0 == sc.initial_position


def test_offline_run_records_the_specimen_force_and_the_load_cell() -> None:
    sc = load_scenario("specimen")
    g = load_gains("tuned")
    r = closed_loop(sc, "sine", build_controller("eso-bsmc", g, sc, sc.rate), seed=1, duration=3.0, record=True)
    tr = r.traces
    assert tr is not None
    p = sc.truth
    assert 500.0 < tr.force.max() < 1200.0  # 1 mm on 1e6 N/m, softened and with the tracking error
    assert np.std(tr.force_meas - tr.force) == pytest.approx(5.0, rel=0.1)
    # the piston force carries the spring, the specimen, the damping and the mass's acceleration
    rest = p.A * tr.p_l - p.K * tr.y - tr.force - p.B * tr.v - p.m * np.gradient(tr.v, 1e-3)
    assert np.mean(np.abs(rest[1000:])) < 0.02 * np.max(np.abs(tr.force))


def test_batch_runs_the_specimen_on_every_plant() -> None:
    sc = load_scenario("specimen")
    g = load_gains("tuned")
    plants = spread_plants(sc, 4, seed=1)
    res = batch(sc, "sine", build_controller("eso-bsmc", g, sc, sc.rate, vector=True), plants, seed=0, duration=1.0)
    one = closed_loop(
        sc, "sine", build_controller("eso-bsmc", g, sc.with_overrides(noise=Noise()), sc.rate), seed=0, duration=1.0
    )
    assert np.all(np.isfinite(res.metrics["mu_mm"])) and not res.unstable.any()
    assert 0.2 * one.metrics.mu_mm < float(np.median(res.metrics["mu_mm"])) < 5 * one.metrics.mu_mm


def test_the_emulator_sends_the_load_cell_with_the_specimen_force_and_its_noise() -> None:
    sc = load_scenario("specimen")
    with LockStep(sc) as ls:
        errs = []
        for k in range(1500):
            m = ls.cycle(1.0 * math.sin(2 * math.pi * k / 500.0), enable=k > 5, rearm=k == 2)
            if k > 10:
                assert m.force.valid and m.force.age_ns == 0
                errs.append(m.force.f - ls.emulator.truth.f_specimen)
        truth = ls.emulator.truth
        assert abs(truth.f_specimen) > 0.0 and ls.driver.stats.rx_frames[0x112] == 1500
        names = [tx.name for tx in ls.emulator.transmitters]
        assert "SENSOR_FORCE" in names and ls.emulator.summary()["frames"]["SENSOR_FORCE"]["sent"] == 1500
    # the frame of cycle k is sampled at the grid instant before the truth the test reads after it: within noise
    assert np.std(errs) < 30.0 and abs(np.mean(errs)) < 5.0


def test_without_noise_the_load_cell_reads_the_model_to_its_resolution() -> None:
    sc = load_scenario("specimen")
    sc = sc.with_overrides(noise=Noise())
    with LockStep(sc) as ls:
        for k in range(300):
            ls.emulator.step(ls.now)
            f_sent = ls.emulator._node.plant.specimen_force()
            m = ls.driver.read(ls.now)
            ls.driver.write(0.8, k > 5, k == 2, now_ns=ls.now)
            ls.now += 1_000_000
            assert abs(m.force.f - f_sent) <= 0.05 + 1e-9
        assert abs(f_sent) > 10.0


# -- the [specimen] table's hostile corpus -----------------------------------------------------------------

HOSTILE: list[tuple[Any, str]] = [
    ({"k": math.nan}, r"specimen.k = nan: out of range, expected number in \(0, 1e\+10\] \[N/m\]"),
    ({"k": math.inf}, r"specimen.k = inf: out of range"),
    ({"k": -1.0e6}, r"specimen.k = -1000000.0: out of range"),
    ({"k": 0.0}, r"specimen.k = 0.0: out of range"),
    ({"k": 1e300}, r"specimen.k = 1e\+300: out of range"),
    ({"k": 1e9}, r"specimen.k = 1000000000.0: too stiff for an integration step of 0.0005 s on m = 300 kg, "
     r"expected <= 3e\+08 N/m"),
    ({"k": "1e6"}, r"specimen.k = '1e6': expected number"),
    ({"k": True}, r"specimen.k = True: expected number"),
    ({"k": [1e6]}, r"specimen.k = \[1000000.0\]: expected number"),
    ({"k": {"deep": {"er": 1}}}, r"specimen.k = \{'deep': \{'er': 1\}\}: expected number"),
    ({}, r"missing key 'specimen.k'"),
    ({"k": 1e6, "stiffness": 1}, r"unknown key 'specimen.stiffness' \(known keys here: c, damage"),
    ({"k": 1e6, "c": -1.0}, r"specimen.c = -1.0: out of range, expected number in \[0, 1e\+07\] \[N s/m\]"),
    ({"k": 1e6, "c": 1e6}, r"specimen.c = 1000000.0: too much damping .* expected <= 3e\+05 N s/m"),
    ({"k": 1e6, "softening": 1.5}, r"specimen.softening = 1.5: out of range, expected number in \[0, 1\]"),
    ({"k": 1e6, "x_ref": 0.0}, r"specimen.x_ref = 0.0: out of range"),
    ({"k": 1e6, "damage": -0.1}, r"specimen.damage = -0.1: out of range"),
    ({"k": 1e6, "damage_cycles": 0.0}, r"specimen.damage_cycles = 0.0: out of range"),
    ({"k": 1e6, "hysteresis": math.nan}, r"specimen.hysteresis = nan: out of range"),
    ({"k": 1e6, "failure_force": -5.0}, r"specimen.failure_force = -5.0: out of range"),
    ({"k": 1e6, "failure_cycles": math.inf}, r"specimen.failure_cycles = inf: out of range"),
    ({"k": 1e6, "residual": 2.0}, r"specimen.residual = 2.0: out of range, expected number in \[0, 1\]"),
    ({"k": 1e6, "y0": 0.6}, r"specimen.y0 = 0.6: out of range"),
    (5, r"specimen = 5: expected table"),
    ([{"k": 1e6}], r"specimen = \[\{'k': 1000000.0\}\]: expected table"),
    ("soft", r"specimen = 'soft': expected table"),
]


@pytest.mark.parametrize(("table", "message"), HOSTILE, ids=[str(i) for i in range(len(HOSTILE))])
def test_hostile_specimen_tables_are_refused_naming_key_value_and_limit(table: Any, message: str) -> None:
    with pytest.raises(ScenarioError, match=message):
        scenario_from_dict({"scenario": {"name": "x"}, "specimen": table})


@pytest.mark.parametrize("bad", [math.nan, -1.0, 1e5, "5", [1.0]])
def test_hostile_force_noise_is_refused(bad: Any) -> None:
    with pytest.raises(ScenarioError, match=r"noise.force = .*expected number"):
        scenario_from_dict({"scenario": {"name": "x"}, "noise": {"force": bad}})


def test_a_hostile_specimen_in_a_file_is_refused_and_nothing_runs(tmp_path: Any) -> None:
    f = tmp_path / "s.toml"
    f.write_text('[scenario]\nname = "x"\n[specimen]\nk = nan\nc = -1\n[specimen.inner]\nk = 1\n')
    with pytest.raises(ScenarioError) as err:
        load_scenario(str(f))
    text = str(err.value)
    assert "specimen.k = nan" in text and "specimen.c = -1" in text and "specimen.inner" in text


# -- hild-sim and hild sim run the same model --------------------------------------------------------------


def test_hild_sim_sends_the_load_cell_for_the_specimen_scenario(capsys: pytest.CaptureFixture[str]) -> None:
    from drivers.can_config import CanConfig
    from drivers.can_driver import CanDriver
    from hild.cli.emulator import main
    from tests.emu_support import PROTOCOL, new_channel
    from tests.test_emulator_cli import SIM_CONFIG

    channel = new_channel("cli")
    driver = CanDriver(CanConfig(channel=channel, rx_queue_size=100_000, max_frames_per_read=10_000), PROTOCOL)
    driver.open()
    try:
        argv = ["--config", SIM_CONFIG, "--scenario", "specimen", "--interface", "virtual", "--channel", channel]
        code = main([*argv, "--duration", "0.3", "--seed", "4", "--rate", "1000"])
        m = driver.read(1)
        while driver.read(2).frames:
            pass
    finally:
        driver.close()
    out = capsys.readouterr().out
    assert code == 0 and m.force.valid and math.isfinite(m.force.f)
    received = driver.stats.rx_frames
    assert received[0x112] > 50 and f"SENSOR_FORCE     0x112  {received[0x112]:>8}" in out


def test_hild_sim_runs_the_daemon_against_the_specimen(tmp_path: Any, capsys: pytest.CaptureFixture[str]) -> None:
    from hild.cli import main

    log = tmp_path / "bus.log"
    code = main(["sim", "--scenario", "specimen", "--duration", "0.5", "--emulator", "lockstep", "--can-log", str(log)])
    out = capsys.readouterr().out
    assert code == 0 and "specimen / sine" in out and "load 38.7% (worst 46.7%) of 1 Mbit/s" in out
    lines = log.read_text().splitlines()
    assert sum(" 112#" in line for line in lines) == sum(" 110#" in line for line in lines) > 400


def test_a_run_at_a_rate_whose_step_cannot_resolve_the_specimen_is_refused() -> None:
    sc = scenario_from_dict(
        {"scenario": {"name": "stiff", "rate": 4000.0, "substeps": 1}, "emulator": {"integration_rate": 4000.0},
         "specimen": {"k": 1.5e8}}
    )  # fmt: skip
    g = load_gains("tuned")
    with pytest.raises(ScenarioError, match=r"at this rate: specimen.k = 150000000.0: too stiff .* 0.001 s"):
        closed_loop(sc, "sine", build_controller("pid", g, sc, 1000.0), seed=0, rate=1000.0, duration=0.01)
    plants = spread_plants(sc, 2, seed=0)
    with pytest.raises(ScenarioError, match=r"too stiff"):
        batch(sc, "sine", build_controller("pid", g, sc, 1000.0, vector=True), plants, seed=0, rate=1000.0)
    assert closed_loop(sc, "sine", build_controller("pid", g, sc, 4000.0), seed=0, duration=0.01).metrics
