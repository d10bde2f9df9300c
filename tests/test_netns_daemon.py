"""Daemon and emulator as two processes on a private network: python-can's udp_multicast inside a network
namespace this test creates and removes (root only; skipped with the reason elsewhere)."""

from __future__ import annotations

import json
import os
import secrets
import subprocess
import sys
from pathlib import Path

import pytest

from hild.paths import config_dir
from tests.netns import CAN_MULTICAST_GROUP, network_namespace
from tests.test_netns_restart import Rig

ROOT = Path(__file__).resolve().parents[1]


def _config(tmp_path: Path, rig: str) -> tuple[Path, Path]:
    """The sim config on udp_multicast (a real bus: in standby, with a latch), and a realistic scenario whose
    amplifier watchdog tolerates this VM."""
    cfg = (config_dir() / "sim.toml").read_text()
    for old, new in (
        ('interface = "virtual"', 'interface = "udp_multicast"'),
        ('channel = "hild-sim"', f'channel = "{CAN_MULTICAST_GROUP}"'),
        ("duration = 10.0", f"duration = {RUN_S}"),
        ("autostart = true", "autostart = false"),  # a real bus moves only on an operator's start
        # a rig's soft start: READY leaves the valve null and the piston drifts under its load (2.5 mm here) until
        # the operator's start, which must ramp in from there (without one the start is refused as a jump)
        ("soft_start = 0.0 ", "soft_start = 1.0 "),
        ('name = "sim"', f'name = "{rig}"'),
        # Two processes on a shared VM: either may be stopped for tens of ms; this test is about the wiring.
        ("stale_cycles = 20 ", "stale_cycles = 200 "),
        ("amp_status_timeout = 0.2", "amp_status_timeout = 0.5"),
        # A stopped emulator process resumes with a jump of its alive counters, which the E2E check counts.
        ("[safety]\n", f"[safety]\ne2e_errors = 500\nfault_file = {str(tmp_path / 'rig.fault')!r}\n"),
    ):
        assert cfg.count(old) == 1, f"configs/sim.toml: expected {old!r} once"
        cfg = cfg.replace(old, new)
    path = tmp_path / "netns.toml"
    path.write_text(cfg)
    # max_gap: a stalled hild-sim holds its plant over the stall (docs/emulator.md), not open loop on the command
    scenario = (config_dir() / "scenarios" / "realistic.toml").read_text()
    scenario += "\n[emulator]\nwatchdog = 0.2\nmax_gap = 0.02\n"
    sc = tmp_path / "realistic-vm.toml"
    sc.write_text(scenario)
    return path, sc


#: Run time of the daemon [s]: its start-up, READY and an operator's start (each ``hild ctl`` a Python start-up
#: on a busy host) come out of it, the rest is tracking.
RUN_S = 20.0


@pytest.mark.realtime  # two processes racing on the wall clock: a stalled one costs tracking and frames
def test_daemon_and_emulator_in_two_processes_over_udp_multicast(tmp_path: Path) -> None:
    rig_name = f"netns-{secrets.token_hex(3)}"
    cfg, scenario = _config(tmp_path, rig_name)
    report = tmp_path / "run.json"
    env = {**os.environ, "PYTHONPATH": str(ROOT), "XDG_RUNTIME_DIR": str(tmp_path)}
    with network_namespace() as ns:
        emulator = ns.popen(
            [
                sys.executable,
                "-m",
                "hild.cli.emulator",
                "--config",
                str(cfg),
                "--scenario",
                str(scenario),
                "--duration",
                "60",
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=env,
        )
        rig = Rig(ns, cfg, rig_name, env)
        daemon = rig.popen([sys.executable, "-m", "hild", "run", "--config", str(cfg), "--json", str(report)], "run")
        try:
            rig.wait_status(lambda s: s.get("state") == "READY", "READY (standby: no autostart on a real bus)", daemon)
            code, reply = rig.ctl("start")
            assert code == 0, reply
            daemon.wait(timeout=120)
        finally:
            if daemon.poll() is None:
                daemon.kill()
                daemon.wait(timeout=30)
            emulator.terminate()
            emu_out, emu_err = emulator.communicate(timeout=30)
    assert daemon.returncode == 0, rig.output(daemon)
    run = json.loads(report.read_text())
    assert [e["to"] for e in run["report"]["events"]] == ["READY", "ACTIVE", "STOPPED"], run["report"]["events"]
    assert run["report"]["fault"] == "NONE"
    m = run["metrics"]
    assert m["error_from"].startswith("measured")
    # 0.04 mm rms sensor noise plus ~0.02 mm of tracking error when the host is quiet; a loaded host stops either
    # process now and then, which costs tracking but must not cost control (a broken path is millimetres off).
    assert m["mu_mm"] < 0.25
    bad, rx = run["bus"]["rx_bad"], sum(run["bus"]["rx_frames"].values())
    assert bad["BAD_CRC"] == bad["WRONG_DLC"] == bad["OUT_OF_RANGE"] == 0  # nothing garbled on the way
    # A stalled process on this VM makes the other side see a few frames lost at once (a counter jump).
    assert sum(bad.values()) <= 0.005 * rx
    assert emulator.returncode is not None and "watchdog" in (emu_out + emu_err).lower()
