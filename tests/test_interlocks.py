"""The e-stop chain and guard (hild.daemon.interlocks): open, stale or bad counts as open; the config's table."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from hild.daemon.interlocks import Interlock, Interlocks

MS = 1_000_000
TIMEOUT = 50 * MS


@pytest.mark.parametrize(
    ("valid", "age_ns", "estop", "guard", "expected", "reason"),
    [
        (True, 10 * MS, 1, 1, Interlock.NONE, ""),
        (True, 10 * MS, 0, 1, Interlock.ESTOP, "the e-stop chain is open (RIG_IO IO_EStop = 0)"),
        (True, TIMEOUT + 1, 1, 1, Interlock.ESTOP, "the e-stop chain is not known closed"),
        (False, 0, 1, 1, Interlock.ESTOP, "the e-stop chain is not known closed"),
        (True, TIMEOUT, 1, 1, Interlock.NONE, ""),  # the bound itself is still fresh
        (True, 10 * MS, 1, 0, Interlock.GUARD_OPEN, "the guard is open (RIG_IO IO_Guard = 0)"),
        (True, 10 * MS, 0, 0, Interlock.ESTOP, "the e-stop chain is open"),  # the worse of the two
    ],
)
def test_each_input_state(valid: bool, age_ns: int, estop: int, guard: int, expected: Interlock, reason: str) -> None:
    il = Interlocks(True, "hold", TIMEOUT)
    assert il.check(valid, age_ns, estop, guard) is expected
    assert il.reason.startswith(reason)


def test_what_each_level_refuses_and_holds() -> None:
    il = Interlocks(True, "refuse_start", TIMEOUT)
    assert il.refuses_motion(il.check(True, 0, 1, 1)) is None
    level = il.check(True, 0, 1, 0)
    assert il.refuses_motion(level) == (
        "guard: the guard is open (RIG_IO IO_Guard = 0) (interlocks.guard = 'refuse_start')"
    )
    assert not il.holds(level)  # refuse_start does not hold a running program
    assert Interlocks(True, "hold", TIMEOUT).holds(level)
    assert il.refuses_motion(il.check(True, 0, 0, 1)) == "e-stop: the e-stop chain is open (RIG_IO IO_EStop = 0)"


def test_nothing_watched_is_nothing_acted_on() -> None:
    il = Interlocks(False, "ignore", TIMEOUT)
    assert not il.watched
    assert il.check(False, 10**18, 0, 0) is Interlock.NONE
    assert Interlocks(False, "hold", TIMEOUT).check(False, 0, 0, 0) is Interlock.GUARD_OPEN  # guard only


@given(valid=st.booleans(), age=st.integers(0, 10**12), estop=st.integers(-5, 20), guard=st.integers(-5, 20))
def test_the_chain_is_closed_only_when_a_fresh_valid_frame_says_exactly_closed(
    valid: bool, age: int, estop: int, guard: int
) -> None:
    level = Interlocks(True, "ignore", TIMEOUT).check(valid, age, estop, guard)
    assert (level is Interlock.NONE) == (valid and age <= TIMEOUT and estop == 1)


@pytest.mark.parametrize(
    ("args", "message"),
    [
        ((True, "open", TIMEOUT), "interlocks.guard = 'open': expected one of ignore, refuse_start, hold"),
        ((True, "hold", 0), "interlocks io timeout = 0 ns: expected an integer > 0"),
        ((True, "hold", 0.5), "interlocks io timeout = 0.5 ns: expected an integer > 0"),
    ],
)
def test_bad_construction(args: tuple[object, ...], message: str) -> None:
    with pytest.raises(ValueError) as err:
        Interlocks(*args)  # type: ignore[arg-type]
    assert str(err.value) == message


@pytest.mark.parametrize(
    ("table", "message"),
    [
        ({"estop": "yes"}, "interlocks.estop = 'yes': expected"),
        ({"estop": 1}, "interlocks.estop = 1: expected"),
        ({"guard": "open"}, "interlocks.guard = 'open': expected string one of 'ignore', 'refuse_start', 'hold'"),
        ({"guard": None}, "interlocks.guard = None: expected"),
        ({"io_timeout": float("nan")}, "interlocks.io_timeout = nan: out of range, expected number in [0.005, 1] [s]"),
        ({"io_timeout": -1.0}, "interlocks.io_timeout = -1.0: out of range"),
        ({"io_timeout": [0.1] * 100_000}, "characters)"),  # the value cut in the message
        ({"chain": True}, "unknown key 'interlocks.chain' (known keys here: estop, guard, io_timeout)"),
    ],
)
def test_a_bad_interlocks_table_is_refused_naming_the_key(table: dict[str, object], message: str) -> None:
    from hild.daemon.config import config_from_dict
    from hild.errors import ConfigError

    with pytest.raises(ConfigError) as err:
        config_from_dict({"interlocks": table})
    assert message in str(err.value) and len(str(err.value)) < 2000


def test_interlocks_are_refused_at_start_until_the_loop_acts_on_them(monkeypatch: pytest.MonkeyPatch) -> None:
    from hild.app.startup import check_loop_acts_on
    from hild.daemon.config import config_from_dict
    from hild.daemon.loop import Daemon
    from hild.errors import ConfigError

    cfg = config_from_dict({"interlocks": {"estop": True, "guard": "hold", "io_timeout": 0.03}})
    assert (cfg.interlocks.estop, cfg.interlocks.guard, cfg.interlocks.io_timeout) == (True, "hold", 0.03)
    monkeypatch.delattr(Daemon, "ACTS_ON_INTERLOCKS", raising=False)
    with pytest.raises(ConfigError, match="interlocks.estop = true, interlocks.guard = 'hold': this daemon's loop"):
        check_loop_acts_on(cfg)
    check_loop_acts_on(config_from_dict({}))
    monkeypatch.setattr(Daemon, "ACTS_ON_INTERLOCKS", True, raising=False)
    check_loop_acts_on(cfg)
