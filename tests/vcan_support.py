"""What the kernel-vcan0 tests share: their marks, and hild-sim started as a process of its own."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
START_TIMEOUT_S = 180.0  # importing numpy, scipy and cantools in the VM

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
