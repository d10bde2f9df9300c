"""The fault latch on disk: written without following links, durable, and anything unreadable counts as latched."""

from __future__ import annotations

import contextlib
import errno
import json
import os
import shutil
import signal
import stat
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from hild.app.startup import claim_rig
from hild.daemon.supervisor import Fault
from hild.errors import ConfigError
from hild.host import faultfile, runstate
from hild.host.faultfile import UNREADABLE, FaultFile
from hild.model.scenario import FaultSpec
from hild.paths import config_dir
from tests.daemon_support import run_latched, run_sim, sim_config
from tests.test_daemon_process import ROOT, NotifyListener, _env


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
    run = run_latched(sim_config(loop={"duration": 0.5}, safety={"fault_file": str(path)}))
    assert run.report.fault == Fault.LATCHED_BEFORE_START.name
    assert "fault file unreadable: " in run.report.reason
    assert all(en == 0 for _, en, _ in run.commands)  # it never enabled the valve


# -- a full disk: the latch's space is reserved at start ------------------------------------------------------


class FullDisk:
    """``os`` for the records' modules: once :attr:`full`, a write that needs a block its file does not have yet
    fails with ENOSPC, as on a file system with no free block (an empty file is still made, a file's own blocks
    are still overwritten in place). :attr:`fail` makes every write of the records fail with EIO,
    :attr:`fail_rename` every rename."""

    def __init__(self) -> None:
        self.full = False
        self.fail = False
        self.fail_rename = False

    def __getattr__(self, name: str):
        return getattr(os, name)

    def _check(self, fd: int, offset: int, n: int) -> None:
        if self.fail:
            raise OSError(errno.EIO, os.strerror(errno.EIO))
        if self.full and offset + n > os.fstat(fd).st_blocks * 512:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    def write(self, fd: int, data) -> int:
        self._check(fd, os.lseek(fd, 0, os.SEEK_CUR), len(data))
        return os.write(fd, data)

    def pwrite(self, fd: int, data, offset: int) -> int:
        self._check(fd, offset, len(data))
        return os.pwrite(fd, data, offset)

    def replace(self, src, dst) -> None:
        if self.fail_rename:
            raise OSError(errno.EIO, os.strerror(errno.EIO), str(src))
        os.replace(src, dst)


@pytest.fixture
def disk(monkeypatch: pytest.MonkeyPatch) -> FullDisk:
    fake = FullDisk()
    monkeypatch.setattr(faultfile, "os", fake)
    monkeypatch.setattr(runstate, "os", fake)
    return fake


def _stale(at: float = 1.0) -> tuple[FaultSpec, ...]:
    return (FaultSpec("silent", "position", at=at, duration=0.3),)


def test_a_disk_full_after_the_start_keeps_the_latch_and_the_next_start_is_latched(
    tmp_path: Path, disk: FullDisk
) -> None:
    """The issue's scenario: the disk fills up once the daemon runs, a fault trips: the latch is on disk (written
    into the space reserved at start), and the next start, once space is freed, comes up latched."""
    latch = tmp_path / "rig.fault"

    def fill(daemon, now_ns: int) -> None:
        disk.full = True

    run = run_sim(sim_config(loop={"duration": 2.0}, safety={"fault_file": str(latch)}), _stale(), on_cycle=fill)
    assert run.report.fault == Fault.POSITION_STALE.name
    assert (FaultFile(latch).read() or "").startswith("POSITION_STALE: no valid position sample")
    with pytest.raises(ConfigError, match=r"cannot reserve the space .*rig\.fault\.reserve: ENOSPC"):
        claim_rig(sim_config(safety={"fault_file": str(latch)}))  # still full: refused, the latch untouched
    assert (FaultFile(latch).read() or "").startswith("POSITION_STALE")
    disk.full = False
    again = run_latched(sim_config(loop={"duration": 0.5}, safety={"fault_file": str(latch)}))
    assert again.report.fault == Fault.LATCHED_BEFORE_START.name
    assert "POSITION_STALE" in again.report.reason
    assert all(en == 0 for _, en, _ in again.commands)  # it never enabled the valve


def test_a_start_that_cannot_reserve_the_space_is_refused_before_the_bus(tmp_path: Path, disk: FullDisk) -> None:
    """A nearly full disk at start: the reservation fails, the start is refused naming the file and the errno,
    exit 2 (a ConfigError), before any bus is opened (claim_rig runs first in open_daemon)."""
    disk.full = True
    cfg = sim_config(safety={"fault_file": str(tmp_path / "rig.fault")})
    with pytest.raises(ConfigError, match=r"safety\.fault_file = .*: cannot reserve .*rig\.run: ENOSPC"):
        claim_rig(cfg)
    disk.full = False
    claim_rig(cfg).release()
    assert (tmp_path / "rig.fault.reserve").stat().st_size == faultfile.RESERVE_BYTES
    assert (tmp_path / "rig.run").stat().st_size == faultfile.RESERVE_BYTES


def test_a_record_that_cannot_be_written_while_running_is_a_fault(tmp_path: Path, disk: FullDisk) -> None:
    """The records fail (EIO: the run file's note of ACTIVE, then the latch): RECORD_WRITE_FAILED, the valve
    null from the next cycle on, FAULT in memory to the end; the next start comes up latched UNCLEAN_EXIT."""
    latch = tmp_path / "rig.fault"

    def failing(daemon, now_ns: int) -> None:
        if daemon.supervisor.state.name == "READY":
            disk.fail = disk.fail_rename = True  # from the note of READY -> ACTIVE on, no record can be written

    run = run_sim(sim_config(loop={"duration": 1.0}, safety={"fault_file": str(latch)}), on_cycle=failing)
    assert run.report.fault == Fault.RECORD_WRITE_FAILED.name
    assert "cannot write the run file" in run.report.reason and "rig.run: EIO" in run.report.reason
    tripped = int(np.flatnonzero(run.rows["fault"] == Fault.RECORD_WRITE_FAILED)[0])
    assert not run.rows["enable"][tripped:].any()  # valve null from the trip on
    assert not latch.exists()  # the latch could not be written either
    disk.fail = disk.fail_rename = False
    again = run_latched(sim_config(loop={"duration": 0.5}, safety={"fault_file": str(latch)}))
    assert again.report.fault == Fault.UNCLEAN_EXIT.name, again.report.reason
    assert all(en == 0 for _, en, _ in again.commands)


def test_a_latch_whose_write_fails_at_the_trip_is_written_at_the_stop(tmp_path: Path, disk: FullDisk) -> None:
    """Only the latch fails at the trip (its rename, EIO): FAULT in memory; at the clean stop the latch is tried
    again, and if it still cannot be written, the run file keeps the fault: the next start is latched."""
    latch = tmp_path / "rig.fault"

    def _failing_replace(src, dst) -> None:
        raise OSError(errno.EIO, os.strerror(errno.EIO), str(src))

    disk.replace = _failing_replace  # type: ignore[method-assign]
    run = run_sim(sim_config(loop={"duration": 2.0}, safety={"fault_file": str(latch)}), _stale())
    assert run.report.fault == Fault.POSITION_STALE.name
    assert not latch.exists()  # never written: the rename failed at the trip and at the stop
    text = runstate.RunState(tmp_path / "rig.run").previous(ran_before=True) or ""
    assert text.startswith("running pid") and "a fault not in the latch file: POSITION_STALE" in text
    del disk.replace
    again = run_latched(sim_config(loop={"duration": 0.5}, safety={"fault_file": str(latch)}))
    assert again.report.fault == Fault.UNCLEAN_EXIT.name and "POSITION_STALE" in again.report.reason
    assert all(en == 0 for _, en, _ in again.commands)



def test_a_latch_write_cut_short_by_a_fatal_signal_is_written_on_the_way_out(tmp_path: Path, disk: FullDisk) -> None:
    """The watchdog's SIGABRT lands in the latch's write (a slow fsync stalled the loop past the watchdog): the
    rename is cut short and the process ends by the signal. The fault is latched in memory all the same, and
    written on the way out, after the safe stop (the signals held there): the next start comes up latched with
    the fault's own reason, not only as an unclean exit."""
    from hild.host.signals import FatalSignal

    latch = tmp_path / "rig.fault"
    landed: list[str] = []

    def replace(src, dst) -> None:
        if not landed and str(dst) == str(latch):
            landed.append(str(src))
            raise FatalSignal(signal.SIGABRT)  # its handler, run as the rename was about to be made
        os.replace(src, dst)

    disk.replace = replace  # type: ignore[method-assign]
    with pytest.raises(FatalSignal, match="SIGABRT"):
        run_sim(sim_config(loop={"duration": 2.0}, safety={"fault_file": str(latch)}), _stale())
    assert landed
    assert (FaultFile(latch).read() or "").startswith("POSITION_STALE: no valid position sample")
    del disk.replace
    again = run_latched(sim_config(loop={"duration": 0.5}, safety={"fault_file": str(latch)}))
    assert again.report.fault == Fault.LATCHED_BEFORE_START.name and "POSITION_STALE" in again.report.reason
    assert all(en == 0 for _, en, _ in again.commands)


_TMPFS_SCRIPT = r"""
mount -t tmpfs -o size=64k,mode=0700 tmpfs "$STATE" || exit 99
# 1. 60 KiB of filler on the 64 KiB state directory: the reservation cannot be made, the start is refused
head -c 61440 /dev/zero > "$STATE/filler"
"$PY" -m hild sim --config "$CFG" --duration 1 > /dev/null 2> "$OUT/1.err"; echo $? > "$OUT/1.rc"
rm -f "$STATE/filler"
# 2. room at start; the test fills the directory once the loop runs; a fault trips at 3 s
"$PY" -m hild sim --config "$CFG" --duration 3.5 --fault silent:position:at=3 --json "$OUT/2.json" 2> "$OUT/2.err"
echo $? > "$OUT/2.rc"
cat "$STATE/rig.fault" > "$OUT/latch" 2> /dev/null
# 3. space freed: the next start comes up latched; the test stops it with a SIGTERM once it says so (a run
# that never becomes ACTIVE would otherwise wait 10 s past its duration for an operator's reset)
rm -f "$STATE/filler"
"$PY" -m hild sim --config "$CFG" --duration 0.2 --json "$OUT/3.json" 2> "$OUT/3.err" &
echo $! > "$OUT/3.pid.tmp" && mv "$OUT/3.pid.tmp" "$OUT/3.pid"
wait $!; echo $? > "$OUT/3.rc"
"""


@pytest.mark.skipif(os.geteuid() != 0, reason="needs root: a small tmpfs mounted in a private mount namespace")
def test_a_nearly_full_tmpfs_state_directory_refuses_the_start_and_keeps_a_latch(tmp_path: Path) -> None:
    """The issue's reproduction on a real file system: a 64 KiB tmpfs (``unshare --mount``: the mount is the
    child's own and goes with it) as the state directory. With 60 KiB of filler the start is refused (exit 2,
    naming the run file and ENOSPC); with room at start and the directory filled while the daemon runs, a
    POSITION_STALE is latched all the same, and the start after the space is freed comes up latched (and ends
    with exit 3 at the SIGTERM the test sends once it has said so)."""
    unshare = shutil.which("unshare")
    if unshare is None:
        pytest.skip("needs unshare (util-linux) for a private tmpfs mount")
    state, out = tmp_path / "state", tmp_path / "out"
    state.mkdir()
    out.mkdir()
    cfg = tmp_path / "small.toml"
    text = (config_dir() / "sim.toml").read_text()
    assert text.count("[safety]\n") == 1
    cfg.write_text(text.replace("[safety]\n", f"[safety]\nfault_file = {str(state / 'rig.fault')!r}\n"))
    notify = NotifyListener(tmp_path / "notify.sock")
    env = _env(NOTIFY_SOCKET=str(notify.path), STATE=str(state), OUT=str(out), CFG=str(cfg), PY=sys.executable)
    proc = subprocess.Popen([unshare, "--mount", "sh", "-c", _TMPFS_SCRIPT], env=env, cwd=ROOT)
    try:
        notify.wait_for("READY=1", 120)  # run 2's loop runs (run 1 never got there)
        filler = Path(f"/proc/{proc.pid}/root{state}/filler")  # the tmpfs, seen through the child's namespace
        with contextlib.suppress(OSError), filler.open("wb", buffering=0) as f:
            while True:
                f.write(b"\0" * 4096)
        early = [m for m in notify.drain() if "POSITION_STALE" in m]
        assert not early, f"the fault tripped before the directory was full: {early}"  # else nothing was tested
        notify.wait_for("LATCHED_BEFORE_START", 120)  # run 3's loop runs, held in FAULT
        pid = out / "3.pid"
        deadline = time.monotonic() + 10
        while not pid.exists() and time.monotonic() < deadline:
            time.sleep(0.01)
        os.kill(int(pid.read_text()), signal.SIGTERM)
        assert proc.wait(timeout=180) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert (out / "1.rc").read_text().strip() == "2", (out / "1.err").read_text()
    err1 = (out / "1.err").read_text()
    assert "cannot reserve the space of the rig's records" in err1 and "rig.run: ENOSPC" in err1, err1
    assert "Traceback" not in err1
    run2 = json.loads((out / "2.json").read_text())["supervisor"]
    assert run2["fault"] == "POSITION_STALE", run2
    assert (out / "latch").read_text().startswith("POSITION_STALE: no valid position sample")
    run3 = json.loads((out / "3.json").read_text())["supervisor"]
    assert run3["fault"] == "LATCHED_BEFORE_START" and "POSITION_STALE" in run3["reason"], run3
    assert [(e["to"], e["reason"]) for e in run3["events"]][-1] == ("STOPPED", "signal SIGTERM"), run3
    assert (out / "3.rc").read_text().strip() == "3"


def test_the_reserve_keeps_the_space_across_a_reset(tmp_path: Path, disk: FullDisk) -> None:
    """Latch, reset, latch again, all on a full disk: the latch goes back to being the reserve at a reset."""
    latch = FaultFile(tmp_path / "rig.fault")
    latch.reserve()
    disk.full = True
    for reason in ("POSITION_STALE: first", "PRESSURE_LIMIT: second"):
        assert latch.write(reason) and latch.read() == reason
        assert latch.clear() and latch.read() is None
        assert (tmp_path / "rig.fault.reserve").stat().st_size == faultfile.RESERVE_BYTES
    disk.fail = True  # the reason cannot be written: the reserve latches with its placeholder all the same
    assert latch.write("AMP_FAULT: third") and latch.read() == faultfile.PLACEHOLDER
    assert not latch.clear() and "reserve again" in latch.error  # unlatched, but its reserve not made again
    disk.fail = False
    latch.reserve()
    disk.fail_rename = True  # nor renamed (EIO), nor written through a new temp file on the full disk (ENOSPC):
    assert not latch.write("AMP_FAULT: fourth") and "ENOSPC" in latch.error  # not latched on disk, False
    assert latch.read() is None


@pytest.mark.parametrize("which", ["rig.run", "rig.fault.reserve"])
@pytest.mark.parametrize("kind", ["symlink", "hardlink", "directory", "fifo", "huge", "garbage"])
def test_a_hostile_file_in_place_of_a_record_refuses_the_start_or_is_overwritten(
    tmp_path: Path, which: str, kind: str
) -> None:
    """Whatever is planted where a record goes, the start neither follows it, blocks on it nor writes through
    it: a ConfigError naming the file and the errno, or (a huge or garbage file of its own) the file rewritten
    at its size, the previous run counted unclean where the run file was not one hild wrote."""
    state = tmp_path / "state"
    state.mkdir()
    target = tmp_path / "target"
    target.write_bytes(b"precious\n")
    path = state / which
    if kind == "symlink":
        path.symlink_to(target)
    elif kind == "hardlink":
        os.link(target, path)
    elif kind == "directory":
        path.mkdir()
    elif kind == "fifo":
        os.mkfifo(path)
    elif kind == "huge":
        path.write_bytes(b"x" * (10 << 20))
    else:
        path.write_bytes(b"\xff\x00" * 3000)
    cfg = sim_config(safety={"fault_file": str(state / "rig.fault")})
    if kind in ("huge", "garbage"):
        claim = claim_rig(cfg)
        claim.release()
        assert path.stat().st_size == faultfile.RESERVE_BYTES
        if which == "rig.run":
            assert claim.records is not None and (claim.records.unclean or "").startswith("run file unreadable")
    else:
        errname = {"symlink": "ELOOP", "hardlink": "EMLINK", "directory": "EISDIR|EINVAL", "fifo": "ENXIO"}[kind]
        with pytest.raises(ConfigError, match=rf"cannot reserve .*{which}: ({errname})"):
            claim_rig(cfg)
    assert target.read_bytes() == b"precious\n"
