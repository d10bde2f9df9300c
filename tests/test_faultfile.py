"""The fault latch on disk: written without following links, durable, and anything unreadable counts as latched."""

from __future__ import annotations

import os
import stat
from pathlib import Path

import pytest

from hild.daemon.supervisor import Fault
from hild.host import faultfile
from hild.host.faultfile import UNREADABLE, FaultFile
from tests.daemon_support import run_sim, sim_config


def test_write_read_clear_round_trip(tmp_path: Path) -> None:
    path = tmp_path / "state" / "rig.fault"
    latch = FaultFile(str(path))
    assert latch.read() is None
    latch.write("FOLLOWING_ERROR: 3.1 mm above 2 mm")
    assert latch.read() == "FOLLOWING_ERROR: 3.1 mm above 2 mm"
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    assert not path.with_name("rig.fault.tmp").exists()
    latch.clear()
    assert latch.read() is None and not path.exists()


def test_a_reason_is_written_as_one_printable_line(tmp_path: Path) -> None:
    latch = FaultFile(str(tmp_path / "rig.fault"))
    latch.write("EXCEPTION: bad\nsecond line\x1b[31m")
    assert (tmp_path / "rig.fault").read_text() == "EXCEPTION: bad\\nsecond line\\x1b[31m\n"


def test_a_planted_symlink_at_the_temp_path_is_not_followed(tmp_path: Path) -> None:
    victim = tmp_path / "victim.conf"
    victim.write_text("precious\n")
    path = tmp_path / "rig.fault"
    path.with_name("rig.fault.tmp").symlink_to(victim)
    FaultFile(str(path)).write("POSITION_STALE: no frame for 5 ms")
    assert victim.read_text() == "precious\n"  # the target was never opened for writing
    assert not path.is_symlink() and path.read_text() == "POSITION_STALE: no frame for 5 ms\n"
    assert not path.with_name("rig.fault.tmp").exists()


def test_a_stale_temp_file_does_not_stop_the_latch(tmp_path: Path) -> None:
    path = tmp_path / "rig.fault"
    path.with_name("rig.fault.tmp").write_text("half written")
    FaultFile(str(path)).write("A: b")
    assert path.read_text() == "A: b\n"


def test_a_temp_path_that_cannot_be_replaced_is_logged_not_raised(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    path = tmp_path / "rig.fault"
    (tmp_path / "rig.fault.tmp").mkdir()  # unlink() of a directory fails: the write gives up, loudly
    FaultFile(str(path)).write("A: b")
    assert not path.exists()
    assert "cannot write the fault file" in caplog.text


def test_write_fsyncs_the_file_and_the_directory(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    synced: list[str] = []
    real_fsync = os.fsync

    def fsync(fd: int) -> None:
        synced.append("dir" if stat.S_ISDIR(os.fstat(fd).st_mode) else "file")
        real_fsync(fd)

    monkeypatch.setattr(faultfile.os, "fsync", fsync)
    FaultFile(str(tmp_path / "rig.fault")).write("A: b")
    assert synced == ["file", "dir"]


def _planted(tmp_path: Path, kind: str) -> Path:
    path = tmp_path / "rig.fault"
    if kind == "not utf-8":
        path.write_bytes(b"FOLLOWING_ERROR: \xff\xfe\n")
    elif kind == "empty":
        path.write_bytes(b"")
    elif kind == "truncated":
        path.write_bytes(b"FOLLOWING_ERR")
    elif kind == "too long":
        path.write_bytes(b"x" * (faultfile.MAX_BYTES + 10) + b"\n")
    elif kind == "directory":
        path.mkdir()
    elif kind == "symlink":
        (tmp_path / "elsewhere").write_text("A: b\n")
        path.symlink_to(tmp_path / "elsewhere")
    elif kind == "fifo":
        os.mkfifo(path)
    return path


UNREADABLE_KINDS = {
    "not utf-8": "not UTF-8 text (byte 17)",
    "empty": "empty",
    "truncated": "cut short (no final newline): FOLLOWING_ERR",
    "too long": f"longer than {faultfile.MAX_BYTES} bytes",
    "directory": "Is a directory",
    "symlink": "it is a symlink",
    "fifo": "empty",  # no writer: nothing to read, and the open does not block
}


@pytest.mark.parametrize("kind", sorted(UNREADABLE_KINDS))
def test_an_unreadable_latch_counts_as_latched(tmp_path: Path, kind: str) -> None:
    path = _planted(tmp_path, kind)
    reason = FaultFile(str(path)).read()
    assert reason is not None and reason.startswith(f"{UNREADABLE}{path}: ")
    assert UNREADABLE_KINDS[kind] in reason


def test_no_permission_counts_as_latched(tmp_path: Path) -> None:
    if os.geteuid() == 0:
        pytest.skip("root reads a mode 000 file")
    path = tmp_path / "rig.fault"
    path.write_text("A: b\n")
    path.chmod(0)
    assert FaultFile(str(path)).read() == f"{UNREADABLE}{path}: Permission denied"


@pytest.mark.parametrize("kind", ["not utf-8", "truncated"])
def test_the_daemon_comes_up_in_fault_on_an_unreadable_latch(tmp_path: Path, kind: str) -> None:
    path = _planted(tmp_path, kind)
    run = run_sim(sim_config(loop={"duration": 0.5}, safety={"fault_file": str(path)}))
    assert run.report.fault == Fault.LATCHED_BEFORE_START.name
    assert "fault file unreadable: " in run.report.reason
    assert all(en == 0 for _, en, _ in run.commands)  # it never enabled the valve
