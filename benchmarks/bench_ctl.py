"""The control plane under load: the loop's lateness while clients send 1000 refused commands a second, against
the same loop idle, in one run; and the cycles from ``hild ctl start`` to ACTIVE.

A child process runs the daemon as ``hild sim --ctl`` does (``simulate_in_loop`` with the embedded rig, lock-step
emulator, 1 kHz, a control socket), alone in its process. This process is the client:

1. ``--starts`` times: ``start`` (the config's reference), a moment RUNNING, ``stop``, back in READY. The reply
   carries the cycle whose rare path took the request; the daemon's rows give the first ACTIVE cycle after it.
   Reported: cycles from the take to ACTIVE, and the client's round trip of ``start`` [ms] for context.
2. ``start`` once more, then ``--rounds`` pairs of rounds of ``--round`` seconds while RUNNING, "idle" and
   "loaded" alternating (the order rotated every pair): loaded, ``--clients`` connections send ``reset`` (refused
   while RUNNING: nothing is latched) paced to ``--rate`` per second in all, each waiting for its reply, as a
   ``hild ctl`` would. Every round is bracketed by one synchronous ``reset`` whose reply names the loop's cycle,
   so a round's window is exact in the daemon's rows. Reported per variant: lateness p50/p99/p99.9/max [us]
   over its windows, overruns, commands achieved per second (those the loop decided, and those refused as busy
   before reaching it), and loaded/idle ratios of the lateness quantiles (idle is the reference of the run).

With ``--program-cycles N`` the loaded rounds are "checking" rounds instead: one client sends ``load`` of
``bench.toml`` back to back, a program of N cycles at the loop's rate (a sine) in a programs folder of the
run's own, so the daemon checks a program the whole round (in its checking process; the socket's thread waits for the answer),
in READY (the command table takes a load there, not while running), on the paper's plant (no external load: at a null
valve it holds still, where the realistic one drifts to its limit).
Reported the same way, with the checks done per second; ``--check-every S`` paces them (one every S seconds).

    python benchmarks/bench_ctl.py --rounds 4 --round 2 --json out/bench_ctl.json
    python benchmarks/bench_ctl.py --rounds 4 --round 2 --program-cycles 20000 --starts 1
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks import harness

REFUSED = "reset"  # refused while RUNNING: "nothing is latched"


def _has_folders() -> bool:
    """The config has ``[rig] programs_dir`` (a tree before it read a program path as given)."""
    from hild.daemon.config import RigConfig

    return "programs_dir" in RigConfig.model_fields


def _child(sock: Path, out: Path, switch_s: float, programs_dir: str = "") -> int:
    """The daemon, as ``hild sim --ctl`` runs it, until SIGTERM; then its rows to ``out`` (.npz)."""
    import numpy as np

    from hild.app.embedded import simulate_in_loop
    from hild.daemon.config import load_config
    from hild.host.logsetup import configure_logging
    from hild.model.scenario import load_scenario

    if switch_s > 0:
        sys.setswitchinterval(switch_s)
    configure_logging(logging.WARNING)  # as `hild sim`: every refused command is a warning on the loop's rare path
    cfg = load_config(
        "sim",
        {
            "loop": {"duration": 0.0},
            "reference": {"autostart": False},
            "can": {"interface": "virtual", "channel": f"bench-ctl-{os.getpid()}"},
            "telemetry": {"ring_cycles": 1_000_000},  # every row of the run (1000 s at 1 kHz)
            **({"rig": {"programs_dir": programs_dir}} if programs_dir and _has_folders() else {}),
            # checking rounds run in READY (a load is checked only where the table takes it): the paper's plant,
            # with no external load, holds still at a null valve, where the realistic one drifts to its limit
            **({"sim": {"scenario": "paper"}} if programs_dir else {}),
        },
    )
    sim = simulate_in_loop(cfg, load_scenario(cfg.sim.scenario), seed=1, ctl_socket=sock)
    r = sim.rows
    keep = ("cycle", "lateness_us", "compute_us", "overruns", "state")
    np.savez(out, **{k: r[k] for k in keep})
    return 0


class Client:
    """Requests over the control socket (one connection per call, as ``hild ctl`` makes)."""

    def __init__(self, sock: Path) -> None:
        self.sock = sock

    def ask(self, command: str, timeout_s: float = 2.0, **args: Any) -> dict[str, Any]:
        from hild.daemon.ctlsocket import request

        return request(self.sock, {"command": command, **args}, timeout_s)

    def wait_state(self, want: str, timeout_s: float = 20.0) -> None:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            with contextlib.suppress(ConnectionError, TimeoutError, OSError):
                if self.ask("status", 1.0)["state"] == want:
                    return
            time.sleep(0.02)
        raise SystemExit(f"bench_ctl: the daemon did not reach {want} within {timeout_s:g} s")

    def marker(self) -> int:
        """One refused command; the cycle of the loop's rare path that decided it."""
        reply = self.ask(REFUSED)
        if "cycle" not in reply:
            raise SystemExit(f"bench_ctl: {REFUSED} was not decided by the loop: {reply}")
        return int(reply["cycle"])


def load(sock: Path, seconds: float, rate: float, clients: int) -> dict[str, float]:
    """``clients`` connections sending ``reset`` at ``rate``/s in all for ``seconds``; what they achieved."""
    counts = {"decided": 0, "busy": 0, "other": 0, "errors": 0}
    lock = threading.Lock()
    period = clients / rate
    t_end = time.perf_counter() + seconds

    def one(k: int) -> None:
        import socket

        line = json.dumps({"command": REFUSED}).encode() + b"\n"
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        s.settimeout(2.0)
        s.connect(str(sock))
        f = s.makefile("rb")
        mine = {"decided": 0, "busy": 0, "other": 0, "errors": 0}
        nxt = time.perf_counter() + k * period / clients
        try:
            while (now := time.perf_counter()) < t_end:
                if now < nxt:
                    time.sleep(nxt - now)
                nxt += period
                try:
                    s.sendall(line)
                    reply = json.loads(f.readline())
                except (OSError, ValueError):
                    mine["errors"] += 1
                    break
                if "cycle" in reply:
                    mine["decided"] += 1
                elif str(reply.get("reason", "")).startswith("busy"):
                    mine["busy"] += 1
                else:
                    mine["other"] += 1
        finally:
            s.close()
            with lock:
                for key, v in mine.items():
                    counts[key] += v

    t0 = time.perf_counter()
    threads = [threading.Thread(target=one, args=(k,)) for k in range(clients)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    wall = time.perf_counter() - t0
    return {**{k: float(v) for k, v in counts.items()}, "wall_s": wall}


def checking(cli: Client, seconds: float, program: str, every: float = 0.0) -> dict[str, float]:
    """``load PROGRAM`` for ``seconds``, one request at a time, back to back or one every ``every`` s at most;
    what it achieved."""
    counts = {"decided": 0, "busy": 0, "other": 0, "errors": 0}
    t0 = time.perf_counter()
    nxt = t0
    while (now := time.perf_counter()) - t0 < seconds:
        if now < nxt:
            time.sleep(min(nxt - now, seconds - (now - t0)))
            continue
        nxt = now + every
        try:
            reply = cli.ask("load", 30.0, program=program)
        except (OSError, ValueError, TimeoutError):
            counts["errors"] += 1
            continue
        counts["decided" if "cycle" in reply else "other"] += 1
    return {**{k: float(v) for k, v in counts.items()}, "wall_s": time.perf_counter() - t0}


def bench_program(folder: Path, cycles: int, rate: float = 1000.0) -> None:
    """``bench.toml`` in ``folder``: a sine of ``cycles`` loop cycles (0.5 Hz, 2 mm), in the sim's limits."""
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "bench.toml").write_text(
        '[program]\nname = "bench"\n[[segments]]\ntype = "sine"\namplitude = 0.002\nfrequency = 0.5\n'
        f"seconds = {cycles / rate!r}\n"
    )


def main(argv: list[str] | None = None) -> int:
    p = harness.parser(__doc__)
    p.add_argument("--rounds", type=int, default=4, help="pairs of idle and loaded rounds (default 4)")
    p.add_argument("--round", type=float, default=2.0, metavar="S", help="seconds per round (default 2)")
    p.add_argument("--rate", type=float, default=1000.0, help="refused commands per second when loaded")
    p.add_argument("--clients", type=int, default=4, help="connections sharing the load (default 4)")
    p.add_argument("--starts", type=int, default=3, help="start -> ACTIVE measurements (default 3)")
    p.add_argument(
        "--switch-interval", type=float, default=0.0, metavar="S",
        help="the daemon process's sys.setswitchinterval (default: Python's, 0.005 s)",
    )  # fmt: skip
    p.add_argument(
        "--program-cycles", type=int, default=0, metavar="N",
        help="loaded rounds check a program of N cycles (`load` back to back) instead of refused commands",
    )  # fmt: skip
    p.add_argument(
        "--check-every", type=float, default=0.0, metavar="S",
        help="with --program-cycles: one load every S seconds at most (default 0: back to back)",
    )  # fmt: skip
    p.add_argument("--programs-dir", default="", help=argparse.SUPPRESS)
    p.add_argument("--child", nargs=2, metavar=("SOCKET", "OUT"), help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    if a.child:
        return _child(Path(a.child[0]), Path(a.child[1]), a.switch_interval, a.programs_dir)
    if not (a.rounds >= 1 and 0.05 <= a.round <= 60 and 1 <= a.rate <= 20_000 and 1 <= a.clients <= 16):
        p.error("--rounds >= 1, --round 0.05..60 s, --rate 1..20000, --clients 1..16")
    if not 0 <= a.program_cycles <= 1_000_000:
        p.error("--program-cycles 0..1000000")
    loaded = "checking" if a.program_cycles else "loaded"
    import numpy as np

    from hild.daemon.supervisor import State

    with tempfile.TemporaryDirectory(prefix="bench-ctl-") as tmp:
        sock, out, log = Path(tmp) / "rig.sock", Path(tmp) / "rows.npz", Path(tmp) / "daemon.log"
        env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
        argv_child = [sys.executable, "-m", "benchmarks.bench_ctl", "--child", str(sock), str(out)]
        argv_child += ["--switch-interval", str(a.switch_interval)]
        if a.program_cycles:
            bench_program(Path(tmp) / "programs", a.program_cycles)
            argv_child += ["--programs-dir", str(Path(tmp) / "programs")]
        log_file = log.open("w")  # a file, not a pipe: the child's log must never block its loop
        child = subprocess.Popen(
            argv_child,
            cwd=Path(__file__).resolve().parents[1],
            env=env,
            stdout=subprocess.DEVNULL,
            stderr=log_file,
        )
        cli = Client(sock)
        starts: list[dict[str, Any]] = []
        windows: dict[str, list[tuple[int, int]]] = {"idle": [], loaded: []}
        achieved: dict[str, list[dict[str, float]]] = {"idle": [], loaded: []}
        try:
            end = time.monotonic() + 60
            while not sock.exists() and child.poll() is None and time.monotonic() < end:
                time.sleep(0.05)
            cli.wait_state("READY")
            for k in range(a.starts + 1):
                t0 = time.perf_counter()
                reply = cli.ask("start")
                rtt = (time.perf_counter() - t0) * 1e3
                if not reply.get("accepted"):
                    raise SystemExit(f"bench_ctl: start refused: {reply}")
                cli.wait_state("RUNNING")
                if k == a.starts:
                    break  # the last start stays RUNNING for the rounds
                starts.append({"take_cycle": int(reply["cycle"]), "rtt_ms": rtt})
                time.sleep(0.2)
                cli.ask("stop")
                cli.wait_state("READY")
            time.sleep(0.3)  # past the soft start
            if a.program_cycles:  # a load is checked in READY (the command table refuses one while running)
                cli.ask("stop")
                cli.wait_state("READY")
            for r in range(a.rounds):
                for name in harness.rotated(["idle", loaded], r):
                    c0 = cli.marker()
                    if name == "checking":
                        bench = str(Path(tmp) / "programs" / "bench.toml")
                        achieved[name].append(checking(cli, a.round, bench, a.check_every))
                    elif name == "loaded":
                        achieved[name].append(load(sock, a.round, a.rate, a.clients))
                    else:
                        time.sleep(a.round)
                    windows[name].append((c0, cli.marker()))
        finally:
            if child.poll() is None:
                child.send_signal(signal.SIGTERM)
            try:
                child.wait(timeout=60)
            except subprocess.TimeoutExpired:
                child.kill()
                child.wait()
            log_file.close()
        if child.returncode != 0 or not out.exists():
            tail = log.read_text(errors="replace")[-4000:]
            raise SystemExit(f"bench_ctl: the daemon child failed ({child.returncode}):\n{tail}")
        rows = np.load(out)
    cycle, late, over, state = rows["cycle"], rows["lateness_us"], rows["overruns"], rows["state"]
    rows_compute = rows["compute_us"]
    active = int(State.ACTIVE)
    for s in starts:
        after = np.flatnonzero((cycle >= s["take_cycle"]) & (state == active))
        s["active_cycle"] = int(cycle[after[0]]) if after.size else -1
        s["cycles_to_active"] = s["active_cycle"] - s["take_cycle"] if after.size else -1
    stats: dict[str, dict[str, Any]] = {}
    for name, spans in windows.items():
        sel = np.zeros(cycle.shape, dtype=bool)
        overruns = 0
        per_window = []
        for c0, c1 in spans:
            inside = (cycle > c0) & (cycle <= c1)
            sel |= inside
            idx = np.flatnonzero(inside)
            per_window.append(int(over[idx[-1]] - over[idx[0] - 1]) if idx.size and idx[0] > 0 else 0)
            overruns += per_window[-1]
        q = harness.quantiles_us([int(x * 1e3) for x in late[sel]])
        work = harness.quantiles_us([int(x * 1e3) for x in rows_compute[sel]])
        runs = achieved[name]
        wall = sum(x["wall_s"] for x in runs)
        stats[name] = {
            "cycles": int(sel.sum()),
            "overruns": overruns,
            "overruns_per_round": per_window,
            "lateness_us": q,
            "p50_us": q["p50"],
            "p99_us": q["p99"],
            "p999_us": q["p999"],
            "compute_us": work,  # read to telemetry row: the loop's own work, without its rare path
            "commands_per_s": sum(x["decided"] + x["busy"] + x["other"] for x in runs) / wall if wall else 0.0,
            "decided_per_s": sum(x["decided"] for x in runs) / wall if wall else 0.0,
            "busy_per_s": sum(x["busy"] for x in runs) / wall if wall else 0.0,
            "errors": int(sum(x["errors"] for x in runs)),
        }
    for key in ("p50_us", "p99_us", "p999_us"):
        harness.add_ratios(stats, "idle", key, key.replace("_us", "_ratio"))
    to_active = [s["cycles_to_active"] for s in starts]
    result = {"rate_hz": 1000.0, "rounds": a.rounds, "round_s": a.round, "target_rate": a.rate, "variants": stats,
              "starts": starts, "cycles_to_active": to_active, "program_cycles": a.program_cycles,
              "check_every_s": a.check_every}  # fmt: skip
    head = "| variant | cycles | overruns | lateness p50 / p99 / p99.9 / max [us] | p50 / p99 / p99.9 vs idle "
    head += "| cmds/s (decided, busy) | compute p50 / p99 [us]"
    print(head + " |")
    print("|---|---|---|---|---|---|---|")
    for name, s in stats.items():
        q = s["lateness_us"]
        print(
            f"| {name} | {s['cycles']} | {s['overruns']} | {q['p50']:.1f} / {q['p99']:.1f} / {q['p999']:.1f} / "
            f"{q['max']:.0f} | {s['p50_ratio']:.2f} / {s['p99_ratio']:.2f} / {s['p999_ratio']:.2f} | "
            f"{s['commands_per_s']:.0f} ({s['decided_per_s']:.0f}, "
            f"{s['busy_per_s']:.0f}) | {s['compute_us']['p50']:.0f} / {s['compute_us']['p99']:.0f} |"
        )
    rtts = ", ".join(f"{s['rtt_ms']:.1f}" for s in starts)
    print(f"start -> ACTIVE: {to_active} cycles after the loop took it; start round trip {rtts} ms")
    if a.json:
        harness.write_json(a.json, result)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
