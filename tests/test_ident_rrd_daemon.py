"""What ``hild identify`` reads from an .rrd is what the daemon's telemetry writes: ``hild sim --record`` rows read
back by :func:`hild.commission.recording.read_recording` match the run's own recording of the controlled part."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from hild.commission.recording import read_recording
from hild.commission.rrd import rigs_in
from hild.errors import RecordingError
from hild.telemetry.ingest import write_rrd
from hild.telemetry.schema import ROW_SIZE, encode_batch, rows_to_array
from tests.daemon_telemetry_support import ROOT

RUN_S = 2.5


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """One real ``hild sim`` run writing its telemetry as .rrd and its controlled part as CSV."""
    d = tmp_path_factory.mktemp("ident-rrd")
    files = {"rrd": d / "run.rrd", "csv": d / "run.csv", "json": d / "run.json"}
    argv = [sys.executable, "-m", "hild", "sim", "--duration", str(RUN_S), "--rig", "bench2",
            "--record", str(files["rrd"]), "--recording", str(files["csv"]), "--json", str(files["json"])]  # fmt: skip
    p = subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    return files


def test_the_rrd_of_a_daemon_run_reads_as_its_controlled_part(run: dict[str, Path]) -> None:
    rrd = read_recording(run["rrd"], rig="bench2")
    csv = read_recording(run["csv"])
    assert rrd.n == csv.n == round(RUN_S * 1000)
    np.testing.assert_allclose(rrd.t, csv.t - csv.t[0], atol=1e-9)  # the rrd reader starts its time at 0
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


def test_identify_reads_the_rrd_as_it_reads_the_csv(run: dict[str, Path]) -> None:
    """Same recording, same verdict (a 2.5 s sine is too short to identify; the reasons must be the same)."""
    outs = []
    for argv in ([str(run["rrd"]), "--rig", "bench2"], [str(run["csv"])]):
        p = subprocess.run([sys.executable, "-m", "hild", "identify", *argv, "--quiet"], cwd=ROOT,
                           capture_output=True, text=True, timeout=300)  # fmt: skip
        outs.append((p.returncode, p.stderr.partition("unusable for identification")[2]))
    assert outs[0] == outs[1] and outs[0][0] == 1 and "too short" in outs[0][1] and "NaN" not in outs[0][1]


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


def test_identify_rig_option_is_for_rrd_only(run: dict[str, Path]) -> None:
    p = subprocess.run([sys.executable, "-m", "hild", "identify", str(run["csv"]), "--rig", "bench2"], cwd=ROOT,
                       capture_output=True, text=True, timeout=120)  # fmt: skip
    assert p.returncode == 2 and "--rig bench2: only for an .rrd recording" in p.stderr
