"""What a remote command costs: a ``status`` round trip over Zenoh with mutual TLS, against the local socket.

One process: a :class:`ControlPlane` with a mailbox and a thread standing in for the loop (it polls every 1 ms,
as the loop does once a cycle), served both by the control socket and by the remote-control queryables on a
mutual-TLS session on loopback (a throw-away CA made with ``cryptography``). The client takes turns, one round of
``--per-round`` requests each way, rotated every round, so the machine's stolen time falls on both; ``start``
(through the mailbox to the loop and back) and ``status`` (answered off the loop) are both timed. Reported: p50
and p90 of each, and the ratio remote / socket of the p50s (the socket is the reference of the same run).

    python benchmarks/bench_remote.py --rounds 10 --per-round 20
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hild.daemon.commands import Command, Mailbox, Reply
from hild.daemon.ctlsocket import ControlPlane, ControlSocket, request
from hild.daemon.remote import open_remote_control
from hild.telemetry import remote
from tests.telemetry_support import free_port
from tests.tls_support import Authority


def _pct(xs: list[float], q: float) -> float:
    s = sorted(xs)
    return s[min(len(s) - 1, int(q * len(s)))]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=10)
    ap.add_argument("--per-round", type=int, default=20)
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        lab = Authority(d, "bench-ca")
        rig, op = lab.issue("localhost", "rig"), lab.issue("op1")
        port = free_port()
        cfg = remote.RemoteConfig(
            enabled=True,
            listen=(f"tls/localhost:{port}",),
            tls_ca=str(lab.path),
            tls_cert=str(rig.cert),
            tls_key=str(rig.key),
            operators=("op1",),
        )
        box, stop = Mailbox(), threading.Event()

        def loop() -> None:
            while not stop.is_set():
                if (req := box.poll()) is not None:
                    req.answer(Reply(True, "ok", "READY"))
                stop.wait(0.001)

        t = threading.Thread(target=loop, daemon=True)
        t.start()
        plane = ControlPlane(box, lambda c, doc: None, lambda: {"cycles": 1}, lambda: "READY")
        sock = ControlSocket(d / "rig.sock", plane).start()
        served = open_remote_control(cfg, "rig1", plane)
        assert served is not None
        session = remote.open_client(f"tls/localhost:{port}", str(lab.path), str(op.cert), str(op.key), 2.0)
        times: dict[str, list[float]] = {f"{w} {c}": [] for w in ("socket", "zenoh") for c in ("status", "start")}
        try:

            def via_zenoh(cmd: str) -> None:
                key = remote.ctl_key("rig1", "op1", cmd)
                replies = [r for r in session.get(key, payload=json.dumps({"command": cmd}), timeout=2.0) if r.ok]
                assert len(replies) == 1, f"no answer on {key}"

            def via_socket(cmd: str) -> None:
                assert request(d / "rig.sock", {"command": cmd}, timeout_s=2.0)["accepted"]

            ways = [("socket", via_socket), ("zenoh", via_zenoh)]
            for cmd in ("status", "start"):
                via_zenoh(cmd)  # warm
                via_socket(cmd)
            for r in range(args.rounds):
                for name, fn in ways[r % 2 :] + ways[: r % 2]:
                    for cmd in (Command.STATUS.value, Command.START.value):
                        for _ in range(args.per_round):
                            t0 = time.perf_counter()
                            fn(cmd)
                            times[f"{name} {cmd}"].append((time.perf_counter() - t0) * 1e6)
        finally:
            remote._close_bounded(session, 2.0)
            served.close()
            sock.close()
            stop.set()
            t.join()
    for k, xs in times.items():
        print(f"{k:14s} n={len(xs):4d}  p50 {statistics.median(xs):8.0f} us  p90 {_pct(xs, 0.9):8.0f} us")
    for cmd in ("status", "start"):
        ratio = statistics.median(times[f"zenoh {cmd}"]) / statistics.median(times[f"socket {cmd}"])
        print(f"{cmd}: zenoh/socket p50 ratio {ratio:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
