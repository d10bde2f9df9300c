"""The power unit's sequence (hild.daemon.hydraulics) on the cycle counter: loop closed before any pressure,
low before high with its dwell, down in order, and every way the unit can fail ends in FAULT with pressure off."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hild.daemon.hydraulics import HIGH_LEVEL, LOW_LEVEL, NO_REQUEST, OFF_LEVEL, Hyd, Hydraulics, UnitState

DWELL, TIMEOUT = 5, 50


class Unit:
    """A power unit that reaches a requested level ``lag`` cycles after it was asked for it."""

    def __init__(self, lag: int = 3) -> None:
        self.lag, self.state, self._asked, self._since = lag, UnitState.OFF, OFF_LEVEL, 0

    def step(self, n: int, level: int) -> int:
        if level != self._asked:
            self._asked, self._since = level, n
        if level >= 0 and n - self._since >= self.lag:
            self.state = (UnitState.OFF, UnitState.LOW, UnitState.HIGH)[level]
        return int(self.state)


def run(h: Hydraulics, unit: Unit, cycles: range, closed: bool = True) -> list[tuple[int, Hyd, int]]:
    out = []
    for n in cycles:
        level = h.step(n, unit.step(n, h.level), True, closed)
        out.append((n, h.state, level))
    return out


def first(trace: list[tuple[int, Hyd, int]], state: Hyd) -> int:
    return next(n for n, s, _ in trace if s is state)


def test_on_closes_the_loop_then_goes_low_then_high_after_the_dwell() -> None:
    h, unit = Hydraulics("managed", DWELL, TIMEOUT), Unit(lag=3)
    assert h.state is Hyd.OFF and not h.closed_loop and h.level == OFF_LEVEL
    assert h.on(0) is None
    assert h.state is Hyd.CLOSING and h.closed_loop and h.level == OFF_LEVEL  # no pressure before the loop holds
    # the loop is not closed yet: nothing is asked for
    assert [lvl for _, _, lvl in run(h, unit, range(0, 10), closed=False)] == [OFF_LEVEL] * 10
    trace = run(h, unit, range(10, 60))
    assert trace[0] == (10, Hyd.TO_LOW, LOW_LEVEL)
    low = first(trace, Hyd.LOW)
    to_high = first(trace, Hyd.TO_HIGH)
    assert to_high - low == DWELL
    assert first(trace, Hyd.HIGH) == to_high + 3 + 1  # the unit's lag, seen on the next cycle
    assert h.may_run and h.may_jog and h.level == HIGH_LEVEL


def test_off_goes_down_through_low_and_opens_the_loop_only_when_the_unit_is_off() -> None:
    h, unit = Hydraulics("managed", DWELL, TIMEOUT), Unit(lag=2)
    h.on(0)
    run(h, unit, range(0, 40))
    assert h.state is Hyd.HIGH
    assert h.off(40) is None and h.state is Hyd.TO_OFF and h.level == LOW_LEVEL and h.closed_loop
    trace = run(h, unit, range(40, 80))
    levels = [lvl for _, _, lvl in trace]
    off_at = levels.index(OFF_LEVEL)
    # low for the dwell once the unit reports low, then off; closed loop until the unit says off
    assert off_at >= 2 + DWELL and all(lvl == LOW_LEVEL for lvl in levels[:off_at])
    opened = first(trace, Hyd.OFF)
    assert opened > 40 + off_at and all(s is Hyd.TO_OFF for n, s, _ in trace if n < opened)
    assert not h.closed_loop and not h.may_jog


@pytest.mark.parametrize(
    ("fault_at", "unit_state", "fresh", "reason"),
    [
        ("HIGH", UnitState.FAULT, True, "the power unit reports a fault"),
        ("HIGH", UnitState.HIGH, False, "the power unit's status is stale"),
        ("HIGH", UnitState.LOW, True, "high pressure lost: the power unit reports LOW"),
        ("LOW", UnitState.OFF, True, "low pressure lost: the power unit reports OFF"),
    ],
)
def test_a_failing_unit_ends_in_fault_with_pressure_off(
    fault_at: str, unit_state: UnitState, fresh: bool, reason: str
) -> None:
    h, unit = Hydraulics("managed", 1000 if fault_at == "LOW" else DWELL, 10_000), Unit()
    h.on(0)
    n = 0
    while h.state is not Hyd[fault_at]:
        n += 1
        h.step(n, unit.step(n, h.level), True, True)
        assert n < 100
    assert h.step(n + 1, int(unit_state), fresh, True) == OFF_LEVEL
    assert h.state is Hyd.FAULT and h.fault_reason == reason and not h.closed_loop
    assert h.on(n + 2) == f"hydraulics faulted ({reason}): reset first"
    assert h.reset(n + 2) is None and h.state is Hyd.OFF and h.fault_reason == ""


def test_each_transition_is_bounded() -> None:
    h = Hydraulics("managed", DWELL, TIMEOUT)
    h.on(0)
    for n in range(TIMEOUT):  # the loop never closes
        h.step(n, int(UnitState.OFF), True, False)
    assert h.state is Hyd.CLOSING
    h.step(TIMEOUT, int(UnitState.OFF), True, False)
    assert h.state is Hyd.FAULT and h.fault_reason.startswith("CLOSING took longer than 50 cycles")
    h.reset(100)
    h.on(100)
    for n in range(100, 100 + TIMEOUT + 1):  # closed, but the unit never reaches low
        h.step(n, int(UnitState.STARTING), True, True)
    assert h.state is Hyd.FAULT and "TO_LOW took longer than 50 cycles (the unit reports STARTING)" in h.fault_reason


def test_low_stops_at_low_and_high_goes_on_from_there() -> None:
    h, unit = Hydraulics("managed", DWELL, TIMEOUT), Unit()
    assert h.low(0) is None
    run(h, unit, range(0, 40))
    assert h.state is Hyd.LOW and h.may_jog and not h.may_run
    assert h.high(40) is None
    run(h, unit, range(40, 80))
    assert h.state is Hyd.HIGH
    assert h.low(80) is None and h.state is Hyd.TO_LOW and h.level == LOW_LEVEL
    run(h, unit, range(80, 100))
    assert h.state is Hyd.LOW


def test_low_goes_on_to_high_only_while_the_loop_holds_closed() -> None:
    """At low, the dwell over: a loop opened by a trip (the supervisor's FAULT, valve null) keeps it at low; the
    way up goes on once the loop holds closed again."""
    h, unit = Hydraulics("managed", DWELL, TIMEOUT), Unit()
    h.on(0)
    run(h, unit, range(0, 8))
    assert h.state is Hyd.LOW
    trace = run(h, unit, range(8, 8 + 4 * DWELL), closed=False)
    assert {(s, lvl) for _, s, lvl in trace} == {(Hyd.LOW, LOW_LEVEL)}
    run(h, unit, range(8 + 4 * DWELL, 8 + 4 * DWELL + 1))
    assert h.state is Hyd.TO_HIGH and h.level == HIGH_LEVEL


def test_off_on_the_way_down_to_low_waits_for_low_and_its_dwell_before_off() -> None:
    """``low`` from high, then ``off`` before the unit got down to low: the order is still high, low for the
    dwell once the unit reports low, then off (not off while the unit is still coming down from high)."""
    h, unit = Hydraulics("managed", DWELL, TIMEOUT), Unit(lag=2)
    h.on(0)
    run(h, unit, range(0, 40))
    assert h.state is Hyd.HIGH
    unit.lag = 4 * DWELL  # the supply falls slowly
    assert h.low(40) is None and h.state is Hyd.TO_LOW
    run(h, unit, range(40, 42))
    assert h.off(42) is None and h.state is Hyd.TO_OFF and h.level == LOW_LEVEL
    trace = [(n, h.step(n, unit.step(n, h.level), True, True), unit.state) for n in range(42, 42 + 8 * DWELL)]
    off_at = next(n for n, lvl, _ in trace if lvl == OFF_LEVEL)
    low_at = next((n for n, _, u in trace if u == UnitState.LOW), None)
    assert low_at is not None and off_at >= low_at + DWELL, (low_at, off_at)
    # on the way up to low (below it), off goes straight down as before
    h2, unit2 = Hydraulics("managed", 0, TIMEOUT), Unit(lag=10)
    h2.on(0)
    run(h2, unit2, range(0, 3))
    assert h2.state is Hyd.TO_LOW and h2.off(3) is None and h2.level == OFF_LEVEL


def test_manual_mode_holds_closed_loop_from_the_operators_word_and_requests_nothing() -> None:
    h = Hydraulics("manual", DWELL, TIMEOUT)
    assert h.level == NO_REQUEST and h.state is Hyd.OFF
    assert h.on(0) is None and h.state is Hyd.CLOSING
    assert h.step(1, int(UnitState.FAULT), False, True) == NO_REQUEST  # the unit is not on the bus
    assert h.state is Hyd.HIGH and h.may_run
    assert h.low(2) == "hydraulics.mode = 'manual': low and high are set at the power unit"
    assert h.off(3) is None and h.state is Hyd.OFF and not h.closed_loop


def test_always_mode_is_on_from_the_start_and_refuses_the_commands() -> None:
    h = Hydraulics("always", DWELL, TIMEOUT)
    assert h.state is Hyd.HIGH and h.may_run and h.level == NO_REQUEST
    assert not h.closed_loop  # the loop is not forced closed: READY stays open-loop with the valve null
    for cmd in (h.on, h.off, h.low):
        assert cmd(0) == "hydraulics.mode = 'always': the supply is not switched by this daemon"
    h.trip(0, "e-stop")
    assert h.state is Hyd.HIGH


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (("pump", 1, 1), "hydraulics.mode = 'pump': expected one of always, manual, managed"),
        (("managed", -1, 1), "hydraulics low dwell = -1 cycles: expected an integer >= 0"),
        (("managed", 1, 0), "hydraulics timeout = 0 cycles: expected an integer >= 1"),
        (("managed", 1.5, 1), "hydraulics low dwell = 1.5 cycles: expected an integer >= 0"),
    ],
)
def test_bad_construction_is_refused_naming_the_value(args: tuple[object, ...], message: str) -> None:
    with pytest.raises(ValueError, match="^" + message.replace("(", r"\(").replace(")", r"\)") + "$"):
        Hydraulics(*args)  # type: ignore[arg-type]


COMMANDS = ("on", "off", "low", "high", "reset", "trip")


@settings(max_examples=200, deadline=None)
@given(
    mode=st.sampled_from(("manual", "managed")),
    events=st.lists(
        st.tuples(
            st.sampled_from((None, *COMMANDS)),
            st.sampled_from([int(s) for s in UnitState] + [7, -1]),
            st.booleans(),
            st.booleans(),
        ),
        max_size=120,
    ),
)
def test_pressure_is_never_asked_for_with_the_loop_open(
    mode: str, events: list[tuple[str | None, int, bool, bool]]
) -> None:
    """Whatever the operator says and the unit reports: a level above off is requested only in a state that
    holds the loop closed, after the loop said it was closed; high only after low was reported; FAULT is off."""
    h = Hydraulics(mode, 3, 20)
    closed_since_up = False
    low_seen = False
    for n, (cmd, unit, fresh, closed) in enumerate(events):
        if cmd == "trip":
            h.trip(n, "tripped")
        elif cmd is not None:
            reply = getattr(h, cmd)(n)
            assert reply is None or isinstance(reply, str)
        if h.state in (Hyd.OFF, Hyd.FAULT, Hyd.CLOSING):
            closed_since_up = low_seen = False
        level = h.step(n, unit, fresh, closed)
        closed_since_up = closed_since_up or (closed and h.state is not Hyd.CLOSING)
        low_seen = low_seen or h.state is Hyd.LOW
        if level in (LOW_LEVEL, HIGH_LEVEL):
            assert h.closed_loop and closed_since_up
        if level == HIGH_LEVEL:
            assert low_seen
        if h.state is Hyd.FAULT:
            assert level in (OFF_LEVEL, NO_REQUEST) and not h.closed_loop and h.fault_reason
        assert h.may_run == (h.state is Hyd.HIGH)
        if mode == "manual":
            assert level == NO_REQUEST


@pytest.mark.parametrize(
    ("table", "message"),
    [
        ({"mode": "pump"}, "hydraulics.mode = 'pump': expected string one of 'always', 'manual', 'managed'"),
        ({"mode": ["managed"]}, "hydraulics.mode = ['managed']: expected string one of"),
        ({"low_dwell": float("nan")}, "hydraulics.low_dwell = nan: out of range, expected number in [0, 600] [s]"),
        ({"low_dwell": float("inf")}, "hydraulics.low_dwell = inf: out of range"),
        ({"low_dwell": "2"}, "hydraulics.low_dwell = '2': expected number in [0, 600] [s]"),
        ({"low_dwell": {"a": {"b": 1}}}, "hydraulics.low_dwell = {'a': {'b': 1}}: expected number"),
        ({"transition_timeout": 1e300}, "hydraulics.transition_timeout = 1e+300: out of range"),
        ({"transition_timeout": 0}, "hydraulics.transition_timeout = 0: out of range, expected number in [0.01, 600]"),
        ({"pressure": 1}, "unknown key 'hydraulics.pressure' (known keys here: low_dwell, mode, status_timeout, transition_timeout)"),
        ({"mode": "managed", "x" * 10_000: 1}, "unknown key 'hydraulics.xxxx"),
    ],
)
def test_a_bad_hydraulics_table_is_refused_naming_the_key(table: dict[str, object], message: str) -> None:
    from hild.daemon.config import config_from_dict
    from hild.errors import ConfigError

    with pytest.raises(ConfigError) as err:
        config_from_dict({"hydraulics": table})
    assert message in str(err.value)
    assert len(str(err.value)) < 2000


def test_hydraulics_in_cycles_and_refused_at_start_until_the_loop_sequences_them(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    from hild.app.startup import check_loop_acts_on
    from hild.daemon.config import config_from_dict
    from hild.daemon.loop import Daemon
    from hild.errors import ConfigError

    cfg = config_from_dict({"hydraulics": {"mode": "managed", "low_dwell": 1.5, "transition_timeout": 0.25}})
    assert cfg.hydraulics.cycles(1000.0) == (1500, 250)
    assert config_from_dict({}).hydraulics.mode == "always"
    check_loop_acts_on(config_from_dict({}))  # always: today's daemon
    monkeypatch.delattr(Daemon, "SEQUENCES_HYDRAULICS", raising=False)
    with pytest.raises(ConfigError, match="hydraulics.mode = 'managed': this daemon's loop does not sequence"):
        check_loop_acts_on(cfg)
    monkeypatch.setattr(Daemon, "SEQUENCES_HYDRAULICS", True, raising=False)
    check_loop_acts_on(cfg)
