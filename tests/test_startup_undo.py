"""The order ``open_daemon`` opens things in and undoes them in, on every way out: a failure at each stage, an
error in the run, a session that ran. The order is a safety property: the valve's null command is sent (the
driver closed) before the bus goes, nothing holds the bus after the rig's lock is gone, and the ways commands come
in (remote control, the control socket) are closed first. Every opener is replaced by a fake that records."""

from __future__ import annotations

import signal
import sys
import types
from contextlib import nullcontext
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import pytest

from drivers.errors import DriverInitError
from hild.app import startup
from hild.errors import HildError
from hild.host.signals import FatalSignal

#: What is opened, in order ("bus" opens the driver and the embedded emulator's bus together; "body" is the run).
OPENING = (
    "claim", "control", "bus", "host", "realtime", "daemon", "recorder", "plane", "control.start", "telemetry",
    "remote", "thread", "thread.start", "body",
)  # fmt: skip
#: What is undone, in order, and the stage whose success opened it.
UNDOING = (
    ("remote", "remote"),
    ("control", "control"),
    ("recorder", "recorder"),
    ("thread", "thread"),
    ("realtime", "realtime"),
    ("driver", "bus"),
    ("emu_bus", "bus"),
    ("telemetry", "telemetry"),
    ("worker", "plane"),
    ("lock", "claim"),
)


class Boom(Exception):
    pass


class Rig:
    def __init__(self, monkeypatch: pytest.MonkeyPatch, fail: str | None = None, error: type = Boom) -> None:
        self.events: list[str] = []
        self.fail, self.error = fail, error
        self.broken: set[str] = set()  # undo steps that raise
        rig = self

        def step(name: str, value: Any = None) -> Any:
            if name == rig.fail:
                raise rig.error(name)
            rig.events.append(name)
            return value

        def undo(name: str) -> None:
            rig.events.append(f"undo {name}")
            if name in rig.broken:
                raise Boom(f"undo {name}")

        closer = type("Closer", (), {})

        def thing(name: str, **attrs: Any) -> Any:
            obj = closer()
            obj.close = obj.release = obj.shutdown = obj.stop = lambda: undo(name)
            obj.__dict__.update(attrs)
            return obj

        class Control:
            def __init__(self, path: Path) -> None:
                step("control")
                self.plane = None

            def start(self) -> None:
                step("control.start")

            def publish(self, *a: Any) -> None:
                pass

            def close(self) -> None:
                undo("control")

        class Daemon:
            def __init__(self, *a: Any, **kw: Any) -> None:
                step("daemon")
                self.operation = SimpleNamespace(armed=None)
                self.operator = SimpleNamespace(checker=object(), resumer=None, listeners=[])
                self.transducers = SimpleNamespace(record=[])
                self.ring = None

            def run(self) -> Any:  # a fatal signal (the command line's guard) before the loop's own try began
                raise FatalSignal(signal.SIGTERM)

        class Thread:
            def __init__(self, emulator: Any) -> None:
                step("thread")

            def start(self) -> None:
                step("thread.start")

            def stop(self) -> None:
                undo("thread")

        def open_embedded(cfg: Any, r: Any, clock: Any) -> tuple[Any, ...]:
            step("bus")
            return thing("driver"), SimpleNamespace(), thing("emu_bus"), None

        def undo_realtime(setup: Any) -> None:
            if setup is not None:
                undo("realtime")

        mp = monkeypatch
        mp.setattr(startup, "checked_runs_dir", lambda cfg, runs: Path(runs))
        mp.setattr(startup, "claim_rig", lambda cfg: step("claim", thing("lock", records=None)))
        mp.setattr(startup, "ControlSocket", Control)
        mp.setattr(startup, "open_embedded", open_embedded)
        mp.setattr(startup.runtime, "host_report", lambda: step("host", object()))
        mp.setattr(startup.runtime, "realtime", lambda cfg: step("realtime", object()))
        mp.setattr(startup.runtime, "undo_realtime", undo_realtime)
        mp.setattr(startup.runtime, "wait_strategy", lambda cfg, setup: None)
        mp.setattr(startup, "Daemon", Daemon)
        mp.setattr(startup, "RunRecorder", lambda cfg, ring, path, calibrations: step("recorder", thing("recorder")))
        mp.setattr(startup, "control_plane", lambda daemon: step("plane", object()))
        mp.setattr(startup, "_publisher", lambda session, **kw: step("telemetry", thing("telemetry")))
        mp.setattr(startup, "off_loop_cpus", lambda setup: nullcontext())
        remote = types.ModuleType("hild.daemon.remote")
        remote.open_remote_control = lambda *a, **kw: step("remote", thing("remote"))  # type: ignore[attr-defined]
        mp.setitem(sys.modules, "hild.daemon.remote", remote)
        runner = types.ModuleType("sim_target.runner")
        runner.EmulatorThread = Thread  # type: ignore[attr-defined]
        mp.setitem(sys.modules, "sim_target.runner", runner)
        programs = types.ModuleType("hild.app.programs")
        programs.close_worker = lambda: undo("worker")  # type: ignore[attr-defined]
        mp.setitem(sys.modules, "hild.app.programs", programs)

    def open(self, ran: bool = False, run: bool = False, wait_subscriber_s: float = 0.0) -> None:
        cfg = SimpleNamespace(
            rig=SimpleNamespace(runs_dir="runs", name="rig1"),
            sim=SimpleNamespace(emulator="thread"),
            remote=SimpleNamespace(enabled=True),
            telemetry=SimpleNamespace(enabled=True),
            can=SimpleNamespace(interface="virtual", channel="vcan9"),
        )
        with startup.open_daemon(
            cfg,  # type: ignore[arg-type]
            rig=SimpleNamespace(can_log=None),  # type: ignore[arg-type]
            telemetry=True,
            wait_subscriber_s=wait_subscriber_s,
            ctl_socket=Path("rig.sock"),
            install_signals=False,
        ) as session:
            if self.fail == "body":
                raise Boom("body")
            if run:
                session.run()
            session.ran = ran
            self.events.append("body")


def test_a_clean_run_opens_in_order_and_undoes_in_order(monkeypatch: pytest.MonkeyPatch) -> None:
    rig = Rig(monkeypatch)
    rig.open()
    assert rig.events == [*OPENING, *(f"undo {name}" for name, _ in UNDOING)]


@pytest.mark.parametrize("stage", OPENING)
def test_a_failure_at_each_stage_undoes_what_was_opened_in_order(stage: str, monkeypatch: pytest.MonkeyPatch) -> None:
    rig = Rig(monkeypatch, fail=stage)
    with pytest.raises(Boom, match=stage):
        rig.open()
    opened = OPENING[: OPENING.index(stage)]
    assert rig.events == [*opened, *(f"undo {name}" for name, by in UNDOING if by in opened)]


def test_a_driver_whose_daemon_ran_is_closed_again_before_the_bus(monkeypatch: pytest.MonkeyPatch) -> None:
    rig = Rig(monkeypatch)
    rig.open(ran=True)  # the daemon closed its driver at the end of its run: closing it again is a no-op
    assert rig.events == [*OPENING, *(f"undo {name}" for name, _ in UNDOING)]  # (test_driver: close idempotent)


def test_a_fatal_signal_before_the_daemon_s_own_try_still_closes_its_driver_before_the_bus(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """``Session.run`` marks the session run before ``Daemon.run`` is in the ``try`` that nulls the valve: a
    signal landing there must not leave the driver open (its close sends the null command, then the bus goes)."""
    rig = Rig(monkeypatch)
    with pytest.raises(FatalSignal):
        rig.open(run=True)
    assert rig.events == [*OPENING[:-1], *(f"undo {name}" for name, _ in UNDOING)]


def test_a_signal_while_waiting_for_a_subscriber_closes_the_telemetry_session_too(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """``hild sim --telemetry --wait-subscriber S`` interrupted (Ctrl-C) while it waits: the Zenoh session it
    opened (its port, its threads) is closed with the rest, as after any later step that fails."""
    rig = Rig(monkeypatch)

    def interrupted(publisher: Any, timeout_s: float) -> bool:
        rig.events.append("wait")
        raise FatalSignal(signal.SIGINT)

    monkeypatch.setattr(startup.runtime, "wait_for_subscriber", interrupted)
    with pytest.raises(FatalSignal):
        rig.open(wait_subscriber_s=5.0)
    opened = OPENING[: OPENING.index("telemetry") + 1]
    assert rig.events == [*opened, "wait", *(f"undo {name}" for name, by in UNDOING if by in opened)]


def test_a_bus_that_cannot_be_opened_is_a_hild_error_after_the_socket_and_lock_are_let_go(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    rig = Rig(monkeypatch, fail="bus", error=DriverInitError)
    with pytest.raises(HildError, match=r"cannot open CAN virtual:vcan9: bus") as err:
        rig.open()
    assert isinstance(err.value.__cause__, DriverInitError)
    assert rig.events == ["claim", "control", "undo control", "undo lock"]


@pytest.mark.parametrize("broken", [name for name, _ in UNDOING[:-1]])
def test_an_undo_step_that_raises_does_not_skip_the_rest(broken: str, monkeypatch: pytest.MonkeyPatch) -> None:
    rig = Rig(monkeypatch)
    rig.broken.add(broken)  # the valve is still nulled, the bus shut and the lock let go, in the same order
    with pytest.raises(Boom, match=f"undo {broken}"):
        rig.open()
    assert rig.events == [*OPENING, *(f"undo {name}" for name, _ in UNDOING)]
