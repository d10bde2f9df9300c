"""What ``hild identify`` reads from an .rrd is what the daemon's telemetry writes: ``hild sim --record`` rows read
back by :func:`hild.commission.recording.read_recording` match the run's own recording of the controlled part.

The runs are ``hild sim`` itself (its CLI, in this process) with the loop on a simulated clock, so the files
are the same on a busy machine as on a quiet one; a stall of the host is put in where a test wants one.
"""

from __future__ import annotations

import functools
import json
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hild.cli import main as hild_main
from hild.commission.checks import check_recording
from hild.commission.recording import read_recording
from hild.commission.rrd import rigs_in
from hild.errors import RecordingError
from hild.telemetry.ingest import write_rrd
from hild.telemetry.schema import ROW_SIZE, encode_batch, rows_to_array
from tests.fakeclock import FakeClock

RUN_S = 2.5
STALL_AT_CYCLE = 1000  # the host takes the CPU away for STALL_S once, this many cycles into the run
STALL_S = 0.03


class StallingClock(FakeClock):
    """A simulated clock whose ``stall_at``-th sleep ends ``stall_ns`` late (a hypervisor stealing the CPU)."""

    def __init__(self, stall_at: int = -1, stall_ns: int = 0) -> None:
        super().__init__(read_cost_ns=2_000, keep_sleeps=False)
        self.stall_at, self.stall_ns = stall_at, stall_ns

    def sleep(self, seconds: float) -> None:
        super().sleep(seconds)
        if self.sleep_calls == self.stall_at:
            self.now += self.stall_ns


def sim_files(d: Path, clock: FakeClock) -> dict[str, Path]:
    """``hild sim --record --recording --json`` for RUN_S s on rig bench2, its loop on ``clock``."""
    import hild.cli.sim as sim_cli

    files = {"rrd": d / "run.rrd", "csv": d / "run.csv", "json": d / "run.json"}
    argv = ["sim", "--duration", str(RUN_S), "--rig", "bench2", "--record", str(files["rrd"]),
            "--recording", str(files["csv"]), "--json", str(files["json"])]  # fmt: skip
    on_clock = functools.partial(sim_cli.simulate_in_loop, clock=clock, sleep=clock.sleep)
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(sim_cli, "simulate_in_loop", on_clock)
        assert hild_main(argv) == 0
    return files


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """One ``hild sim`` run writing its telemetry as .rrd and its controlled part as CSV."""
    return sim_files(tmp_path_factory.mktemp("ident-rrd"), StallingClock())


def test_the_rrd_of_a_daemon_run_reads_as_its_controlled_part(run: dict[str, Path]) -> None:
    rrd = read_recording(run["rrd"], rig="bench2")
    csv = read_recording(run["csv"])
    assert rrd.n == csv.n == round(RUN_S * 1000)
    assert csv.t[0] > 0.0  # the controlled part starts after INIT and READY: the run's time, not 0
    np.testing.assert_allclose(rrd.t, csv.t, atol=1e-9)  # both readers: the run's time
    for name in ("u", "y", "p1", "p2", "yd"):
        np.testing.assert_allclose(getattr(rrd, name), getattr(csv, name), rtol=1e-9, atol=1e-12, err_msg=name)
    assert rrd.yd is not None and np.isfinite(rrd.yd).all() and rrd.rate == pytest.approx(1000.0, rel=1e-6)
    assert rrd.meta["rrd_rig"] == "bench2" and rrd.meta["rrd_window"].startswith("samples ")
    assert rigs_in(run["rrd"]) == ["bench2"]


def test_every_sample_of_the_run_when_asked(run: dict[str, Path]) -> None:
    out = json.loads(run["json"].read_text())
    whole = read_recording(run["rrd"], rig="bench2", control_only=False)
    assert whole.n == out["loop"]["cycles"]  # every cycle of the run: INIT, READY, re-arm and STOPPED included
    assert whole.yd is not None and np.isnan(whole.yd).sum() >= 3  # those have no reference


def test_identify_reads_the_rrd_as_it_reads_the_csv(run: dict[str, Path], capsys: pytest.CaptureFixture[str]) -> None:
    """Same recording, same verdict (a 2.5 s sine is too short to identify; the reasons must be the same)."""
    outs = []
    for argv in ([str(run["rrd"]), "--rig", "bench2"], [str(run["csv"])]):
        code = hild_main(["identify", *argv, "--quiet"])
        outs.append((code, capsys.readouterr().err.partition("unusable for identification")[2]))
    assert outs[0] == outs[1] and outs[0][0] == 2 and "too short" in outs[0][1] and "NaN" not in outs[0][1]


def test_rigs_are_told_apart_and_two_runs_in_one_file_are_refused(run: dict[str, Path], tmp_path: Path) -> None:
    whole = read_recording(run["rrd"], rig="bench2", control_only=False)
    rows = np.zeros(whole.n, dtype=rows_to_array(b"").dtype)
    for k, v in whole.columns().items():
        rows[k] = v
    rows["cycle"] = np.arange(whole.n)
    rows["state"], rows["enable"] = 2, 1
    raw = rows.tobytes()
    two = [encode_batch(rig, i, raw[i * ROW_SIZE : (i + 500) * ROW_SIZE]) for rig in ("a", "b")
           for i in range(0, whole.n, 500)]  # fmt: skip
    write_rrd(tmp_path / "two.rrd", two)
    assert rigs_in(tmp_path / "two.rrd") == ["a", "b"]
    with pytest.raises(RecordingError, match=r"rigs a, b in the file: name one"):
        read_recording(tmp_path / "two.rrd")
    assert read_recording(tmp_path / "two.rrd", rig="b", control_only=False).n == whole.n
    write_rrd(tmp_path / "again.rrd", [*two[: len(two) // 2], *two[: len(two) // 2]])  # rig a restarted
    with pytest.raises(RecordingError, match=r"appears more than once: the file holds more than one run"):
        read_recording(tmp_path / "again.rrd", rig="a")


def test_identify_rig_option_is_for_rrd_only(run: dict[str, Path], capsys: pytest.CaptureFixture[str]) -> None:
    assert hild_main(["identify", str(run["csv"]), "--rig", "bench2"]) == 2
    assert "--rig bench2: only for an .rrd recording" in capsys.readouterr().err


def _problems(rec: Any) -> list[str]:
    with pytest.raises(RecordingError) as err:
        check_recording(rec)
    return str(err.value).splitlines()[1:]


def test_both_readers_name_a_gap_at_the_same_time(tmp_path: Path) -> None:
    """A stall of the host skips deadlines: a gap in t. The .rrd and the CSV of that run name it at the same
    time, the run's time of the last sample before it."""
    files = sim_files(tmp_path, StallingClock(stall_at=STALL_AT_CYCLE, stall_ns=round(STALL_S * 1e9)))
    rrd, csv = read_recording(files["rrd"], rig="bench2"), read_recording(files["csv"])
    assert rrd.n == csv.n
    np.testing.assert_allclose(rrd.t, csv.t, atol=1e-9)
    gaps = [[p for p in _problems(r) if " gap(s) " in p] for r in (rrd, csv)]
    assert gaps[0] == gaps[1] and len(gaps[0]) == 1, gaps
    found = re.search(r"the longest ([0-9.e-]+) s at t = ([0-9.e-]+) s", gaps[0][0])
    assert found is not None, gaps[0][0]
    longest, at = float(found[1]), float(found[2])
    assert longest >= STALL_S  # the skipped deadlines, and the cycle itself
    i = int(np.argmax(np.diff(csv.t)))
    assert at == pytest.approx(csv.t[i], abs=1e-5) and csv.t[i] > csv.t[0]  # the run's time, not from 0


def test_the_rrd_of_a_run_with_a_load_cell_gives_its_force_as_the_run_s_recording_does(tmp_path: Path) -> None:
    """On the specimen scenario the viewer logs ``force`` = [fd, force]; the .rrd read back has the recording's
    ``f``, sample for sample the same as the CSV of ``hild sim --recording`` (which a specimen is identified
    from); on the plain scenario (no load cell: NaN) it has none."""
    import hild.cli.sim as sim_cli
    from hild.paths import config_dir

    clock = StallingClock()
    files = {"rrd": tmp_path / "run.rrd", "csv": tmp_path / "run.csv"}
    specimen = config_dir() / "scenarios" / "specimen.toml"
    argv = ["sim", "--duration", "1.5", "--rig", "bench3", "--scenario", str(specimen), "--record", str(files["rrd"]),
            "--recording", str(files["csv"])]  # fmt: skip
    on_clock = functools.partial(sim_cli.simulate_in_loop, clock=clock, sleep=clock.sleep)
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(sim_cli, "simulate_in_loop", on_clock)
        assert hild_main(argv) == 0
    rrd, csv = read_recording(files["rrd"], rig="bench3"), read_recording(files["csv"])
    assert csv.f is not None and rrd.f is not None and rrd.n == csv.n
    np.testing.assert_allclose(rrd.f, csv.f, rtol=1e-9, atol=1e-9)
    assert float(np.ptp(rrd.f)) > 100.0  # the specimen loaded by the sine: a force that moves


def test_the_rrd_of_a_run_without_a_load_cell_has_no_force(run: dict[str, Path]) -> None:
    rrd = read_recording(run["rrd"], rig="bench2")
    assert rrd.f is None and rrd.meta["rrd_force"].startswith("not used: ")
