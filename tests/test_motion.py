"""The cycle's motion and the operator's side as objects: re-arming and entry in Motion, the command table's
dispatch, and the program checker a daemon is given (nothing calls up into hild.app)."""

from __future__ import annotations

import math
from types import SimpleNamespace
from typing import Any

import pytest

from hild.daemon.commands import SPECS, Command
from hild.daemon.loop import Daemon
from hild.daemon.motion import REARM_CYCLES, Motion
from hild.daemon.operation import ProgramRun, config_program
from hild.daemon.operator import Operator
from hild.daemon.supervisor import State
from hild.model.trajectories import Sine
from tests.daemon_support import sim_config

PERIOD_NS = 1_000_000


class Controller:
    def __init__(self) -> None:
        self.resets: list[tuple[float, float]] = []
        self.skips: list[int] = []

    def reset(self, y: float, p_l: float) -> None:
        self.resets.append((y, p_l))

    def skip(self, n: int) -> None:
        self.skips.append(n)


def _motion(soft: float = 0.0) -> tuple[Motion, Controller, Any]:
    ctrl, sup = Controller(), SimpleNamespace(state=State.ACTIVE)
    ref = Sine(amplitude=0.002, frequency=1.0, offset=0.001)
    return Motion(ctrl, sup, ref, period_ns=PERIOD_NS, soft=soft), ctrl, sup  # type: ignore[arg-type]


def test_every_entry_into_active_rearms_first_then_enters_where_the_actuator_is() -> None:
    motion, ctrl, _ = _motion()
    now = 5 * PERIOD_NS
    for k in range(REARM_CYCLES):  # the amplifier is asked to re-arm: no reference, nothing controlled
        assert motion.follow(k, now + k * PERIOD_NS, 0.004, 1e5, 0) is None
        assert not motion.controlling
    entry = now + REARM_CYCLES * PERIOD_NS
    ref = motion.follow(REARM_CYCLES, entry, 0.004, 1e5, 0)
    assert ref == pytest.approx((0.001, 0.002 * 2 * math.pi, 0.0, -0.002 * (2 * math.pi) ** 3))  # t = 0 at entry
    assert motion.controlling and motion.t0_ns == entry and motion.entry_y == 0.004
    assert ctrl.resets == [(0.004, 1e5)] and motion.active_from == REARM_CYCLES
    assert motion.follow(REARM_CYCLES + 1, entry + PERIOD_NS, 0.004, 1e5, 2) is not None
    assert ctrl.skips == [2]  # an overrun is told to the controller, not a new entry
    motion.release()  # a cycle outside ACTIVE (READY, a fault): the next ACTIVE re-arms again
    assert not motion.controlling
    again = entry + 10 * PERIOD_NS
    for k in range(REARM_CYCLES):
        assert motion.follow(20 + k, again + k * PERIOD_NS, 0.003, 0.0, 0) is None
    assert motion.follow(30, again + REARM_CYCLES * PERIOD_NS, 0.003, 0.0, 0) is not None
    assert ctrl.resets[-1] == (0.003, 0.0) and motion.t0_ns == again + REARM_CYCLES * PERIOD_NS
    assert motion.active_from == REARM_CYCLES  # the run's first entry, kept for loop.duration


def test_a_started_program_is_entered_with_the_soft_start_and_its_end_is_flagged_for_the_rare_path() -> None:
    motion, _, _ = _motion(soft=0.5)
    program = config_program(Sine(amplitude=0.002, frequency=1.0), home=0.0)
    motion.start(program)
    for k in range(REARM_CYCLES):
        motion.follow(k, k * PERIOD_NS, 0.003, 0.0, 0)
    yd = motion.follow(REARM_CYCLES, REARM_CYCLES * PERIOD_NS, 0.003, 0.0, 0)
    assert yd is not None and yd[0] == pytest.approx(0.003)  # the soft start begins where the actuator is
    assert motion.due  # a program is asked about at once (its first segment's event)
    motion.reached_end(REARM_CYCLES * PERIOD_NS)
    assert not motion.due and motion.end > 0.0 and motion.op_state(State.ACTIVE).value == "RUNNING"
    assert motion.hold(None, 0.1) == "held" and motion.op_state(State.ACTIVE).value == "HELD"
    assert motion.stop(None, 0.2) == "stopping: going home" and motion.stopped
    assert motion.op_state(State.ACTIVE).value == "STOPPING" and motion.op_state(State.READY).value == "READY"


def test_every_command_of_the_table_is_carried_out_by_the_object_its_spec_names() -> None:
    for command, spec in SPECS.items():
        owner, name = (Motion, command.attr) if spec.moves else (Operator, "_" + command.attr)
        assert callable(getattr(owner, name, None)), f"{command.value}: no {owner.__name__}.{name}"
    assert set(SPECS) == set(Command)


def test_hild_ctl_offers_the_commands_of_the_daemons_table() -> None:
    from hild.cli import ctl

    assert ctl.COMMANDS == (*(c.value for c in Command), "watch")


def _daemon(checker: Any = None) -> Daemon:
    m = SimpleNamespace(force=None, position=None, pressure=None, rig_io=None, hpu=None)
    driver = SimpleNamespace(set_rates=lambda *a: None, measurement=m)
    return Daemon(sim_config(), driver, install_signals=False, checker=checker, mailbox=None)  # type: ignore[arg-type]


def test_a_requests_program_is_checked_by_the_checker_the_daemon_was_given_from_the_last_position() -> None:
    asked: list[tuple[str, float]] = []
    run = ProgramRun("demo", config_program(Sine()).reference, source="file")

    def checker(name: str, start: float) -> ProgramRun:
        asked.append((name, start))
        return run

    daemon = _daemon(checker)
    daemon.operator.last_status = {"position": 0.0125}
    assert daemon.operator.validate(Command.LOAD, {"command": "load", "program": "demo"}) is run
    assert asked == [("demo", 0.0125)]
    assert daemon.operator.validate(Command.HOLD, {"command": "hold"}) is None and len(asked) == 1
    with pytest.raises(ValueError, match="checks no programs"):
        _daemon().operator.validate(Command.START, {"command": "start", "program": "demo"})
