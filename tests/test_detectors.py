"""The limit detectors (hild.daemon.detectors) on the simulated cycle counter: persistence, severity, latching,
clearing with hysteresis, every action on every signal, bounds at their edges, and the quiet path equal to a
plain walk of every detector."""

from __future__ import annotations

import math
import sys
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hild.app.startup import check_loop_acts_on, claim_rig
from hild.cli import main
from hild.daemon.config import DETECTOR_ACTIONS, DetectorConfig, load_config
from hild.daemon.detectors import MAX_PENDING, SIGNALS, Action, DetectorBank
from hild.daemon.loop import Daemon

INSIDE = {"position": 0.0, "load_pressure": 0.0, "p1": 5e6, "p2": 5e6, "following_error": 0.0, "velocity": 0.0,
          "command": 0.0}  # fmt: skip


def det(name: str = "d", signal: str = "position", **kw: Any) -> DetectorConfig:
    kw.setdefault("action", "interlock")
    if "lower" not in kw and "upper" not in kw:
        kw["upper"] = 0.01
    return DetectorConfig(name=name, signal=signal, **kw)


def values(**changed: float) -> tuple[float, ...]:
    v = {**INSIDE, **changed}
    return tuple(v[s] for s in SIGNALS)


def run(bank: DetectorBank, cycle: int, **changed: float) -> Action:
    return bank.check(cycle, *values(**changed))


def test_actions_are_ordered_by_severity() -> None:
    assert [a.name for a in sorted(Action)] == ["NONE", "INDICATE", "HOLD", "STOP", "INTERLOCK", "HYDRAULICS_OFF"]
    assert [Action[a.upper()] for a in DETECTOR_ACTIONS] == sorted(Action)[1:]
    assert not Action.NONE and all(a for a in Action if a is not Action.NONE)


@settings(max_examples=60, deadline=None)
@given(n=st.integers(1, 40), start=st.integers(0, 10**6), gap_at=st.integers(0, 39))
def test_a_detector_trips_on_exactly_the_nth_cycle_in_a_row_beyond(n: int, start: int, gap_at: int) -> None:
    bank = DetectorBank([det(persistence=n)])
    cycle = start
    # a run of n - 1 beyond, one inside: never trips, and the count starts again
    for _ in range(n - 1):
        assert run(bank, cycle, position=0.02) is Action.NONE
        cycle += 1
    assert run(bank, cycle, position=0.0) is Action.NONE
    cycle += 1
    gap = gap_at % n
    for k in range(gap):  # a shorter run, broken again
        assert run(bank, cycle, position=0.02) is Action.NONE
        cycle += 1
    if gap:
        assert run(bank, cycle, position=0.0) is Action.NONE
        cycle += 1
    first = cycle
    for k in range(n):
        got = run(bank, cycle, position=0.02)
        assert got is (Action.INTERLOCK if k == n - 1 else Action.NONE), (k, n)
        cycle += 1
    (ev,) = bank.take_events()
    assert ev.tripped and ev.cycle == first + n - 1 and ev.value == 0.02 and ev.bound == 0.01
    assert ev.name == "d" and ev.signal == "position" and ev.unit == "m" and ev.action is Action.INTERLOCK
    assert "above 0.01 m" in ev.reason
    assert bank.reason(0) == (
        f"detector 'd' (interlock): position 0.02 m above 0.01 m for {n} cycle{'s' if n > 1 else ''} "
        f"(cycle {first + n - 1})"
    )


@pytest.mark.parametrize("signal", SIGNALS)
@pytest.mark.parametrize("action", DETECTOR_ACTIONS)
def test_each_action_is_returned_for_each_signal(signal: str, action: str) -> None:
    inside = INSIDE[signal]

    def bank_of() -> DetectorBank:
        d = DetectorConfig(name="x", signal=signal, lower=inside - 1, upper=inside + 1, action=action)
        return DetectorBank([d])

    bank = bank_of()
    assert run(bank, 0) is Action.NONE and bank.worst == -1
    assert run(bank, 1, **{signal: inside + 2.0}) is Action[action.upper()]
    assert bank.worst == 0 and bank.name(bank.worst) == "x"
    (ev,) = bank.take_events()
    assert (ev.signal, ev.value, ev.bound, ev.cycle) == (signal, inside + 2.0, inside + 1.0, 1)
    assert run(bank, 2, **{signal: inside - 3.0}) is Action[action.upper()]  # latched: still tripped
    other = bank_of()  # the other signals, far beyond, do not reach it
    assert run(other, 0, **{s: INSIDE[s] + 1e9 for s in SIGNALS if s != signal}) is Action.NONE
    assert other.take_events() == []


def test_the_most_severe_tripped_detector_wins_and_the_first_of_a_tie() -> None:
    bank = DetectorBank(
        [
            det("ind", "velocity", upper=0.1, action="indicate"),
            det("hold", "position", upper=0.01, action="hold"),
            det("stop", "position", upper=0.02, action="stop"),
            det("stop2", "command", upper=5.0, action="stop"),
            det("off", "p1", upper=9e6, action="hydraulics_off", persistence=3),
        ]
    )
    assert run(bank, 0, velocity=0.2) is Action.INDICATE and bank.name(bank.worst) == "ind"
    assert run(bank, 1, position=0.015) is Action.HOLD and bank.name(bank.worst) == "hold"
    assert run(bank, 2, command=6.0) is Action.STOP and bank.name(bank.worst) == "stop2"
    assert run(bank, 3, position=0.03) is Action.STOP and bank.name(bank.worst) == "stop"  # first of the tie
    for c in (4, 5):
        assert run(bank, c, p1=9.5e6) is Action.STOP
    assert run(bank, 6, p1=9.5e6) is Action.HYDRAULICS_OFF and bank.name(bank.worst) == "off"
    assert bank.tripped() == ["ind", "hold", "stop", "stop2", "off"]
    assert [e.name for e in bank.take_events()] == ["ind", "hold", "stop2", "stop", "off"]


def test_a_latched_detector_stays_tripped_until_reset_and_trips_again_after_it() -> None:
    bank = DetectorBank([det(action="hold", persistence=2)])
    run(bank, 0, position=0.02)
    assert run(bank, 1, position=0.02) is Action.HOLD
    for c in range(2, 50):
        assert run(bank, c, position=0.0) is Action.HOLD  # back inside: still tripped
    assert bank.reset() is True and bank.reset() is False
    assert run(bank, 50, position=0.0) is Action.NONE
    assert run(bank, 51, position=0.02) is Action.NONE  # after a reset it counts its persistence again
    assert run(bank, 52, position=0.02) is Action.HOLD
    assert [(e.cycle, e.tripped) for e in bank.take_events()] == [(1, True), (52, True)]


def test_an_unlatched_detector_clears_only_back_inside_its_hysteresis() -> None:
    bank = DetectorBank([det(lower=-0.01, upper=0.01, action="stop", latched=False, hysteresis=0.002)])
    assert run(bank, 0, position=0.0105) is Action.STOP
    assert run(bank, 1, position=0.0095) is Action.STOP  # inside, but not by the hysteresis
    assert run(bank, 2, position=0.008) is Action.NONE  # 0.01 - 0.002: clears at the edge of the band
    assert run(bank, 3, position=-0.0101) is Action.STOP  # trips again, on the other bound
    assert run(bank, 4, position=-0.0085) is Action.STOP
    assert run(bank, 5, position=-0.0079) is Action.NONE
    ev = bank.take_events()
    assert [(e.cycle, e.tripped, e.bound) for e in ev] == [
        (0, True, 0.01), (2, False, 0.008), (3, True, -0.01), (5, False, -0.008),
    ]  # fmt: skip
    assert "cleared" in ev[1].reason


def test_without_hysteresis_an_unlatched_detector_clears_as_soon_as_it_is_inside() -> None:
    bank = DetectorBank([det(upper=0.01, action="indicate", latched=False, persistence=3)])
    got = [run(bank, c, position=y) for c, y in enumerate([0.02, 0.02, 0.02, 0.02, 0.01, 0.02, 0.02, 0.02])]
    assert got == [Action.NONE] * 2 + [Action.INDICATE] * 2 + [Action.NONE] * 3 + [Action.INDICATE]


@settings(max_examples=100, deadline=None)
@given(bound=st.floats(-0.04, 0.04), upper=st.booleans())
def test_a_value_on_its_bound_is_inside_and_the_next_float_beyond_trips(bound: float, upper: bool) -> None:
    kw = {"upper": bound} if upper else {"lower": bound}
    bank = DetectorBank([det(**kw)])
    assert run(bank, 0, position=bound) is Action.NONE
    beyond = math.nextafter(bound, math.inf if upper else -math.inf)
    assert run(bank, 1, position=beyond) is Action.INTERLOCK


@pytest.mark.parametrize("signal", SIGNALS)
def test_a_value_that_is_not_a_number_trips_its_detectors(signal: str) -> None:
    bank = DetectorBank([DetectorConfig(name="n", signal=signal, upper=INSIDE[signal] + 1.0, action="stop")])
    assert run(bank, 0, **{signal: math.nan}) is Action.STOP
    (ev,) = bank.take_events()
    assert math.isnan(ev.value) and math.isnan(ev.bound) and "beyond" in ev.reason
    assert f"{signal} nan" in bank.reason(0) and "beyond -inf.." in bank.reason(0)


def test_no_detectors_never_act() -> None:
    bank = DetectorBank()
    assert len(bank) == 0
    assert bank.check(0, math.nan, math.inf, -math.inf, 1e300, math.nan, math.nan, math.nan) is Action.NONE
    assert bank.events == [] and bank.tripped() == []


def test_events_wait_in_a_bounded_list() -> None:
    bank = DetectorBank([det(upper=0.01, action="indicate", latched=False)])
    for c in range(2 * MAX_PENDING):
        run(bank, c, position=0.02 if c % 2 == 0 else 0.0)
    assert len(bank.events) == MAX_PENDING and bank.dropped == MAX_PENDING
    assert len(bank.take_events()) == MAX_PENDING and bank.events == []


def test_the_quiet_path_allocates_nothing() -> None:
    bank = DetectorBank([det(f"d{i}", s, upper=INSIDE[s] + 1.0) for i, s in enumerate(SIGNALS)])
    v = values()
    check = bank.check
    for c in range(1000):
        check(c, *v)
    before = sys.getallocatedblocks()
    for c in range(20_000):
        check(c, *v)
    assert sys.getallocatedblocks() - before < 10


def test_a_signal_without_a_channel_is_refused_by_the_bank_too() -> None:
    force = DetectorConfig.model_construct(name="f", signal="force", upper=1.0, action="stop")
    with pytest.raises(ValueError, match="no channel"):
        DetectorBank([force])


# --- the quiet path against a plain walk of every detector ---------------------------------------------------


class Oracle:
    """The rules of the module's docstring, written plainly: every detector, every cycle."""

    def __init__(self, dets: list[DetectorConfig]) -> None:
        self.dets = dets
        self.count = [0] * len(dets)
        self.tripped = [False] * len(dets)

    def check(self, vals: dict[str, float]) -> tuple[Action, int]:
        worst, which = Action.NONE, -1
        for i, d in enumerate(self.dets):
            x = vals[d.signal]
            lo = -math.inf if d.lower is None else d.lower
            hi = math.inf if d.upper is None else d.upper
            if self.tripped[i]:
                if not d.latched and lo + d.hysteresis <= x <= hi - d.hysteresis:
                    self.tripped[i], self.count[i] = False, 0
            elif lo <= x <= hi:
                self.count[i] = 0
            else:
                self.count[i] += 1
                self.tripped[i] = self.count[i] >= d.persistence
            action = Action[d.action.upper()]
            if self.tripped[i] and action > worst:
                worst, which = action, i
        return worst, which


@st.composite
def detector_sets(draw: st.DrawFn) -> list[DetectorConfig]:
    out = []
    for i in range(draw(st.integers(0, 8))):
        signal = draw(st.sampled_from(["position", "velocity", "command"]))
        a, b = sorted(draw(st.lists(st.integers(-4, 4), min_size=2, max_size=2, unique=True)))
        which = draw(st.sampled_from(["both", "lower", "upper"]))
        latched = draw(st.booleans())
        h = 0.0 if latched or which != "both" and draw(st.booleans()) else draw(st.sampled_from([0.0, 0.25, 0.5]))
        if which == "both" and 2 * h >= b - a:
            h = 0.0
        kw: dict[str, Any] = {"lower": a * 0.01, "upper": b * 0.01}
        if which != "both":
            kw.pop("upper" if which == "lower" else "lower")
        out.append(DetectorConfig(
            name=f"d{i}", signal=signal, action=draw(st.sampled_from(DETECTOR_ACTIONS)), latched=latched,
            persistence=draw(st.integers(1, 4)), hysteresis=h * 0.01, **kw,
        ))  # fmt: skip
    return out


@settings(max_examples=200, deadline=None)
@given(
    dets=detector_sets(),
    steps=st.lists(
        st.tuples(st.integers(-6, 6), st.integers(-6, 6), st.integers(-6, 6), st.booleans()), min_size=1, max_size=40
    ),
)
def test_the_bank_does_what_a_plain_walk_of_every_detector_does(
    dets: list[DetectorConfig], steps: list[tuple[int, int, int, bool]]
) -> None:
    bank, oracle = DetectorBank(dets), Oracle(dets)
    for cycle, (y, v, u, reset) in enumerate(steps):
        if reset and cycle % 7 == 6:
            bank.reset()
            oracle = Oracle(dets)
        vals = {**INSIDE, "position": y * 0.005, "velocity": v * 0.005, "command": u * 0.005}
        got = bank.check(cycle, *(vals[s] for s in SIGNALS))
        want, which = oracle.check(vals)
        assert (got, bank.worst) == (want, which), (cycle, vals)
        assert bank.tripped() == [d.name for d, t in zip(dets, oracle.tripped, strict=True) if t]


# --- a config's detectors are never only checked and then ignored ----------------------------------------------

RUNAWAY = "[[detectors]]\nname = 'runaway'\nsignal = 'velocity'\nlower = -0.2\nupper = 0.2\naction = 'interlock'\n"


def test_the_loop_acts_on_detectors_so_a_config_with_them_starts(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The loop acts on ``[[detectors]]`` (tests/test_detector_actions.py): the start-up gate lets them through,
    and ``hild check-config`` no longer refuses them."""
    cfg_path = tmp_path / "c.toml"
    cfg_path.write_text(RUNAWAY)
    cfg = load_config(cfg_path)
    assert DetectorBank.of(cfg.detectors).name(0) == "runaway"
    assert Daemon.ACTS_ON_DETECTORS is True
    check_loop_acts_on(cfg)
    claim_rig(cfg).release()  # before any bus is opened: nothing refuses it
    assert main(["check-config", str(cfg_path)]) == 0
    assert "does not act on limit detectors" not in capsys.readouterr().err
