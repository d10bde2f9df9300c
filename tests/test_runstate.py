"""The restart interlock: an unclean end of the previous run is known at the next start."""

from __future__ import annotations

from pathlib import Path

from hild.host.runstate import RunState, lock_file_of, run_file_of


def test_clean_and_unclean_ends(tmp_path: Path) -> None:
    path = run_file_of(str(tmp_path / "rig1.fault"))
    assert path == tmp_path / "rig1.run" and lock_file_of(str(tmp_path / "rig1.fault")) == tmp_path / "rig1.lock"
    rs = RunState(path)
    assert rs.previous() is None  # first start ever
    assert rs.running()
    rs.state("ACTIVE")
    crashed = RunState(path).previous()  # what the next start sees after a SIGKILL now
    assert crashed is not None and crashed.startswith("running pid") and crashed.endswith("last state ACTIVE")
    rs.clean_stop("STOPPED")
    assert RunState(path).previous() is None
    path.write_bytes(b"\xff\xfe")  # garbage: counts as unclean
    assert (RunState(path).previous() or "").startswith("run file unreadable")


def test_no_latch_no_interlock() -> None:
    assert run_file_of("") is None
    rs = RunState(None)
    assert not rs.enabled and rs.previous() is None and rs.running()
