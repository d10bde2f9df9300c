"""`hild report` of a run in force control: the archive says the run's mode, and the report shows the force
against fd [N] and its error (yd is NaN in such a run), read from the run's telemetry rows."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from hild.app.runrecord import RunRecorder
from hild.app.runreport import analyse, load_run, load_runs
from hild.cli import main
from hild.errors import RunRecordError
from tests.daemon_support import run_sim
from tests.report_support import write_run
from tests.test_force_mode import force_rig

pytest.importorskip("pyarrow")
pytest.importorskip("matplotlib")
pytestmark = pytest.mark.xdist_group("force-mode")


@pytest.fixture(scope="module")
def force_record(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A recorded run of the config's force sine (1000 +- 500 N at 1 Hz, the ESO force law on the specimen)."""
    runs = tmp_path_factory.mktemp("force") / "runs"
    runs.mkdir()
    cfg = force_rig(
        loop={"duration": 3.0},
        reference={"mode": "force", "trajectory": "sine1hz", "scenario": "specimen", "autostart": True},
    )

    def hook(d, now_ns: int) -> None:  # type: ignore[no-untyped-def]
        if d.runs is None:
            d.runs = RunRecorder(d.cfg, d.ring, runs)

    run = run_sim(cfg, on_cycle=hook, spy=False)
    assert run.report.fault == "NONE", run.report.reason
    run.daemon.runs.close()
    (path,) = run.daemon.runs.written
    return path


def test_a_force_run_s_record_says_force_and_its_report_is_force_against_fd(
    force_record: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    doc = json.loads(force_record.read_text())
    assert doc["mode"] == "force" and doc["controlled_rows"] > 2500
    rep = analyse(load_runs([str(force_record)]))
    assert (rep.mode, rep.quantity, rep.unit) == ("force", "force", "N")
    assert rep.rows == doc["controlled_rows"]
    mean_e = rep.error_abs_sum / rep.rows
    assert 0.5 < mean_e < 12.0 and rep.error_max < 100.0  # newtons: the load cell's 5 N noise and the law's error
    c = rep.cycles
    assert c.n >= 2
    assert np.nanmax(c.ref_peak) == pytest.approx(1500.0, abs=1.0)
    assert np.nanmin(c.ref_valley) == pytest.approx(500.0, abs=1.0)
    assert np.nanmax(np.abs(c.fb_peak - c.ref_peak)) < 50.0
    out = tmp_path / "force.html"
    code = main(["report", str(force_record), "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 0, err
    page = out.read_text()
    for shown in ("force [N]", "mean |e| [N]", "ref peak [N]", "Force, reference, error", "(force) with a hysteresis"):
        assert shown in page
    assert "[mm]" not in page
    assert page.count("data:image/png;base64,") == 2  # the time plots and the cycle plots


def test_a_position_run_is_reported_in_mm_as_before(tmp_path: Path) -> None:
    rep = analyse([load_run(str(write_run(tmp_path / "runs", n=3000)))])
    assert (rep.mode, rep.unit, rep.scale) == ("position", "mm", 1e3)


def test_a_record_of_an_unknown_mode_or_of_both_modes_is_refused(force_record: Path, tmp_path: Path) -> None:
    bad = write_run(tmp_path / "a", n=3000, doc={"mode": "torque"})
    with pytest.raises(RunRecordError, match=r"key 'mode' = 'torque': expected one of position, force"):
        load_run(str(bad))
    for junk in ([1], {"a": 1}, None, "x" * 10_000):
        path = write_run(tmp_path / "b", n=3000, doc={"mode": junk})
        with pytest.raises(RunRecordError, match=r"key 'mode'"):
            load_run(str(path))
    pos = write_run(tmp_path / "c", n=3000)
    with pytest.raises(RunRecordError, match=r"both force and position control"):
        analyse([load_run(str(pos)), load_run(str(force_record))])
