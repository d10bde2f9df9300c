"""The benchmark scripts run and report what they claim (tiny sample counts; no timing asserted)."""

from __future__ import annotations

import json
from pathlib import Path

from benchmarks import bench_codec


def test_bench_codec_reports_every_message_and_variant(tmp_path: Path) -> None:
    out = tmp_path / "codec.json"
    assert bench_codec.main(["--rounds", "2", "--calls", "5", "--json", str(out)]) == 0
    results = json.loads(out.read_text())
    assert set(results["messages"]) == {
        "VALVE_COMMAND",
        "SENSOR_POSITION",
        "SENSOR_PRESSURE",
        "VALVE_STATUS",
        "HILD_HEARTBEAT",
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
