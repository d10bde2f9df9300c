"""What the kernel-vcan0 tests share: their marks, and hild-sim started as a process of its own."""

from __future__ import annotations

import os
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
START_TIMEOUT_S = 180.0  # importing numpy, scipy and cantools in the VM

#: PID gains for 100 Hz with a delay margin. The shipped `tuned` PID (kp 1000, ki 10000, kd 5) tracks the sine
#: to 0.59 mm offline at 100 Hz but has one sample of delay margin: with 2 extra samples (20 ms) it saturates a
#: chamber (mu 7.2 mm, |P_L| 10 MPa). In the VM the emulator misses deadlines for tens of ms and the sensors
#: come at 200 Hz, so the daemon sees stale positions for 2-3 cycles at times, and the run tripped
#: PRESSURE_LIMIT after the start in about half the runs. These gains hold the plant with up to 6 extra samples
#: offline (`closed_loop(realistic, "sine", pid, rate=100, delay=d)`: mu 2.74 / 3.05 / 3.59 / 18.4 mm and
#: |P_L| at most 1.9 / 1.7 / 1.9 / 7.2 MPa for d = 0 / 3 / 6 / 8; tests/test_simulate.py checks it).
VM_GAINS = """\
[pid]
kp = 300.0
ki = 1000.0
kd = 0.0
derivative_tau = 0.005
"""
#: The tracking bound: untracked, the 10 mm sine gives mu ~6.4 mm; these gains 2.7 mm offline, 3.6 mm with 60 ms
#: of extra delay.
MU_BOUND_MM = 4.5

#: ``pytestmark`` of a module that needs a kernel vcan0.
VCAN_MARKS = [
    pytest.mark.vcan,
    pytest.mark.skipif(
        os.environ.get("HILD_TEST_VCAN") != "1",
        reason="needs a kernel vcan0 and HILD_TEST_VCAN=1: run under tests/vcan/run-in-qemu.sh, "
        "or bring vcan0 up on a rig PC (docs/testing.md)",
    ),
]


def start_hild_sim(args: list[str], scenario_name: str) -> subprocess.Popen[str]:
    """``hild-sim ARGS --log-level info`` on this checkout; returns once it says it emulates ``scenario_name`` on
    socketcan:vcan0 (asserting that within :data:`START_TIMEOUT_S`). The caller ends it by its handle."""
    argv = [sys.executable, "-m", "hild.cli.emulator", *args, "--log-level", "info"]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen(argv, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stderr is not None
        started = time.monotonic()
        want = f"emulating {scenario_name} on socketcan:vcan0"
        lines = [proc.stderr.readline()]  # python-can logs its socket first
        while lines[-1] and want not in lines[-1]:
            lines.append(proc.stderr.readline())
        assert want in lines[-1], lines
        assert time.monotonic() - started < START_TIMEOUT_S
    except BaseException:
        proc.kill()
        proc.wait()
        raise
    return proc
