"""The package's layers (pyproject.toml's import-linter contract): imports go one way, from the CLI down to the
drivers, so a change cannot quietly make the drivers depend on the daemon or library code on the CLI."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def test_the_import_contracts_hold() -> None:
    pytest.importorskip("importlinter")
    run = subprocess.run(
        [sys.executable, "-c", "import sys; from importlinter.cli import lint_imports; sys.exit(lint_imports())"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
        env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"},
    )
    assert run.returncode == 0, run.stdout[-4000:] + run.stderr[-2000:]
    assert "0 broken" in run.stdout
    # the forbidden imports too: the laws no driver, the emulator no daemon machinery, telemetry no plant
    assert "4 kept" in run.stdout, run.stdout[-4000:]
