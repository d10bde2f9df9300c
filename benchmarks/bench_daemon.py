"""The daemon's loop against a bare reference loop, side by side in one run.

    python -m benchmarks.bench_daemon [--seconds 60] [--chunk 5] [--rate 1000] [--json PATH]
    python -m benchmarks.bench_daemon --compare OTHER_TREE [--seconds 60] [--chunk 5] [--json PATH]
        [--program FILE.toml]
    python -m benchmarks.bench_daemon --calibrated [--seconds 60] [--chunk 5] [--json PATH]

Both run on the same Ticker with the same wake-up strategy, real-time set-up and GC policy, in interleaved
chunks (bare, daemon, bare, daemon, ...) so that the host's drifting noise hits both alike:

* ``bare``: the Ticker alone, no work per cycle;
* ``daemon``: ``hild sim`` (configs/sim.toml: ESO-BSMC on the realistic sine, the emulator in lock-step on the
  virtual CAN bus): drain + supervise + control + command + heartbeat + telemetry row every cycle (the row is
  filled after the compute's clock stops: its cost is not in the compute figure).

Reported: wake-up lateness p50/p90/p99/p99.9/max [us], cycles > 100 us late and overruns per 10k cycles, the
ratios daemon/bare of p90 and p99, and the daemon's cycle compute time (from the read to the heartbeat; the emulator's
lock-step step is measured apart, since on a rig it is not in the loop). Runs unchanged on a rig PC.

``--compare OTHER_TREE`` times this source tree against another one of the project (e.g. the tree before a
change: ``git archive <commit> | tar -x -C /tmp/before``) in one run: the daemon chunk runs in a child process per
tree (``benchmarks/_daemon_chunk.py`` with ``PYTHONPATH`` set to the tree), the two trees interleaved in
alternating order round after round, and the result is the ratios this/other of the cycle compute time's p50 and
p99 and of the wake-up lateness's p50 and p99 (pooled over the rounds, and the median of the per-round ratios).
``--calibrated`` is the same comparison of this tree against itself: "this" runs the config with a
``[calibration]`` of the position and both pressures (:data:`CALIBRATION`: the driver's multiply-add on every
sample), "other" the config as it is.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from benchmarks.harness import parser, write_json
from hild.app import runtime
from hild.daemon.config import load_config
from hild.host.gcpolicy import LoopGc
from hild.host.loopstats import CycleRecorder, count_above, percentiles
from hild.host.timing import Ticker
from hild.model.scenario import load_scenario


def bare_chunk(cfg: Any, seconds: float) -> tuple[list[int], int, int]:
    setup = runtime.realtime(cfg)
    try:
        n = round(seconds * cfg.loop.rate)
        rec = CycleRecorder(n + 8)
        ticker = Ticker(
            cfg.loop.period_ns,
            strategy=runtime.wait_strategy(cfg, setup),
            margin_ns=round(cfg.loop.spin_margin * 1e9),
            recorder=rec,
        )
        with LoopGc("freeze+disable"):
            ticker.start()
            for _ in range(n):
                ticker.wait()
            ticker.stop()
        return rec.lateness(), ticker.overruns, ticker.cycles
    finally:
        runtime.undo_realtime(setup)


def daemon_chunk(cfg: Any, seconds: float, k: int) -> dict[str, Any]:
    from hild.app.embedded import simulate_in_loop

    c = load_config(
        cfg.source, {"loop": {"duration": seconds, "rate": cfg.loop.rate}, "can": {"channel": f"bench-daemon-{k}"}}
    )
    sim = simulate_in_loop(c, load_scenario(c.sim.scenario))
    report, out = sim.report, sim.summary
    return {
        "lateness": sim.lateness_ns,
        "compute": sim.compute_ns,
        "overruns": report.overruns,
        "cycles": report.cycles,
        "fault": report.fault,
        "plant_us": report.plant_step_us,
        "mu_mm": out["metrics"].get("mu_mm"),
    }


HERE = Path(__file__).resolve().parent
THIS_TREE = HERE.parent
#: What ``--calibrated`` appends to the config: every measured value of the shipped sim calibrated.
CALIBRATION = """
[calibration.position]
serial = "bench-lvdt"
calibrated = 2026-01-01
due = 9999-01-01
full_scale = 0.1
scale = 1.0002
offset = -1e-6

[calibration.p1]
serial = "bench-p1"
calibrated = 2026-01-01
due = 9999-01-01
full_scale = 2.5e7
scale = 0.9998
offset = 1000.0

[calibration.p2]
serial = "bench-p2"
calibrated = 2026-01-01
due = 9999-01-01
full_scale = 2.5e7
scale = 1.0001
offset = -500.0
"""


def tree_chunk(
    tree: Path, cfg_name: str, seconds: float, rate: float, channel: str, program: Path | None = None
) -> dict[str, Any]:
    """One daemon chunk of ``tree``'s code, in a child process (so that each tree imports its own modules and
    resolves a shipped config's name, and the gains and scenarios it names, in its own ``configs``: an installed
    editable hild would lend its own)."""
    env = {**os.environ, "PYTHONPATH": str(tree)}
    if (tree / "configs").is_dir():
        env["HILD_CONFIG_DIR"] = str(tree.resolve() / "configs")
    with tempfile.TemporaryDirectory(prefix="bench-daemon-") as tmp:
        out = Path(tmp) / "chunk.json"
        cmd = [sys.executable, "-P", str(HERE / "_daemon_chunk.py"), "--config", cfg_name, "--seconds", str(seconds)]
        cmd += ["--rate", str(rate), "--channel", channel, "--out", str(out)]
        cmd += ["--program", str(program.resolve())] if program is not None else []
        done = subprocess.run(cmd, cwd=tree, env=env, capture_output=True, text=True, timeout=120 + 10 * seconds)
        if done.returncode != 0:
            raise RuntimeError(f"daemon chunk in {tree} failed ({done.returncode}): {done.stderr.strip()[-2000:]}")
        result: dict[str, Any] = json.loads(out.read_text())
    if Path(result["tree"]).resolve() != tree.resolve():
        raise RuntimeError(f"the chunk meant for {tree} imported hild from {result['tree']}")
    return result


def compare(args: argparse.Namespace) -> int:
    """This tree against ``args.compare`` (or, ``--calibrated``, against itself without the calibration),
    interleaved; prints and returns the after/before ratios."""
    if args.calibrated:
        with tempfile.TemporaryDirectory(prefix="bench-daemon-cal-") as tmp:
            source = Path(load_config(args.config).source)
            calibrated = Path(tmp) / source.name
            calibrated.write_text(source.read_text() + CALIBRATION)
            return _compare(args, THIS_TREE, {"this": str(calibrated), "other": args.config})
    return _compare(args, args.compare, {"this": args.config, "other": args.config})


def _compare(args: argparse.Namespace, other_tree: Path, configs: dict[str, str]) -> int:
    other = other_tree.resolve()
    if not (other / "hild" / "__init__.py").is_file():
        print(f"--compare {other}: not a source tree of the project (no hild/__init__.py)", file=sys.stderr)
        return 2
    trees = {"this": THIS_TREE, "other": other}
    pooled: dict[str, dict[str, list[int]]] = {k: {"compute": [], "lateness": []} for k in trees}
    per_round: dict[str, list[float]] = {"compute_p50": [], "compute_p99": []}
    runs: dict[str, list[dict[str, Any]]] = {k: [] for k in trees}
    rounds = max(1, round(args.seconds / args.chunk))
    t0 = time.monotonic()
    for k in range(rounds):
        order = ("this", "other") if k % 2 == 0 else ("other", "this")
        got = {}
        for name in order:
            r = tree_chunk(trees[name], configs[name], args.chunk, args.rate, f"bench-cmp-{name}-{k}", args.program)
            got[name] = r
            pooled[name]["compute"] += r["compute"]
            pooled[name]["lateness"] += r["lateness"]
            runs[name].append({key: r[key] for key in ("overruns", "cycles", "fault", "mu_mm")})
        a, b = percentiles(got["this"]["compute"]), percentiles(got["other"]["compute"])
        per_round["compute_p50"].append(a.p50 / b.p50)
        per_round["compute_p99"].append(a.p99 / b.p99)
        print(
            f"round {k + 1}/{rounds}: compute p50 {a.p50 / 1e3:.1f} / {b.p50 / 1e3:.1f} us, "
            f"p99 {a.p99 / 1e3:.1f} / {b.p99 / 1e3:.1f} us ({time.monotonic() - t0:.0f} s)",
            file=sys.stderr,
        )
    summary: dict[str, Any] = {"rate_hz": args.rate, "seconds_each": rounds * args.chunk, "rounds": rounds}
    summary["trees"] = {k: str(v) for k, v in trees.items()}
    summary["configs"] = {k: Path(v).name for k, v in configs.items()}
    summary["calibrated"] = bool(getattr(args, "calibrated", False))
    for name in trees:
        c, lat = percentiles(pooled[name]["compute"]), percentiles(pooled[name]["lateness"])
        summary[name] = {
            "compute_p50_us": c.p50 / 1e3,
            "compute_p99_us": c.p99 / 1e3,
            "lateness_p50_us": lat.p50 / 1e3,
            "lateness_p99_us": lat.p99 / 1e3,
            "runs": runs[name],
        }
    this, oth = summary["this"], summary["other"]
    # As for daemon/bare: values below 1 us are taken as 1 us (the clock read itself costs ~0.1 us).
    summary["ratio"] = {
        key: max(this[f"{key}_us"], 1.0) / max(oth[f"{key}_us"], 1.0)
        for key in ("compute_p50", "compute_p99", "lateness_p50", "lateness_p99")
    }
    summary["ratio_median_of_rounds"] = {key: statistics.median(v) for key, v in per_round.items()}
    print(f"{'tree':<7}{'compute p50':>13}{'p99':>8}{'lateness p50':>14}{'p99':>8}  [us]")
    for name in trees:
        r = summary[name]
        print(
            f"{name:<7}{r['compute_p50_us']:>13.1f}{r['compute_p99_us']:>8.1f}"
            f"{r['lateness_p50_us']:>14.1f}{r['lateness_p99_us']:>8.1f}"
        )
    ratio, med, cfgs = summary["ratio"], summary["ratio_median_of_rounds"], summary["configs"]
    print(
        f"this/other ({THIS_TREE} {cfgs['this']} / {other} {cfgs['other']}): "
        f"compute p50 {ratio['compute_p50']:.3f}, p99 {ratio['compute_p99']:.3f} "
        f"(median of {rounds} rounds: {med['compute_p50']:.3f}, {med['compute_p99']:.3f}); "
        f"lateness p50 {ratio['lateness_p50']:.3f}, p99 {ratio['lateness_p99']:.3f}"
    )
    if args.json:
        args.json.write_text(json.dumps(summary, indent=2) + "\n")
    return 0


def stats(lat: list[int], overruns: int, cycles: int) -> dict[str, float]:
    p = percentiles(lat)
    return {
        "cycles": cycles,
        "p50_us": p.p50 / 1e3,
        "p90_us": p.p90 / 1e3,
        "p99_us": p.p99 / 1e3,
        "p999_us": p.p999 / 1e3,
        "max_us": p.max / 1e3,
        "late100_per_10k": count_above(lat, 100_000) * 1e4 / max(1, len(lat)),
        "overruns_per_10k": overruns * 1e4 / max(1, cycles),
    }


def main(argv: list[str] | None = None) -> int:
    ap = parser(__doc__)
    ap.add_argument("--seconds", type=float, default=60.0, help="total per configuration")
    ap.add_argument("--chunk", type=float, default=5.0, help="seconds per interleaved chunk")
    ap.add_argument("--rate", type=float, default=1000.0)
    ap.add_argument("--config", default="sim")
    ap.add_argument(
        "--program", type=Path, metavar="FILE.toml", default=None,
        help="with --compare: run this program file instead of the config's reference (e.g. a counted fatigue block)",
    )  # fmt: skip
    ap.add_argument(
        "--compare", type=Path, metavar="TREE", help="time this source tree against another one (after / before)"
    )
    ap.add_argument(
        "--calibrated", action="store_true",
        help="time this tree with every measured value calibrated against itself without (calibrated / plain)",
    )  # fmt: skip
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.ERROR)
    if args.compare is not None or args.calibrated:
        return compare(args)
    cfg = load_config(args.config, {"loop": {"rate": args.rate}})
    rounds = max(1, round(args.seconds / args.chunk))
    bare_lat: list[int] = []
    bare_ov = bare_cyc = 0
    d_lat: list[int] = []
    d_comp: list[int] = []
    d_ov = d_cyc = 0
    plant_p50 = []
    mus = []
    faults = []
    t0 = time.monotonic()
    for k in range(rounds):
        order = ("bare", "daemon") if k % 2 == 0 else ("daemon", "bare")
        for mode in order:
            if mode == "bare":
                lat, ov, cyc = bare_chunk(cfg, args.chunk)
                bare_lat += lat
                bare_ov += ov
                bare_cyc += cyc
            else:
                r = daemon_chunk(cfg, args.chunk, k)
                d_lat += r["lateness"]
                d_comp += r["compute"]
                d_ov += r["overruns"]
                d_cyc += r["cycles"]
                plant_p50.append(r["plant_us"].get("p50", 0.0))
                mus.append(r["mu_mm"])
                faults.append(r["fault"])
        print(f"round {k + 1}/{rounds} done ({time.monotonic() - t0:.0f} s)", file=sys.stderr)
    bare = stats(bare_lat, bare_ov, bare_cyc)
    dmn = stats(d_lat, d_ov, d_cyc)
    comp = percentiles(d_comp)
    result = {
        "rate_hz": args.rate,
        "seconds_each": rounds * args.chunk,
        "wait": runtime.wait_strategy(cfg, None) if cfg.loop.wait != "auto" else "auto",
        "bare": bare,
        "daemon": dmn,
        "ratio_p90": max(dmn["p90_us"], 1.0) / max(bare["p90_us"], 1.0),
        "ratio_p99": max(dmn["p99_us"], 1.0) / max(bare["p99_us"], 1.0),
        "compute_us": {
            "p50": comp.p50 / 1e3,
            "p90": comp.p90 / 1e3,
            "p99": comp.p99 / 1e3,
            "p999": comp.p999 / 1e3,
            "max": comp.max / 1e3,
        },
        "emulator_step_p50_us": statistics.median(plant_p50) if plant_p50 else None,
        "daemon_mu_mm": mus,
        "daemon_faults": faults,
    }
    hdr = (
        f"{'loop':<8}{'cycles':>8}{'p50':>8}{'p90':>8}{'p99':>8}{'p99.9':>9}{'max':>9}"
        f"{'>100us/10k':>12}{'overruns/10k':>14}"
    )
    print(hdr)
    print("-" * len(hdr))
    for name, r in (("bare", bare), ("daemon", dmn)):
        print(
            f"{name:<8}{r['cycles']:>8}{r['p50_us']:>8.1f}{r['p90_us']:>8.1f}{r['p99_us']:>8.1f}{r['p999_us']:>9.1f}"
            f"{r['max_us']:>9.0f}{r['late100_per_10k']:>12.1f}{r['overruns_per_10k']:>14.1f}"
        )
    print(
        f"daemon/bare: p90 {result['ratio_p90']:.2f}x, p99 {result['ratio_p99']:.2f}x "
        "(values below 1 us are taken as 1 us: the clock read itself costs ~0.1 us)"
    )
    c = result["compute_us"]
    print(
        f"daemon cycle compute [us]: p50 {c['p50']:.1f}  p90 {c['p90']:.1f}  p99 {c['p99']:.1f}  "
        f"p99.9 {c['p999']:.1f}  max {c['max']:.0f};  lock-step emulator step p50 "
        f"{result['emulator_step_p50_us']:.1f} us (not in compute)"
    )
    print(f"daemon runs: mu {', '.join(f'{m:.4f}' for m in mus if m is not None)} mm; faults {set(faults)}")
    if args.json:
        write_json(args.json, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
