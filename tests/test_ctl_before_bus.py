"""The control socket is bound before any bus is opened: a second daemon on a live socket exits 2 (ConfigError)
without touching the bus, so nothing of it reaches the running daemon's stream."""

from __future__ import annotations

import contextlib
import os
from pathlib import Path

import pytest

from hild.app import programs, startup
from hild.app.rig import EmbeddedRig
from hild.daemon.commands import Mailbox
from hild.daemon.ctlsocket import ControlPlane, ControlSocket
from hild.errors import ConfigError
from hild.model.scenario import load_scenario
from tests.daemon_support import sim_config
from tests.telemetry_support import free_port
from tests.tls_support import Authority


def test_a_live_socket_is_refused_before_the_bus_is_opened(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "rig.sock"
    live = ControlSocket(path, ControlPlane(Mailbox(), lambda c, d: None, dict, lambda: "READY")).start()
    opened: list[str] = []

    def open_driver(cfg: object) -> object:
        opened.append("bus")
        raise RuntimeError("the bus was opened")

    monkeypatch.setattr(startup.runtime, "open_driver", open_driver)
    try:
        with pytest.raises(ConfigError, match="another daemon is serving it"), startup.open_daemon(
            sim_config(), ctl_socket=path, install_signals=False
        ):
            pass
    finally:
        live.close()
    assert opened == []


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="needs two CPUs to keep one for the loop")
@pytest.mark.parametrize("running_before", [False, True], ids=["started-by-the-daemon", "running-before"])
def test_the_checking_worker_starts_off_the_loop_s_cpus(tmp_path: Path, running_before: bool) -> None:
    """The worker, the control socket's threads and the run recorder's are started by the loop thread after its
    real-time set-up (``[realtime] cpus``): started there, they and every check the worker forks would run on the
    loop's CPU (a check moves off only to CPUs it has besides). A worker already running (a program checked
    before the daemon opened, as ``hild sim --program``'s) has every CPU: it is moved off the loop's too."""
    programs.close_worker()  # not one an earlier test in this process left
    if running_before:
        programs.start_worker()
    before = os.sched_getaffinity(0)
    loop_cpu = min(before)
    cfg = sim_config(realtime={"cpus": [loop_cpu]})
    runs = tmp_path / "runs"
    runs.mkdir()
    try:
        with startup.open_daemon(
            cfg, rig=EmbeddedRig(load_scenario(cfg.sim.scenario)), ctl_socket=tmp_path / "rig.sock",
            install_signals=False, runs_dir=runs,
        ) as session:  # fmt: skip
            assert os.sched_getaffinity(0) == {loop_cpu}  # the loop thread, pinned
            worker = programs._worker
            assert worker is not None and worker.poll() is None
            assert os.sched_getaffinity(worker.pid) == before - {loop_cpu}
            control = session.daemon.operator.listeners[-1].__self__  # the socket's publish: its socket
            assert isinstance(control, ControlSocket)
            for thread in control._threads:  # the socket's threads (one of them restarts a worker killed at a deadline)
                assert os.sched_getaffinity(thread.native_id) == before - {loop_cpu}, thread.name
            recorder = session.daemon.runs._thread  # the run recorder's (it encodes and writes the runs' files)
            assert os.sched_getaffinity(recorder.native_id) == before - {loop_cpu}, recorder.name
    finally:
        programs.close_worker()  # ended by the session already; by its handle here if an assertion came first
        os.sched_setaffinity(0, before)


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="needs two CPUs to keep one for the loop")
def test_remote_control_s_own_session_starts_its_threads_off_the_loop_s_cpus(tmp_path: Path) -> None:
    """Remote control without telemetry opens a Zenoh session of its own: its runtime threads inherit the CPUs of
    the thread that opens it, the loop thread after its real-time set-up."""
    lab = Authority(tmp_path / "lab", "lab-ca")
    rig = lab.issue("localhost", "rig")
    remote = {"enabled": True, "listen": [f"tls/localhost:{free_port()}"], "tls_ca": str(lab.path),
              "tls_cert": str(rig.cert), "tls_key": str(rig.key), "operators": ["op1"]}  # fmt: skip
    before = os.sched_getaffinity(0)
    loop_cpu = min(before)
    cfg = sim_config(realtime={"cpus": [loop_cpu]}, remote=remote, telemetry={"enabled": False})
    tasks = set(os.listdir("/proc/self/task"))
    try:
        with startup.open_daemon(cfg, rig=EmbeddedRig(load_scenario(cfg.sim.scenario)), install_signals=False):
            started = set(os.listdir("/proc/self/task")) - tasks
            assert started  # the session's runtime threads
            pinned = {}
            for tid in started:
                with contextlib.suppress(ProcessLookupError):  # a short-lived one that has ended since
                    pinned[tid] = os.sched_getaffinity(int(tid))
            assert pinned and all(cpus == before - {loop_cpu} for cpus in pinned.values()), pinned
    finally:
        programs.close_worker()
        os.sched_setaffinity(0, before)
