"""The restart interlock: an unclean end of the previous run is known at the next start."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from hild.daemon.supervisor import Fault
from hild.host.runstate import RigRecords, RunState, lock_file_of, run_file_of
from hild.paths import config_dir
from tests.daemon_support import run_latched, run_sim, sim_config
from tests.test_daemon_process import ROOT, NotifyListener, _env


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


# -- a missing run file --------------------------------------------------------------------------------------


def test_a_run_file_deleted_while_running_then_a_kill_counts_as_unclean(tmp_path: Path) -> None:
    records = RigRecords(str(tmp_path / "rig1.fault"))
    assert not records.ran_before()
    records.open()  # the first start ever: nothing latched, nothing unclean
    assert records.latched is None and records.unclean is None
    records.run.start()
    records.run.state("ACTIVE")
    (tmp_path / "rig1.run").unlink()  # deleted while ACTIVE; then SIGKILL: nothing more is written
    after = RigRecords(str(tmp_path / "rig1.fault"))
    assert after.ran_before()  # the latch's reserve is there
    after.open()
    assert after.unclean is not None and "rig1.run missing at start" in after.unclean
    assert after.run.previous(ran_before=True) == after.unclean  # the reserved record keeps saying so


def test_a_fresh_directory_is_a_first_start_and_a_missing_run_file_is_made_again(tmp_path: Path) -> None:
    """A fresh install starts clean; a run file deleted while the daemon runs is made again at its next write
    (here the stop), so that a clean stop is still known as one."""
    latch = tmp_path / "rig.fault"
    cfg = sim_config(loop={"duration": 1.0}, safety={"fault_file": str(latch)})

    def delete(daemon, now_ns: int) -> None:
        run_file = tmp_path / "rig.run"
        if daemon.supervisor.state.name == "ACTIVE" and run_file.exists():
            run_file.unlink()

    first = run_sim(cfg, on_cycle=delete)
    assert first.report.fault == Fault.NONE.name, first.report.reason
    assert RunState(tmp_path / "rig.run").previous(ran_before=True) is None  # made again: "clean stop"
    again = run_sim(sim_config(loop={"duration": 0.5}, safety={"fault_file": str(latch)}))
    assert again.report.fault == Fault.NONE.name, again.report.reason


def test_a_sigkill_after_the_run_file_was_deleted_restarts_unclean(tmp_path: Path) -> None:
    """The issue's case: ``hild sim`` ACTIVE, its run file deleted, SIGKILL: the restart comes up latched
    UNCLEAN_EXIT naming the missing run file, and never enables the valve."""
    state = tmp_path / "state"
    state.mkdir()
    cfg = tmp_path / "sim.toml"
    text = (config_dir() / "sim.toml").read_text()
    assert text.count("[safety]\n") == 1
    cfg.write_text(text.replace("[safety]\n", f"[safety]\nfault_file = {str(state / 'rig.fault')!r}\n"))
    notify = NotifyListener(tmp_path / "notify.sock")
    proc = subprocess.Popen(
        [sys.executable, "-m", "hild", "sim", "--config", str(cfg), "--duration", "60"],
        env=_env(NOTIFY_SOCKET=str(notify.path)),
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        notify.wait_for("STATUS=ACTIVE", 120)
        (state / "rig.run").unlink()
        proc.kill()
        proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    restart = run_latched(sim_config(loop={"duration": 0.5}, safety={"fault_file": str(state / "rig.fault")}))
    assert restart.report.fault == Fault.UNCLEAN_EXIT.name, restart.report.reason
    assert "rig.run missing at start" in restart.report.reason
    assert all(en == 0 for _, en, _ in restart.commands)
