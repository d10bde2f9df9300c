"""Wall time of the qemu vcan harness: boot, Python start-up inside the VM, the vcan smoke tests.

Figures are medians over ``--reps`` runs. Each VM figure is set against a reference measured in the
same run on the host, so that the ratios survive the machine's drift: Python start-up steps against
the same step on the host, whole runs against the host's ``python -c "import can"``.

Usage (from the repository root)::

    python benchmarks/vcan_qemu.py [--reps 3] [--cold]

``--cold`` adds one run from an empty cache folder (it downloads the kernel package, about 70 MB).
"""

from __future__ import annotations

import argparse
import json
import logging
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

log = logging.getLogger(__name__)

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "tests" / "vcan" / "run-in-qemu.sh"
VCAN_TESTS = ["-m", "pytest", "-q", "-p", "no:cacheprovider", "tests/test_vcan_smoke.py"]
NO_HYPOTHESIS = ["-p", "no:hypothesispytest"]

#: Python start-up steps timed on the host and inside the VM: label -> code for ``python -c``.
STARTUP_STEPS = {
    "python -c pass": "pass",
    "import can": "import can",
    "import pytest": "import pytest",
    "CPU: sum(range(10**7))": "sum(range(10**7))",
}


def time_startup(python: str, reps: int) -> dict[str, list[float]]:
    """Seconds of each :data:`STARTUP_STEPS` entry as a fresh ``python -c`` process, ``reps`` times."""
    times: dict[str, list[float]] = {label: [] for label in STARTUP_STEPS}
    for _ in range(reps):
        for label, code in STARTUP_STEPS.items():
            start = time.perf_counter()
            subprocess.run([python, "-c", code], check=True)
            times[label].append(time.perf_counter() - start)
    return times


def timed(argv: Sequence[str]) -> tuple[float, str]:
    """Wall seconds and stdout of ``argv`` run from the repository root; raise if it fails."""
    start = time.perf_counter()
    done = subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, check=False)
    elapsed = time.perf_counter() - start
    if done.returncode != 0:
        raise RuntimeError(f"{' '.join(argv)} exited {done.returncode}:\n{done.stdout}\n{done.stderr}")
    return elapsed, done.stdout


def pytest_session_s(stdout: str) -> float:
    """The session time pytest reports on its last line ("3 passed in 7.51s")."""
    found = re.findall(r" in ([0-9.]+)s", stdout)
    if not found:
        raise ValueError(f"no pytest summary line in: {stdout[-300:]!r}")
    return float(found[-1])


@dataclass(frozen=True)
class Row:
    """One figure: seconds in the VM and the host reference it is divided by."""

    what: str
    vm_s: float
    reference_s: float
    against: str


def _pytest_in_vm(python: str, extra: Sequence[str], cache: str | None = None) -> tuple[float, float]:
    """Whole wall seconds and pytest session seconds of the vcan tests in one boot."""
    argv = [
        str(SCRIPT),
        *(["--cache", cache] if cache else []),
        python,
        *VCAN_TESTS[:-1],
        *extra,
        VCAN_TESTS[-1],
    ]
    wall, out = timed(argv)
    return wall, pytest_session_s(out)


def measure(reps: int, cold: bool) -> list[Row]:
    """All figures; the host's ``import can`` is the reference of the whole-run rows."""
    python = sys.executable
    log.info("Python start-up, host then VM")
    host = time_startup(python, reps)
    import_can = statistics.median(host["import can"])
    _, out = timed(
        [str(SCRIPT), python, str(Path(__file__).resolve()), "--startup-json", "--reps", str(reps)]
    )
    guest = json.loads(out.strip().splitlines()[-1])
    rows = [
        Row(
            f"in the VM: {label}",
            statistics.median(guest[label]),
            statistics.median(host[label]),
            "same on host",
        )
        for label in STARTUP_STEPS
    ]
    against = "host import can"
    log.info("boots, then the vcan tests (%d runs each)", reps)
    boots = [timed([str(SCRIPT), "true"])[0] for _ in range(reps)]
    rows.append(
        Row(
            "warm cache: `run-in-qemu.sh true` (boot, power-off)",
            statistics.median(boots),
            import_can,
            against,
        )
    )
    for label, extra in (("-p no:hypothesispytest", NO_HYPOTHESIS), ("hypothesis plugin loaded", [])):
        runs = [_pytest_in_vm(python, extra) for _ in range(reps)]
        rows.append(
            Row(
                f"warm cache: vcan tests, {label}: whole wall",
                statistics.median(r[0] for r in runs),
                import_can,
                against,
            )
        )
        rows.append(
            Row(
                f"warm cache: vcan tests, {label}: pytest session",
                statistics.median(r[1] for r in runs),
                import_can,
                against,
            )
        )
    if cold:
        log.info("one run from an empty cache folder")
        cache = tempfile.mkdtemp(prefix="hild-vcan-cold-")
        try:
            wall, session = _pytest_in_vm(python, NO_HYPOTHESIS, cache)
        finally:
            shutil.rmtree(cache)
        rows.append(
            Row(
                "fresh cache: vcan tests, -p no:hypothesispytest: whole wall (download included)",
                wall,
                import_can,
                against,
            )
        )
        rows.append(Row("fresh cache: same run: pytest session", session, import_can, against))
    rows.append(Row("reference: host `python -c 'import can'`", import_can, import_can, "itself"))
    return rows


def report(rows: Sequence[Row]) -> str:
    """A Markdown table of the rows."""
    lines = ["| what | VM s | reference s | ratio | reference |", "|---|---:|---:|---:|---|"]
    lines += [
        f"| {r.what} | {r.vm_s:.2f} | {r.reference_s:.3f} | {r.vm_s / r.reference_s:.1f} | {r.against} |"
        for r in rows
    ]
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    """Command line: the benchmark, or (``--startup-json``, inside the VM) the start-up timings."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    parser.add_argument("--reps", type=int, default=3, help="runs per figure (median)")
    parser.add_argument("--cold", action="store_true", help="add a run from an empty cache folder")
    parser.add_argument("--startup-json", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    if args.startup_json:
        print(json.dumps(time_startup(sys.executable, args.reps)))
        return 0
    print(report(measure(args.reps, args.cold)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
