"""The benchmark scripts run and report what they claim (tiny sample counts; no timing asserted)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from benchmarks import bench_codec, bench_daemon_telemetry, bench_driver, bench_emulator


def test_bench_codec_reports_every_message_and_variant(tmp_path: Path) -> None:
    out = tmp_path / "codec.json"
    assert bench_codec.main(["--rounds", "2", "--calls", "5", "--json", str(out)]) == 0
    results = json.loads(out.read_text())
    assert set(results["messages"]) == {
        "VALVE_COMMAND",
        "SENSOR_POSITION",
        "SENSOR_PRESSURE",
        "SENSOR_FORCE",
        "VALVE_STATUS",
        "HILD_HEARTBEAT",
        "RIG_IO",
        "HPU_REQUEST",
        "HPU_STATUS",
    }
    for stats in results["messages"].values():
        assert set(stats) == {
            "encode/fast",
            "encode/cantools",
            "decode/fast",
            "decode/fast+e2e",
            "decode/cantools",
        }
        for s in stats.values():
            assert s["samples"] == 10
            assert 0 <= s["median_us"] <= s["p99_us"]


def test_bench_driver_reports_read_and_write_against_python_can(tmp_path: Path) -> None:
    out = tmp_path / "driver.json"
    assert bench_driver.main(["--rounds", "2", "--calls", "5", "--json", str(out)]) == 0
    results = json.loads(out.read_text())
    assert results["bad_frames"] == 0  # the rig's frames were all accepted
    assert set(results["stats"]) == {
        "read/driver",
        "read/python-can",
        "write/driver",
        "write/python-can",
        "write/python-can new Message",
    }
    assert results["stats"]["read/python-can"]["over_python_can"] == 1.0


def test_bench_driver_calibrated_reads_the_same_traffic_beside_and_gives_its_ratio(tmp_path: Path) -> None:
    out = tmp_path / "driver.json"
    assert bench_driver.main(["--rounds", "2", "--calls", "5", "--with-force", "--calibrated", "--json", str(out)]) == 0
    results = json.loads(out.read_text())
    cal = results["stats"]["read/driver calibrated"]
    assert results["bad_frames"] == 0 and results["calibrated"] and cal["samples"] == 10
    assert cal["over_uncalibrated"] > 0 and cal["mean_over_uncalibrated"] > 0
    assert results["stats"]["read/driver"]["over_uncalibrated"] == 1.0


@pytest.mark.realtime  # rates of the paced thread and process over wall time
def test_bench_emulator_reports_lockstep_thread_and_process(tmp_path: Path) -> None:
    out = tmp_path / "emulator.json"
    assert bench_emulator.main(["--seconds", "0.3", "--cycles", "400", "--json", str(out)]) == 0
    results = json.loads(out.read_text())
    lockstep = results["lockstep"]
    assert lockstep["bad_frames"] == 0
    assert set(lockstep["stats"]) == {"step()", "step() on a null bus", "python-can traffic", "2 RK4 steps"}
    for s in lockstep["stats"].values():
        assert s["samples"] == 400 and 0 <= s["median_us"] <= s["p90_us"] <= s["p99_us"]
    for name in bench_emulator.PACED:
        r = results[name]
        assert r["rate_hz"] > 100  # ~1000 position sends (or reference ticks) per second
        assert 0 < r["emulator_cpu_share"] < 2
    assert results["thread/emulator"]["received_hz"] > 200  # the driver in the main loop got the frames


@pytest.mark.realtime  # cycles of paced runs and throughput over wall time
def test_bench_daemon_telemetry_runs_both_sections(tmp_path: Path) -> None:
    out = tmp_path / "daemon-telemetry.json"
    argv = ["--seconds", "2", "--rounds", "1", "--view-seconds", "1.5", "--view-rigs", "1", "--json", str(out)]
    assert bench_daemon_telemetry.main(argv) == 0
    results = json.loads(out.read_text())
    d = results["daemon"]
    assert d["off"]["cycles"] == d["on"]["cycles"] >= 2000 and d["off"]["cpu"]["zenoh"] == 0.0
    tel = d["telemetry"]
    assert tel["rows_received"] == tel["rows_produced"] == d["on"]["cycles"] and tel["first_seq_of_each_run"] == [0]
    assert tel["tcp_bytes_per_s"] >= 0.9 * tel["payload_bytes_per_s"] > 50_000  # the last batch may be in flight
    assert tel["publisher_cpu_zenoh_threads"] > 0
    assert tel["service_us"]["p50"] <= tel["service_us"]["p99"] <= tel["service_us"]["max"]
    (view,) = results["view"]
    assert view["rigs"] == 1 and view["ingested"] == view["produced"] >= 1500


def test_bench_program_reports_boundaries_segments_home_and_the_cost_ratio(tmp_path: Path) -> None:
    from benchmarks import bench_program

    out = tmp_path / "program.json"
    assert bench_program.main(["--rounds", "4", "--calls", "20", "--json", str(out)]) == 0
    data = json.loads(out.read_text())
    assert len(data["segments"]) >= 5 and all(s["max_mm"] < 0.5 for s in data["segments"])
    assert max(max(b["dy_m"], b["dy1_m_s"]) for b in data["boundaries"]) < 1e-12
    assert abs(data["end_at_home"]["last_mm"]) < 0.1
    assert data["eval_cost"]["ratio"] > 0.0 and data["eval_cost"]["sine_ns"] > 0.0
