"""The loop keeps its deadlines when the subscriber stalls or the router disappears (realtime: judged on the wall
clock, run by `pytest -m realtime`).

A synthetic 1 kHz loop (sleep-then-spin, ~30 us of work) runs first without telemetry, then with the
publisher serviced every cycle while the far side misbehaves. The bounds are generous (this machine steals
time), but a single blocking put (BLOCK waits up to 5 s for a stalled peer) would break them by far.
"""

from __future__ import annotations

import gc
import json
import signal
import subprocess
import sys
from collections.abc import Callable, Iterator

import pytest

from benchmarks.harness import PacedSlice, paced, quantiles_us
from hild.telemetry.config import TelemetryConfig
from hild.telemetry.publisher import TelemetryPublisher
from hild.telemetry.synthetic import calibrate_work, spin_work, synthetic_row
from tests.telemetry_support import free_port

pytestmark = pytest.mark.realtime

SUPPORT = "tests.telemetry_support"


def _timed(seconds: float, body: Callable[[int, float, float], None]) -> PacedSlice:
    gc.collect()
    gc.disable()
    try:
        return paced(seconds, body)
    finally:
        gc.enable()


def _assert_kept_deadlines(off: PacedSlice, on: PacedSlice) -> None:
    qo, qn = quantiles_us(off.lateness_ns), quantiles_us(on.lateness_ns)
    assert qn["p50"] <= qo["p50"] + 50.0, (qo, qn)
    assert qn["p90"] <= 3.0 * qo["p90"] + 300.0, (qo, qn)
    assert on.overruns <= 3 * off.overruns + 150, (off.overruns, on.overruns)
    assert on.wall_s < 1.5 * off.wall_s


@pytest.fixture(scope="module")
def n_work() -> int:
    return calibrate_work(30.0)


def _start(args: list[str]) -> subprocess.Popen[str]:
    p = subprocess.Popen([sys.executable, "-m", SUPPORT, *args], stdout=subprocess.PIPE, text=True)
    assert p.stdout is not None and p.stdout.readline().strip() == "READY"
    return p


def _end(p: subprocess.Popen[str]) -> None:
    if p.poll() is None:
        p.send_signal(signal.SIGCONT)
        p.kill()
    p.wait()


@pytest.fixture
def procs() -> Iterator[list[subprocess.Popen[str]]]:
    started: list[subprocess.Popen[str]] = []
    yield started
    for p in started:
        _end(p)


def _wait_match(pub: TelemetryPublisher) -> None:
    import time

    t_end = time.monotonic() + 20
    while not pub.has_subscribers():
        assert time.monotonic() < t_end, "no subscriber matched"
        time.sleep(0.02)


def test_deadlines_hold_while_the_subscriber_is_stalled(n_work: int, procs: list[subprocess.Popen[str]]) -> None:
    off = _timed(3.0, lambda c, t, late: spin_work(n_work))
    port = free_port()
    pub = TelemetryPublisher(TelemetryConfig(rig="s1", listen=(f"tcp/127.0.0.1:{port}",)))
    ring = pub.ring
    assert ring is not None
    try:
        sub = _start(["sub", str(port), "hild/*/telemetry"])
        procs.append(sub)
        _wait_match(pub)
        sub.send_signal(signal.SIGSTOP)  # frozen: nothing is read, its socket fills

        def body(c: int, t: float, late: float) -> None:
            spin_work(n_work)
            ring.write_values(*synthetic_row(c, t, late))
            pub.service(0)

        on = _timed(3.0, body)
        sub.send_signal(signal.SIGCONT)
        pub.flush()
        _assert_kept_deadlines(off, on)
        st = pub.stats()
        assert st["rows_lost"] == 0 and st["rows_sent"] == ring.written == on.cycles and st["put_errors"] == 0
        import time

        time.sleep(1.0)
        sub.send_signal(signal.SIGTERM)
        out, _ = sub.communicate(timeout=20)
        got = json.loads(out.strip().splitlines()[-1])
        assert got["in_order"] and got["rows"] + got["missing"] <= on.cycles
    finally:
        pub.close()


def test_deadlines_hold_when_the_router_disappears(n_work: int, procs: list[subprocess.Popen[str]]) -> None:
    off = _timed(3.0, lambda c, t, late: spin_work(n_work))
    port = free_port()
    router = _start(["router", str(port)])
    procs.append(router)
    cfg = TelemetryConfig(rig="r1", mode="client", listen=(), connect=(f"tcp/127.0.0.1:{port}",),
                          close_timeout_s=1.0)  # fmt: skip
    pub = TelemetryPublisher(cfg)
    ring = pub.ring
    assert ring is not None
    try:
        sub = _start(["sub", str(port), "hild/*/telemetry", "client"])
        procs.append(sub)
        _wait_match(pub)
        kill_at = 1000

        def body(c: int, t: float, late: float) -> None:
            spin_work(n_work)
            ring.write_values(*synthetic_row(c, t, late))
            pub.service(0)
            if c == kill_at:
                router.kill()  # the router vanishes mid-run (the test's own handle)

        on = _timed(3.0, body)
        pub.flush()
        _assert_kept_deadlines(off, on)
        st = pub.stats()
        assert st["rows_lost"] == 0 and st["rows_sent"] == ring.written == on.cycles
        assert not pub.has_subscribers()  # the loss shows in counters and status only
        sub.send_signal(signal.SIGTERM)
        out, _ = sub.communicate(timeout=20)
        got = json.loads(out.strip().splitlines()[-1])
        assert 0 < got["rows"] < on.cycles and got["in_order"]
    finally:
        assert pub.close() in (True, False)
