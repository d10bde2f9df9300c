"""``hild report RUN...``: a self-contained HTML report (and a PDF) of a recorded run, or of one test's runs."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from hild.cli.common import bounded_float, check_output, writing
from hild.errors import ConfigError


def add_parser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser(
        "report",
        help="a self-contained HTML report (or PDF) of a recorded program run, or of one test's runs",
        description="Report a program run recorded in the runs directory ([rig] runs_dir, hild sim --runs): "
        "the outcome and its reason, the tracking error (mean |e|, max |e|, RMS), position against reference, "
        "command and pressures over time, the peaks and valleys per cycle of the feedback against the "
        "reference's, the events (state and fault changes), the program and the config, program and "
        "calibration digests. One HTML file that opens anywhere without a network (plots inline); --pdf prints "
        "it with headless Chromium. Several runs of one test (resumed after a fault) are given in the order "
        "they ran and reported as one. Exit status: 0 written, 1 an output not written, 2 a bad or unusable "
        "run record (nothing written).",
    )
    p.add_argument(
        "runs",
        nargs="+",
        metavar="RUN",
        help="a run's JSON (<rig>-<program>-<UTC>.json in the runs directory) or that path without .json",
    )
    p.add_argument(
        "--out",
        type=Path,
        default=None,
        metavar="FILE.html",
        help="the HTML report (default: <first run>.report.html in the current directory)",
    )
    p.add_argument("--pdf", type=Path, default=None, metavar="FILE.pdf", help="also print it to PDF (needs chromium)")
    p.add_argument(
        "--hysteresis",
        type=bounded_float(0.0, 1000.0, "mm (N for a force run)"),
        default=None,
        metavar="MM",
        help="hysteresis of the turning points, at most 1000 mm, or N for a run in force control (default: 5%% "
        "of the reference's range, at least 0.01 mm or 1 N)",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from hild import extras

    extras.require("hild report", "commission", ("matplotlib", "pyarrow"))
    out = args.out
    if out is None:
        name = Path(args.runs[0]).name.removesuffix(".json")
        out = Path(f"{name or 'run'}.report.html")
    check_output("--out", out, (".html", ".htm"))
    check_output("--pdf", args.pdf, (".pdf",))
    if args.pdf is not None:
        from hild.app.reportpage import chromium

        if chromium() is None:
            raise ConfigError(f"--pdf {args.pdf}: needs Chromium (Debian's chromium package); not found on PATH")
    from hild.app.reportpage import print_pdf, render, write_atomic
    from hild.app.runreport import analyse, load_runs

    runs = load_runs(args.runs)
    unit = 1.0 if runs[0].doc["mode"] == "force" else 1e-3  # the option's mm, or N: the analysis's m, or N
    report = analyse(runs, None if args.hysteresis is None else args.hysteresis * unit)
    page = render(report)
    if args.pdf is not None:
        print_pdf(page, args.pdf)
    with writing("--out", out):
        write_atomic(out, page.encode("utf-8"))
    counted = f", test {report.test_cycles} of {report.programmed_cycles} cycles" if report.test_id else ""
    print(f"{out}: report of {len(runs)} run(s), {report.rows} rows, {report.cycles.n} cycles{counted}", file=sys.stderr)
    if args.pdf is not None:
        print(f"{args.pdf}: the same as PDF", file=sys.stderr)
    return 0
