"""One daemon per rig: a second one is refused naming the holder's PID; a killed holder does not block."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from hild.errors import ConfigError
from hild.host.instance import InstanceLock

HOLD = (
    "import sys, time; from hild.host.instance import InstanceLock; "
    "InstanceLock(sys.argv[1], 'rig1').acquire(); print('held', flush=True); time.sleep(60)"
)


def _holder(path: Path) -> subprocess.Popen[str]:
    root = Path(__file__).resolve().parents[1]
    proc = subprocess.Popen(
        [sys.executable, "-c", HOLD, str(path)],
        stdout=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONPATH": str(root)},
    )
    assert proc.stdout is not None and proc.stdout.readline().strip() == "held"
    return proc


def test_a_second_daemon_is_refused_naming_the_holder(tmp_path: Path) -> None:
    lock = tmp_path / "rig1.lock"
    proc = _holder(lock)
    try:
        with pytest.raises(ConfigError, match=rf"already controlled by another daemon \(pid {proc.pid}"):
            InstanceLock(lock, "rig1").acquire()
    finally:
        proc.kill()
        proc.wait()
    with InstanceLock(lock, "rig1") as mine:  # the kernel dropped the killed holder's lock
        assert lock.read_text().strip() == str(os.getpid())
        with pytest.raises(ConfigError, match=f"pid {os.getpid()}"):
            InstanceLock(lock, "rig1").acquire()
    mine.release()  # idempotent
    InstanceLock(lock, "rig1").acquire().release()


def test_a_lock_that_cannot_be_created_names_the_key(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"safety\.fault_file: cannot create the instance lock"):
        InstanceLock(tmp_path / "missing" / "rig1.lock", "rig1").acquire()
    target = tmp_path / "elsewhere"
    target.write_text("x")
    (tmp_path / "planted.lock").symlink_to(target)
    with pytest.raises(ConfigError, match="cannot create the instance lock"):
        InstanceLock(tmp_path / "planted.lock", "rig1").acquire()  # a symlink is not followed
    assert target.read_text() == "x"
