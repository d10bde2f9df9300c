"""Run the daemon against the embedded emulator on a fake clock: fast, deterministic, no wall-time sleeps."""

from __future__ import annotations

import itertools
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import can
import numpy as np

from drivers.can_driver import CanDriver
from drivers.codec import Protocol
from hild.daemon.commands import Command, Mailbox, Request
from hild.daemon.config import DaemonConfig, load_config
from hild.daemon.loop import Daemon, RunReport
from hild.daemon.supervisor import State
from hild.model.scenario import FaultSpec, Scenario, load_scenario
from hild.telemetry.schema import rows_to_array
from sim_target.emulator import Emulator
from tests.fakeclock import FakeClock, stamped_bus

_channels = itertools.count()


@dataclass
class SimRun:
    cfg: DaemonConfig
    daemon: Daemon
    report: RunReport
    rows: np.ndarray
    #: every VALVE_COMMAND frame on the bus, (command V, enable, rearm), or None: not captured (no ``spy``)
    captured: list[tuple[float, int, int]] | None
    emulator: Emulator

    @property
    def commands(self) -> list[tuple[float, int, int]]:
        """The command frames of the run; a run without the spy has none to give, and says so (never an empty
        list, over which an ``all(...)`` would hold of frames nobody saw)."""
        assert self.captured is not None, "no command frame was captured: run_sim(..., spy=True) keeps them"
        return self.captured

    def first_row(self, cond: np.ndarray) -> int:
        idx = np.flatnonzero(cond)
        return int(self.rows["cycle"][idx[0]]) if idx.size else -1


def sim_config(**sections: dict[str, Any]) -> DaemonConfig:
    """The shipped sim config with overrides (section -> key -> value) and a channel of its own."""
    overrides: dict[str, dict[str, Any]] = {
        "can": {"channel": f"test-daemon-{next(_channels)}"},
        "realtime": {"sched_fifo": False, "mlockall": False},
    }
    for k, v in sections.items():
        overrides.setdefault(k, {}).update(v)
    return load_config("sim", overrides)


def run_sim(
    cfg: DaemonConfig,
    faults: tuple[FaultSpec, ...] = (),
    scenario: Scenario | None = None,
    on_cycle: Callable[[Daemon, int], None] | None = None,
    seed: int = 1,
    telemetry: Callable[[Daemon, FakeClock], Any] | None = None,
    mailbox: Mailbox | None = None,
    stop_when_done: bool = False,
    armed: Any = None,
    today: Callable[[], Any] | None = None,
    spy: bool = False,
    wait: str | None = "sleep",
) -> SimRun:
    """Run the daemon in lock-step with the emulator on a fake clock; with ``spy``, capture every command frame
    on the bus (``commands``).

    ``telemetry(daemon, clock)`` makes the publisher the loop services (on the fake clock), if given. The spy
    is a bus of its own on the channel, and python-can's virtual bus copies every frame sent to each other bus
    on it: some 15-20 % of a simulated cycle's CPU, for the tests that look at the frames alone. Without it
    ``commands`` refuses (an AssertionError), not an empty list. The spy's queue holds a million frames, some
    250 s of the bus: a longer run would fill it and fail the daemon's sends. ``wait``: the loop's wake-up
    strategy; a plain sleep lands on the fake clock's deadline, where sleep+spin (the config's ``auto``, ``None``
    here) reads the fake clock some 100 times a cycle for its last 200 us, a fifth of a simulated cycle's CPU."""
    protocol = Protocol.load(cfg.can.dbc)
    sc = scenario if scenario is not None else load_scenario(cfg.sim.scenario)
    if faults:
        sc = sc.with_overrides(faults=tuple(faults))
    clock = FakeClock(read_cost_ns=2_000, keep_sleeps=False)
    # Frames are stamped on the fake clock as they are sent (stamped_bus), and the driver reads that clock as
    # its receive clock: queue lags are measured on the simulated time.
    emu_bus = stamped_bus(lambda: clock.now, channel=cfg.can.channel, rx_queue_size=4096)
    # No can_filters here: python-can filters in software and recv(timeout=0) gives up at the first frame
    # that does not match, so a filtered virtual bus cannot be drained without blocking.
    spy_bus = (
        can.Bus(interface="virtual", channel=cfg.can.channel, ignore_config=True, rx_queue_size=1_000_000)
        if spy
        else None
    )
    emulator = Emulator(sc, emu_bus, protocol, seed=seed)
    driver = CanDriver(cfg.can, protocol, rx_clock=lambda: clock.now * 1e-9)
    driver.open()
    daemon = Daemon(
        cfg,
        driver,
        plant=emulator,
        clock=clock,
        sleep=clock.sleep,
        install_signals=False,
        mailbox=mailbox,
        stop_when_done=stop_when_done,
        today=today,
        wait=wait,
    )
    if armed is not None:  # the program autostart runs (hild sim --program)
        daemon.motion.armed = armed
    if telemetry is not None:
        daemon.telemetry = telemetry(daemon, clock)
    if on_cycle is not None:
        step = emulator.step

        def stepped(now_ns: int) -> None:
            on_cycle(daemon, now_ns)
            step(now_ns)

        emulator.step = stepped  # type: ignore[method-assign]
    try:
        report = daemon.run()
    finally:
        emu_bus.shutdown()
    codec = protocol["VALVE_COMMAND"]
    commands: list[tuple[float, int, int]] | None = None if spy_bus is None else []
    while spy_bus is not None and commands is not None and (msg := spy_bus.recv(timeout=0)) is not None:
        if msg.is_error_frame or msg.arbitration_id != codec.frame_id:  # CAN_ERR_RESTARTED is 0x100 too
            continue
        _, _, values = codec.unpack(bytes(msg.data))
        commands.append((float(values[0]), int(values[1]), int(values[2])))
    if spy_bus is not None:
        spy_bus.shutdown()
    _, data, _ = daemon.ring.reader(from_start=True).take()
    return SimRun(cfg, daemon, report, rows_to_array(data), commands, emulator)


#: How long :func:`run_latched` lets a run stay in the FAULT it came up in (twice the 0.5 s of control its tests ask).
LATCHED_HOLD_S = 1.0


def run_latched(cfg: DaemonConfig, **kwargs: Any) -> SimRun:
    """:func:`run_sim` of a start that comes up latched (FAULT from INIT, never ACTIVE), stopped after
    :data:`LATCHED_HOLD_S` of FAULT. Left alone it would run 10 s past its ``loop.duration`` (``Operator.bounds``:
    the time an operator has to reset it), 10 000 cycles of the same FAULT with no mailbox to bring a reset.
    A run that never enters FAULT is not stopped here: it ends as :func:`run_sim`'s would, and its test's
    assertion on the fault says so. ``on_cycle`` in ``kwargs`` is called first, each cycle."""
    kwargs.setdefault("spy", True)  # its tests look at the frames: the valve never enabled
    inner = kwargs.pop("on_cycle", None)
    hold = int(LATCHED_HOLD_S * cfg.loop.rate)
    in_fault = [0]

    def stop_when_held(daemon: Daemon, now_ns: int) -> None:
        if inner is not None:
            inner(daemon, now_ns)
        if daemon.supervisor.state is State.FAULT:
            in_fault[0] += 1
            if in_fault[0] == hold:
                daemon.supervisor.request_stop(f"held latched for {LATCHED_HOLD_S:g} s (the test's end)")

    run = run_sim(cfg, on_cycle=stop_when_held, **kwargs)
    assert run.report.events and run.report.events[0]["to"] == "FAULT", run.report.events  # latched from INIT
    return run


def operator_says(daemon: Daemon, command: Command, argument: Any = None, who: str = "test operator") -> Request:
    """Put a command in the daemon's mailbox from inside the loop's thread (an on_cycle hook): the loop takes
    it on this cycle's rare path; its answer is in the returned request's ``reply`` afterwards."""
    assert daemon.operator.mailbox is not None
    req = Request(command, who, argument, command.value)
    daemon.operator.mailbox._q.append(req)
    return req
