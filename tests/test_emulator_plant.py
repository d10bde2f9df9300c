"""The emulated plant against the offline plant, sensor noise statistics, truth, bounded work and memory."""

from __future__ import annotations

from typing import Any

import gc
import math
import random
import statistics
import sys

import pytest

from hild.model.plant import Plant
from hild.model.scenario import Noise, Scenario
from sim_target.plant_node import PlantNode
from tests.emu_support import MS, PROTOCOL, LockStep, variant
from tests.worker_support import hold_other_threads, release_other_threads


def command_sequence(n: int, seed: int = 3) -> list[float]:
    """A held command per 1 ms period, in 1 mV steps (the command's resolution on the bus)."""
    rng = random.Random(seed)
    u, out = 0.0, []
    for k in range(n):
        if k % 50 == 0:
            u = rng.uniform(-2.0, 2.0)
        out.append(round(u + 0.3 * math.sin(k * 0.02), 3))
    return out


def on_the_bus(u: float) -> float:
    """The command as the amplifier decodes it (raw * 0.001 V)."""
    codec = PROTOCOL["VALVE_COMMAND"]
    return codec.unpack(codec.pack(0, u, 1, 0))[2][0]


def offline_trajectory(scenario: Scenario, commands: list[float], rate: float) -> list[float]:
    """y(k ms) of the offline plant with ``commands[k]`` (as decoded) held over [k, k+1) ms, stepped at ``rate``."""
    plant = Plant(scenario.truth)
    plant.reset(scenario.initial_position)
    per_ms = round(rate / 1000.0)
    h = 1.0 / rate
    n = 0
    ys = [plant.y]
    for u in map(on_the_bus, commands):
        for _ in range(per_ms):
            plant.step(u, scenario.load.force(n * h), h, 1)
            n += 1
        ys.append(plant.y)
    return ys


@pytest.mark.parametrize("integration_rate", [1000.0, 2000.0, 4000.0])
def test_noise_free_emulator_follows_the_offline_plant(realistic: Scenario, integration_rate: float) -> None:
    scenario = variant(realistic, noise=Noise(), integration_rate=integration_rate)
    commands = command_sequence(600)
    expected = offline_trajectory(scenario, commands, integration_rate)
    worst_truth = worst_frame = 0.0
    with LockStep(scenario, start_latched=False) as rig:
        for k, u in enumerate(commands):
            m = rig.cycle(u)
            assert rig.emulator.truth.t_ns == k * MS
            worst_truth = max(worst_truth, abs(rig.emulator.truth.y - expected[k]))
            worst_frame = max(worst_frame, abs(m.position.y - expected[k]))
            assert m.position.valid
        assert rig.emulator.amplifier.trips == 0
    assert worst_truth == 0.0  # the same arithmetic, step for step
    assert worst_frame <= 0.5e-7 + 1e-12  # the frame adds only the 0.1 um quantisation (< 0.1 um asked)
    assert max(abs(y) for y in expected) > 1e-3  # the plant did move


def test_frames_decode_to_truth_plus_noise_of_the_configured_rms(realistic: Scenario) -> None:
    noise = Noise(position=4e-5, input=0.1, pressure=2e4)
    scenario = variant(realistic, noise=noise)
    errors: dict[str, list[float]] = {"y": [], "p1": [], "p2": []}
    inputs = []
    commands = command_sequence(3001)
    with LockStep(scenario) as rig:
        for _ in range(5):
            rig.cycle(1.0)  # latched: no drive, and no input noise either
            assert rig.emulator.truth.u_applied == 0.0
        rig.rearm()
        for u in commands:
            truth = rig.emulator.truth
            m = rig.cycle(u)
            if rig.now < 20 * MS:
                continue
            # after the step at t, the frames read at t were sampled at t: compare with the truth at t
            errors["y"].append(m.position.y - truth.y)
            errors["p1"].append(m.pressure.p1 - truth.p1)
            errors["p2"].append(m.pressure.p2 - truth.p2)
            inputs.append(truth.u_applied - truth.u_amp)
    n = len(errors["y"])
    for key, sigma in (("y", noise.position), ("p1", noise.pressure), ("p2", noise.pressure)):
        e = errors[key]
        assert abs(statistics.fmean(e)) < 5 * sigma / math.sqrt(n), key
        assert statistics.pstdev(e) == pytest.approx(sigma, rel=0.06), key
    # input noise: one draw per 1 ms control period while driving; u_applied is that of the last step
    assert statistics.pstdev(inputs) == pytest.approx(noise.input, rel=0.06)


@pytest.mark.parametrize("integration_rate", [1000.0, 2000.0, 2500.0, 4000.0])
def test_input_noise_is_one_draw_per_control_period_whatever_the_grid(
    realistic: Scenario, integration_rate: float
) -> None:
    """As the offline simulation: one N(0, noise.input) per control period (1 ms here), held over the grid
    steps inside it (2.5 steps at 2.5 kHz: the period a step starts in), none while the amplifier is off."""
    scenario = variant(realistic, noise=Noise(input=0.1))
    node = PlantNode(scenario, integration_rate, random.Random(7))
    periods = 4000
    draws: dict[int, set[float]] = {}
    for n in range(round(periods * integration_rate / scenario.rate)):
        t_start = n / integration_rate
        node.advance(0.0, driving=True)
        draws.setdefault(int(t_start * scenario.rate + 1e-9), set()).add(node.u_applied)
    assert sorted(draws) == list(range(periods))
    assert all(len(held) == 1 for held in draws.values())
    values = [next(iter(held)) for held in draws.values()]
    assert statistics.pstdev(values) == pytest.approx(0.1, rel=0.05)
    assert len(set(values)) == periods  # a fresh draw each period
    node.advance(0.5, driving=False)
    assert node.u_applied == 0.5


def test_same_seed_same_frames_other_seed_other_noise(realistic: Scenario) -> None:
    def run(seed: int) -> list[float]:
        with LockStep(variant(realistic, noise=Noise(position=1e-5)), seed=seed) as rig:
            return [rig.cycle().position.y for _ in range(50)]

    assert run(5) == run(5)
    assert run(5) != run(6)


def test_the_scenarios_max_gap_holds_the_plant_over_a_stall_instead_of_running_it_open_loop(
    realistic: Scenario,
) -> None:
    """A host that stalls the emulator 200 ms (a VM): by default the plant runs the whole stall on the held
    command; with ``[emulator] max_gap = 0.02`` it is held over the older 180 ms and integrated over 20 ms."""

    def moved_over_a_stall(**spec: float) -> tuple[float, dict[str, Any]]:
        scenario = variant(realistic, noise=Noise(), integration_rate=1000.0, watchdog=1.0, **spec)
        with LockStep(scenario) as rig:
            rig.rearm()
            for _ in range(20):
                rig.cycle(1.0)  # 1 V held: moving when the stall begins
            emu = rig.emulator
            emu.step(rig.now)
            y0, before = emu.truth.y, emu.summary()["integration_steps"]
            emu.step(rig.now + 200 * MS)
            s = emu.summary()
            s["integration_steps"] -= before
            return emu.truth.y - y0, s

    full, s_full = moved_over_a_stall()
    held, s_held = moved_over_a_stall(max_gap=0.02)
    assert s_full["stats"]["gaps"] == 0 and s_full["integration_steps"] == 200
    assert s_held["stats"]["gaps"] == 1 and s_held["stats"]["skipped_ns"] == 180 * MS
    assert s_held["integration_steps"] == 20
    assert abs(held) < 0.25 * abs(full)


def test_a_huge_gap_is_integrated_up_to_the_bound_then_held(realistic: Scenario) -> None:
    scenario = variant(realistic, noise=Noise(), integration_rate=2000.0)
    with LockStep(scenario, monitor=True, max_gap=0.5, max_backlog=0.01) as rig:
        emu = rig.emulator
        emu.step(0)
        rig.frames()
        steps0 = emu.summary()["integration_steps"]
        emu.step(100_000 * MS)  # 100 s later
        s = emu.summary()
        assert s["integration_steps"] - steps0 == 1000  # 0.5 s at 2 kHz, not 200 000 steps
        assert s["stats"]["skipped_ns"] == 99_500 * MS
        assert emu.truth.t_ns == 100_000 * MS
        sent = rig.frames()
        # only the instants of the last 10 ms go out (99.990 s ... 100.000 s: 11 position, 11 pressure,
        # 2 status), the ones from 1 ms to 99.989 s are missed, not sent in a burst
        assert sorted(msg.arbitration_id for msg in sent) == [0x110] * 11 + [0x111] * 11 + [0x120] * 2
        assert s["frames"]["SENSOR_POSITION"]["missed"] == 99_989
        assert s["frames"]["VALVE_STATUS"]["missed"] == 9_998
        emu.step(100_001 * MS)
        assert len(rig.frames()) == 2  # and back to the schedule


def test_time_going_backwards_is_ignored(realistic: Scenario) -> None:
    with LockStep(realistic) as rig:
        emu = rig.emulator
        emu.step(10 * MS)
        emu.step(15 * MS)
        y = emu.truth.y
        emu.step(12 * MS)
        assert emu.stats.clock_backwards == 1
        assert emu.truth.t_ns == 15 * MS and emu.truth.y == y


def test_truth_reports_the_state_at_the_current_grid_instant(realistic: Scenario) -> None:
    with LockStep(variant(realistic, integration_rate=2000.0)) as rig:
        emu = rig.emulator
        emu.step(1_000 * MS)
        emu.step(1_000 * MS + 700_000)  # between grid instants: the plant is at the last one before
        assert emu.truth.t_ns == 1_000 * MS + 500_000
        assert emu.truth.t == pytest.approx(0.0005)
        p = emu.truth
        assert p.p1 - p.p2 == pytest.approx(p.p_l) and p.p1 + p.p2 == pytest.approx(float(realistic.truth.P_s))
        assert p.f_load == pytest.approx(realistic.load.force(0.0005))


def test_a_long_run_does_not_grow_memory(realistic: Scenario) -> None:
    with LockStep(realistic) as rig:
        rig.rearm()
        for _ in range(2000):
            rig.cycle(0.5)
        held = hold_other_threads()  # the count is the process's: no other thread's blocks in it
        try:
            gc.collect()
            blocks = sys.getallocatedblocks()
            for _ in range(20000):
                rig.cycle(0.5)
            gc.collect()
            growth = sys.getallocatedblocks() - blocks
        finally:
            release_other_threads(held)
    assert growth < 200, f"{growth} memory blocks more after 20 000 cycles"


def test_the_hydraulics_are_off_until_the_amplifier_is_first_enabled(realistic: Scenario) -> None:
    """A rig's cylinder does not drift under its load before anyone enabled the valve (it drifted 47 mm in 10 s
    with the valve at null, so a daemon started after the emulator latched POSITION_LIMIT); once enabled, the
    plant is integrated whatever the amplifier does."""
    scenario = variant(realistic, noise=Noise())
    scenario = scenario.with_overrides(emulator=scenario.emulator.replace(hydraulics_on_enable=True))
    assert not scenario.load.is_zero
    with LockStep(scenario, start_latched=False) as rig:
        for _ in range(3000):
            m = rig.cycle()  # no command: the amplifier stays disabled
        assert rig.emulator.truth.y == scenario.initial_position
        assert m.position.y == pytest.approx(scenario.initial_position, abs=1e-7)
        for _ in range(500):
            rig.cycle(0.0, enable=True)  # valve at null, enabled: the load now moves it
        moved = abs(rig.emulator.truth.y - scenario.initial_position)
        for _ in range(200):
            rig.cycle(0.0, enable=False)  # disabled again: the hydraulics stay on
        assert moved > 1e-5
        assert abs(rig.emulator.truth.y - scenario.initial_position) > moved
