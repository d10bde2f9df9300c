"""Child processes of ``bench_daemon_telemetry.py``: one daemon run on the ``hild sim`` path, and a subscriber.

    python benchmarks/_daemon_child.py run --seconds S --out FILE.npz [--rig R --connect EP]
    python benchmarks/_daemon_child.py sub --listen EP          (SIGTERM ends it)

``run`` builds the config exactly as ``hild sim`` does (``config_from_args``) and runs ``simulate_in_loop``
(lock-step emulator, realistic scenario, sine), with telemetry when ``--rig`` is given (connecting to the
subscriber, waiting for it before the loop starts). It wraps ``Daemon.run`` and ``Daemon._safe_stop`` to read
the clocks when the loop starts and ends (CPU of the loop thread and of the whole process, loopback bytes), and
writes the loop's raw lateness and compute times to ``--out``; it prints one JSON line. ``sub`` counts, per rig,
every row, batch, payload byte and sequence gap and prints one JSON line when it ends.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import signal
import subprocess
import sys
import time
from array import array
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

#: Names Zenoh gives its runtime threads (app-N, net-N, acc-N, rx-N, tx-N, ...).
ZENOH_THREAD = re.compile(r"(app|net|acc|rx|tx)(-\w+)?-\d+$")


def thread_cpu_ns() -> dict[int, tuple[str, int]]:
    """CPU time [ns] of every thread of this process, by thread id, with its name (/proc/self/task/*/schedstat)."""
    out = {}
    for tid in os.listdir("/proc/self/task"):
        try:
            name = Path(f"/proc/self/task/{tid}/comm").read_text().strip()
            out[int(tid)] = (name, int(Path(f"/proc/self/task/{tid}/schedstat").read_text().split()[0]))
        except (OSError, ValueError, IndexError):  # the thread ended meanwhile
            continue
    return out


def tcp_bytes(port: int) -> dict[str, int]:
    """``bytes_acked`` / ``bytes_received`` of this machine's TCP connections to 127.0.0.1:port (``ss -ti``)."""
    out = subprocess.run(["ss", "-tinH", "dst", f"127.0.0.1:{port}"], capture_output=True, text=True, timeout=10)
    total = {"bytes_acked": 0, "bytes_received": 0}
    for key in total:
        total[key] = sum(int(v) for v in re.findall(rf"{key}:(\d+)", out.stdout))
    return total


class LoopProbe:
    """Reads the clocks when the daemon's loop starts and ends, and times every telemetry call the loop makes.

    Wraps ``Daemon.run`` (start: wall time, per-thread CPU; the publisher's ``service`` and ``status`` get a
    timing wrapper that stores each call's duration in a preallocated array) and ``Daemon._safe_stop`` (end).
    The publisher's ``close`` is wrapped to read the TCP byte counters of its connection first (it runs after
    the valve is null, as always).
    """

    def __init__(self, port: int | None) -> None:
        from hild.daemon.loop import Daemon

        self.daemon: Any = None
        self.start: dict[str, Any] = {}
        self.end: dict[str, Any] = {}
        self.tcp: dict[str, int] = {}
        self.service_ns = array("q")
        self.status_ns = 0
        run, safe_stop = Daemon.run, Daemon._safe_stop

        def timed_run(daemon: Any) -> Any:
            self.daemon = daemon
            if daemon.telemetry is not None:
                self._instrument(daemon.telemetry, daemon.max_cycles + 20_000, port)
            self.start = {"wall": time.perf_counter(), "threads": thread_cpu_ns()}
            return run(daemon)

        def timed_stop(daemon: Any) -> None:
            self.end = {"wall": time.perf_counter(), "threads": thread_cpu_ns()}
            safe_stop(daemon)

        Daemon.run = timed_run  # type: ignore[method-assign,assignment]
        Daemon._safe_stop = timed_stop  # type: ignore[method-assign,assignment]

    def _instrument(self, pub: Any, capacity: int, port: int | None) -> None:
        service, status, close = pub.service, pub.status, pub.close
        buf = self.service_ns = array("q", bytes(8 * capacity))
        n = [0]
        clock = time.perf_counter_ns

        def timed_service(until_ns: int = 0) -> None:
            t0 = clock()
            service(until_ns)
            i = n[0]
            if i < capacity:
                buf[i] = clock() - t0
                n[0] = i + 1

        def timed_status(doc: Any) -> None:
            t0 = clock()
            status(doc)
            self.status_ns += clock() - t0

        def measured_close(timeout_s: float | None = None) -> bool:
            pub.flush()
            if port is not None:
                self.tcp = tcp_bytes(port)
            return bool(close(timeout_s))

        pub.service, pub.status, pub.close = timed_service, timed_status, measured_close
        self._n = n

    def threads(self) -> dict[str, float]:
        """CPU [s] during the loop: the loop thread, Zenoh's threads, and any other thread (numerical libraries)."""
        pid = os.getpid()
        out = {"loop": 0.0, "zenoh": 0.0, "other": 0.0}
        for tid, (name, end) in self.end["threads"].items():
            begin = self.start["threads"].get(tid, (name, 0))[1]
            kind = "loop" if tid == pid else "zenoh" if ZENOH_THREAD.match(name) else "other"
            out[kind] += (end - begin) * 1e-9
        return out

    def service_calls(self) -> Any:
        import numpy as np

        return np.frombuffer(self.service_ns, dtype=np.int64)[: self._n[0]].copy() if self.service_ns else None


def run_main(a: argparse.Namespace) -> int:
    import numpy as np

    from hild.app.embedded import simulate_in_loop
    from hild.cli import build_parser
    from hild.cli.sim import config_from_args
    from hild.model.scenario import load_scenario

    argv = ["sim", "--duration", str(a.seconds), "--seed", str(a.seed), "--config", a.config]
    if a.rig:
        argv += ["--telemetry", "--rig", a.rig, "--zenoh-connect", a.connect, "--wait-subscriber", "60"]
    args = build_parser(load="sim").parse_args(argv)
    cfg = config_from_args(args)
    probe = LoopProbe(int(a.connect.rsplit(":", 1)[1]) if a.rig else None)
    sim = simulate_in_loop(
        cfg, load_scenario(cfg.sim.scenario), seed=args.seed, telemetry=args.telemetry,
        wait_subscriber_s=args.wait_subscriber,
    )  # fmt: skip
    report, out = sim.report, sim.summary
    d = probe.daemon
    service = probe.service_calls()
    np.savez(a.out, lateness_ns=np.asarray(sim.lateness_ns, dtype=np.int64),
             compute_ns=np.asarray(sim.compute_ns, dtype=np.int64),
             service_ns=service if service is not None else np.zeros(0, dtype=np.int64))  # fmt: skip
    wall = probe.end["wall"] - probe.start["wall"]
    result = {
        "cycles": report.cycles,
        "overruns": report.overruns,
        "skipped": report.skipped,
        "max_overrun_streak": report.max_overrun_streak,
        "final_state": report.final_state,
        "fault": report.fault,
        "wait": d.wait_strategy,
        "wall_s": wall,
        "cpu_s": probe.threads(),
        "status_s": probe.status_ns * 1e-9,
        "tcp": probe.tcp,
        "telemetry": out.get("telemetry"),
        "tracking_mu_mm": out["metrics"].get("mu_mm"),
    }
    print(json.dumps(result), flush=True)
    return 0


def sub_main(a: argparse.Namespace) -> int:
    import zenoh

    from hild.telemetry.config import zenoh_config
    from hild.telemetry.errors import SchemaError
    from hild.telemetry.schema import decode_header

    stop: list[int] = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    zenoh.init_log_from_env_or("error")
    session = zenoh.open(zenoh_config("peer", [a.listen], []))
    # the daemon's --wait-subscriber waits for the events key too; a ring channel of its own keeps the last few
    events = session.declare_subscriber(a.key.rsplit("/", 1)[0] + "/events", zenoh.handlers.RingChannel(16))
    sub = session.declare_subscriber(a.key, zenoh.handlers.FifoChannel(4096))
    print("READY", flush=True)
    rigs: dict[str, dict[str, int]] = {}
    cpu0 = time.process_time()
    while not stop:
        sample = sub.try_recv()
        if sample is None:
            time.sleep(0.002)
            continue
        buf = sample.payload.to_bytes()
        try:
            h = decode_header(buf)
        except SchemaError:
            continue
        r = rigs.setdefault(h.rig, {"rows": 0, "batches": 0, "bytes": 0, "gaps": 0, "first_seq": h.first_seq,
                                    "next_seq": h.first_seq})  # fmt: skip
        if h.first_seq != r["next_seq"]:
            r["gaps"] += 1
        r["next_seq"] = h.first_seq + h.count
        r["rows"] += h.count
        r["batches"] += 1
        r["bytes"] += len(buf)
    print(json.dumps({"rigs": rigs, "cpu_s": time.process_time() - cpu0}), flush=True)
    events.undeclare()
    session.close()
    return 0


def main() -> int:
    p = argparse.ArgumentParser()
    sp = p.add_subparsers(dest="role", required=True)
    r = sp.add_parser("run")
    r.add_argument("--seconds", type=float, required=True)
    r.add_argument("--out", type=Path, required=True)
    r.add_argument("--seed", type=int, default=1)
    r.add_argument("--rig", default="")
    r.add_argument("--connect", default="")
    r.add_argument("--config", default="sim")
    s = sp.add_parser("sub")
    s.add_argument("--listen", required=True)
    s.add_argument("--key", default="hild/*/telemetry")
    a = p.parse_args()
    return run_main(a) if a.role == "run" else sub_main(a)


if __name__ == "__main__":
    raise SystemExit(main())
