"""Recordings: CSV and Parquet round trips, units, the .rrd reader, bad recordings named (candump logs:
test_ident_candump.py)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from hild.commission.checks import check_recording, resample_uniform
from hild.commission.recording import Recording, read_recording
from hild.errors import RecordingError
from hild.model.scenario import Scenario


@pytest.fixture(scope="module")
def rec(realistic_recording: tuple[Scenario, Recording]) -> Recording:
    return realistic_recording[1]


def _copy(rec: Recording, **changes: object) -> Recording:
    return dataclasses.replace(rec, **changes)  # type: ignore[arg-type]


@pytest.mark.parametrize("suffix", [".csv", ".parquet"])
def test_round_trip(rec: Recording, tmp_path: Path, suffix: str) -> None:
    path = tmp_path / f"r{suffix}"
    rec.write(path)
    back = read_recording(path)
    for name, col in rec.columns().items():
        np.testing.assert_allclose(back.columns()[name], col, rtol=1e-9, atol=1e-12, err_msg=name)
    assert back.meta["scenario"] == "realistic" and back.source == rec.source
    assert back.rate == pytest.approx(1000.0)


def test_csv_header_names_units_and_other_units_are_converted(rec: Recording, tmp_path: Path) -> None:
    path = tmp_path / "r.csv"
    rec.write_csv(path)
    lines = path.read_text().splitlines()
    header = next(line for line in lines if not line.startswith("#"))
    assert header == "t_s,u_V,y_m,p1_Pa,p2_Pa,yd_m"
    data = np.column_stack([rec.t * 1e3, rec.u, rec.y * 1e3, rec.p1 / 1e5, rec.p2 / 1e5])
    other = tmp_path / "mm.csv"
    np.savetxt(other, data, delimiter=",", header="t_ms,u_V,y_mm,p1_bar,p2_bar", comments="", fmt="%.12g")
    back = read_recording(other)
    np.testing.assert_allclose(back.y, rec.y, rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(back.p1, rec.p1, rtol=1e-9)
    assert back.units["y"] == "mm"
    check_recording(back)


def _problem(rec: Recording, match: str) -> None:
    with pytest.raises(RecordingError, match=match):
        check_recording(rec)


def test_nan_is_named_with_its_time(rec: Recording) -> None:
    y = rec.y.copy()
    y[1234] = np.nan
    _problem(_copy(rec, y=y), r"y: 1 NaN or infinite sample\(s\), first at sample 1234 \(t = 1.234 s\)")


def test_time_that_does_not_increase_is_named(rec: Recording) -> None:
    t = rec.t.copy()
    t[500] = t[499]
    _problem(_copy(rec, t=t), r"t: time does not increase at sample 500")


def test_too_short(rec: Recording) -> None:
    _problem(
        rec.slice(0, 1500), r"too short: 1500 samples over 1.5 s; identification needs at least 2000 samples"
    )


def test_saturated_command(rec: Recording) -> None:
    u = rec.u.copy()
    u[::50] = 10.0
    _problem(_copy(rec, u=u), r"u: command saturated at \+-10 V on 2.0% of samples")


def test_position_in_mm_labelled_m(rec: Recording) -> None:
    _problem(
        _copy(rec, y=rec.y * 1e3 + 1.0),
        r"y: \|position\| reaches .* above 0.5 m for column unit 'm' \(is it in mm\?\)",
    )


def test_pressures_in_bar_labelled_pa(rec: Recording) -> None:
    _problem(
        _copy(rec, p1=rec.p1 / 1e5, p2=rec.p2 / 1e5),
        r"median p1 \+ p2 = 100 Pa, below 1 bar: "
        r"not a pressurised axis in unit 'Pa' \(is it in bar or MPa\?\)",
    )


def test_command_in_mv_labelled_v(rec: Recording) -> None:
    _problem(
        _copy(rec, u=rec.u * 1e3),
        r"u: \|command\| reaches .* beyond the amplifier range \+-10 V \(is it in mV\?\)",
    )


def test_time_in_ms_labelled_s(rec: Recording) -> None:
    _problem(_copy(rec, t=rec.t * 1e3), r"t: sample period 1 s is above 20 ms \(50 Hz\) \(is t in ms\?\)")


def test_a_band_without_excitation_names_what_cannot_be_identified(rec: Recording) -> None:
    """Keep only what is below 3 Hz: the high band is empty."""
    from scipy.signal import butter, sosfiltfilt

    sos = butter(6, 3.0, fs=1000.0, output="sos")
    slow = _copy(rec, y=sosfiltfilt(sos, rec.y), p1=sosfiltfilt(sos, rec.p1), p2=sosfiltfilt(sos, rec.p2))
    rng = np.random.default_rng(0)
    slow.y += rng.standard_normal(slow.n) * 4e-5
    slow.p1 += rng.standard_normal(slow.n) * 2e3
    slow.p2 += rng.standard_normal(slow.n) * 2e3
    _problem(slow, r"no excitation in the high band 5-25 Hz .*: m, beta_e/V_t, C_t and the valve lag")


def test_missing_column_and_unknown_unit(tmp_path: Path) -> None:
    f = tmp_path / "a.csv"
    f.write_text("t_s,u_V,y_m,p1_Pa\n0,0,0,1\n")
    with pytest.raises(RecordingError, match=r"missing column\(s\) for p2"):
        read_recording(f)
    f.write_text("t_s,u_V,y_ft,p1_Pa,p2_Pa\n0,0,0,1,1\n")
    with pytest.raises(
        RecordingError, match=r"column 'y_ft': unit 'ft' is not a unit of y \(expected one of m, mm, um\)"
    ):
        read_recording(f)
    f.write_text("t_s,u_V,y_m,p1_Pa,p2_Pa\n0,0,0,1\n")
    with pytest.raises(RecordingError, match="4 values per row but 5 column names"):
        read_recording(f)
    with pytest.raises(RecordingError, match=r"unknown recording format '\.txt'"):
        (tmp_path / "a.txt").write_text("x")
        read_recording(tmp_path / "a.txt")


def test_resample_holds_the_command_and_interpolates_sensors(rec: Recording) -> None:
    jittered = _copy(rec, t=rec.t + np.random.default_rng(1).uniform(0, 4e-4, rec.n))
    with pytest.raises(RecordingError, match="sampling is not uniform"):
        check_recording(jittered)
    even = resample_uniform(jittered, 1000.0)
    assert np.allclose(np.diff(even.t), 1e-3)
    assert set(np.unique(even.u)) <= set(np.unique(rec.u))


# -- rrd ----------------------------------------------------------------------------------------------------


def test_rrd_with_the_telemetry_layout(
    rec: Recording, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import rerun as rr

    monkeypatch.setenv("HOME", str(tmp_path))
    short = rec.slice(0, 2000)
    stream = rr.RecordingStream("hild-test")
    path = tmp_path / "run.rrd"
    stream.save(str(path))
    index = [rr.TimeColumn("t", duration=short.t + 5.0)]
    for leaf, series in (
        ("tracking", [short.yd * 1e3, short.y * 1e3]),
        ("command", [short.u]),
        ("pressure", [short.p1 / 1e6, short.p2 / 1e6]),
    ):
        flat = np.column_stack(series).ravel()
        stream.send_columns(
            f"rigs/bench/{leaf}",
            indexes=index,
            columns=rr.Scalars.columns(scalars=flat).partition([len(series)] * short.n),
        )
    stream.flush()
    stream.disconnect()
    back = read_recording(path)
    assert back.meta["rrd_rig"] == "bench" and back.n == short.n
    np.testing.assert_allclose(back.t, short.t + 5.0, atol=1e-9)  # the time as logged: the run's, not from 0
    np.testing.assert_allclose(back.y, short.y, rtol=1e-12)
    np.testing.assert_allclose(back.p2, short.p2, rtol=1e-12)
    with pytest.raises(RecordingError, match=r"no entity 'rigs/other/tracking'"):
        read_recording(path, rig="other")


def test_position_in_mm_within_the_range_is_caught_by_the_mass(rec: Recording) -> None:
    """A position 1000x too large that still fits 0.5 m passes the range check, not the motion equation."""
    from hild.commission.identify import identify
    from hild.model.params import PlantParams

    small = _copy(rec, y=rec.y * 1e3 * 0.05)  # a 0.25 mm-scale run written in mm, labelled m
    with pytest.raises(RecordingError, match=r"moving mass of .* x the nominal 300 kg: check the units of y"):
        identify(small, PlantParams())


def test_from_rows_takes_the_daemons_structured_rows(rec: Recording) -> None:
    dtype = [("cycle", "u8"), ("t", "f8"), ("yd", "f4"), ("y", "f4"), ("p1", "f4"), ("p2", "f4"), ("u", "f4")]
    rows = np.zeros(rec.n, dtype=dtype)
    for k in ("t", "yd", "y", "p1", "p2", "u"):
        rows[k] = rec.columns()[k]
    back = Recording.from_rows(rows, source="rig A", meta={"rig": "A"})
    assert back.n == rec.n and back.source == "rig A" and back.meta == {"rig": "A"}
    np.testing.assert_allclose(back.y, rec.y, rtol=1e-6)  # float32 telemetry
    with pytest.raises(RecordingError, match=r"no field\(s\) p2"):
        Recording.from_rows({k: rec.columns()[k] for k in ("t", "u", "y", "p1")})


def test_a_recording_is_read_bounded_by_the_one_column_reader_of_drive_files(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A CSV or Parquet recording goes through hild.model.columns as a program's drive file does: the line and the
    column of a bad value named, a line, a row count and a file size over their bounds refused before parsing."""
    from hild.commission import recording

    f = tmp_path / "r.csv"
    head = "# source = rig\nt_s,u_V,y_m,p1_Pa,p2_Pa\n"
    f.write_text(head + "0,0,0,1,1\n0.001,abc,0,1,1\n")
    with pytest.raises(RecordingError, match=r"r\.csv: line 4: u_V \(field 2\) is not a number"):
        read_recording(f)
    f.write_text(head + "0,0,0,1,1\n" + "," * 100_000 + "\n")
    with pytest.raises(RecordingError, match=r"r\.csv: line 4 is longer than 4096 bytes"):
        read_recording(f)
    f.write_text(head + "".join(f"{k / 1000},0,0,1,1\n" for k in range(20)))
    monkeypatch.setattr(recording, "MAX_RECORDING_ROWS", 10)
    with pytest.raises(RecordingError, match=r"more than 10 rows \(the bound\)"):
        read_recording(f)
    monkeypatch.setattr(recording, "MAX_RECORDING_BYTES", 100)
    with pytest.raises(RecordingError, match=r"more than the 100-byte bound of a recording"):
        read_recording(f)
