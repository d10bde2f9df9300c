"""Peak/valley compensation and a program's events, through the daemon on the simulated clock.

A sine segment with ``compensate`` adapts its command's amplitude and mean once per measured cycle until the
feedback's peaks and valleys reach their targets (bounded by its table and by the envelope checked at load);
``events`` act once per cycle on the rare path (mark, hold, stop, end, jump). The schema is hostile-tested here
too: every new key with garbage, huge, nested, non-finite and wrong-type values, unknown keys, jumps to missing
segments and jumps back (a loop)."""

from __future__ import annotations

import copy
import dataclasses
import math
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hild.daemon.commands import Command, Mailbox
from hild.daemon.loop import Daemon
from hild.daemon.operation import ProgramRun
from hild.errors import ProgramError, ProgramLimitError
from hild.model.peakvalley import PeakValleyDetector
from hild.model.program import program_from_dict
from hild.model.program_check import check_program, program_limits
from hild.model.scenario import Noise, Scenario, load_scenario
from tests.daemon_support import SimRun, operator_says, run_sim, sim_config

A = 0.0005  # m: the sine's amplitude (PID at 10 Hz keeps the realistic plant's pressure well inside its bounds)
F = 10.0  # Hz
HOLD_S = 0.5
TABLE = {"max_factor": 1.5, "mean_bound": 0.2, "max_step": 0.2, "mean_gain": 1.0}


def _quiet() -> Scenario:
    sc = load_scenario("realistic")
    return dataclasses.replace(sc, noise=Noise(position=0.0, input=0.0, pressure=0.0))


def _program(sine: dict[str, Any], *more: dict[str, Any]) -> dict[str, Any]:
    seg = {"type": "sine", "amplitude": A, "frequency": F, **sine}
    return {"program": {"name": "cyclic"}, "segments": [{"type": "hold", "seconds": HOLD_S}, seg, *more]}


def _play(
    raw: dict[str, Any],
    scenario: Scenario | None = None,
    on_cycle: Any = None,
    detectors: list[dict[str, Any]] | None = None,
) -> tuple[SimRun, list[dict[str, Any]]]:
    """Compile and check ``raw`` for the sim config with PID, then play it from the first READY to home."""
    cfg = sim_config(loop={"duration": 0.0}, control={"controller": "pid"})
    if detectors is not None:
        from tests.test_detector_actions import det_config

        base = det_config(detectors, duration=0.0)
        cfg = dataclasses.replace(base, control=cfg.control)
    ref = program_from_dict(raw).compile(start=0.0, rate=cfg.loop.rate)
    check_program(ref, program_limits(cfg.safety, cfg.model.nominal), cfg.model.nominal, cfg.loop.rate)
    events: list[dict[str, Any]] = []

    def hook(daemon: Daemon, now_ns: int) -> None:
        if not daemon.operator.listeners:
            daemon.operator.listeners.append(events.append)
        if on_cycle is not None:
            on_cycle(daemon, now_ns)

    run = run_sim(
        cfg, scenario=scenario or _quiet(), on_cycle=hook, mailbox=Mailbox(), stop_when_done=True,
        armed=ProgramRun("cyclic", ref, source="test"),
    )
    return run, events


def _entry(run: SimRun) -> float:
    rows = run.rows
    return float(rows["t"][np.isfinite(rows["yd"])][0])


def true_errors(run: SimRun, cycles: int, blend: float = 1.0 / F) -> list[float]:
    """Per steady cycle of the sine (after its fade-in, before its fade-out): the worse of the true position's
    peak and valley error, % of the amplitude (a noise-free detector on the plant's true position)."""
    return [max(abs(p), abs(v)) for p, v in signed_errors(run, cycles, blend)]


def signed_errors(run: SimRun, cycles: int, blend: float = 1.0 / F) -> list[tuple[float, float]]:
    """Per steady cycle: the true position's (peak - target, valley - target), % of the amplitude."""
    t0 = _entry(run) + HOLD_S
    lo, hi = t0 + blend, t0 + cycles / F - blend
    det = PeakValleyDetector(0.05 * A, fit=2)
    out = []
    for t, y in zip(run.rows["t"].tolist(), run.rows["truth_y"].tolist(), strict=True):
        if det.update(t, y) and lo <= det.t_peak and det.t_valley <= hi:
            out.append(((det.peak - A) / A * 100.0, (det.valley + A) / A * 100.0))
    return out


# -- compensation --------------------------------------------------------------------------------------------


def test_compensation_brings_the_peaks_and_valleys_within_half_a_percent_by_cycle_20_where_plain_misses_by_5() -> None:
    """PID at 10 Hz on the realistic plant (noise off): played as written the feedback's peaks and valleys miss
    by more than 5 % every cycle; compensated they are within 0.5 % from cycle 20 on (checked on the true
    position, not on what the detector measured)."""
    plain, _ = _play(_program({"cycles": 30}))  # 3 s: it ends before the scenario's load step at 4 s
    comp, _ = _play(_program({"cycles": 30, "compensate": TABLE}))
    off, on = true_errors(plain, 30), true_errors(comp, 30)
    assert len(off) >= 26 and len(on) >= 26
    assert min(off) > 5.0, off
    assert max(on[19:]) < 0.5, on
    assert on[0] > 5.0  # the first cycle is played as written: the compensation did it
    t, yd = comp.rows["t"], comp.rows["yd"]
    t0 = _entry(comp) + HOLD_S
    late = yd[(t > t0 + 1.5) & (t < t0 + 2.8)]
    assert 0.6 * A < late.max() < 0.8 * A  # the PID loop overshoots by ~30 %: the command's amplitude came down


def test_the_compensated_command_stays_inside_the_envelope_checked_at_load() -> None:
    """A tight table (max_factor 1.1, no mean bound): the compensator wants more (the PID loop overshoots by
    ~30 %, so it asks for less: bounded at a*/1.1), and the command never leaves [off - 1.1 a, off + 1.1 a]."""
    run, _ = _play(_program({"cycles": 30, "compensate": {"max_factor": 1.1, "mean_bound": 0.0}}))
    yd = run.rows["yd"][np.isfinite(run.rows["yd"])]
    assert yd.max() <= 1.1 * A + 1e-9 and yd.min() >= -1.1 * A - 1e-9
    errs = true_errors(run, 30)
    assert min(errs[10:]) > 5.0  # bounded, it cannot reach the targets: the bound held, not the targets


def test_a_compensated_segment_is_checked_at_load_at_its_worst_case_and_refused_naming_it() -> None:
    """The same sine passes the check as written and is refused compensated with max_factor 2 (its command may
    double): the check at load covers every command the compensator may produce."""
    cfg = sim_config(control={"controller": "pid"})
    limits = program_limits(cfg.safety, cfg.model.nominal)
    raw = _program({"cycles": 20, "amplitude": 0.001})
    check_program(program_from_dict(raw).compile(start=0.0, rate=1000.0), limits, cfg.model.nominal, 1000.0)
    raw["segments"][1]["compensate"] = {"max_factor": 2.0}
    with pytest.raises(ProgramLimitError, match=r"segments\[1\] \(sine\).*load pressure"):
        check_program(program_from_dict(raw).compile(start=0.0, rate=1000.0), limits, cfg.model.nominal, 1000.0)


def test_compensation_with_the_realistic_noise_reaches_what_the_noise_allows() -> None:
    """With the realistic scenario's noise (4e-5 m rms on the position, 0.1 V rms on the valve's input) the true
    peaks scatter from cycle to cycle by a standard deviation of 4-5 % of the 0.5 mm amplitude even played as
    written (the input noise moves the plant itself), so no cycle-by-cycle 0.5 % is to be had; compensation
    takes out the systematic ~31 % miss: the mean peak and valley errors over cycles 20-30 fall within 3 %."""
    noisy = load_scenario("realistic")
    plain, _ = _play(_program({"cycles": 34}), scenario=noisy)
    comp, _ = _play(_program({"cycles": 34, "compensate": TABLE}), scenario=noisy)
    off, on = np.array(signed_errors(plain, 34))[19:30], np.array(signed_errors(comp, 34))[19:30]
    assert len(off) == len(on) == 11
    assert off[:, 0].mean() > 25.0 and off[:, 1].mean() < -25.0, off
    assert np.all(np.abs(on.mean(axis=0)) < 3.0), on
    assert off[:, 0].std() > 2.0  # the scatter is the plant's, compensated or not


# -- events ----------------------------------------------------------------------------------------------------


def _program_events(events: list[dict[str, Any]], cycles: int = 30) -> dict[str, Any]:
    return _program(
        {"cycles": cycles, "events": events},
        {"type": "ramp", "to": 0.002, "velocity": 0.01},
        {"type": "hold", "seconds": 0.3},
    )


def _reasons(events: list[dict[str, Any]], kind: str) -> list[str]:
    return [e["reason"] for e in events if e["event"] == kind]


def test_a_mark_at_a_count_is_an_event_and_the_program_goes_on_to_its_end() -> None:
    run, events = _play(_program_events([{"cycles": 10, "action": "mark", "name": "ten"}]))
    marks = [e for e in events if e["event"] == "mark"]
    assert len(marks) == 1 and "event 'ten'" in marks[0]["reason"] and "10 cycles played" in marks[0]["reason"]
    assert marks[0]["event_name"] == "ten" and marks[0]["action"] == "mark"
    assert [e["segment"] for e in events if e["event"] == "program" and "segments" in e] == [1, 2, 3, 4]
    assert run.daemon.motion.done and not run.daemon.motion.stopped


def test_a_jump_goes_on_with_a_later_segment_skipping_those_between() -> None:
    """At 12 cycles of the sine: on with segment 4 (the hold at 2 mm), the ramp (segment 3) not played: the jump
    brakes the sine along its path and ramps at the program's stop velocity to where segment 4 begins."""
    run, events = _play(_program_events([{"cycles": 12, "action": "jump", "to": 4}]))
    segs = [e["segment"] for e in events if e["event"] == "program" and "segments" in e]
    assert segs == [1, 2, 4], segs
    assert any("(jump)" in r and "on with segment 4" in r for r in _reasons(events, "program"))
    assert abs(float(np.nanmax(run.rows["truth_y"])) - 0.002) < 0.0003
    assert run.daemon.motion.done and not run.daemon.motion.stopped
    sine_s = float(np.count_nonzero(np.isfinite(run.rows["yd"]))) / 1000.0
    assert sine_s < HOLD_S + 30 / F  # the sine did not play its 30 cycles


@pytest.mark.parametrize(
    ("action", "done", "stopped", "state"),
    [("stop", True, True, "STOPPING"), ("end", True, False, "STOPPING")],
)
def test_stop_and_end_events_go_home_at_their_cycle(action: str, done: bool, stopped: bool, state: str) -> None:
    """stop: home, the run's outcome "stopped"; end: home, "done" (as if played to its end)."""
    run, events = _play(_program_events([{"cycles": 8, "action": action}]))
    acted = [e for e in events if e["event"] == "program" and e.get("action") == action]
    assert len(acted) == 1 and acted[0]["state"] == state
    assert run.daemon.motion.done is done and run.daemon.motion.stopped is stopped
    assert [e["segment"] for e in events if e["event"] == "program" and "segments" in e] == [1, 2]
    assert float(np.nanmax(run.rows["truth_y"])) < 0.001  # the ramp to 2 mm never played


def test_a_hold_event_holds_the_program_and_a_resume_goes_on() -> None:
    said: dict[str, Any] = {}

    def operator(daemon: Daemon, now_ns: int) -> None:
        p = daemon.motion.phase.value
        if p == "hold" and "held_at" not in said:
            said["held_at"] = now_ns
        if "held_at" in said and "resume" not in said and now_ns - said["held_at"] > 500_000_000:
            said["resume"] = operator_says(daemon, Command.RESUME)

    run, events = _play(_program_events([{"seconds": 1.0, "action": "hold"}]), on_cycle=operator)
    assert any("(hold)" in r and "program held" in r for r in _reasons(events, "program"))
    assert said["resume"].reply is not None and run.daemon.motion.done
    assert [e["segment"] for e in events if e["event"] == "program" and "segments" in e] == [1, 2, 3, 4]


def test_a_peak_drift_event_stops_the_test_at_the_cycle_the_load_steps() -> None:
    """Uncompensated, the realistic plant (noise off) takes a 200 N load step at 4 s: the peak moves by more
    than 2 % of the amplitude from its value at cycle 5 in the first cycle after the step, and the test stops
    there (not before: the load's slow sine moves it by less)."""
    run, events = _play(_program_events([{"peak_drift": 2.0, "after": 5, "action": "stop"}], cycles=60))
    stops = [e for e in events if e["event"] == "program" and e.get("action") == "stop"]
    assert len(stops) == 1, _reasons(events, "program")
    t_step = 4.0  # the scenario's step, on the run's time axis
    t_stop = next(e["t_s"] for e in events if e["event"] == "program" and e.get("action") == "stop")
    assert t_step < t_stop < t_step + 2.0 / F, (t_stop, stops[0]["reason"])
    assert "drifted" in stops[0]["reason"] and "from cycle 5" in stops[0]["reason"]


def test_a_detector_event_jumps_when_the_detector_trips() -> None:
    """A [[detectors]] entry of action indicate on the position trips at 0.4 mm: the sine's event on it jumps to
    the last segment."""
    det = [{"name": "near-peak", "signal": "position", "upper": 0.0004, "action": "indicate"}]
    run, events = _play(
        _program_events([{"detector": "near-peak", "action": "jump", "to": 4}], cycles=20), detectors=det
    )
    assert any("detector 'near-peak' tripped" in r for r in _reasons(events, "program"))
    assert [e["segment"] for e in events if e["event"] == "program" and "segments" in e] == [1, 2, 4]


def _degrading() -> Scenario:
    """The specimen scenario (the realistic plant against the 1e6 N/m softening specimen), noise off, its damage
    fast (half its stiffness lost over 500 cycles, linear in cycles) and no failure by force."""
    sc = load_scenario("specimen")
    assert sc.specimen is not None
    spec = dataclasses.replace(sc.specimen, damage=0.5, damage_cycles=500.0, failure_force=math.inf)
    return dataclasses.replace(sc, noise=Noise(position=0.0, input=0.0, pressure=0.0, force=0.0), specimen=spec)


def test_a_stiffness_drop_event_stops_the_test_on_a_degrading_specimen_at_the_cycle_the_model_says() -> None:
    """Position control, 0.5 mm at 10 Hz on a specimen losing 0.1 % of its stiffness a cycle: a
    ``stiffness_drop = 10`` event (reference: the mean of cycles 5-14) stops the test within 2 cycles of the
    first cycle whose stiffness by the specimen's law, h(N) = 1 - d N / N_ref at the specimen's own cycle count
    N when the segment's cycle completes, is 10 % below the same mean of h."""
    sc = _degrading()
    assert sc.specimen is not None
    d, n_ref = sc.specimen.damage, sc.specimen.damage_cycles
    at: dict[int, float] = {}  # the segment's cycle -> the specimen's cycles when it completed

    def count(daemon: Daemon, _now: int) -> None:
        j = daemon.motion.cyclic.counted
        if j not in at:
            at[j] = daemon.plant._node.plant.specimen_state.cycles  # type: ignore[union-attr]

    after = 5
    raw = _program({"cycles": 300, "events": [{"stiffness_drop": 10.0, "after": after, "action": "stop"}]},
                   {"type": "hold", "seconds": 0.3})
    run, events = _play(raw, scenario=sc, on_cycle=count)
    stops = [e for e in events if e["event"] == "program" and e.get("action") == "stop"]
    assert len(stops) == 1, _reasons(events, "program")
    assert stops[0]["condition"] == "stiffness_drop" and "of cycles 5-14 (limit 10 %)" in stops[0]["reason"]
    fired = stops[0]["segment_cycle"]
    # the specimen counts one cycle a segment's cycle (N_j = N_0 + j, the fade-in's cycles in N_0), and a cycle's
    # force range spans the two half cycles before its end, at N_j - 1/2 on average
    n0 = {n - j for j, n in at.items() if j >= 1}
    assert len(n0) == 1, n0
    (start,) = n0

    def h(j: int) -> float:
        return 1.0 - d * (start + j - 0.5) / n_ref

    ref = sum(h(j) for j in range(after, after + 10)) / 10.0
    expected = next(j for j in range(after + 10, 10_000) if h(j) < 0.9 * ref)
    print(f"stiffness_drop = 10: expected cycle {expected} (N_0 = {start}), fired at cycle {fired}")
    assert abs(fired - expected) <= 2, (fired, expected)
    assert run.daemon.motion.stopped and run.daemon.motion.done
    sine_s = float(np.count_nonzero(np.isfinite(run.rows["yd"]))) / 1000.0
    assert sine_s < HOLD_S + (fired + 5) / F  # stopped there, not played to its 300 cycles


def test_a_stiffness_drop_event_on_a_sound_specimen_never_fires_and_status_shows_the_stiffness() -> None:
    """The same block on the shipped specimen (0.2 % lost over 1000 cycles: 20 % over 1e5): the event does not
    fire over 40 cycles (the per-cycle stiffness is steady to far better than 10 %), and the watched segment's
    status carries the last cycle's stiffness, about the specimen's 1e6 N/m (1000 N/mm)."""
    sc = _degrading()
    assert sc.specimen is not None
    sound = dataclasses.replace(sc, specimen=dataclasses.replace(sc.specimen, damage=0.2, damage_cycles=1e5))
    seen: list[dict[str, Any]] = []

    def look(daemon: Daemon, _now: int) -> None:
        st = daemon.motion.cyclic.status()
        if st is not None and "stiffness_n_per_mm" in st:
            seen.append(st)

    raw = _program({"cycles": 40, "events": [{"stiffness_drop": 10.0, "after": 5, "action": "stop"}]})
    run, events = _play(raw, scenario=sound, on_cycle=look)
    assert not [e for e in events if e.get("action") == "stop"], _reasons(events, "program")
    assert run.daemon.motion.done and not run.daemon.motion.stopped
    assert seen and all(900.0 < s["stiffness_n_per_mm"] < 1100.0 for s in seen), seen[-1]


class _Garbled:
    """The load cell's sample as the loop reads it (``.f``), with non-finite values in: every one (``every = 1``),
    or every ``every``-th and an infinite spike at the read ``spike``."""

    def __init__(self, cell: Any, every: int, spike: int = -1) -> None:
        self.cell, self.every, self.spike, self.n = cell, every, spike, 0

    @property
    def f(self) -> float:
        self.n += 1
        if self.n == self.spike:
            return math.inf
        return math.nan if self.n % self.every == 0 else float(self.cell.f)


@pytest.mark.parametrize("every", [1, 3])
def test_non_finite_force_samples_are_left_out_of_the_stiffness_and_never_fire_it(every: int) -> None:
    """A load cell that reads NaN every sample: no cycle has a stiffness, the event never holds, the program plays
    to its end without a fault. NaN every third sample and one +inf: the NaNs are left out of the extremes (the
    stiffness still about 1000 N/mm), the cycle of the inf has none, and nothing fires."""
    sc = _degrading()
    assert sc.specimen is not None
    sound = dataclasses.replace(sc, specimen=dataclasses.replace(sc.specimen, damage=0.0))
    seen: list[float] = []

    def garble(daemon: Daemon, _now: int) -> None:
        m = daemon.motion
        if not isinstance(m.load_cell, _Garbled):
            m.load_cell = _Garbled(m.load_cell, every, spike=2500 if every > 1 else -1)
        st = m.cyclic.status()
        if st is not None and "stiffness_n_per_mm" in st:
            seen.append(st["stiffness_n_per_mm"])

    raw = _program({"cycles": 30, "events": [{"stiffness_drop": 1.0, "after": 2, "action": "stop"}]})
    run, events = _play(raw, scenario=sound, on_cycle=garble)
    assert run.report.fault == "NONE", run.report.reason
    assert not [e for e in events if e.get("action") == "stop"], _reasons(events, "program")
    assert run.daemon.motion.done and not run.daemon.motion.stopped
    if every == 1:
        assert not seen
    else:
        assert seen and all(900.0 < k < 1100.0 for k in seen), sorted(set(seen))


# -- the schema's hostile corpus ----------------------------------------------------------------------------------

BAD_SINE: list[tuple[dict[str, Any], str]] = [
    ({"compensate": 1}, r"segments\[1\] \(sine\): compensate = 1: must be true, false or a table"),
    ({"compensate": "yes"}, r"compensate = 'yes': must be true, false or a table"),
    ({"compensate": [True]}, r"compensate = \[True\]: must be true, false or a table"),
    ({"compensate": {"gain": 2.0}}, r"compensate: gain = 2.0: must be less than or equal to 1"),
    ({"compensate": {"gain": math.nan}}, r"compensate: gain = nan: must be a finite number"),
    ({"compensate": {"gain": math.inf}}, r"compensate: gain = inf: must be a finite number"),
    ({"compensate": {"gain": "0.5"}}, r"compensate: gain = '0.5': must be a valid number"),
    ({"compensate": {"max_factor": 1e300}}, r"compensate: max_factor = 1e\+300: must be less than or equal to 10"),
    ({"compensate": {"skip": 1.5}}, r"compensate: skip = 1.5: must be a valid integer"),
    ({"compensate": {"hysteresis": 0.0}}, r"compensate: hysteresis = 0.0: must be greater than 0"),
    ({"compensate": {"gian": 0.5}}, r"compensate: unknown key 'gian' \(known keys here: enabled, gain, hysteresis"),
    ({"compensate": {"gain": {"a": {"b": 1}}}}, r"compensate: gain = \{'a': \{'b': 1\}\}: must be a valid number"),
    ({"compensate": True, "amplitude": -0.0005}, r"compensate: amplitude = -0.0005 must be > 0"),
    ({"events": "x"}, r"events = 'x': must be a valid list"),
    ({"events": [1]}, r"events\[0\]: .*must be a valid dictionary"),
    ({"events": [{"action": "hold"}]}, r"events\[0\]: give exactly one condition .*given: none"),
    ({"events": [{"cycles": 3, "seconds": 1.0, "action": "hold"}]}, r"given: cycles, seconds"),
    ({"events": [{"cycles": 3}]}, r"events\[0\]: missing key 'action'"),
    ({"events": [{"cycles": 3, "action": "explode"}]}, r"events\[0\]: action = 'explode': must be 'mark', 'hold'"),
    ({"events": [{"cycles": 3, "action": "jump"}]}, r"events\[0\]: action = 'jump' takes `to`"),
    ({"events": [{"cycles": 3, "action": "hold", "to": 3}]}, r"and only a jump does"),
    ({"events": [{"cycles": 3.5, "action": "hold"}]}, r"events\[0\]: cycles = 3.5: must be a valid integer"),
    ({"events": [{"cycles": 10**30, "action": "hold"}]}, r"events\[0\]: cycles = .*must be less than or equal to"),
    ({"events": [{"peak_drift": math.nan, "action": "mark"}]}, r"peak_drift = nan: must be a finite number"),
    ({"events": [{"peak_drift": -1.0, "action": "mark"}]}, r"peak_drift = -1.0: must be greater than 0"),
    ({"events": [{"seconds": math.inf, "action": "mark"}]}, r"seconds = inf: must be a finite number"),
    ({"events": [{"stiffness_drop": math.nan, "action": "stop"}]},
     r"events\[0\]: stiffness_drop = nan: must be a finite number"),
    ({"events": [{"stiffness_drop": -math.inf, "action": "stop"}]}, r"stiffness_drop = -inf: must be a finite"),
    ({"events": [{"stiffness_drop": -5.0, "action": "stop"}]}, r"stiffness_drop = -5.0: must be greater than 0"),
    ({"events": [{"stiffness_drop": 0.0, "action": "stop"}]}, r"stiffness_drop = 0.0: must be greater than 0"),
    ({"events": [{"stiffness_drop": 100.0, "action": "stop"}]}, r"stiffness_drop = 100.0: must be less than 100"),
    ({"events": [{"stiffness_drop": 150.0, "action": "stop"}]}, r"stiffness_drop = 150.0: must be less than 100"),
    ({"events": [{"stiffness_drop": 1e300, "action": "stop"}]}, r"stiffness_drop = 1e\+300: must be less than 100"),
    ({"events": [{"stiffness_drop": 10**400, "action": "stop"}]},
     r"stiffness_drop = 1000.*\(401 digits\): must be a valid number"),
    ({"events": [{"stiffness_drop": "10", "action": "stop"}]}, r"stiffness_drop = '10': must be a valid number"),
    ({"events": [{"stiffness_drop": True, "action": "stop"}]}, r"stiffness_drop = True: must be a valid number"),
    ({"events": [{"stiffness_drop": [10.0], "action": "stop"}]}, r"stiffness_drop = \[10.0\]: must be a valid"),
    ({"events": [{"stiffness_drop": {"a": {"b": 1}}, "action": "stop"}]}, r"stiffness_drop = \{'a': \{'b': 1\}\}"),
    ({"events": [{"stiffness_drop": 10.0, "peak_drift": 2.0, "action": "stop"}]},
     r"give exactly one condition .*given: peak_drift, stiffness_drop"),
    ({"events": [{"stiffness_drop": 10.0, "after": 0, "action": "stop"}]},
     r"after = 0: must be greater than or equal to 1"),
    ({"events": [{"detector": "", "action": "mark"}]}, r"detector = '': .*at least 1 character"),
    ({"events": [{"detector": "x" * 10_000, "action": "mark"}]}, r"detector = 'xxxx.*\(10000 characters\)"),
    ({"events": [{"cycles": 3, "action": "mark", "bogus": 1}]},
     r"events\[0\]: unknown key 'bogus' \(known keys here: action, after"),
    ({"events": [{"cycles": 3, "action": "mark"}] * 17}, r"events = a list of 17: .*at most 16"),
    ({"events": [{"cycles": 3, "action": "jump", "to": 9}]},
     r"events\[0\]: to = 9: there is no segment 9 \(the program has 3\)"),
    ({"events": [{"cycles": 3, "action": "jump", "to": 2}]}, r"events\[0\]: to = 2: a jump goes forward only"),
    ({"events": [{"cycles": 3, "action": "jump", "to": 1}]}, r"events\[0\]: to = 1: a jump goes forward only"),
    ({"events": [{"cycles": 3, "action": "jump", "to": 0}]},
     r"events\[0\]: to = 0: must be greater than or equal to 1"),
]


@pytest.mark.parametrize(("sine", "message"), BAD_SINE, ids=[str(i) for i in range(len(BAD_SINE))])
def test_hostile_compensate_and_events_are_refused_naming_the_segment_and_the_key(
    sine: dict[str, Any], message: str
) -> None:
    raw = _program({"cycles": 10, **sine}, {"type": "hold", "seconds": 0.1})
    with pytest.raises(ProgramError) as err:
        program_from_dict(raw)
    assert __import__("re").search(message, str(err.value)), str(err.value)
    assert "Traceback" not in str(err.value)


def test_a_jump_inside_a_repeat_block_counts_from_the_block_and_loops_of_jumps_are_refused() -> None:
    """Segment 2 jumps to 3 and segment 3 back to 2 (a loop): the jump back is refused; a jump from inside a
    repeat block (segment 2) to segment 2 too; each names where it is."""
    sine = {"type": "sine", "amplitude": A, "frequency": F, "cycles": 5}
    raw = {
        "program": {"name": "loop"},
        "segments": [
            {"type": "hold", "seconds": 0.1},
            {
                "type": "repeat",
                "count": 3,
                "segments": [{**sine, "events": [{"cycles": 2, "action": "jump", "to": 2}]}],
            },
            {**sine, "events": [{"cycles": 2, "action": "jump", "to": 2}]},
            {"type": "hold", "seconds": 0.1},
        ],
    }
    with pytest.raises(ProgramError) as err:
        program_from_dict(raw)
    text = str(err.value)
    assert "segments[1] (repeat).segments[0] (sine).events[0]: to = 2: a jump goes forward only" in text
    assert "segments[2] (sine).events[0]: to = 2: a jump goes forward only" in text
    raw["segments"][1]["segments"][0]["events"][0]["to"] = 4
    raw["segments"][2]["events"][0]["to"] = 4
    program_from_dict(raw)  # forward: fine


def test_compensate_and_events_are_not_a_scenario_trajectory() -> None:
    from hild.model.segments import OPEN, SineSegment

    with pytest.raises(ValueError, match="a scenario's trajectory is not a program's segment"):
        SineSegment.model_validate({"type": "sine", "amplitude": A, "frequency": F, "compensate": True}, context=OPEN)


def test_garbage_in_every_new_key_is_a_program_error_naming_the_segment() -> None:
    """The checked program a request names is refused before anything of it reaches the loop; here the same
    table straight: a deep copy of a good program, each value replaced by garbage, always a ProgramError."""
    good = _program({"cycles": 10, "compensate": True, "events": [{"cycles": 3, "action": "mark"}]})
    garbage: list[Any] = [None, "", "x" * 100_000, [], {}, [[[[[]]]]], {"a": {"b": {"c": {}}}}, math.nan, -math.inf,
                          10**400, -1, 0, True, 1e308]
    sine = good["segments"][1]
    for key in ("compensate", "events"):
        for value in garbage:
            raw = copy.deepcopy(good)
            raw["segments"][1][key] = value
            try:
                program_from_dict(raw)
            except ProgramError as err:
                assert "segments[1] (sine)" in str(err)
            else:
                assert key == "compensate" and value in (True, 0, {}) or key == "events" and value == []
    for key in ("gain", "max_factor", "mean_bound", "max_step", "skip", "hysteresis", "mean_gain", "enabled"):
        for value in garbage:
            raw = copy.deepcopy(good)
            raw["segments"][1]["compensate"] = {key: value}
            try:
                program_from_dict(raw)
            except ProgramError as err:
                assert f"compensate: {key}" in str(err) or "compensate" in str(err)
    for key in ("cycles", "seconds", "peak_drift", "valley_drift", "stiffness_drop", "detector", "after", "action",
                "to", "name"):
        for value in garbage:
            raw = copy.deepcopy(good)
            raw["segments"][1]["events"] = [{**sine["events"][0], key: value}]
            try:
                program_from_dict(raw)
            except ProgramError as err:
                assert "segments[1] (sine).events[0]" in str(err)


def test_status_shows_the_watched_segments_last_cycle_and_the_compensated_command() -> None:
    seen: list[dict[str, Any]] = []

    def look(daemon: Daemon, now_ns: int) -> None:
        prog = daemon.operator.last_status.get("program", {}) if daemon.operator.last_status else {}
        if "cyclic" in prog:
            seen.append(prog["cyclic"])

    _play(_program({"cycles": 30, "compensate": TABLE}), on_cycle=look)
    assert seen, "no status showed the watched segment"
    last = seen[-1]
    assert last["cycles"] >= 20 and abs(last["peak_error_pct"]) < 2.0 and abs(last["valley_error_pct"]) < 2.0
    assert 0.3 < last["amplitude_mm"] < 0.45 and last["limited"] is False


def test_a_request_naming_a_program_with_a_loop_of_jumps_is_refused_by_the_check_process(tmp_path: Any) -> None:
    """What a `hild ctl load|start` names is checked in the checking process: a jump back is refused there with
    the segment and key named (the loop never sees it)."""
    from hild.app import programs
    from hild.app.programs import checked_program

    (tmp_path / "loop.toml").write_text(
        '[program]\nname = "loop"\n[[segments]]\ntype = "hold"\nseconds = 0.2\n'
        '[[segments]]\ntype = "sine"\namplitude = 0.0005\nfrequency = 10.0\ncycles = 5\ncompensate = true\n'
        '  [[segments.events]]\n  cycles = 2\n  action = "jump"\n  to = 1\n'
    )
    try:
        with pytest.raises(ProgramError, match=r"segments\[1\] \(sine\)\.events\[0\]: to = 1: a jump goes forward"):
            checked_program(sim_config(), "loop", start=0.0, folders=(tmp_path, tmp_path))
    finally:
        programs.close_worker()


_JSON = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=50),
    lambda inner: st.lists(inner, max_size=5) | st.dictionaries(st.text(max_size=12), inner, max_size=5),
    max_leaves=20,
)
_KEYS = st.sampled_from(
    ["compensate", "events", "gain", "to", "action", "cycles", "peak_drift", "stiffness_drop", "after", "detector",
     "max_factor", "input", "state", "edge"]
)


@settings(max_examples=300, deadline=None)
@given(
    compensate=_JSON | st.dictionaries(_KEYS, _JSON, max_size=4),
    events=_JSON | st.lists(st.dictionaries(_KEYS, _JSON, max_size=5), max_size=4),
)
def test_any_value_of_the_new_keys_is_a_program_or_a_program_error(compensate: Any, events: Any) -> None:
    raw = _program({"cycles": 10, "compensate": compensate, "events": events}, {"type": "hold", "seconds": 0.1})
    try:
        program_from_dict(raw)
    except ProgramError as err:
        assert str(err).startswith("<program>:") and "Traceback" not in str(err)
