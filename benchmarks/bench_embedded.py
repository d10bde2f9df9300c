"""How to embed the plant emulator next to the daemon's loop: lock-step, a thread, or a second process.

    python -m benchmarks.bench_embedded [--seconds 30] [--chunk 5] [--json PATH]

Side by side, in interleaved chunks of ``hild sim``-like runs (ESO-BSMC, realistic sine, 1 kHz):

* ``lockstep``: the loop steps the emulator itself once per cycle, before draining its driver (one thread);
* ``thread``: the emulator in its own thread on its own clock (it shares the GIL with the loop);
* ``process``: ``hild run`` and ``hild-sim`` as two processes on python-can's udp_multicast inside a netns (a
  network namespace made for the run and removed after it; root only; skipped with the reason otherwise).

Reported per mode: the loop's wake-up lateness p50/p90/p99/max (median over chunks), overruns per 10k cycles,
the cycle compute time, and the tracking error mu on the *measured* position (the only one all three modes
have; it includes the sensor's 0.04 mm rms noise).
"""

from __future__ import annotations

import json
import logging
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.harness import parser, write_json
from hild.daemon.config import load_config
from hild.model.scenario import load_scenario
from hild.paths import config_dir

ROOT = Path(__file__).resolve().parents[1]
GROUP = "239.74.163.2"  # IPv4 multicast group on the namespace's own loopback (tests/netns.py)


def in_process(mode: str, seconds: float, k: int) -> dict[str, Any]:
    from hild.app.embedded import simulate_in_loop
    from hild.host.loopstats import percentiles

    cfg = load_config(
        "sim",
        {"loop": {"duration": seconds}, "sim": {"emulator": mode}, "can": {"channel": f"bench-embedded-{mode}-{k}"}},
    )
    sim = simulate_in_loop(cfg, load_scenario(cfg.sim.scenario))
    report, rows = sim.report, sim.rows
    win = rows[(rows["cycle"] >= report.active_from_cycle) & np.isfinite(rows["yd"])]
    lat = percentiles(sim.lateness_ns)
    comp = percentiles(sim.compute_ns)
    return {
        "p50": lat.p50 / 1e3,
        "p90": lat.p90 / 1e3,
        "p99": lat.p99 / 1e3,
        "max": lat.max / 1e3,
        "overruns": report.overruns,
        "cycles": report.cycles,
        "fault": report.fault,
        "compute_p50": comp.p50 / 1e3,
        "compute_p99": comp.p99 / 1e3,
        "mu_measured_mm": float(np.abs(win["y"] - win["yd"]).mean() * 1e3) if win.size else None,
    }


def two_processes(seconds: float, workdir: Path) -> dict[str, Any]:
    from tests.netns import network_namespace

    cfg = (config_dir() / "sim.toml").read_text()
    cfg = cfg.replace('interface = "virtual"', 'interface = "udp_multicast"')  # run only inside the netns below
    cfg = cfg.replace('channel = "hild-sim"', f'channel = "{GROUP}"')
    cfg = cfg.replace("duration = 10.0", f"duration = {seconds}")
    cpath = workdir / "process.toml"
    cpath.write_text(cfg)
    sc = workdir / "realistic-vm.toml"
    sc.write_text((config_dir() / "scenarios" / "realistic.toml").read_text() + "\n[emulator]\nwatchdog = 0.05\n")
    report = workdir / "run.json"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    with network_namespace("hild-bench") as ns:
        emu = ns.popen(
            [
                sys.executable,
                "-m",
                "hild.cli.emulator",
                "--config",
                str(cpath),
                "--scenario",
                str(sc),
                "--duration",
                str(seconds + 30),
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            env=env,
        )
        try:
            ns.run(
                [sys.executable, "-m", "hild", "run", "--config", str(cpath), "--json", str(report)],
                timeout_s=seconds + 120,
            )
        finally:
            emu.terminate()
            emu.wait(timeout=30)
    run = json.loads(report.read_text())
    r, m = run["report"], run["metrics"]
    return {
        "p50": r["lateness_us"]["p50"],
        "p90": r["lateness_us"]["p90"],
        "p99": r["lateness_us"]["p99"],
        "max": r["lateness_us"]["max"],
        "overruns": r["overruns"],
        "cycles": r["cycles"],
        "fault": r["fault"],
        "compute_p50": r["compute_us"]["p50"],
        "compute_p99": r["compute_us"]["p99"],
        "mu_measured_mm": m.get("mu_mm"),
    }


def main(argv: list[str] | None = None) -> int:
    ap = parser(__doc__)
    ap.add_argument("--seconds", type=float, default=30.0, help="total per mode")
    ap.add_argument("--chunk", type=float, default=5.0)
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.ERROR)
    from tests.netns import unavailable_reason

    modes = ["lockstep", "thread", "process"]
    skip = unavailable_reason()
    if skip:
        print(f"process mode skipped: {skip}", file=sys.stderr)
        modes.remove("process")
    rounds = max(1, round(args.seconds / args.chunk))
    chunks: dict[str, list[dict[str, Any]]] = {m: [] for m in modes}
    with tempfile.TemporaryDirectory(prefix="hild-bench-") as tmp:
        for k in range(rounds):
            for mode in modes[k % len(modes) :] + modes[: k % len(modes)]:
                if mode == "process":
                    chunks[mode].append(two_processes(args.chunk, Path(tmp)))
                else:
                    chunks[mode].append(in_process(mode, args.chunk, k))
            print(f"round {k + 1}/{rounds}", file=sys.stderr)
    result: dict[str, Any] = {"seconds_each": rounds * args.chunk, "modes": {}}
    for mode, cs in chunks.items():
        med = {
            key: statistics.median(c[key] for c in cs)
            for key in ("p50", "p90", "p99", "max", "compute_p50", "compute_p99")
        }
        cyc = sum(c["cycles"] for c in cs)
        med["overruns_per_10k"] = sum(c["overruns"] for c in cs) * 1e4 / max(cyc, 1)
        mus = [c["mu_measured_mm"] for c in cs if c["mu_measured_mm"] is not None]
        med["mu_measured_mm"] = statistics.median(mus) if mus else None
        med["faults"] = sorted({c["fault"] for c in cs})
        result["modes"][mode] = med
    ref = result["modes"]["lockstep"]["p99"]
    hdr = (
        f"{'mode':<10}{'p50 us':>8}{'p90':>8}{'p99':>9}{'max':>9}{'p99/lockstep':>14}{'overruns/10k':>14}"
        f"{'compute p50':>12}{'p99':>8}{'mu meas mm':>12}  faults"
    )
    print(hdr)
    print("-" * len(hdr))
    for mode, r in result["modes"].items():
        mu = f"{r['mu_measured_mm']:.4f}" if r["mu_measured_mm"] is not None else "-"
        print(
            f"{mode:<10}{r['p50']:>8.1f}{r['p90']:>8.1f}{r['p99']:>9.1f}{r['max']:>9.0f}"
            f"{max(r['p99'], 1.0) / max(ref, 1.0):>13.2f}x{r['overruns_per_10k']:>14.1f}{r['compute_p50']:>12.1f}"
            f"{r['compute_p99']:>8.1f}{mu:>12}  {','.join(r['faults'])}"
        )
    if args.json:
        write_json(args.json, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
