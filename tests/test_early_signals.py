"""A SIGUSR1 (fault reset) while ``hild sim`` starts is ignored, never fatal (its default action ends a process).

The test sends it at two moments of a starting daemon, found from ``/proc`` rather than by sleeping: as soon as
the process catches SIGUSR1 or has begun its heavy imports (numpy mapped), whichever comes first, and again once
numpy is mapped (the imports before the daemon's own handlers are in). The run must end as it would without.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.test_daemon_process import _env

pytestmark = pytest.mark.skipif(not Path("/proc/self/status").exists(), reason="needs Linux /proc")


def _catches_usr1(pid: int) -> bool:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("SigCgt:"):
            return bool(int(line.split()[1], 16) >> (signal.SIGUSR1 - 1) & 1)
    return False


def _numpy_mapped(pid: int) -> bool:
    return "numpy" in Path(f"/proc/{pid}/maps").read_text()


def _wait(proc: subprocess.Popen[str], *conditions, timeout: float = 30.0) -> bool:
    """Poll until one of ``conditions`` holds for the child; False if it ended first."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            return False
        try:
            if any(c(proc.pid) for c in conditions):
                return True
        except (FileNotFoundError, ProcessLookupError):
            return False
        time.sleep(0.0005)
    raise AssertionError("the child never reached the point to signal it")


def test_sigusr1_during_start_up_is_ignored_not_fatal(tmp_path: Path) -> None:
    proc = subprocess.Popen(
        [sys.executable, "-m", "hild", "sim", "--duration", "0.3", "--json", str(tmp_path / "run.json")],
        env=_env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        if _wait(proc, _catches_usr1, _numpy_mapped):
            proc.send_signal(signal.SIGUSR1)
        if _wait(proc, _numpy_mapped):
            proc.send_signal(signal.SIGUSR1)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, (proc.returncode, err[-2000:])
    assert "SIGUSR1 (fault reset) before the control loop started: ignored" in err
    assert (tmp_path / "run.json").exists()
