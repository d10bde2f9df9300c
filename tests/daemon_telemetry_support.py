"""Processes of the live-daemon telemetry tests: ``hild sim`` runs, probes (tests/telemetry_probe.py), routers.

Every process is started through a :class:`Procs`, which ends each one by its own handle (SIGCONT first, for
the ones a test stopped).
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]


class Procs:
    """Processes a test started; :meth:`end_all` ends every one still running, by its handle."""

    def __init__(self) -> None:
        self.started: list[subprocess.Popen[str]] = []

    def start(self, argv: list[str], **kw: Any) -> subprocess.Popen[str]:
        p = subprocess.Popen(argv, cwd=ROOT, text=True, **kw)
        self.started.append(p)
        return p

    def end_all(self) -> None:
        for p in self.started:
            if p.poll() is None:
                p.send_signal(signal.SIGCONT)
                p.kill()
            p.wait()


def expect_line(p: subprocess.Popen[str], word: str, timeout_s: float = 60.0) -> None:
    """Read ``p``'s stdout until a line ``word`` (the child's handshake); fail on EOF."""
    assert p.stdout is not None
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        line = p.stdout.readline()
        if not line:
            raise AssertionError(f"child {p.args!r} ended before saying {word!r} (exit {p.poll()})")
        if line.strip() == word:
            return
    raise AssertionError(f"child {p.args!r} did not say {word!r} in {timeout_s} s")


def start_probe(procs: Procs, out: Path, rig: str, *zenoh: str, **opts: int) -> subprocess.Popen[str]:
    """A probe process (zenoh: ``--listen EP`` / ``--connect EP`` / ``--mode M`` arguments), once READY."""
    argv = [sys.executable, "-m", "tests.telemetry_probe", "--rig", rig, "--out", str(out), *zenoh]
    for k, v in opts.items():
        argv += [f"--{k.replace('_', '-')}", str(v)]
    p = procs.start(argv, stdout=subprocess.PIPE)
    expect_line(p, "READY")
    return p


def start_router(procs: Procs, port: int) -> subprocess.Popen[str]:
    """A Zenoh router on 127.0.0.1:port (scouting off), once READY."""
    p = procs.start([sys.executable, "-m", "tests.telemetry_support", "router", str(port)], stdout=subprocess.PIPE)
    expect_line(p, "READY")
    return p


def sim_argv(json_path: Path, duration: float, *extra: str) -> list[str]:
    """``hild sim`` for ``duration`` s at 1 kHz (the shipped sim config: lock-step emulator, realistic sine)."""
    return [sys.executable, "-m", "hild", "sim", "--duration", str(duration), "--seed", "3",
            "--json", str(json_path), *extra]  # fmt: skip


@dataclass
class SimResult:
    out: dict[str, Any]
    wall_s: float
    stderr: str

    @property
    def loop(self) -> dict[str, Any]:
        return dict(self.out["loop"])

    @property
    def sup(self) -> dict[str, Any]:
        return dict(self.out["supervisor"])


def finish_sim(p: subprocess.Popen[str], json_path: Path, t0: float, timeout_s: float = 90.0) -> SimResult:
    """Wait for a ``hild sim`` started with :func:`sim_argv` and read its report; fail on a non-zero exit."""
    _, err = p.communicate(timeout=timeout_s)
    wall = time.monotonic() - t0
    assert p.returncode == 0, err
    return SimResult(json.loads(json_path.read_text()), wall, err or "")


def run_sim(procs: Procs, json_path: Path, duration: float, *extra: str) -> SimResult:
    t0 = time.monotonic()
    p = procs.start(sim_argv(json_path, duration, *extra), stderr=subprocess.PIPE)
    return finish_sim(p, json_path, t0)


def finish_probe(p: subprocess.Popen[str], out: Path, timeout_s: float = 30.0) -> dict[str, Any]:
    """Wait for a probe to end by itself (after the STOPPED event), else SIGTERM it; return its result."""
    try:
        p.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        p.terminate()
        p.wait(timeout=30)
    return dict(json.loads(out.read_text()))


def keeps_deadlines(on: SimResult, off: SimResult, trip: int = 50) -> list[str]:
    """What is wrong with ``on``'s timing against the telemetry-off reference ``off`` (generous bounds for a VM
    whose hypervisor steals up to ~170 ms at a time); empty when nothing is."""
    problems = []
    lo, lf = on.loop, off.loop
    p99_on, p99_off = lo["lateness_us"]["p99"], lf["lateness_us"]["p99"]
    if p99_on > max(5.0 * p99_off, 2000.0):
        problems.append(f"lateness p99 {p99_on:.0f} us against {p99_off:.0f} us without telemetry")
    if lo["skipped"] > max(5 * lf["skipped"], 500):
        problems.append(f"{lo['skipped']} deadlines skipped against {lf['skipped']} without telemetry")
    if lo["max_overrun_streak"] >= trip:
        problems.append(f"overrun streak {lo['max_overrun_streak']} reached the trip ({trip})")
    if (on.sup["final_state"], on.sup["fault"]) != ("STOPPED", "NONE"):
        problems.append(f"ended {on.sup['final_state']} {on.sup['fault']}: {on.sup['reason']}")
    if not on.sup["stop_cause"].startswith("duration"):
        problems.append(f"stopped by {on.sup['stop_cause']!r}")
    return problems
