"""Identification through the daemon: what `hild identify` recovers from an excitation the daemon played against
the embedded emulator (`hild excite --sim`), and what it costs.

    python benchmarks/bench_excite.py [--json PATH] [--duration 20] [--repeat 3] [--seeds 6] [--sections 1,2]
        [--fast]

1. `hild excite --sim --out REC.parquet --can-log RUN.log` in a process of its own, on the real clock (the
   realistic scenario's true plant and noise, no load, seed 1): its wall time and the daemon's overruns; then
   `hild identify` on the daemon's rows and on the candump log of the same run: true vs identified with 95%
   intervals, and the wall time of `hild identify` (median of --repeat in-process runs with file read) as a
   ratio to the offline simulation of the same excitation (`hild excite --simulate`'s work), measured here.
   --fast: the same on the simulated clock (hild.app.excite.SimulatedClock: the lock-step loop as fast as it
   computes, no stalls of the host).
2. Over --seeds seeds, on the simulated clock: the worst and mean error per parameter and the interval
   coverage, through the daemon and offline.
"""

from __future__ import annotations

import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from benchmarks.harness import parser, quiet_cli, timed, write_json  # noqa: E402
from hild.app.excite import SimulatedClock, excite_in_loop, plan_for_daemon  # noqa: E402
from hild.commission.config import config_from_dict  # noqa: E402
from hild.commission.estimate import lumped_of  # noqa: E402
from hild.commission.experiment import safe_controller, simulate_excitation  # noqa: E402
from hild.commission.identify import identify  # noqa: E402
from hild.daemon.config import load_config  # noqa: E402
from hild.model.report import table  # noqa: E402
from hild.model.scenario import load_scenario  # noqa: E402

PARAMS = ("m", "B", "K", "flow_gain", "beta_over_vt", "C_t", "valve_tau")
COLUMNS = (
    ("name", "parameter", "{}"),
    ("truth", "true", "{:.5g}"),
    ("value", "identified", "{:.5g}"),
    ("low", "95% low", "{:.5g}"),
    ("high", "95% high", "{:.5g}"),
    ("error", "error %", "{:+.2f}"),
    ("inside", "in CI", "{}"),
)


def section_through_daemon(work: Path, duration: float, repeat: int, fast: bool) -> dict[str, Any]:
    rec, log = work / "rec.parquet", work / "run.log"
    cmd = [sys.executable, "-m", "hild.cli", "excite", "--sim", "--duration", f"{duration:g}"]
    cmd += ["--out", str(rec), "--can-log", str(log), "--quiet", *(["--fast"] if fast else [])]
    t0 = time.perf_counter()
    done = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600, check=False)
    t_excite = time.perf_counter() - t0
    if done.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed:\n{done.stderr}")
    daemon_line = next((ln for ln in done.stderr.splitlines() if ln.startswith("daemon:")), "")
    clock = "simulated clock" if fast else "real clock"
    print(f"\n== 1. hild excite --sim --duration {duration:g} ({clock}): {t_excite:.1f} s wall; {daemon_line}")
    sc = load_scenario("realistic")
    excitation = config_from_dict({"excite": {"duration": duration}}).profile()

    def offline() -> None:
        simulate_excitation(sc, excitation, safe_controller("pid", "tuned", 0.5, sc.nominal, sc.rate), seed=1)

    t_sim, _ = timed(offline, repeat)
    out: dict[str, Any] = {"excite_wall_s": t_excite, "daemon": daemon_line, "simulate_s": t_sim}
    for name, path in (("daemon rows", rec), ("candump log", log)):
        js = work / f"{path.stem}.json"
        args = ["identify", str(path), "--truth", "realistic", "--json", str(js), "--quiet"]
        t_id, _ = timed(lambda a=args: quiet_cli(a), repeat)
        rows = json.loads(js.read_text())["rows"]
        print(f"\n{name} ({path.name}): true vs identified, 95% intervals")
        print(table([r for r in rows if "truth" in r], COLUMNS))
        print(
            f"hild identify {path.name}: {t_id:.2f} s (median of {repeat}); offline simulation of the same "
            f"{duration:g} s excitation: {t_sim:.2f} s; ratio {t_id / t_sim:.1f}x"
        )
        out[name] = {"rows": rows, "identify_s": t_id, "ratio_to_simulate": t_id / t_sim}
    return out


def section_seeds(seeds: int) -> dict[str, Any]:
    sc = load_scenario("realistic")
    truth = lumped_of(sc.truth)
    cfg = load_config("sim", {"can": {"channel": "bench-excite"}, "realtime": {"sched_fifo": False, "mlockall": False}})
    run = plan_for_daemon(config_from_dict({}), cfg, start_position=sc.initial_position)
    ctrl_offline = lambda: safe_controller("pid", "tuned", 0.5, sc.nominal, sc.rate)  # noqa: E731
    rows = []
    for path in ("daemon", "offline"):
        err: dict[str, list[float]] = {k: [] for k in PARAMS}
        inside: dict[str, int] = dict.fromkeys(PARAMS, 0)
        noise = []
        for seed in range(1, seeds + 1):
            if path == "daemon":
                clock = SimulatedClock()
                rec = excite_in_loop(run, sc, seed=seed, clock=clock, sleep=clock.sleep).recording()
            else:
                rec = simulate_excitation(sc, run.plan.excitation, ctrl_offline(), seed=seed)
            ident = identify(rec, sc.nominal)
            for k in PARAMS:
                e = ident.estimates[k]
                err[k].append(100.0 * (e.value / truth[k] - 1.0))
                inside[k] += e.contains(truth[k])
            noise.append(ident.noise["input"].value)
        for k in PARAMS:
            rows.append(
                {
                    "path": path,
                    "name": k,
                    "worst": max(abs(v) for v in err[k]),
                    "mean": statistics.fmean(err[k]),
                    "inside": f"{inside[k]}/{seeds}",
                }
            )
        rows.append({"path": path, "name": "input noise V", "worst": max(noise), "mean": statistics.fmean(noise)})
    print(f"\n== 2. {seeds} seeds, 20 s excitation: error % per parameter (simulated clock through the daemon)")
    cols = (
        ("path", "path", "{}"),
        ("name", "parameter", "{}"),
        ("worst", "worst |err| % (noise: max)", "{:.3g}"),
        ("mean", "mean err % (noise: mean)", "{:+.3g}"),
        ("inside", "truth in 95% CI", "{}"),
    )
    print(table(rows, cols))
    return {"rows": rows}


def main(argv: list[str] | None = None) -> int:
    ap = parser(__doc__)
    ap.add_argument("--duration", type=float, default=20.0, help="excitation of section 1 [s]")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--seeds", type=int, default=6)
    ap.add_argument("--sections", default="1,2")
    ap.add_argument("--fast", action="store_true", help="section 1 on the simulated clock")
    args = ap.parse_args(argv)
    sections = {int(x) for x in args.sections.split(",")}
    result: dict[str, Any] = {}
    with tempfile.TemporaryDirectory() as tmp:
        if 1 in sections:
            result["through_daemon"] = section_through_daemon(Path(tmp), args.duration, args.repeat, args.fast)
        if 2 in sections:
            result["seeds"] = section_seeds(args.seeds)
    if args.json is not None:
        write_json(args.json, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
