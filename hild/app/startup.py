"""One start-up path: a daemon config in, a running daemon out, and everything it opened undone on the way out.

``hild run``, ``hild sim`` and ``hild excite`` all start the daemon here, as python-can's ``can.Bus()`` is the one
place that turns a config into a bus::

    with open_daemon(cfg) as session:                      # hild run: the configured bus
        result = session.run()
    with open_daemon(cfg, rig=EmbeddedRig(scenario)) as s:  # hild sim: the emulator on the virtual bus
        result = s.run()

In order: the instance lock and the control socket (a live daemon on either refused before any bus is touched),
the bus (and in ``hild sim`` the emulator on the other end of the in-process virtual bus), the host
report, the loop thread's real-time set-up, the daemon, telemetry (its threads off the loop's CPUs), the
emulator thread where the config asks for one. On the way out (:class:`contextlib.ExitStack`): remote control
and the control socket close, the run recorder, the emulator stops, the real-time set-up of the calling thread is
undone, the driver is closed (it sends the null command first; a no-op where its daemon closed it), the virtual
bus is shut down, telemetry closes, the program-checking worker ends, and the lock goes last. The daemon itself
nulls the valve on every way out of its run.
"""

from __future__ import annotations

import logging
import os
import time
from collections.abc import Callable, Iterator
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from drivers.base import IODriver
from drivers.errors import DriverError
from hild.app import runtime
from hild.app.programs import RigPrograms
from hild.app.rig import EmbeddedRig, FrameTap, open_embedded
from hild.app.resume import Resumer
from hild.app.runrecord import RunRecorder, checked_runs_dir
from hild.daemon.commands import Mailbox
from hild.daemon.config import DaemonConfig, is_real_bus
from hild.daemon.ctlsocket import ControlPlane, ControlSocket
from hild.daemon.loop import Daemon, RunReport
from hild.daemon.runmetrics import daemon_rows
from hild.errors import ConfigError, HildError
from hild.host.faultfile import errno_name
from hild.host.hostcheck import HostReport
from hild.host.instance import BusLock, InstanceLock
from hild.host.rt import RtSetup, off_loop_cpus
from hild.host.runstate import RigRecords, lock_file_of

if TYPE_CHECKING:
    import numpy as np

    from hild.daemon.operation import ProgramRun
    from hild.daemon.ports import LockstepPlant
    from hild.model.controllers import Controller
    from hild.model.trajectories import Trajectory
    from hild.telemetry.publisher import TelemetryPublisher
    from sim_target.emulator import Emulator

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class RunResult:
    """What a daemon run leaves: its report, every telemetry row of the run, loop timings, the bus counters."""

    report: RunReport
    rows: np.ndarray
    lateness_ns: list[int]
    compute_ns: list[int]
    bus: dict[str, object]
    telemetry: dict[str, object] | None = None
    emulator: dict[str, object] | None = None
    frames_logged: int = 0
    lockstep: bool = False
    wait: str = ""


@dataclass
class Session:
    """An opened daemon with what it runs on; :meth:`run` runs it once."""

    cfg: DaemonConfig
    daemon: Daemon
    driver: IODriver
    setup: RtSetup | None
    host: HostReport | None
    publisher: TelemetryPublisher | None = None
    emulator: Emulator | None = None
    tap: FrameTap | None = None
    can_log: Path | None = None
    ran: bool = field(default=False, init=False)

    def run(self) -> RunResult:
        """Run the daemon until it stops (duration, signal, fault); the valve is null when this returns."""
        if self.ran:
            raise HildError("a daemon session runs once")
        self.ran = True
        try:
            report = self.daemon.run()
        finally:  # the frames up to the null command are the record, on every way out (a fatal signal too)
            frames = self.tap.write(self.can_log, self.cfg.can.channel) if self.tap and self.can_log else 0
        d = self.daemon
        return RunResult(
            report=report,
            rows=daemon_rows(d),
            lateness_ns=d.recorder.lateness(),
            compute_ns=d.recorder.work(),
            bus=self.driver.stats.as_dict(),
            telemetry={"rig": self.cfg.rig.name, **self.publisher.stats()} if self.publisher is not None else None,
            emulator=self.emulator.summary() if self.emulator is not None else None,
            frames_logged=frames,
            lockstep=self.emulator is not None and self.cfg.sim.emulator == "lockstep",
            wait=d.wait_strategy,
        )


@contextmanager
def open_daemon(
    cfg: DaemonConfig,
    *,
    rig: EmbeddedRig | None = None,
    driver: IODriver | None = None,
    plant: LockstepPlant | None = None,
    controller: Controller | None = None,
    reference: Trajectory | None = None,
    telemetry: bool | None = None,
    wait_subscriber_s: float = 0.0,
    clock: Callable[[], int] | None = None,
    sleep: Callable[[float], None] | None = None,
    install_signals: bool = True,
    ctl_socket: Path | None = None,
    stop_when_done: bool = False,
    program: ProgramRun | None = None,
    runs_dir: Path | str | None = None,
) -> Iterator[Session]:
    """Open everything a daemon run needs, yield the :class:`Session`, undo it all on the way out.

    ``rig``: run against the embedded emulator on the virtual bus (``hild sim``); otherwise the config's bus, or
    ``driver`` (opened by the caller) with ``plant`` stepped by the loop (lock-step tests). ``controller`` and
    ``reference`` replace the config's. ``telemetry``: publish (default: the config's ``[telemetry] enabled``);
    asked for explicitly, a session that cannot be opened is a ``HildError``, from the config it is logged and
    the run goes on without. ``clock`` and ``sleep`` replace the loop's (a fake clock runs a lock-step loop as
    fast as it computes). ``ctl_socket``: serve operator commands there (``hild ctl``); ``program``: a checked
    program that runs at the first READY (``hild sim --program``), ``stop_when_done`` ending the run when it is
    back home. ``runs_dir``: record every program run there (default: the config's ``[rig] runs_dir``; empty:
    not recorded; :mod:`hild.app.runrecord`).
    """
    runs = cfg.rig.runs_dir if runs_dir is None else str(runs_dir)
    runs_path = checked_runs_dir(cfg, runs) if runs else None  # before anything is opened: a ConfigError
    emulator = emu_bus = tap = None
    session: Session | None = None
    # Undone in four stacks, each in reverse, on every way out (an undo step that raises does not skip the rest):
    # the ways commands come in (remote control, the control socket); the run recorder (after the loop: the rows
    # of the last run are in the ring still); the emulator thread, the real-time set-up, the driver (null command
    # first) and the virtual bus; telemetry, the checking worker and, last, the rig's lock: nothing holds the bus
    # without it.
    with ExitStack() as claim, ExitStack() as bus, ExitStack() as records, ExitStack() as inputs:
        lock = claim_rig(cfg)  # before any bus is touched: one daemon per rig and bus, its records' space reserved
        claim.callback(lock.release)
        # the control socket held before any bus is touched too: a live daemon on it refused (exit 2)
        control = ControlSocket(ctl_socket) if ctl_socket is not None else None
        if control is not None:
            inputs.callback(control.close)
        try:
            if rig is not None:
                driver, emulator, emu_bus, tap = open_embedded(cfg, rig, clock)
            elif driver is None:
                driver = runtime.open_driver(cfg)
        except DriverError as err:
            raise HildError(f"cannot open CAN {cfg.can.interface}:{cfg.can.channel}: {err}") from err
        if emu_bus is not None:
            bus.callback(emu_bus.shutdown)
        opened: IODriver = driver

        def release_driver() -> None:
            # on every way out, a session that ran too: a signal landing after Session.run marked it run and
            # before the daemon's own try leaves the driver open; closing again is a no-op (IODriver.close)
            opened.close()  # sends the null command before letting go

        bus.callback(release_driver)
        host = runtime.host_report()
        setup = runtime.realtime(cfg)
        bus.callback(runtime.undo_realtime, setup)
        lockstep = emulator is not None and cfg.sim.emulator == "lockstep"
        daemon = Daemon(
            cfg,
            driver,
            plant=emulator if lockstep else plant,
            wait=runtime.wait_strategy(cfg, setup),
            controller=controller,
            reference=reference,
            clock=clock or time.perf_counter_ns,
            sleep=sleep or time.sleep,
            install_signals=install_signals,
            mailbox=Mailbox() if ctl_socket is not None or program is not None or cfg.remote.enabled else None,
            stop_when_done=stop_when_done,
            records=lock.records,
            checker=RigPrograms(cfg),
            armed=program,
        )
        if runs_path is not None:
            with off_loop_cpus(setup):  # its thread encodes and writes the runs' files: not on the loop's CPUs
                recorder = daemon.runs = RunRecorder(cfg, daemon.ring, runs_path, lambda: daemon.transducers.record)
            records.callback(recorder.close)
            daemon.operator.resumer = Resumer(runs_path, daemon.operator.checker or RigPrograms(cfg), cfg.rig.name)
        with off_loop_cpus(setup):  # the checking worker (and each check it forks) inherits the CPUs: not the loop's
            plane = control_plane(daemon) if ctl_socket is not None or cfg.remote.enabled else None
        if plane is not None:
            from hild.app.programs import close_worker

            claim.callback(close_worker)
        if control is not None and plane is not None:
            control.plane = plane
            with off_loop_cpus(setup):  # its threads, as the emulator's and telemetry's, off the loop's CPUs
                control.start()
            daemon.operator.listeners.append(control.publish)
            log.info("operator commands on %s", ctl_socket)
        session = Session(cfg, daemon, driver, setup, host, emulator=emulator, tap=tap, can_log=rig and rig.can_log)
        if telemetry or (telemetry is None and cfg.telemetry.enabled):
            session.publisher = _publisher(session, required=bool(telemetry))
            if session.publisher is not None:  # closed by a daemon that ran; by this after a later step failed
                claim.callback(session.publisher.close)  # after the valve's null command and the bus
                if wait_subscriber_s > 0:
                    runtime.wait_for_subscriber(session.publisher, wait_subscriber_s)
        if cfg.remote.enabled and plane is not None:
            from hild.daemon.remote import open_remote_control

            with off_loop_cpus(setup):  # its own Zenoh session's threads (without telemetry), off the loop's CPUs
                remote = open_remote_control(cfg.remote, cfg.rig.name, plane, telemetry=session.publisher)
            inputs.callback(remote.close)
        if emulator is not None and not lockstep:
            from sim_target.runner import EmulatorThread

            with off_loop_cpus(setup):  # the emulator thread inherits the CPUs: not the loop's
                thread = EmulatorThread(emulator)
                bus.callback(thread.stop)
                thread.start()
        yield session


def control_plane(daemon: Daemon) -> ControlPlane:
    """The control plane of ``daemon`` (local socket and remote control alike), with the worker its program checks
    run in started before the loop runs, not at the first load."""
    from hild.app.programs import start_worker

    start_worker()
    return daemon.operator.plane()


@dataclass
class Claim:
    """What :func:`claim_rig` holds for a daemon: the bus lock, the latch's lock, the rig's records."""

    bus: BusLock | None = None
    latch: InstanceLock | None = None
    records: RigRecords | None = None

    def release(self) -> None:
        """Let go of both locks (idempotent); the records stay on disk."""
        if self.latch is not None:
            self.latch.release()
        if self.bus is not None:
            self.bus.release()


def claim_rig(cfg: DaemonConfig) -> Claim:
    """Refuse to start (``ConfigError``, exit 2, no bus touched, no frame sent) where a fault could not be latched
    or another daemon controls the rig: a rig (socketcan) needs ``safety.fault_file``; a real bus (any interface
    but ``virtual``, whose bus lives inside one process) is locked by interface and channel, whatever the config's
    file or fault file (:class:`hild.host.instance.BusLock`); the latch's directory must take a file, its lock
    must be free, and the latch's and the run file's space is reserved now
    (:meth:`hild.host.runstate.RigRecords.open`), so that a fault latched later needs no new blocks on a full
    disk. Returns what is held until the session ends."""
    check_latch_named(cfg)
    check_loop_acts_on(cfg)
    claim = Claim()
    try:
        if cfg.can.interface != "virtual":
            claim.bus = BusLock(cfg.can.interface, cfg.can.channel, cfg.rig.name).acquire()
        fault_file = cfg.safety.fault_file
        if fault_file:
            records = RigRecords(fault_file)
            lock_path = lock_file_of(fault_file)
            assert lock_path is not None
            _probe_writable(Path(fault_file))
            claim.latch = InstanceLock(lock_path, cfg.rig.name).acquire()
            try:
                records.open()
            except OSError as err:
                raise ConfigError(
                    f"safety.fault_file = {fault_file!r}: cannot reserve the space of the rig's records: "
                    f"{err.filename}: {errno_name(err)}; refusing to start"
                ) from err
            claim.records = records
    except BaseException:
        claim.release()
        raise
    return claim


def check_latch_named(cfg: DaemonConfig) -> None:
    """``ConfigError`` if a rig (a real bus: any interface but virtual) names no ``safety.fault_file``: what
    ``hild check-config`` can tell from the file alone (whether its directory takes a file is for the start on
    the rig itself)."""
    if not cfg.safety.fault_file and is_real_bus(cfg.can.interface):
        raise ConfigError(
            f"{cfg.source}: safety.fault_file is empty: a rig (can.interface = {cfg.can.interface}) must keep its "
            "faults latched across restarts, e.g. /var/lib/hild/<rig>.fault in the unit's StateDirectory"
        )


def check_loop_acts_on(cfg: DaemonConfig) -> None:
    """``ConfigError`` if the config asks for station behaviour the loop does not have: ``[hydraulics] mode``
    other than always (the loop's ``Daemon.SEQUENCES_HYDRAULICS``), ``[interlocks]`` inputs
    (``ACTS_ON_INTERLOCKS``). A power sequence or an e-stop the rig engineer counts on is never only checked in
    the config and then ignored: the daemon refuses to start instead (exit 2), as ``hild check-config`` says.
    (``[[detectors]]`` are acted on by the loop: ``Daemon.ACTS_ON_DETECTORS``.)"""
    lines = []
    if cfg.hydraulics.mode != "always" and not getattr(Daemon, "SEQUENCES_HYDRAULICS", False):
        lines.append(
            f"hydraulics.mode = {cfg.hydraulics.mode!r}: this daemon's loop does not sequence hydraulic power yet; "
            "refusing to start (mode = 'always' runs with the supply on and the loop open in standby)"
        )
    il = cfg.interlocks
    if (il.estop or il.guard != "ignore") and not getattr(Daemon, "ACTS_ON_INTERLOCKS", False):
        lines.append(
            f"interlocks.estop = {str(il.estop).lower()}, interlocks.guard = {il.guard!r}: this daemon's loop does "
            "not act on the rig I/O node's inputs yet; refusing to start a rig whose e-stop it would not see"
        )
    if lines:
        raise ConfigError(f"{cfg.source}: " + "; ".join(lines))


def _probe_writable(fault_file: Path) -> None:
    probe = fault_file.with_name(f".{fault_file.name}.probe-{os.getpid()}")
    try:
        fd = os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | os.O_CLOEXEC, 0o600)
        try:
            os.write(fd, b"probe\n")
            os.fsync(fd)
        finally:
            os.close(fd)
            probe.unlink()
    except OSError as err:
        raise ConfigError(
            f"safety.fault_file = {str(fault_file)!r}: a fault could not be latched there ({err.strerror}); "
            "refusing to start"
        ) from err


def _publisher(session: Session, *, required: bool) -> TelemetryPublisher | None:
    """The daemon's telemetry publisher (None where it could not be opened and is not ``required``)."""
    cfg, daemon = session.cfg, session.daemon
    info = runtime.summary(cfg, session.host, session.setup)
    publisher = runtime.open_telemetry(cfg, daemon, info, session.setup)
    if publisher is None:
        if not required:
            return None
        raise HildError(
            f"--telemetry: no Zenoh session for rig {cfg.rig.name!r} on listen {list(cfg.telemetry.listen)} "
            f"connect {list(cfg.telemetry.connect)} (see the error above; another rig on the same port? "
            "give each its own --zenoh-listen)"
        )
    daemon.telemetry = publisher
    return publisher
