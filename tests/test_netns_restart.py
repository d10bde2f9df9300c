"""The restart interlock with the daemon and ``hild-sim`` as two processes, the bus captured as a candump log.

Inside a network namespace this test creates (root only; skipped with the reason elsewhere): ``hild-sim`` and
``hild run`` over python-can's udp_multicast, a third process (python-can's logger) writing every frame to a
candump ``.log``. The daemon is started by ``hild ctl start``, SIGKILLed while it moves the plant, and started
again: it must come up in FAULT ``UNCLEAN_EXIT`` naming the previous run's last state, and put no enabled command
on the bus until an operator has sent ``hild ctl reset`` (-> READY, still disabled) and ``hild ctl start``.
The log is read back through :func:`hild.commission.candump.valve_commands` (the project's codec), and the enable
bit of every valve command is asserted per phase, the phases cut at instants this test took on the same clock
as the bus timestamps (``time.time()``). A second ``hild run`` for the rig is refused (exit 2, the holder's PID)
and sends nothing.

The refused starts that need no bus (a latch directory that cannot be written, an empty ``safety.fault_file`` on
a rig) are at the end, in-process through ``hild check-config``'s twin, :func:`hild.app.startup.open_daemon`.

Every wait on the wall clock is a poll for a condition with a generous deadline; nothing is judged on timing,
but the ACTIVE phase needs both processes to keep up with the wall clock, so the two-process test is also
``realtime`` (``sudo python -m pytest -m netns tests/test_netns_restart.py`` runs it).
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import secrets
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hild.app.startup import claim_rig, open_daemon
from hild.commission.candump import valve_commands
from hild.daemon.config import load_config
from hild.errors import ConfigError
from hild.paths import config_dir
from tests.netns import CAN_MULTICAST_GROUP, NetNamespace, network_namespace
from tests.test_daemon_process import NotifyListener

ROOT = Path(__file__).resolve().parents[1]
#: Deadline of each wait for a state (start-up of a Python process on a busy shared host included).
STATE_TIMEOUT_S = 60.0
#: Seconds of bus watched in each phase that must carry no enabled command.
QUIET_S = 1.0


def _config(tmp_path: Path, rig: str) -> Path:
    """The sim config on udp_multicast in standby, its fault latch in ``tmp_path``, tolerant of a busy host."""
    cfg = (config_dir() / "sim.toml").read_text()
    for old, new in (
        ('interface = "virtual"', 'interface = "udp_multicast"'),
        ('channel = "hild-sim"', f'channel = "{CAN_MULTICAST_GROUP}"'),
        ("duration = 10.0", "duration = 0.0"),  # until stopped
        ("autostart = true", "autostart = false"),
        # a rig's soft start: the piston creeps on the nulled valve's leakage while the daemon is down, and the
        # second start must enter from where it is (without one, that start is refused as a jump)
        ("soft_start = 0.0 ", "soft_start = 1.0 "),
        ('name = "sim"', f'name = "{rig}"'),
        ("stale_cycles = 20 ", "stale_cycles = 200 "),
        ("amp_status_timeout = 0.2", "amp_status_timeout = 0.5"),
        ("[safety]\n", f"[safety]\ne2e_errors = 500\nfault_file = {str(tmp_path / 'latch' / 'rig.fault')!r}\n"),
    ):
        assert cfg.count(old) == 1, f"configs/sim.toml: expected {old!r} once"
        cfg = cfg.replace(old, new)
    (tmp_path / "latch").mkdir()
    path = tmp_path / "restart.toml"
    path.write_text(cfg)
    return path


def _scenario(tmp_path: Path) -> Path:
    """The realistic plant without its external load and input noise, and an amplifier watchdog this host can
    hold: a killed daemon leaves the valve nulled by the watchdog, and an unloaded piston then stays where it
    was (under the scenario's 200 N load it would drift on the valve's leakage, out of the position limits, and
    the test would be about that instead of the interlock)."""
    text = (config_dir() / "scenarios" / "realistic.toml").read_text()
    for old, new in (
        ("sine_amplitude = 50.0", "sine_amplitude = 0.0"),
        ("steps = [[4.0, 200.0]]", "steps = []"),
        ("input = 0.1 ", "input = 0.0 "),
    ):
        assert text.count(old) == 1, f"configs/scenarios/realistic.toml: expected {old!r} once"
        text = text.replace(old, new)
    path = tmp_path / "unloaded.toml"
    # max_gap: a stall of hild-sim on a busy host holds the plant instead of running it open loop on the held
    # command (docs/emulator.md), which wound the controller up into a following-error trip after the restart
    path.write_text(text + "\n[emulator]\nwatchdog = 0.2\nmax_gap = 0.02\n")
    return path


class Rig:
    """The processes of one rig in a namespace, and ``hild ctl`` against its daemon."""

    def __init__(self, ns: NetNamespace, cfg: Path, rig: str, env: dict[str, str]) -> None:
        self.ns, self.cfg, self.rig, self.env = ns, cfg, rig, env
        self.logs: dict[int, Path] = {}

    def popen(self, argv: list[str], name: str, env: dict[str, str] | None = None) -> subprocess.Popen[str]:
        """Start ``argv`` with its output in ``<name>.out`` beside the config (a file: a pipe that nobody reads
        while the process runs would block it once full); ``env`` replaces the rig's environment."""
        out = self.cfg.with_name(f"{name}.out")
        with out.open("w") as f:
            proc = self.ns.popen(argv, cwd=ROOT, env=env or self.env, stdout=f, stderr=subprocess.STDOUT, text=True)
        self.logs[proc.pid] = out
        return proc

    def output(self, proc: subprocess.Popen[str]) -> str:
        return self.logs[proc.pid].read_text(errors="replace")

    def daemon(self, name: str) -> subprocess.Popen[str]:
        return self.popen([sys.executable, "-m", "hild", "run", "--config", str(self.cfg)], name)

    def ctl(self, command: str) -> tuple[int, dict[str, Any]]:
        """``hild ctl --rig RIG --json COMMAND``: its exit status and the daemon's reply ({} without one)."""
        argv = [sys.executable, "-m", "hild", "ctl", "--rig", self.rig, "--timeout", "5", "--json", command]
        done = subprocess.run(
            self.ns.command(argv), cwd=ROOT, env=self.env, capture_output=True, text=True, timeout=60, check=False
        )
        try:
            reply = json.loads(done.stdout) if done.stdout.strip() else {}
        except json.JSONDecodeError:
            reply = {}
        return done.returncode, reply

    def wait_status(self, ok: Callable[[dict[str, Any]], bool], what: str, proc: subprocess.Popen[str]) -> dict:
        """Poll ``hild ctl status`` until ``ok(status)``; fail naming ``what`` and the last status seen."""
        deadline = time.monotonic() + STATE_TIMEOUT_S
        last: dict[str, Any] = {}
        while time.monotonic() < deadline:
            assert proc.poll() is None, f"daemon exited {proc.returncode} waiting for {what}: {self.output(proc)}"
            code, reply = self.ctl("status")
            if code == 0:
                last = reply.get("status", {})
                if ok(last):
                    return last
            time.sleep(0.2)
        raise AssertionError(f"no {what} within {STATE_TIMEOUT_S:g} s; last status {last}")


def _enabled_between(frames: np.ndarray, t0: float, t1: float) -> np.ndarray:
    """The valve commands with the enable bit set on the bus between ``t0`` and ``t1``."""
    t, enable = frames[:, 0], frames[:, 2]
    return frames[(t >= t0) & (t < t1) & (enable > 0)]


def _in(frames: np.ndarray, t0: float, t1: float) -> np.ndarray:
    return frames[(frames[:, 0] >= t0) & (frames[:, 0] < t1)]


@pytest.mark.netns
# Two processes racing on the wall clock while ACTIVE: a stalled emulator on a busy host (seen with a VM beside
# it) winds the controller up into a pressure or following-error trip before the kill, and the restart is then
# about that latched fault. Nothing here is a timing figure; `-m netns` still selects it (the last -m wins).
@pytest.mark.realtime
def test_a_sigkilled_daemon_restarts_latched_and_enables_only_after_reset_and_start(tmp_path: Path) -> None:
    rig_name = f"restart-{secrets.token_hex(3)}"
    cfg = _config(tmp_path, rig_name)
    log_file = tmp_path / "bus.log"
    # The control socket goes to $XDG_RUNTIME_DIR/hild/<rig>.sock for both hild run and hild ctl (hild.paths),
    # unless /run/hild exists: the rig's name is this test's own either way.
    env = {**os.environ, "PYTHONPATH": str(ROOT), "XDG_RUNTIME_DIR": str(tmp_path)}
    marks: dict[str, float] = {}
    with network_namespace() as ns:
        rig = Rig(ns, cfg, rig_name, env)
        sniffer = rig.popen(
            [sys.executable, "-m", "can.logger", "-i", "udp_multicast", "-c", CAN_MULTICAST_GROUP, "-f", str(log_file)],
            "sniffer",
        )
        sim = rig.popen(
            [sys.executable, "-m", "hild.cli.emulator", "--config", str(cfg), "--scenario", str(_scenario(tmp_path))],
            "hild-sim",
        )
        # -- first run: standby, then an operator's start, then SIGKILL while it moves
        first = rig.daemon("first")
        ready = rig.wait_status(lambda s: s.get("state") == "READY", "READY after the first start-up", first)
        assert ready["fault"] == "NONE", ready
        marks["first_ready"] = time.time()
        time.sleep(QUIET_S)  # standby: the bus must carry the null command with enable off
        marks["first_start"] = time.time()
        code, reply = rig.ctl("start")
        assert code == 0 and reply.get("accepted"), reply
        moving = rig.wait_status(
            lambda s: s.get("state") == "ACTIVE" and abs(s.get("position", 0.0)) > 1e-3, "ACTIVE and moving", first
        )
        assert moving["fault"] == "NONE", moving
        first.send_signal(signal.SIGKILL)
        first.wait(timeout=30)
        assert first.returncode == -signal.SIGKILL
        marks["killed"] = time.time()  # the first daemon is reaped: no frame after this is its own

        # -- second run: comes up latched, the previous run's last state named
        second = rig.daemon("second")
        latched = rig.wait_status(lambda s: s.get("state") == "FAULT", "FAULT after the restart", second)
        assert latched["fault"] == "UNCLEAN_EXIT", latched
        assert "did not stop cleanly" in latched["reason"] and "last state ACTIVE" in latched["reason"], latched
        code, reply = rig.ctl("start")  # refused while latched
        assert code == 1 and not reply.get("accepted"), reply
        time.sleep(QUIET_S)
        assert rig.wait_status(lambda s: True, "a status", second)["state"] == "FAULT"

        # -- a second daemon for the same rig: refused before it touches the bus, naming the holder
        marks["intruder"] = time.time()
        intruder = rig.daemon("intruder")
        intruder.wait(timeout=STATE_TIMEOUT_S)
        intruder_err = rig.output(intruder)
        marks["intruder_done"] = time.time()
        assert intruder.returncode == 2, intruder_err
        assert f"pid {second.pid}" in intruder_err and "already controlled" in intruder_err, intruder_err

        # -- the operator's reset: READY, still disabled; then start: enabled
        marks["reset"] = time.time()
        code, reply = rig.ctl("reset")
        assert code == 0 and reply.get("accepted"), reply
        ready = rig.wait_status(lambda s: s.get("state") == "READY", "READY after reset", second)
        assert ready["fault"] == "NONE", ready
        time.sleep(QUIET_S)
        marks["second_start"] = time.time()
        code, reply = rig.ctl("start")
        assert code == 0 and reply.get("accepted"), reply
        rig.wait_status(lambda s: s.get("state") == "ACTIVE", "ACTIVE after reset and start", second)
        time.sleep(QUIET_S)
        marks["stop"] = time.time()
        second.send_signal(signal.SIGTERM)  # a clean way out: enable off, null command, clean stop written
        second.wait(timeout=60)
        assert second.returncode == 0, rig.output(second)
        for proc in (sim, sniffer):
            proc.send_signal(signal.SIGINT)  # python-can's logger closes its file on SIGINT
            proc.wait(timeout=30)
    assert (tmp_path / "latch" / "rig.run").read_text().startswith("clean stop")

    frames = valve_commands(log_file)
    assert frames.shape[0] > 0, f"{log_file}: no VALVE_COMMAND frames"
    t = frames[:, 0]

    def phase(a: str, b: str) -> np.ndarray:
        return _in(frames, marks[a], marks[b])

    # first run in standby: commands on the bus, every one disabled at 0 V
    standby = phase("first_ready", "first_start")
    assert standby.shape[0] > 0 and not standby[:, 2].any() and not standby[:, 1].any(), standby
    # after the operator's start: enabled commands, until the kill
    assert _enabled_between(frames, marks["first_start"], marks["killed"]).shape[0] > 0
    # from the kill to the second start: the restarted daemon commanded, and not one command was enabled
    # (latched, the intruder's attempt, READY after the reset)
    assert phase("killed", "second_start").shape[0] > 0
    enabled = _enabled_between(frames, marks["killed"], marks["second_start"])
    assert enabled.shape[0] == 0, (
        f"enabled commands before the operator's start: t - kill = {enabled[:, 0] - marks['killed']}"
    )
    assert phase("reset", "second_start").shape[0] > 0  # READY after reset: commanding, disabled
    # after the second start: enabled again
    assert _enabled_between(frames, marks["second_start"], marks["stop"]).shape[0] > 0
    # the last command on the bus, after SIGTERM: enable off, 0 V
    assert frames[-1, 2] == 0 and frames[-1, 1] == 0.0, frames[-5:]
    # the intruder sent nothing: one sender's alive counter throughout its attempt, every frame passing E2E
    assert phase("intruder", "intruder_done")[:, 3].all()
    assert t[-1] >= marks["stop"]


def test_a_second_daemon_is_refused_naming_the_holder(tmp_path: Path) -> None:
    """In-process twin of the intruder above: the lock is taken before any bus (nothing is opened)."""
    cfg = load_config(_config(tmp_path, "second"))
    held = claim_rig(cfg)
    assert held is not None
    try:
        with pytest.raises(ConfigError, match=rf"already controlled by another daemon \(pid {os.getpid()}"):
            claim_rig(cfg)
    finally:
        held.release()
    again = claim_rig(cfg)  # free again once the holder lets go
    assert again is not None
    again.release()


def test_a_fault_file_in_a_missing_directory_refuses_the_start(tmp_path: Path) -> None:
    cfg = load_config(_config(tmp_path, "latch"))
    (tmp_path / "latch").rmdir()
    with (
        pytest.raises(ConfigError, match=r"safety\.fault_file = .*a fault could not be latched there"),
        open_daemon(cfg, telemetry=False, install_signals=False),
    ):
        raise AssertionError("the daemon was opened")
    assert not (tmp_path / "latch").exists()


def test_a_fault_file_in_a_read_only_directory_refuses_hild_run(tmp_path: Path) -> None:
    """``hild run`` exits 2 naming ``safety.fault_file`` before it opens the bus (the config's udp_multicast
    group is not even reachable outside a namespace). Root writes any directory whatever its mode, so as root the
    latch directory is a read-only tmpfs mounted in a mount namespace of the daemon's own (``unshare --mount``:
    the mount is private to that process and goes with it); as another user a 0555 directory does it."""
    cfg = _config(tmp_path, "latch")
    latch = tmp_path / "latch"
    argv = [sys.executable, "-m", "hild", "run", "--config", str(cfg)]
    if os.geteuid() == 0:
        unshare = shutil.which("unshare")
        if unshare is None:
            pytest.skip("as root a read-only directory needs unshare (util-linux) for a private read-only mount")
        argv = [unshare, "--mount", "sh", "-c", 'mount -t tmpfs -o ro tmpfs "$0" && exec "$@"', str(latch), *argv]
    else:
        latch.chmod(0o555)
    try:
        done = subprocess.run(
            argv,
            cwd=ROOT,
            env={**os.environ, "PYTHONPATH": str(ROOT)},
            capture_output=True,
            text=True,
            timeout=120,
            check=False,
        )
    finally:
        latch.chmod(0o700)
    assert done.returncode == 2, (done.stdout, done.stderr)
    assert "safety.fault_file" in done.stderr and "could not be latched" in done.stderr, done.stderr
    assert "Read-only file system" in done.stderr or "Permission denied" in done.stderr, done.stderr
    assert not list(latch.iterdir())


def test_an_empty_fault_file_on_a_rig_is_refused_by_check_config_and_start_up(tmp_path: Path) -> None:
    text, n = re.subn(r"^fault_file = .*$", 'fault_file = ""', (config_dir() / "vcan.toml").read_text(), flags=re.M)
    assert n == 1, "configs/vcan.toml: expected one fault_file"
    cfg_path = tmp_path / "rig.toml"
    cfg_path.write_text(text)
    cfg = load_config(cfg_path)
    assert cfg.can.interface == "socketcan" and cfg.safety.fault_file == ""
    with (
        pytest.raises(ConfigError, match=r"safety\.fault_file is empty"),
        open_daemon(cfg, telemetry=False, install_signals=False),
    ):
        raise AssertionError("the daemon was opened")
    done = subprocess.run(
        [sys.executable, "-m", "hild", "check-config", str(cfg_path)],
        cwd=ROOT,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert done.returncode == 2, (done.stdout, done.stderr)
    assert "safety.fault_file" in done.stdout + done.stderr


@pytest.mark.netns
def test_a_second_daemon_on_the_same_bus_is_refused_and_sends_no_frame(tmp_path: Path) -> None:
    """One daemon per bus, whatever the config file: copies of the running daemon's config with another
    ``fault_file`` (the same rig name, and another one) on the same udp_multicast group exit 2 naming the
    holder's PID, and put not one frame on the bus (a frame of theirs would break the holder's alive counter)."""
    rig_name = f"bus-{secrets.token_hex(3)}"
    (tmp_path / "a").mkdir()
    cfg = _config(tmp_path / "a", rig_name)
    copies = []
    for folder, name in (("b", rig_name), ("c", f"other-{secrets.token_hex(3)}")):
        (tmp_path / folder).mkdir()
        copies.append(_config(tmp_path / folder, name))
    log_file = tmp_path / "bus.log"
    env = {**os.environ, "PYTHONPATH": str(ROOT), "XDG_RUNTIME_DIR": str(tmp_path)}
    windows = []
    with network_namespace() as ns:
        rig = Rig(ns, cfg, rig_name, env)
        sniffer = rig.popen(
            [sys.executable, "-m", "can.logger", "-i", "udp_multicast", "-c", CAN_MULTICAST_GROUP, "-f", str(log_file)],
            "sniffer",
        )
        # The holder's READY=1 (systemd's notify protocol, a path socket: it crosses the namespace) comes once
        # its bus lock is held and its loop sends: no `hild ctl status` polled while it starts.
        notify = NotifyListener(tmp_path / "notify.sock")
        try:
            holder = rig.popen(
                [sys.executable, "-m", "hild", "run", "--config", str(cfg)],
                "holder",
                env={**env, "NOTIFY_SOCKET": str(notify.path)},
            )
            deadline = time.monotonic() + STATE_TIMEOUT_S
            while not any("READY=1" in m for m in notify.messages):
                assert holder.poll() is None, f"the holder exited {holder.returncode}: {rig.output(holder)}"
                assert time.monotonic() < deadline, f"no READY=1 from the holder within {STATE_TIMEOUT_S:g} s"
                with contextlib.suppress(AssertionError):
                    notify.wait_for("READY=1", 0.5)
        finally:
            notify.close()
        # Both copies at once, each its own process: each is refused on its own, in a window of its own.
        intruders = []
        for i, copy in enumerate(copies):
            argv = [sys.executable, "-m", "hild", "run", "--config", str(copy)]
            intruders.append((copy, time.time(), rig.popen(argv, f"intruder{i}")))
        for copy, start, intruder in intruders:
            try:
                intruder.wait(timeout=STATE_TIMEOUT_S)
            finally:
                if intruder.poll() is None:
                    intruder.kill()
                    intruder.wait()
            out = rig.output(intruder)
            assert intruder.returncode == 2, out
            assert f"pid {holder.pid}" in out and "already controlled" in out and "udp_multicast:" in out, out
            assert "Traceback" not in out
            assert not list((copy.parent / "latch").iterdir())  # refused before its records were made
            windows.append((start, time.time()))
        time.sleep(0.2)  # the holder's frames after the last attempt: a broken counter would show there too
        holder.send_signal(signal.SIGTERM)
        holder.wait(timeout=60)
        assert holder.returncode in (0, 3), rig.output(holder)
        sniffer.send_signal(signal.SIGINT)
        sniffer.wait(timeout=30)
    frames = valve_commands(log_file)
    for t0, t1 in windows:
        during = _in(frames, t0, t1 + 0.2)
        assert during.shape[0] > 0 and during[:, 3].all(), during[~during[:, 3].astype(bool)]
    assert frames[:, 3].all()  # one sender throughout: every frame passed the E2E check
