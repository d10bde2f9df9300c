"""Every benchmark answers ``--help`` as ``python -m benchmarks.NAME`` would run it; the quick ones run tiny.

The longer runs of bench_codec, bench_driver, bench_emulator and bench_daemon_telemetry are in
``tests/test_benchmarks.py``. No timing is asserted: the figures' presence and shape are.
"""

from __future__ import annotations

import json
import logging
import runpy
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from benchmarks import bench_core, bench_ctl, bench_detectors, bench_telemetry, bench_wakeup, harness, redteam
from tests.worker_support import free_port

SCRIPTS = sorted(
    p.stem for p in (Path(__file__).resolve().parents[1] / "benchmarks").glob("*.py") if not p.stem.startswith("_")
)


@pytest.fixture(autouse=True)
def logging_restored() -> Iterator[None]:
    """Benchmarks configure logging for a whole run (basicConfig, quiet 'hild'); undo it for the next tests."""
    root, hild = logging.getLogger(), logging.getLogger("hild")
    saved = (root.level, list(root.handlers), hild.level)
    yield
    for h in root.handlers[:]:
        if h not in saved[1]:
            root.removeHandler(h)
    root.setLevel(saved[0])
    hild.setLevel(saved[2])


def test_every_script_is_listed() -> None:
    assert len(SCRIPTS) == 36 and "bench_acquisition" in SCRIPTS and "bench_ctl" in SCRIPTS and "harness" in SCRIPTS and "bench_telemetry" in SCRIPTS
    assert "pvc_offline" in SCRIPTS and "bench_detectors" in SCRIPTS
    assert "redteam" in SCRIPTS and "force_daemon" in SCRIPTS and {"bench_cyclic", "pvc_daemon"} <= set(SCRIPTS)
    assert {"bench_coverage", "bench_tune_chirp", "bench_tune_speed", "bench_commission_unseen", "bench_force_commissioning"} <= set(SCRIPTS)


@pytest.mark.filterwarnings("ignore:.*found in sys.modules:RuntimeWarning")  # the test module imported some
@pytest.mark.parametrize("name", [s for s in SCRIPTS if s != "harness"])
def test_help_as_a_module(name: str, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setattr(sys, "argv", [f"benchmarks.{name}", "--help"])
    with pytest.raises(SystemExit) as end:
        runpy.run_module(f"benchmarks.{name}", run_name="__main__", alter_sys=False)
    assert end.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith("usage:") and "--help" in out


def test_harness_quantiles_interleaving_and_ratios() -> None:
    assert harness.rotated([1, 2, 3], 4) == [2, 3, 1]
    order: list[str] = []
    samples = harness.interleave({n: (lambda out, n=n: (order.append(n), out.append(1))) for n in "abc"}, 3)
    assert order == [*"abc", *"abc", *"bca", *"cab"]  # warm-up, then rounds rotated
    assert {n: len(s) for n, s in samples.items()} == {"a": 3, "b": 3, "c": 3}
    q = harness.quantiles_us(list(range(1000, 0, -1)))
    assert (q["p50"], q["p99"], q["p999"], q["max"]) == (0.5, 0.99, 0.999, 1.0)
    stats = {"ref": {"m": 2.0}, "x": {"m": 3.0}}
    harness.add_ratios(stats, "ref", "m", "r")
    assert (stats["ref"]["r"], stats["x"]["r"]) == (1.0, 1.5)
    cost = harness.cost_stats([1100, 1200, 50], overhead_ns=100)
    assert cost == {"median_us": 1.0, "p99_us": 1.1, "samples": 3}


def test_paced_runs_on_the_ticker_and_reports_every_cycle() -> None:
    seen: list[int] = []
    run = harness.paced(0.05, lambda c, t, late: seen.append(c), period_ns=5_000_000)
    assert run.cycles == len(seen) == len(run.lateness_ns) == len(run.compute_ns) > 0
    assert seen[-1] < 10 and run.cycles + run.overruns <= 10 and run.wall_s >= 0.04


def test_bench_core_tiny(tmp_path: Path) -> None:
    out = tmp_path / "core.json"
    assert bench_core.main(["--plants", "2", "--repeat", "1", "--duration", "0.05", "--json", str(out)]) == 0
    r = json.loads(out.read_text())
    assert r["yardstick_us"] > 0 and set(r["controllers"]) >= {"pid", "eso-bsmc"}
    for c in r["controllers"].values():
        assert 0 < c["step_float_median_us"] <= c["step_float_p99_us"] and c["mc_plants"] == 2
    assert set(r["force_controllers"]) == {"pid-force", "eso-force"}
    for c in r["force_controllers"].values():
        assert 0 < c["step_float_median_us"] <= c["step_float_p99_us"] and c["over_eso_bsmc"] > 0


def test_bench_detectors_tiny(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "det.json"
    assert bench_detectors.main(["--rounds", "2", "--calls", "50", "--json", str(out)]) == 0
    r = json.loads(out.read_text())["results"]
    assert set(r) == {"reference", "0 detectors", "4 detectors", "16 detectors", "16 detectors, one tripped"}
    assert r["reference"]["ratio"] == 1.0 and all(v["median_ns"] > 0 for v in r.values())
    assert "x1.00" in capsys.readouterr().out


def test_bench_telemetry_tiny_off_only(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "tel.json"
    argv = ["--modes", "off", "--rounds", "1", "--slice", "0.3", "--port", str(free_port()), "--json", str(out)]
    assert bench_telemetry.main(argv) == 0
    r = json.loads(out.read_text())["off"]
    (slice_,) = r["slices"]
    assert slice_["cycles"] + slice_["overruns"] >= 250 and slice_["lateness"]["count"] == slice_["cycles"]
    assert r["final"]["cycles"] == slice_["cycles"] and "| off |" in capsys.readouterr().out


def test_bench_wakeup_tiny(tmp_path: Path) -> None:
    out = tmp_path / "wake.json"
    argv = ["--seconds", "0.2", "--chunk", "0.1", "--no-fifo", "--margins", "200", "--json", str(out)]
    assert bench_wakeup.main(argv) == 0
    assert json.loads(out.read_text())


def test_bench_ctl_tiny(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "ctl.json"
    argv = ["--rounds", "1", "--round", "0.2", "--starts", "1", "--rate", "200", "--clients", "2", "--json", str(out)]
    assert bench_ctl.main(argv) == 0
    r = json.loads(out.read_text())
    idle, loaded = r["variants"]["idle"], r["variants"]["loaded"]
    assert idle["cycles"] > 100 and loaded["cycles"] > 100 and idle["p99_ratio"] == 1.0
    assert loaded["decided_per_s"] > 0 and loaded["errors"] == 0 and idle["commands_per_s"] == 0
    (start,) = r["starts"]
    assert start["cycles_to_active"] >= 1 and start["active_cycle"] > start["take_cycle"]
    assert "| loaded |" in capsys.readouterr().out


def test_bench_ctl_checking_tiny(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """--program-cycles: the loaded rounds load (check) a program of N cycles back to back."""
    out = tmp_path / "ctl.json"
    argv = ["--rounds", "1", "--round", "0.2", "--starts", "1", "--program-cycles", "2000", "--json", str(out)]
    assert bench_ctl.main(argv) == 0
    r = json.loads(out.read_text())
    checking = r["variants"]["checking"]
    assert r["program_cycles"] == 2000 and checking["cycles"] > 100 and checking["errors"] == 0
    assert checking["decided_per_s"] > 0  # the checks passed and the loop decided each load
    assert "| checking |" in capsys.readouterr().out


def test_redteam_verdicts_come_from_what_the_child_did() -> None:
    def o(rc: int | None, err: str = "", rss: int = 0) -> redteam.Outcome:
        return redteam.Outcome(rc=rc, seconds=0.1, maxrss=rss, stdout="", stderr=err)

    tb = "Traceback (most recent call last):\n  ...\nRecursionError: maximum recursion depth exceeded\n"
    assert redteam.classify_cli(o(2, "hild check-config: error: x\n")) == []
    assert redteam.classify_cli(o(0)) == ["accepted"]
    assert redteam.classify_cli(o(1, tb)) == ["traceback", "wrong"]
    assert redteam.classify_cli(o(1, "MemoryError\n")) == ["memory", "wrong"]
    assert redteam.classify_cli(o(2, rss=2 * redteam.GIB)) == ["memory"]
    assert redteam.classify_cli(o(None)) == ["hang"]
    assert redteam.classify_cli(o(None), runs_if_accepted=True) == ["accepted"]
    assert redteam.classify_cli(o(0), expect=(0,)) == [] and redteam.classify_cli(o(3), expect=(0, 2, 3)) == []
    assert redteam.names("hild identify: error: --dbc /tmp/x/a.dbc: not a regular file", "dbc")
    assert not redteam.names("hild identify: error: /tmp/x/dbc/rec.log: 0 valve-command frames", "dbc")


def test_redteam_kills_a_hung_childs_whole_group(tmp_path: Path) -> None:
    runner = redteam.Runner(Path(__file__).resolve().parents[1], tmp_path)
    out = runner.run(["sh", "-c", "sleep 30 & echo $! > grandchild; sleep 30"], timeout=0.5)
    assert out.timed_out and out.seconds < 10
    grandchild = int((tmp_path / "grandchild").read_text())
    for _ in range(100):  # killed with its group; reaped by init
        if not Path(f"/proc/{grandchild}").exists() or "Z" in Path(f"/proc/{grandchild}/stat").read_text().split()[2]:
            break
        time.sleep(0.05)
    else:
        raise AssertionError("the hung child's grandchild outlived the timeout")


def test_redteam_tiny_configs_class(tmp_path: Path) -> None:
    """Two check-config invocations of this tree: a FIFO as the config (refused, no hang) and a bare pcan config."""
    out = tmp_path / "rt.json"
    root = Path(__file__).resolve().parents[1]
    argv = ["--tree", str(root), "--classes", "configs", "--only", "pcan: [can] only,a FIFO", "--json", str(out)]
    # In a child of its own: a child's peak RSS (wait4) starts from its parent's high-water mark at the fork, and
    # this test process may be large by now; the harness is a command, run from a small process.
    proc = subprocess.run(
        [sys.executable, "-m", "benchmarks.redteam", *argv], cwd=root, capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 0, proc.stderr
    r = json.loads(out.read_text())
    assert r["classes"]["configs"]["invocations"] == r["classes"]["total"]["invocations"] == 2
    verdicts = {i["name"]: i["verdict"] for i in r["invocations"]}
    assert verdicts["the config is a FIFO"] == "refused"
    assert verdicts["pcan: [can] only, no [safety], autostart omitted"] == "refused"  # a real bus is a rig
    assert "invoc" in proc.stdout
