"""The daemon as a process: systemd notifications, SIGTERM while ACTIVE, bad configs, and hild sim's figures.

The process tests run in real time (the process is the thing under test); each waits on events, never on a
fixed sleep. What a run computes (its faults, its figures) is judged in this process on a simulated clock.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import can
import pytest

from drivers.codec import Protocol
from hild.cli import main
from tests.conftest import DBC_PATH
from tests.fakeclock import FakeClock, hild_sim_on

ROOT = Path(__file__).resolve().parents[1]


def _env(**extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID")}
    env["PYTHONPATH"] = str(ROOT)
    env.update(extra)
    return env


class NotifyListener:
    """A fake systemd: an AF_UNIX datagram socket that collects the daemon's notifications."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(str(path))
        self.messages: list[str] = []

    def wait_for(self, text: str, timeout: float, after: int = 0) -> int:
        """Wait for a message containing ``text`` among those from index ``after`` on; returns its index."""
        deadline = time.monotonic() + timeout
        while not any(text in m for m in self.messages[after:]):
            left = deadline - time.monotonic()
            if left <= 0:
                raise AssertionError(f"no {text!r} from the daemon within {timeout} s; got {self.messages}")
            self.sock.settimeout(left)
            try:
                self.messages.append(self.sock.recv(4096).decode())
            except TimeoutError:
                continue
        return after + next(i for i, m in enumerate(self.messages[after:]) if text in m)

    def drain(self) -> list[str]:
        self.sock.setblocking(False)
        while True:
            try:
                self.messages.append(self.sock.recv(4096).decode())
            except BlockingIOError:
                return self.messages

    def close(self) -> None:
        self.sock.close()


def test_sigterm_while_active_ends_with_a_null_command_and_systemd_hears_it_all(tmp_path: Path) -> None:
    notify = NotifyListener(tmp_path / "notify.sock")
    log, report = tmp_path / "run.log", tmp_path / "run.json"
    proc = subprocess.Popen(
        [sys.executable, "-m", "hild", "sim", "--duration", "60", "--can-log", str(log), "--json", str(report)],
        env=_env(NOTIFY_SOCKET=str(notify.path), WATCHDOG_USEC="200000"),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        notify.wait_for("READY=1", 60)
        active = notify.wait_for("STATUS=ACTIVE", 30)
        # The loop pets the watchdog while it keeps its deadlines (every 100 ms here): wait for two more.
        notify.wait_for("WATCHDOG=1", 10, after=notify.wait_for("WATCHDOG=1", 10, after=active + 1) + 1)
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=60)
        notify.drain()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        notify.close()
    assert proc.returncode == 0, err
    assert any(m.startswith("STOPPING=1") for m in notify.messages)
    assert notify.messages.index(next(m for m in notify.messages if "READY=1" in m)) == 0
    events = json.loads(report.read_text())["supervisor"]["events"]
    assert [e["to"] for e in events] == ["READY", "ACTIVE", "STOPPED"]
    assert events[-1]["reason"] == "signal SIGTERM"
    # The last frame on the bus is the valve command, 0 V with enable off.
    proto = Protocol.load(DBC_PATH)
    frames = list(can.LogReader(str(log)))
    last = frames[-1]
    assert last.arbitration_id == proto["VALVE_COMMAND"].frame_id
    status, _, values = proto["VALVE_COMMAND"].unpack(bytes(last.data))
    assert status == 0 and values[0] == 0.0 and values[1] == 0  # command, enable
    enabled = [f for f in frames if f.arbitration_id == 0x100 and f.data[2] & 1]
    assert len(enabled) > 100  # it really was controlling when the signal came


def test_no_notify_socket_no_notifications(tmp_path: Path) -> None:
    # Silent without NOTIFY_SOCKET: nothing to assert on the socket side but that the run is clean.
    proc = subprocess.run(
        [sys.executable, "-m", "hild", "sim", "--duration", "0.2"],
        env=_env(),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    assert "notify" not in proc.stderr.lower()


def test_a_bad_config_is_refused_by_name_and_nothing_touches_the_bus(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cfg = tmp_path / "bad.toml"
    cfg.write_text('[can]\ninterface = "virtual"\nchannel = "bad-config-bus"\n[safety]\nfollowing_eror = 0.001\n')
    listener = can.Bus(interface="virtual", channel="bad-config-bus", ignore_config=True)
    try:
        assert main(["run", "--config", str(cfg)]) == 2
        assert "unknown key 'safety.following_eror'" in capsys.readouterr().err
        assert listener.recv(timeout=0.2) is None
    finally:
        listener.shutdown()


def test_a_run_that_ends_with_a_latched_fault_exits_3(capsys: pytest.CaptureFixture[str]) -> None:
    """A script (or systemd) can tell a run that ended in FAULT from a clean one: 3, not 0."""
    with hild_sim_on(FakeClock(read_cost_ns=2_000, keep_sleeps=False)):
        assert main(["sim", "--duration", "1", "--fault", "silent:position:at=0.3"]) == 3
        out = capsys.readouterr().out
        assert "ACTIVE -> FAULT  POSITION_STALE" in out and "FAULT -> STOPPED   duration 1 s reached" in out
        assert main(["sim", "--duration", "0.3"]) == 0
    assert "supervisor STOPPED NONE" in capsys.readouterr().out


def test_hild_sim_reproduces_the_offline_figures_and_the_ordering(tmp_path: Path) -> None:
    """The daemon's lock-step run, on a simulated clock, tracks as the offline simulation does."""
    mu = {}
    for controller in ("pid", "backstepping", "eso-bsmc"):
        out = tmp_path / f"{controller}.json"
        with hild_sim_on(FakeClock(read_cost_ns=2_000, keep_sleeps=False)):
            code = main(["sim", "--controller", controller, "--duration", "3", "--compare", "--json", str(out)])
        assert code == 0
        run = json.loads(out.read_text())
        assert run["supervisor"]["fault"] == "NONE", run["supervisor"]
        m, offline = run["metrics"], run["offline"]
        for key in (
            "scenario",
            "trajectory",
            "controller",
            "gains",
            "mu_mm",
            "sigma_mm",
            "E_mm",
            "max_mm",
            "max_ss_mm",
        ):
            assert key in m
        assert {"lateness_us", "compute_us", "overruns", "cycles"} <= set(run["loop"])
        assert {"driver", "load_nominal"} <= set(run["bus"])
        if controller == "eso-bsmc":
            assert m["mu_mm"] == pytest.approx(offline["mu_mm"], rel=0.25)
            assert m["E_mm"] == pytest.approx(offline["E_mm"], rel=0.25)
        mu[controller] = m["mu_mm"]
    assert mu["pid"] > mu["backstepping"] > mu["eso-bsmc"]
