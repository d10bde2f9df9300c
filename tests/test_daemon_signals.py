"""Fatal signals end a daemon process with the valve null first and the documented 128+N, never a traceback.

``hild sim`` runs as a process (the daemon with the embedded emulator on the virtual bus); the test plays
systemd: it waits on the daemon's notifications (no fixed sleeps), signals it while ACTIVE, and reads the
candump log the run writes on its way out.
"""

from __future__ import annotations

import signal
import subprocess
import sys
from pathlib import Path
from typing import Any

import can
import pytest

from drivers.codec import Protocol
from hild.host.signals import CommandGuard, FatalSignal, SignalFlags, StopNow
from tests.conftest import DBC_PATH
from tests.test_daemon_process import NotifyListener, _env


def _last_frame_is_the_null_command(log: Path) -> None:
    proto = Protocol.load(DBC_PATH)
    frames = list(can.LogReader(str(log)))
    command_id = proto["VALVE_COMMAND"].frame_id
    assert frames[-1].arbitration_id == command_id
    status, _, values = proto["VALVE_COMMAND"].unpack(bytes(frames[-1].data))
    assert status == 0 and values[0] == 0.0 and values[1] == 0  # command 0 V, enable off
    enabled = [f for f in frames if f.arbitration_id == command_id and f.data[2] & 1]
    assert len(enabled) > 50  # it was controlling when the signal came


def _taken(spy: can.BusABC) -> list[can.Message]:
    """Every frame ``spy`` received, and the spy shut down."""
    frames = []
    while (msg := spy.recv(timeout=0)) is not None:
        frames.append(msg)
    spy.shutdown()
    return frames


def _valve_commands(proto: Any, frames: list[can.Message]) -> list[tuple[Any, ...]]:
    """The (command V, enable, ...) of each VALVE_COMMAND among ``frames``, in order."""
    command = proto["VALVE_COMMAND"]
    return [command.unpack(bytes(f.data))[2] for f in frames if f.arbitration_id == command.frame_id]


@pytest.mark.parametrize(
    ("signals", "expected"),
    [
        ((signal.SIGABRT,), (128 + signal.SIGABRT,)),
        ((signal.SIGQUIT,), (128 + signal.SIGQUIT,)),
        # The second SIGTERM raises while the loop stops, is held while the valve is nulled, or (after the
        # daemon has let go) is held by the command line's guard until the run's outputs are written.
        ((signal.SIGTERM, signal.SIGTERM), (128 + signal.SIGTERM,)),
    ],
    ids=["SIGABRT", "SIGQUIT", "second-SIGTERM"],
)

def test_a_fatal_signal_nulls_the_valve_and_exits_128_plus_n(
    tmp_path: Path, signals: tuple[signal.Signals, ...], expected: tuple[int, ...]
) -> None:
    notify = NotifyListener(tmp_path / "notify.sock")
    log = tmp_path / "run.log"
    proc = subprocess.Popen(
        [sys.executable, "-m", "hild", "sim", "--duration", "60", "--can-log", str(log)],
        env=_env(NOTIFY_SOCKET=str(notify.path), WATCHDOG_USEC="200000"),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        notify.wait_for("READY=1", 60)
        active = notify.wait_for("STATUS=ACTIVE", 30)
        notify.wait_for("WATCHDOG=1", 10, after=notify.wait_for("WATCHDOG=1", 10, after=active + 1) + 1)
        proc.send_signal(signals[0])
        if len(signals) > 1:
            notify.wait_for("STATUS=STOPPED", 30, after=active + 1)  # the first one is being acted on
            proc.send_signal(signals[1])
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        notify.close()
    assert "Traceback" not in err + out
    _last_frame_is_the_null_command(log)
    if len(signals) > 1 and proc.returncode == -signals[1]:
        # The second signal came after the command line had written the run's outputs, decided its exit code and
        # let go of its guard: the process ends by the signal's own action (a shell and systemd read 128 + n),
        # the valve null and the CAN log whole (its last frame, above). A loaded host can delay the test's send
        # that long.
        return
    assert proc.returncode in expected, err
    name = signal.Signals(proc.returncode - 128).name
    assert err.splitlines()[-1] == f"hild sim: stopped by {name} (valve null, enable off)"


def test_while_the_safe_stop_runs_fatal_and_second_stop_signals_are_held_not_raised() -> None:
    flags = SignalFlags()
    flags._on_stop(signal.SIGTERM, None)
    assert flags.stop and flags.stop_signal == signal.SIGTERM
    with pytest.raises(StopNow):
        flags._on_stop(signal.SIGTERM, None)
    with pytest.raises(FatalSignal) as exc:
        flags._on_fatal(signal.SIGABRT, None)
    assert exc.value.signum == signal.SIGABRT
    flags.hold()
    flags._on_fatal(signal.SIGQUIT, None)
    flags._on_stop(signal.SIGTERM, None)
    flags._on_fatal(signal.SIGABRT, None)
    assert flags.pending == signal.SIGQUIT  # the first one held names the exit code


def test_the_command_guard_raises_before_a_daemon_stops_and_holds_after() -> None:
    guard = CommandGuard().install()
    try:
        with pytest.raises(FatalSignal):
            guard._on_signal(signal.SIGTERM, None)  # start-up unwinds: the driver's close nulls the valve
        SignalFlags().hold()  # a daemon of this process begins its safe stop
        guard._on_signal(signal.SIGTERM, None)
        assert guard.pending == signal.SIGTERM
    finally:
        guard.restore()
    assert signal.getsignal(signal.SIGTERM) != guard._on_signal


def test_a_fatal_signal_while_the_daemons_handlers_go_in_still_nulls_the_valve_and_restores_them(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """A SIGQUIT that lands between two of the daemon's ``signal.signal`` calls (its SIGABRT handler in, the
    command line's guard still on SIGQUIT) raises in the daemon's run before the loop: the safe stop runs all the
    same (null command with enable off, the driver closed: the start-up leaves a driver whose daemon ran to it) and
    the handlers in before the run are back."""
    from drivers.can_driver import CanDriver
    from hild.daemon.loop import Daemon
    from hild.host import signals as host_signals
    from tests.daemon_support import sim_config
    from tests.fakeclock import FakeClock

    cfg = sim_config(loop={"duration": 0.2})
    proto = Protocol.load(cfg.can.dbc)
    clock = FakeClock(read_cost_ns=2_000, keep_sleeps=False)
    spy = can.Bus(interface="virtual", channel=cfg.can.channel, ignore_config=True)
    driver = CanDriver(cfg.can, proto, rx_clock=lambda: clock.now * 1e-9)
    driver.open()
    daemon = Daemon(cfg, driver, clock=clock, sleep=clock.sleep, install_signals=True, wait="sleep")
    guard = CommandGuard().install()  # as the command line runs a daemon
    before = signal.getsignal(signal.SIGTERM)
    real = signal.signal

    def landing(sig: int, handler: Any) -> Any:
        previous = real(sig, handler)
        if sig == signal.SIGABRT:
            signal.getsignal(signal.SIGQUIT)(signal.SIGQUIT, None)  # what the SIGQUIT's handler does when it lands
        return previous

    monkeypatch.setattr(host_signals.signal, "signal", landing)
    try:
        with pytest.raises(FatalSignal, match="SIGQUIT"):
            daemon.run()
    finally:
        monkeypatch.undo()
        after = signal.getsignal(signal.SIGTERM)
        closed = not driver.is_open
        guard.restore()
        frames = _taken(spy)
        if driver.is_open:
            driver.close()
    assert closed  # closed by the daemon's safe stop (its close sends the null command once more)
    commands = _valve_commands(proto, frames)
    assert commands and all(v[0] == 0.0 and v[1] == 0 for v in commands)  # only null commands, enable off
    assert after == before



@pytest.mark.parametrize(
    ("first", "expected"),
    [
        (signal.SIGTERM, StopNow),  # the loop stops at the end of its cycle; the second one raises
        (signal.SIGABRT, FatalSignal),  # raised in the loop, the valve enabled
        (None, RuntimeError),  # the loop fails (an exception, latched as a fault)
    ],
    ids=["after-SIGTERM", "after-SIGABRT", "after-an-exception"],
)
def test_a_signal_landing_as_the_hold_is_taken_still_gets_the_safe_stop(
    first: signal.Signals | None, expected: type[BaseException]
) -> None:
    """One more signal (a SIGTERM after a SIGTERM, a SIGQUIT otherwise) lands at the very start of taking the
    hold, before ``holding`` is set (a Python function's entry is where a pending signal's handler runs): the
    safe stop runs all the same (the null command with enable off last, the driver closed)."""
    from drivers.can_driver import CanDriver
    from hild.daemon.loop import Daemon
    from hild.daemon.supervisor import State
    from hild.model.scenario import load_scenario
    from sim_target.emulator import Emulator
    from tests.daemon_support import sim_config
    from tests.fakeclock import FakeClock, stamped_bus

    cfg = sim_config(loop={"duration": 5.0})
    proto = Protocol.load(cfg.can.dbc)
    clock = FakeClock(read_cost_ns=2_000, keep_sleeps=False)
    emu_bus = stamped_bus(lambda: clock.now, channel=cfg.can.channel, rx_queue_size=4096)
    spy = can.Bus(interface="virtual", channel=cfg.can.channel, ignore_config=True, rx_queue_size=1_000_000)
    emulator = Emulator(load_scenario(cfg.sim.scenario), emu_bus, proto, seed=1)
    driver = CanDriver(cfg.can, proto, rx_clock=lambda: clock.now * 1e-9)
    driver.open()
    daemon = Daemon(cfg, driver, plant=emulator, clock=clock, sleep=clock.sleep, install_signals=False, wait="sleep")
    flags, take_hold = daemon.signals, daemon.signals.hold
    landed: list[int] = []
    active = [0]

    def landing() -> None:
        if not landed:  # one signal, at the first hold taken
            landed.append(1)
            if first == signal.SIGTERM:
                flags._on_stop(signal.SIGTERM, None)
            else:
                flags._on_fatal(signal.SIGQUIT, None)
        take_hold()

    flags.hold = landing  # type: ignore[method-assign]
    step = emulator.step

    def stepped(now_ns: int) -> None:
        if daemon.supervisor.state is State.ACTIVE:
            active[0] += 1
            if active[0] == 200:
                if first == signal.SIGTERM:
                    flags._on_stop(signal.SIGTERM, None)  # stop at the end of this cycle
                elif first is not None:
                    flags._on_fatal(first, None)
                else:
                    raise RuntimeError("a bug in the loop")
        step(now_ns)

    emulator.step = stepped  # type: ignore[method-assign]
    try:
        with pytest.raises((expected, FatalSignal)):
            daemon.run()
    finally:
        closed = not driver.is_open
        emu_bus.shutdown()
        frames = _taken(spy)
        if driver.is_open:
            driver.close()
    assert landed
    commands = _valve_commands(proto, frames)
    assert sum(1 for v in commands if v[1]) > 50  # it was controlling when the signals came
    assert commands[-1][0] == 0.0 and commands[-1][1] == 0  # the last command: 0 V, enable off
    assert closed  # the driver closed by the safe stop (its close sends the null command once more)
