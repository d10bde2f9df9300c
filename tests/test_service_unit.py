"""configs/hild.service: what the daemon relies on from systemd is in the unit, and systemd itself accepts it."""

from __future__ import annotations

import configparser
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from hild.cli import main

UNIT = Path(__file__).resolve().parents[1] / "configs" / "hild.service"


def unit() -> configparser.ConfigParser:
    parser = configparser.ConfigParser(interpolation=None, strict=True)
    parser.optionxform = str  # type: ignore[assignment,method-assign]  # systemd keys are case-sensitive
    parser.read_string(UNIT.read_text())
    return parser


def test_the_unit_asks_for_what_the_daemon_does() -> None:
    service = unit()["Service"]
    # sd_notify: READY after start-up, WATCHDOG=1 from the loop, STOPPING at the end (tests/test_sdnotify.py)
    assert service["Type"] == "notify" and service["NotifyAccess"] == "main"
    assert service["WatchdogSec"].endswith("s") and 0 < float(service["WatchdogSec"][:-1]) <= 10
    # a crash restarts into the latched fault (the state directory keeps it), a bad config does not restart
    assert service["Restart"] == "on-failure" and service["StateDirectory"] == "hild"
    assert service["RestartPreventExitStatus"] == "2"
    # the control socket of hild ctl lives in /run/hild, readable by the group hild only
    assert service["RuntimeDirectory"] == "hild" and service["RuntimeDirectoryMode"] == "0750"
    assert service["Group"] == "hild"
    # real time the daemon asks for itself (hild.host.rt): allowed here
    assert service["CPUSchedulingPolicy"] == "fifo" and int(service["CPUSchedulingPriority"]) <= 95
    assert int(service["LimitRTPRIO"]) >= int(service["CPUSchedulingPriority"])
    assert service["LimitMEMLOCK"] == "infinity"
    assert service["StandardOutput"] == service["StandardError"] == "journal"
    assert service["KillSignal"] == "SIGTERM"
    assert service["ExecStart"].split()[1:3] == ["run", "--config"]


#: The sandbox of the unit: what a CAN daemon at SCHED_FIFO with locked memory can live with.
SANDBOX = {
    "NoNewPrivileges": "yes",
    "ProtectSystem": "strict",
    "ProtectHome": "yes",
    "PrivateTmp": "yes",
    "PrivateDevices": "yes",
    "PrivateMounts": "yes",
    "ProtectKernelTunables": "yes",
    "ProtectKernelModules": "yes",
    "ProtectKernelLogs": "yes",
    "ProtectControlGroups": "yes",
    "ProtectClock": "yes",
    "ProtectHostname": "yes",
    "RestrictNamespaces": "yes",
    "RestrictSUIDSGID": "yes",
    "LockPersonality": "yes",
    "SystemCallArchitectures": "native",
    "UMask": "0077",
    "IPAddressDeny": "any",
    "IPAddressAllow": "localhost",
}


def test_the_unit_is_sandboxed_but_keeps_what_the_daemon_needs() -> None:
    service = unit()["Service"]
    for key, value in SANDBOX.items():
        assert service.get(key) == value, key
    assert set(service["RestrictAddressFamilies"].split()) == {"AF_CAN", "AF_NETLINK", "AF_UNIX", "AF_INET", "AF_INET6"}
    assert service["SystemCallFilter"] == "@system-service"
    assert service["SystemCallErrorNumber"] == "EPERM"  # a refused call is an error the daemon handles safely
    # SCHED_FIFO and mlockall: exactly these two capabilities, and nothing that forbids real time
    assert service["AmbientCapabilities"].split() == service["CapabilityBoundingSet"].split()
    assert set(service["CapabilityBoundingSet"].split()) == {"CAP_SYS_NICE", "CAP_IPC_LOCK"}
    assert "RestrictRealtime" not in service and "PrivateUsers" not in service and "ProcSubset" not in service


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze is not installed")
def test_the_units_exposure_is_at_most_2_5() -> None:
    """``systemd-analyze security`` of the unit file as it ships (6.2 MEDIUM before the sandbox)."""
    done = subprocess.run(
        ["systemd-analyze", "security", "--offline=yes", "--threshold=25", "--no-pager", str(UNIT)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    found = re.search(r"Overall exposure level for hild\.service: (\d+\.\d)", done.stdout)
    assert found is not None, done.stdout + done.stderr
    assert float(found.group(1)) <= 2.5
    assert done.returncode == 0, done.stdout[-2000:]


def test_a_bad_config_exits_with_the_status_the_unit_does_not_restart_on(tmp_path: Path) -> None:
    bad = tmp_path / "rig.toml"
    bad.write_text('[loop]\nrate = "fast"\n')
    assert str(main(["run", "--config", str(bad)])) == unit()["Service"]["RestartPreventExitStatus"]


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze is not installed")
def test_systemd_accepts_the_unit(tmp_path: Path) -> None:
    """``systemd-analyze verify`` on the unit, its ExecStart pointed at this environment's hild (verify checks
    that the command exists). It exits 0 on keys it cannot parse and says so on stderr: nothing may be said."""
    hild = Path(sys.executable).with_name("hild")
    assert hild.exists(), hild
    text = UNIT.read_text()
    assert text.count("/opt/hild/.venv/bin/hild") == 1
    copy = tmp_path / "hild.service"
    copy.write_text(text.replace("/opt/hild/.venv/bin/hild", str(hild)))
    done = subprocess.run(
        ["systemd-analyze", "verify", "--man=no", str(copy)], capture_output=True, text=True, timeout=60
    )
    assert done.returncode == 0 and done.stderr == "", done.stderr
