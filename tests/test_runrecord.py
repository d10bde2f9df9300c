"""Every program run leaves its record in the runs directory: Parquet that `hild identify` reads, every telemetry
row, the program file as checked and a JSON of digests, cycles and outcome (on the simulated clock)."""

from __future__ import annotations

import hashlib
import json
from datetime import date
from pathlib import Path
from typing import Any

import pytest

from hild.app.embedded import simulate_in_loop
from hild.app.programs import checked_program
from hild.app.runrecord import run_name
from hild.commission.recording import read_recording
from hild import paths
from hild.errors import ConfigError
from hild.model.scenario import load_scenario
from tests.daemon_support import sim_config
from tests.fakeclock import FakeClock

pytest.importorskip("pyarrow")

SHORT = """\
[program]
name = "short step"
home = 0.0
stop_velocity = 0.02
acceleration = 0.5

[[segments]]
type = "hold"
seconds = 0.2

[[segments]]
type = "ramp"
to = 0.002
velocity = 0.02

[[segments]]
type = "home"
"""


def _run(tmp_path: Path, runs: Path) -> tuple[object, Path]:
    prog_file = tmp_path / "short.toml"
    prog_file.write_text(SHORT)
    lvdt = {"serial": "LVDT 7", "calibrated": date(2026, 6, 1), "due": date(9999, 1, 1), "full_scale": 0.1}
    cfg = sim_config(
        loop={"duration": 0.0}, rig={"programs_dir": str(tmp_path)}, calibration={"position": {**lvdt, "scale": 1.001}}
    )
    clock = FakeClock(read_cost_ns=2_000, keep_sleeps=False)
    program = checked_program(cfg, str(prog_file))
    sim = simulate_in_loop(
        cfg, load_scenario(cfg.sim.scenario), seed=3, clock=clock, sleep=clock.sleep, program=program, runs_dir=runs
    )
    return sim, prog_file


def test_a_program_run_leaves_parquet_identify_reads_the_program_and_its_digests(tmp_path: Path) -> None:
    runs = tmp_path / "runs"
    sim, prog_file = _run(tmp_path, runs)
    (meta_file,) = runs.glob("*.json")
    doc = json.loads(meta_file.read_text())
    stem = meta_file.stem
    assert stem.startswith("sim-short_step-") and stem.endswith("Z")
    assert sorted(p.name for p in runs.iterdir()) == sorted(
        [f"{stem}.json", f"{stem}.parquet", f"{stem}.rows.parquet", f"{stem}.toml", f"{stem}.events.parquet"]
    )
    assert doc["events"] == {"rows": 0, "dropped": 0}  # a program without events: its table is there, empty
    assert doc["outcome"] == "done" and doc["rows_lost"] == 0 and doc["program"] == "short step"
    assert doc["calibrations"] == [
        {"channel": "position", "serial": "LVDT 7", "calibrated": "2026-06-01", "due": "9999-01-01", "full_scale": 0.1,
         "unit": "m", "scale": 1.001, "offset": 0.0, "zero": 0.0, "zeroed_utc": ""}
    ]  # fmt: skip
    assert doc["program_sha256"] == hashlib.sha256(prog_file.read_bytes()).hexdigest()
    assert (runs / f"{stem}.toml").read_bytes() == prog_file.read_bytes()
    assert doc["config_sha256"] == hashlib.sha256(Path(doc["config"]).read_bytes()).hexdigest()
    # the run spans the start (READY) to back in READY: the READY->ACTIVE and ACTIVE->READY transitions inside
    rows = sim.rows
    span = rows[(rows["cycle"] >= doc["start_cycle"]) & (rows["cycle"] <= doc["end_cycle"])]
    assert doc["rows"] == span.size and doc["end_cycle"] > doc["start_cycle"]
    assert span["state"][0] != span["state"][span.size // 2]  # READY at the start, ACTIVE in the middle
    rec = read_recording(runs / f"{stem}.parquet")
    assert rec.n == doc["controlled_rows"] > 200 and rec.yd is not None
    assert abs(rec.rate - 1000.0) < 1.0 and rec.meta["config_sha256"] == doc["config_sha256"]
    assert float(abs(rec.y[-1] - 0.0)) < 5e-4  # back home
    import pyarrow.parquet as pq

    full = pq.read_table(str(runs / f"{stem}.rows.parquet"))
    assert full.num_rows == doc["rows"] and "lateness_us" in full.column_names


def test_run_names_are_safe_and_a_runs_dir_that_cannot_be_written_is_refused_first(tmp_path: Path) -> None:
    assert run_name("rig1", "a/b c", 0.0) == "rig1-a_b_c-19700101T000000Z"
    blocker = tmp_path / "file"
    blocker.write_text("")
    cfg = sim_config(loop={"duration": 0.0})
    with pytest.raises(ConfigError, match=r"rig.runs_dir = .*file/runs"):
        simulate_in_loop(cfg, load_scenario(cfg.sim.scenario), runs_dir=blocker / "runs")


def test_hild_sim_runs_option_records_the_program_run(tmp_path: Path) -> None:
    from hild.cli import main as hild
    from tests.fakeclock import hild_sim_on

    prog_file = tmp_path / "short.toml"
    prog_file.write_text(SHORT)
    runs = tmp_path / "runs"
    config = tmp_path / "sim.toml"  # the shipped one, with this folder for its programs
    shipped = (paths.config_dir() / "sim.toml").read_text()
    config.write_text(shipped.replace("[rig]", f"[rig]\nprograms_dir = {str(tmp_path)!r}", 1))
    with hild_sim_on(FakeClock(read_cost_ns=2_000, keep_sleeps=False)):
        args = ["sim", "--config", str(config), "--program", "short", "--runs", str(runs), "--seed", "2"]
        assert hild(args) == 0
    (meta_file,) = runs.glob("sim-short_step-*.json")
    doc = json.loads(meta_file.read_text())
    assert doc["outcome"] == "done" and doc["config"].endswith("sim.toml")
    assert read_recording(meta_file.with_suffix(".parquet")).n == doc["controlled_rows"]


def test_the_drive_files_a_program_plays_are_copied_beside_its_run_with_their_sha256(tmp_path: Path) -> None:
    t = [k * 0.01 for k in range(101)]
    drive = tmp_path / "bump.csv"
    drive.write_text("t,position\n" + "".join(f"{x:.2f},{0.001 * (x * (1.0 - x)) * 4:.7f}\n" for x in t))
    prog_file = tmp_path / "drv.toml"
    prog_file.write_text(
        '[program]\nname = "drv"\n[[segments]]\ntype = "drive"\nfile = "bump.csv"\ncutoff = 5.0\nblend = 0.1\n'
        '[[segments]]\ntype = "home"\n'
    )
    cfg = sim_config(loop={"duration": 0.0}, rig={"programs_dir": str(tmp_path)})
    clock = FakeClock(read_cost_ns=2_000, keep_sleeps=False)
    program = checked_program(cfg, "drv")
    runs = tmp_path / "runs"
    simulate_in_loop(
        cfg, load_scenario(cfg.sim.scenario), seed=3, clock=clock, sleep=clock.sleep, program=program, runs_dir=runs
    )
    (meta_file,) = runs.glob("*.json")
    doc = json.loads(meta_file.read_text())
    (entry,) = doc["drive_files"]
    assert entry["sha256"] == hashlib.sha256(drive.read_bytes()).hexdigest() and entry["not_copied"] == ""
    assert (runs / entry["file"]).read_bytes() == drive.read_bytes() and entry["file"] in doc["files"]
    # a drive file changed between the check and the run's end is not copied as if it were the one played
    program = checked_program(cfg, "drv")
    drive.write_text(drive.read_text().replace("0.00,", "0.000,", 1))
    runs2 = tmp_path / "runs2"
    simulate_in_loop(
        cfg, load_scenario(cfg.sim.scenario), seed=3, clock=clock, sleep=clock.sleep, program=program, runs_dir=runs2
    )
    (meta2,) = runs2.glob("*.json")
    (entry2,) = json.loads(meta2.read_text())["drive_files"]
    assert entry2["not_copied"] == "changed since it was checked" and entry2["file"] == ""
    assert not list(runs2.glob("*.drive0.csv"))


def test_every_file_of_a_run_record_is_fsynced_before_its_rename_and_the_directory_after(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A power cut after the record was renamed into place must not leave an empty JSON (the test's count a resume
    goes on from, lost) or a JSON naming empty or missing files: each file is fsynced before it is renamed into
    place, and the runs directory after the JSON's rename."""
    import os
    import stat

    from hild.app import runrecord

    order: list[tuple[str, str]] = []
    real_fsync, real_replace = os.fsync, os.replace

    def fsync(fd: int) -> None:
        path = os.readlink(f"/proc/self/fd/{fd}")
        order.append(("dir" if stat.S_ISDIR(os.fstat(fd).st_mode) else "fsync", os.path.basename(path)))
        real_fsync(fd)

    def replace(src: Any, dst: Any) -> None:
        real_replace(src, dst)
        order.append(("rename", os.path.basename(dst)))

    runs = tmp_path / "runs"
    monkeypatch.setattr(runrecord.os, "fsync", fsync)
    monkeypatch.setattr(runrecord.os, "replace", replace)
    _run(tmp_path, runs)
    monkeypatch.undo()
    (meta_file,) = runs.glob("*.json")
    doc = json.loads(meta_file.read_text())
    for name in [*doc["files"], meta_file.name]:
        renamed = order.index(("rename", name))
        assert ("fsync", f".{name}.tmp") in order[:renamed], name
    assert ("dir", "runs") in order[order.index(("rename", meta_file.name)) :]


def test_a_runs_dir_refused_for_a_full_disk_is_left_without_its_probe(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """On a full disk the probe file is made (an inode is free) but its bytes cannot be written: the start is
    refused naming why, and no probe is left behind in the runs directory at each refused start."""
    import errno

    from hild.app.runrecord import checked_runs_dir

    def full(self: Path, data: bytes) -> int:
        with open(self, "wb"):
            pass
        raise OSError(errno.ENOSPC, "No space left on device", str(self))

    monkeypatch.setattr(Path, "write_bytes", full)
    runs = tmp_path / "runs"
    with pytest.raises(ConfigError, match=r"runs cannot be recorded there \(No space left on device\)"):
        checked_runs_dir(sim_config(loop={"duration": 0.0}), runs)
    monkeypatch.undo()
    assert list(runs.iterdir()) == []


def test_a_row_the_loop_is_writing_over_is_not_recorded_under_the_old_rows_number(tmp_path: Path) -> None:
    """The recorder copies on its own thread. Caught between the loop's pack of row 4 into the slot of row 0 (a
    ring of 4) and its store of the counter, the copy has row 4's values in row 0's place: that row is lost
    (counted), never recorded as row 0 (which would record cycle 4 twice and lose row 0 uncounted)."""
    from hild.app.runrecord import RunRecorder, _OpenRun
    from hild.telemetry import ring as ringmod
    from hild.telemetry.schema import FIELD_NAMES, rows_to_array

    ring = ringmod.TelemetryRing(4)
    cycle = FIELD_NAMES.index("cycle")

    def row(n: int) -> list[float | int]:
        v: list[float | int] = [0] * len(FIELD_NAMES)
        v[cycle] = n
        return v

    for n in range(5):
        ring.write_values(*row(n))
    ringmod._COUNTER.pack_into(ring._buf, ringmod._COUNTER_OFFSET, 4)  # row 4 packed, not yet counted
    rec = RunRecorder(sim_config(), ring, tmp_path)
    try:
        run = _OpenRun(None, 0, 0.0)  # type: ignore[arg-type]
        rec._drain(run, 4)
    finally:
        rec.close()
    assert list(rows_to_array(b"".join(run.chunks))["cycle"]) == [1, 2, 3]
    assert run.lost == 1 and run.next_seq == 4
