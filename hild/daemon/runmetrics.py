"""Tracking metrics of a daemon run, from its telemetry rows (the same metrics as ``hild simulate``)."""

from __future__ import annotations

from typing import Any

import numpy as np

from hild.daemon.config import DaemonConfig
from hild.daemon.loop import Daemon, RunReport
from hild.model.metrics import compute, hf_cutoff


def control_window(
    rows: np.ndarray, report: RunReport, rate: float, duration: float, reference: str = "yd"
) -> np.ndarray:
    """The rows of the controlled part of a run: from the first cycle with a ``reference`` (``yd``, or ``fd``
    in force control), ``duration`` long (the whole controlled part when ``duration`` is 0)."""
    if report.active_from_cycle < 0:
        return rows[:0]
    sel = rows[(rows["cycle"] >= report.active_from_cycle) & np.isfinite(rows[reference])]
    return sel[: round(duration * rate) + 1] if duration > 0 else sel


def daemon_rows(daemon: Daemon) -> np.ndarray:
    """Every telemetry row the daemon's ring still holds (all of a run sized by ``loop.duration``)."""
    from hild.telemetry.schema import rows_to_array

    _, data, _ = daemon.ring.reader(from_start=True).take()
    return rows_to_array(data)


def _span(win: np.ndarray) -> float:
    return float(win["t"][-1] - win["t"][0]) if win.size > 1 else 0.0


def run_metrics(cfg: DaemonConfig, rows: np.ndarray, report: RunReport, scenario: str = "") -> dict[str, object]:
    """Metrics of the controlled window against the emulator's truth when the rows carry it, else against the
    measured position (which then includes the sensor's noise)."""
    force = cfg.reference.mode == "force"
    win = control_window(rows, report, cfg.loop.rate, cfg.loop.duration, "fd" if force else "yd")
    out: dict[str, Any] = {
        "scenario": scenario or cfg.reference.scenario,
        "trajectory": cfg.reference.trajectory,
        "mode": cfg.reference.mode,
        "controller": cfg.control.force_controller if force else cfg.control.controller,
        "gains": cfg.gains.name,
        "rate": cfg.loop.rate,
        "duration": cfg.loop.duration if cfg.loop.duration > 0 else _span(win),
        "rows": int(win.size),
    }
    if win.size <= 10:
        return out
    if force:  # against the load cell (the rows carry no true force): its noise is in the error
        e = win["fd"].astype(float) - win["force"].astype(float)
        a = np.abs(e)
        t = win["t"] - win["t"][0]
        steady = a[t >= 1.0] if (t >= 1.0).any() else a
        out.update(mu_N=float(a.mean()), sigma_N=float(e.std()), max_N=float(a.max()), max_ss_N=float(steady.max()))
        out["error_from"] = "measured force (includes the load cell's noise)"
        return out
    truth = win["truth_y"].astype(float)
    use_truth = bool(np.isfinite(truth).all())
    y = truth if use_truth else win["y"].astype(float)
    t = win["t"] - win["t"][0]
    traj = cfg.trajectories.trajectory_named(cfg.reference.trajectory)
    u_max = cfg.gains.for_controller(cfg.control.controller).u_max
    m = compute(t, y - win["yd"].astype(float), win["u"].astype(float), u_max, hf_cutoff(traj.top_frequency))
    out.update(m.as_dict())
    out["error_from"] = "emulator truth" if use_truth else "measured position (includes sensor noise)"
    return out
