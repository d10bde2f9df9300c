"""One ``hild sim`` chunk of ``bench_daemon.py --compare``, in whichever source tree ``PYTHONPATH`` names.

    python -P benchmarks/_daemon_chunk.py --config sim --seconds S --rate R --channel NAME --out FILE.json
        [--program FILE.toml]

Uses only what every tree of the project has had (``load_config``, ``load_scenario``, ``simulate_in_loop``) and
imports nothing from ``benchmarks`` (``-P`` keeps this script's directory off ``sys.path``), so the same script
times the current tree and an older one. Writes the loop's raw lateness and compute times [ns] and the run's
overruns, cycles and fault as JSON. ``--program`` runs a program file (checked by the tree's
``hild.app.programs.checked_program``, from its folder) instead of the config's reference.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--config", default="sim")
    ap.add_argument("--seconds", type=float, required=True)
    ap.add_argument("--rate", type=float, default=1000.0)
    ap.add_argument("--channel", required=True)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--program", type=Path, default=None)
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.ERROR)
    import importlib

    import hild

    # This tree's modules, or where a tree from before the layered layout had them (by the tree's own files: an
    # installed editable hild would otherwise lend its newer modules to an older tree's package).
    layered = (Path(hild.__file__).resolve().parent / "app" / "embedded.py").is_file()
    names = (
        ("hild.app.embedded", "hild.daemon.config", "hild.model.scenario")
        if layered
        else ("hild.embedded", "hild.config", "hild.scenario")
    )
    embedded, config, scenario = (importlib.import_module(n) for n in names)
    simulate_in_loop = embedded.simulate_in_loop
    load_config = config.load_config
    load_scenario = scenario.load_scenario

    over = {"loop": {"duration": args.seconds, "rate": args.rate}, "can": {"channel": args.channel}}
    if args.program is not None:
        over["rig"] = {"programs_dir": str(args.program.resolve().parent)}
    cfg = load_config(args.config, over)
    program = None
    if args.program is not None:
        program = importlib.import_module("hild.app.programs").checked_program(cfg, str(args.program.resolve()))
    run = simulate_in_loop(cfg, load_scenario(cfg.sim.scenario), **({"program": program} if program else {}))
    if isinstance(run, tuple):  # a tree from before the one start-up path: (report, summary with _ keys)
        report, out = run
        lateness, compute = out["_lateness_ns"], out["_compute_ns"]
    else:
        report, out, lateness, compute = run.report, run.summary, run.lateness_ns, run.compute_ns
    result = {
        "tree": str(Path(hild.__file__).resolve().parent.parent),
        "lateness": list(lateness),
        "compute": list(compute),
        "overruns": report.overruns,
        "cycles": report.cycles,
        "fault": report.fault,
        "mu_mm": out["metrics"].get("mu_mm"),
    }
    args.out.write_text(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
