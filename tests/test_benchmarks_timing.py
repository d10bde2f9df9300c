"""The timing benchmarks run end to end (briefly, on wall time: they measure the real clock by design)."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _run(script: str, out: Path, *args: str) -> dict[str, Any]:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / script), *args, "--json", str(out)],
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr
    return json.loads(out.read_text())  # type: ignore[no-any-return]


@pytest.mark.realtime  # wake-ups of paced loops on the wall clock
def test_bench_wakeup_reports_every_configuration(tmp_path: Path) -> None:
    result = _run(
        "bench_wakeup.py",
        tmp_path / "w.json",
        *(
            "--seconds",
            "0.2",
            "--chunk",
            "0.1",
            "--rate",
            "1000",
            "2000",
            "--margins",
            "200",
            "500",
            "--no-fifo",
        ),
    )
    rates = result["rates"]
    assert isinstance(rates, dict) and set(rates) == {"1000", "2000"}
    names_1k = [r["name"] for r in rates["1000"]["rows"]]
    assert names_1k == ["sleep", "sleep+spin 200", "sleep+spin 500", "spin"]
    # a 500 µs margin is not below the 2 kHz period: that configuration is left out, not run wrong
    assert [r["name"] for r in rates["2000"]["rows"]] == ["sleep", "sleep+spin 200", "spin"]
    for rate, block in rates.items():
        for row in block["rows"]:
            expected = 0.2 * float(rate)
            assert 0.5 * expected <= row["cycles"] + row["skipped"] <= expected + 4, row
            assert row["lateness_us"]["p50"] <= row["lateness_us"]["p99"] <= row["lateness_us"]["max"]
            assert 0.0 < row["cpu_share"] <= 1.05
        (run,) = block["runs"]  # one run: its rows are the table's
        assert run == block["rows"]
        best = next(r for r in run if r["name"] == block["best_per_run"][0])
        # the reference p99 is floored at 1 µs: the best row's ratio is 1, or its p99 in µs if below 1
        assert best["p99_vs_best"] == pytest.approx(min(1.0, best["lateness_us"]["p99"]))
        assert all(r["p99_vs_best"] >= best["p99_vs_best"] for r in run)


def test_bench_gc_reports_each_policy(tmp_path: Path) -> None:
    result = _run(
        "bench_gc.py", tmp_path / "g.json", "--seconds", "0.3", "--chunk", "0.3", "--no-fifo", "--no-heavy"
    )
    rows = result["rows"]
    assert isinstance(rows, list)
    assert [r["gc"] for r in rows] == ["default", "freeze", "freeze+disable"]
    disabled = rows[2]
    assert disabled["gc_collections"] == [0, 0, 0]  # the policy really stops collections in the loop
    assert disabled["garbage_left_by_loop"] >= 0.5 * disabled["cycles"]  # one reference cycle per cycle
    assert result["full_collection_ms"] > 0


def test_bench_daemon_compares_two_source_trees_in_one_run(tmp_path: Path) -> None:
    # This tree against itself: the ratios are of the noise alone; the point is that both children ran, each
    # on the tree it was given, and that every ratio comes out.
    argv = ("--compare", str(ROOT), "--seconds", "0.6", "--chunk", "0.3")
    result = _run("bench_daemon.py", tmp_path / "cmp.json", *argv)
    assert result["rounds"] == 2 and result["trees"] == {"this": str(ROOT), "other": str(ROOT)}
    for tree in ("this", "other"):
        runs = result[tree]["runs"]
        assert len(runs) == 2 and all(r["fault"] == "NONE" and r["cycles"] >= 250 for r in runs)
        assert result[tree]["compute_p50_us"] > 0
    assert set(result["ratio"]) == {"compute_p50", "compute_p99", "lateness_p50", "lateness_p99"}
    assert all(math.isfinite(r) and r > 0 for r in result["ratio"].values())  # lateness of 0.3 s chunks is noise
    proc = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "bench_daemon.py"), "--compare", str(tmp_path)],
        env={**os.environ, "PYTHONPATH": str(ROOT)},
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert proc.returncode == 2 and "not a source tree of the project" in proc.stderr


def test_bench_daemon_calibrated_times_this_tree_with_and_without_a_calibration(tmp_path: Path) -> None:
    result = _run("bench_daemon.py", tmp_path / "cal.json", "--calibrated", "--seconds", "0.6", "--chunk", "0.3")
    assert result["calibrated"] and result["trees"] == {"this": str(ROOT), "other": str(ROOT)}
    assert result["configs"] == {"this": "sim.toml", "other": "sim"}
    for tree in ("this", "other"):
        assert all(r["fault"] == "NONE" and r["cycles"] >= 250 for r in result[tree]["runs"])
    assert all(math.isfinite(r) and r > 0 for r in result["ratio"].values())
