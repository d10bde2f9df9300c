"""Runs for `hild report` tests: a synthetic run's four files written as the recorder writes them, or a real
program run of the daemon on the simulated clock."""

from __future__ import annotations

import contextlib
import io
import json
import os
import shutil
import signal
import subprocess
from pathlib import Path
from typing import Any

import numpy as np
import pytest

SINE_PROGRAM = """\
[program]
name = "{name}"
home = 0.0
stop_velocity = 0.02
acceleration = 0.5

[[segments]]
type = "ramp"
to = 0.002
velocity = 0.02

[[segments]]
type = "sine"
amplitude = 0.002
frequency = 2.0
cycles = 6

[[segments]]
type = "home"
"""


def write_run(
    directory: Path,
    stem: str = "sim-synthetic-20260101T000000Z",
    *,
    n: int = 5000,
    rate: float = 1000.0,
    frequency: float = 5.0,
    amplitude: float = 0.004,
    gain: float = 0.9,
    lag_s: float = 0.005,
    t0: float = 0.0,
    program: str = "synthetic",
    program_toml: str | None = None,
    row_group: int | None = None,
    faults: tuple[tuple[int, int], ...] = (),
    spike: tuple[int, float] | None = None,
    doc: dict[str, Any] | None = None,
    start_utc: str = "2026-01-01T00:00:00Z",
) -> Path:
    """A run of ``n`` controlled rows: reference a sine of ``amplitude`` at ``frequency``, feedback the same at
    ``gain`` and ``lag_s`` later; ``faults``: (row, code) where the fault column turns to ``code``; ``spike``: (row,
    dy) added to the feedback of that one row. Returns the JSON's path."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from hild.telemetry.schema import DTYPE

    directory.mkdir(parents=True, exist_ok=True)
    t = t0 + np.arange(n) / rate
    yd = amplitude * np.sin(2 * np.pi * frequency * (t - t0))
    y = gain * amplitude * np.sin(2 * np.pi * frequency * (t - t0 - lag_s))
    if spike is not None:
        y[spike[0]] += spike[1]
    table = pa.table(
        {"t_s": t, "u_V": 0.5 * np.cos(2 * np.pi * frequency * t), "y_m": y, "p1_Pa": 5e6 + 1e6 * np.sin(t),
         "p2_Pa": 5e6 - 1e6 * np.sin(t), "yd_m": yd},
        metadata={"format": "hild-recording 1", "rate_Hz": str(rate)},
    )  # fmt: skip
    pq.write_table(table, str(directory / f"{stem}.parquet"), row_group_size=row_group)
    rows = np.zeros(n, dtype=DTYPE)
    rows["cycle"] = np.arange(n) + 100
    rows["t"] = t
    rows["y"], rows["yd"] = y, yd
    rows["state"] = 2
    for at, code in faults:
        rows["fault"][at:] = code
        rows["state"][at:] = 3
    pq.write_table(pa.table({k: rows[k] for k in DTYPE.names or ()}), str(directory / f"{stem}.rows.parquet"))
    files = [f"{stem}.parquet", f"{stem}.rows.parquet"]
    if program_toml is not None:
        (directory / f"{stem}.toml").write_text(program_toml)
        files.append(f"{stem}.toml")
    base = {
        "format": "hild-run 1",
        "rig": "sim",
        "program": program,
        "program_source": f"/srv/programs/{program}.toml",
        "program_sha256": "ab" * 32,
        "drive_files": [],
        "config": "/etc/hild/sim.toml",
        "config_sha256": "cd" * 32,
        "rate_hz": rate,
        "start_utc": start_utc,
        "end_utc": start_utc,
        "start_cycle": 100,
        "end_cycle": 100 + n - 1,
        "rows": n,
        "controlled_rows": n,
        "rows_lost": 0,
        "outcome": "fault" if faults else "done",
        "reason": "POSITION_LIMIT" if faults else "back home",
        "files": files,
    }
    base.update(doc or {})
    path = directory / f"{stem}.json"
    path.write_text(json.dumps(base, indent=2))
    return path


def program_run(tmp_path: Path, name: str = "sine block", more: str = "") -> Path:
    """A real run of :data:`SINE_PROGRAM` (``more`` TOML after it: an ``[acquisition]``, say) by the daemon's
    loop against the emulator (simulated clock), recorded in ``tmp_path / "runs"``; returns its JSON."""
    from hild.app.embedded import simulate_in_loop
    from hild.app.programs import checked_program
    from hild.model.scenario import load_scenario
    from tests.daemon_support import sim_config
    from tests.fakeclock import FakeClock

    prog_file = tmp_path / "block.toml"
    prog_file.write_text(SINE_PROGRAM.format(name=name) + more)
    runs = tmp_path / "runs"
    cfg = sim_config(loop={"duration": 0.0}, rig={"programs_dir": str(tmp_path)})
    clock = FakeClock(read_cost_ns=2_000, keep_sleeps=False)
    program = checked_program(cfg, str(prog_file))
    simulate_in_loop(
        cfg, load_scenario(cfg.sim.scenario), seed=3, clock=clock, sleep=clock.sleep, program=program, runs_dir=runs
    )
    (path,) = runs.glob("*.json")
    return path


def read_both(path: Path) -> dict[str, list[Any]]:
    """A Parquet table by pyarrow and, where installed, by pandas (asserted to agree: the same columns and
    rows); its columns as lists."""
    import pyarrow.parquet as pq

    table = pq.read_table(str(path))
    cols = {k: table.column(k).to_pylist() for k in table.column_names}
    try:
        import pandas as pd
    except ImportError:
        return cols
    frame = pd.read_parquet(path)
    assert list(frame.columns) == table.column_names and len(frame) == table.num_rows
    return cols


def report_cli(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str]:
    """``hild report ARGV``: its exit code and its stderr (no traceback on either stream)."""
    from hild.cli import main

    code = main(["report", *argv])
    out = capsys.readouterr()
    assert "Traceback" not in out.err + out.out
    return code, out.err


def report_once(*argv: str) -> tuple[int, str]:
    """``hild report ARGV`` outside a test's capsys (a page a module renders once for the tests that only read
    it): its exit code and its stderr (no traceback on either stream)."""
    from hild.cli import main

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(["report", *argv])
    assert "Traceback" not in err.getvalue() + out.getvalue()
    return code, err.getvalue()


CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


def screenshot(tmp_path: Path, page: Path, width: int, height: int, *flags: str) -> np.ndarray:
    """Headless Chromium's screenshot of ``page`` (its profile and the PNG in ``tmp_path``) at width x height, as
    an RGB array (height x width x 3); Chromium runs in a process group of its own, killed by its handle if it
    outlives its two minutes."""
    from PIL import Image

    assert CHROMIUM is not None
    shot = tmp_path / "shot.png"
    argv = [CHROMIUM, "--headless", "--disable-gpu", f"--user-data-dir={tmp_path / 'profile'}", *flags,
            f"--screenshot={shot}", f"--window-size={width},{height}", page.as_uri()]  # fmt: skip
    if os.geteuid() == 0:
        argv.insert(2, "--no-sandbox")
    proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        proc.wait(timeout=120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)  # its own process group: Chromium and its children
            proc.wait()
    return np.asarray(Image.open(shot).convert("RGB"))
