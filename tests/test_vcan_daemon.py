"""The product path on a real kernel vcan0: `hild run` against `hild-sim`, two processes, SocketCAN between them.

Needs a kernel with vcan0 up and HILD_TEST_VCAN=1 (tests/vcan/run-in-qemu.sh gives both inside a VM; on a rig
PC see docs/testing.md). Inside the VM (software emulation, no KVM) Python runs 15-50 times slower than on the
host: the daemon computes a cycle in ~4 ms there, so it runs at 100 Hz with PID (whose gains hold the plant at
100 Hz: tests/test_simulate.py), with sensors at 200 Hz and no real-time set-up; the emulator misses many of
its own 1 ms deadlines. What is asserted is what does not depend on that: the lifecycle (the daemon comes up in
standby, READY with the valve null, and moves only when ``hild ctl start`` is sent), every frame valid on both
sides, the plant tracked, and the valve left at null with enable off.

``hild ctl`` runs in this test's process (``hild.cli.main``), not as a process of its own: a Python start-up in
the VM takes seconds, and a daemon with ``loop.duration`` gives up after 10 s in READY without an operator.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

from hild.cli import main
from hild.paths import runtime_dir
from tests.vcan_support import MU_BOUND_MM, ROOT, VCAN_MARKS, VM_GAINS, start_hild_sim

pytestmark = VCAN_MARKS

RUN_TIMEOUT_S = 300.0
#: Deadline of the daemon's start-up to READY in the VM (a poll, not a timing figure).
READY_TIMEOUT_S = 300.0  # hild-sim's own start-up there is allowed 180 s (tests/vcan_support.py)
RATE_HZ, DURATION_S = 100, 5.0

SCENARIO = """\
[scenario]
name = "vm"
rate = 100.0
[emulator]
watchdog = 1.0
position_rate = 200.0
pressure_rate = 200.0
integration_rate = 1000.0
max_gap = 0.02  # a stall of the VM holds the plant instead of running it open loop on the held command
"""


def daemon_config(path: Path) -> None:
    """configs/vcan.toml for the VM, its fault latch beside ``path``: each key set by name, each there once."""
    text = (ROOT / "configs" / "vcan.toml").read_text()
    for key, value in (
        ("rate", f"{RATE_HZ:.1f}"),
        ("duration", f"{DURATION_S}"),
        ("overrun_streak_trip", "1000"),
        ("sched_fifo", "false"),
        ("mlockall", "false"),
        ("controller", '"pid"'),
        ("gains", repr(str(path.with_name("vm-gains.toml")))),
        ("soft_start", "0.5"),
        ("stale_cycles", "100"),
        ("enabled", "false"),  # telemetry
        ("fault_file", repr(str(path.with_name("vm.fault")))),
    ):
        text, n = re.subn(rf"^{key} = .*$", f"{key} = {value}", text, flags=re.MULTILINE)
        assert n == 1, f"configs/vcan.toml sets {key} {n} times, expected once"
    # Standby lasts as long as the test takes to see READY and send start: the emulator, missing its deadlines
    # in the VM, must not trip the amplifier status's 50 ms default meanwhile (the key is not in vcan.toml).
    assert "amp_status_timeout" not in text
    text = text.replace("\nstale_cycles = 100\n", "\nstale_cycles = 100\namp_status_timeout = 1.0\n", 1)
    assert "amp_status_timeout = 1.0" in text
    # A rig's bounds follow its loop rate: at the VM's 100 Hz, 1 s of saturation is 100 cycles and the slew limit
    # at most the full range (20 V) in one cycle; vcan.toml's values are for its own 1 kHz.
    text, n = re.subn(r"^command_rate_limit = .*$", "command_rate_limit = 2000.0\nsaturation_cycles = 100", text,
                      flags=re.MULTILINE)  # fmt: skip
    assert n == 1 and "saturation_cycles" not in (ROOT / "configs" / "vcan.toml").read_text()
    path.write_text(text)
    path.with_name("vm-gains.toml").write_text(VM_GAINS)


def ctl(capsys: pytest.CaptureFixture[str], sock: Path, command: str) -> tuple[int, dict[str, Any]]:
    """``hild ctl --socket SOCK --json COMMAND`` in this process: its exit status and the daemon's reply."""
    capsys.readouterr()
    code = main(["ctl", "--socket", str(sock), "--timeout", "10", "--json", command])
    out = capsys.readouterr().out
    return code, json.loads(out) if out.strip() else {}


def wait_ready(
    capsys: pytest.CaptureFixture[str], sock: Path, daemon: subprocess.Popen[str], log: Path
) -> dict[str, Any]:
    """Poll ``hild ctl status`` until the daemon is READY; its status then (failing with the daemon's log)."""
    deadline = time.monotonic() + READY_TIMEOUT_S
    last: dict[str, Any] = {}
    while time.monotonic() < deadline:
        assert daemon.poll() is None, f"hild run exited {daemon.returncode} before READY: {log.read_text()}"
        code, reply = ctl(capsys, sock, "status")
        last = reply.get("status", {}) if code == 0 else last
        if last.get("state") == "READY":
            return last
        time.sleep(0.2)
    raise AssertionError(f"hild run not READY within {READY_TIMEOUT_S:g} s; last status {last}; {log.read_text()}")


def test_hild_run_controls_hild_sim_over_vcan0_and_leaves_the_valve_at_null(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    cfg, scenario, report = tmp_path / "vm.toml", tmp_path / "vm-scenario.toml", tmp_path / "run.json"
    daemon_config(cfg)
    scenario.write_text(SCENARIO)
    # hild run serves runtime_dir()/vcan.sock: this test's own directory (unless the VM has /run/hild)
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(tmp_path))
    sock = runtime_dir() / "vcan.sock"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    daemon_log = tmp_path / "daemon.log"  # a file, not a pipe nobody reads while the daemon runs
    sim = start_hild_sim(["--config", str(cfg), "--scenario", str(scenario), "--rate", "1000"], "vm")
    try:
        with daemon_log.open("w") as log_out:
            daemon = subprocess.Popen(
                [sys.executable, "-m", "hild", "run", "--config", str(cfg), "--json", str(report)],
                cwd=ROOT,
                env=env,
                stdout=log_out,
                stderr=subprocess.STDOUT,
                text=True,
            )
        try:
            # standby: READY, nothing latched, no program running, until an operator starts one
            standby = wait_ready(capsys, sock, daemon, daemon_log)
            assert standby["fault"] == "NONE" and standby["op_state"] == "READY", standby
            code, reply = ctl(capsys, sock, "start")
            assert code == 0 and reply.get("accepted"), (reply, ctl(capsys, sock, "status"))
            daemon.wait(timeout=RUN_TIMEOUT_S)
        finally:
            if daemon.poll() is None:
                daemon.kill()
                daemon.wait()
        assert daemon.returncode == 0, daemon_log.read_text()
        sim.send_signal(signal.SIGTERM)
        sim_out, _ = sim.communicate(timeout=60)
    finally:
        if sim.poll() is None:
            sim.kill()
            sim.wait()
    assert sim.returncode == 0
    out = json.loads(report.read_text())
    run, bus, metrics = out["report"], out["bus"], out["metrics"]
    lifecycle = [(e["from"], e["to"]) for e in run["events"]]
    assert lifecycle == [("INIT", "READY"), ("READY", "ACTIVE"), ("ACTIVE", "STOPPED")], run["events"]
    assert run["fault"] == "NONE" and run["stop_cause"] == f"duration {DURATION_S:g} s reached"
    assert run["cycles"] >= 0.95 * RATE_HZ * DURATION_S
    # every frame valid both ways: the daemon's decoder, and the emulated amplifier's. Frames lost while the VM
    # stalls a process for hundreds of ms (its socket's queue overflows) are counted apart, as counter jumps.
    bad = {k: v for k, v in bus["rx_bad"].items() if k != "COUNTER_JUMP"}
    assert not any(bad.values()) and bus["tx_errors"] == bus["enobufs"] == 0, bus
    received = re.search(r"commands received: (\d+) valid, 0 bad", sim_out)
    assert received is not None, sim_out
    assert int(received.group(1)) >= run["cycles"]  # each cycle's command, plus the null ones on the way out
    # tracked: the 10 mm sine untracked would give mu ~6.4 mm; these gains at 100 Hz offline 2.7 mm
    assert metrics["rows"] == RATE_HZ * DURATION_S and metrics["mu_mm"] < MU_BOUND_MM
    # the daemon's last commands were 0 V with enable off: the amplifier ended disabled, not latched
    assert re.search(r"amplifier: DISABLED, watchdog [0-9.]+ ms, trips 0", sim_out), sim_out
    # a clean way out: the next start will not come up in UNCLEAN_EXIT
    assert (tmp_path / "vm.run").read_text().startswith("clean stop")
