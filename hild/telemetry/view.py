"""``hild view``: subscribe to rigs' telemetry over Zenoh and plot it live in Rerun.

A process of its own, never the control loop's. It subscribes to ``hild/<rig>/telemetry`` (or
``hild/*/telemetry``), ``.../events`` and ``.../status``, decodes batches with numpy and sends them to Rerun
as columns, with a blueprint of one tab per rig. Every message is checked before use and a bad one is dropped
and counted by cause (:mod:`hild.telemetry.guard`): nothing anyone puts on the keys stops the viewer.

Sinks: a spawned local viewer (default), ``--save FILE.rrd``, ``--serve`` (a gRPC server on 127.0.0.1 unless
``--bind`` names an address) and ``--connect URL`` (a viewer elsewhere); ``--save`` can go with any of the
others.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import math
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from hild.errors import ConfigError
from hild.telemetry.config import DEFAULT_LISTEN, check_endpoint, check_prefix, memory_limit, zenoh_config
from hild.telemetry.errors import SchemaError, TransportError, ViewerError
from hild.telemetry.schema import check_rig_name

if TYPE_CHECKING:
    import rerun as rr
    import zenoh

log = logging.getLogger(__name__)

DEFAULT_MEMORY_LIMIT = "2GiB"
#: Bounds of the viewer's numeric options: the plots' window [s], the flush delay [ms], the run [s] (a year).
MAX_WINDOW_S = 3600.0
MAX_FLUSH_MS = 10_000.0
MAX_VIEW_S = 366 * 86400.0
DEFAULT_GRPC_PORT = 9876
#: Messages each key's channel holds, and the most taken from one key before the others, the stop and the flush.
CHANNEL = 1024


def _number(lo: float, hi: float, unit: str, integer: bool = False) -> Callable[[str], float]:
    """argparse type: a finite number in ``(lo, hi]`` (an integer in ``[lo, hi]``)."""

    def parse(text: str) -> float:
        try:
            v = int(text) if integer else float(text)
        except ValueError as err:
            raise argparse.ArgumentTypeError(f"{text!r} is not {'an integer' if integer else 'a number'}") from err
        if not (math.isfinite(v) and (lo <= v if integer else lo < v) and v <= hi):
            where = f"[{lo:g}, {hi:g}]" if integer else f"({lo:g}, {hi:g}]"
            raise argparse.ArgumentTypeError(f"{text!r} is outside {where} {unit}".rstrip())
        return v

    return parse


def _memory(text: str) -> str:
    try:
        return memory_limit(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from err


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add the ``view`` subcommand to an argparse ``subparsers`` object; its handler is :func:`run`."""
    p = subparsers.add_parser("view", help="plot rigs' telemetry live in Rerun", description=__doc__)
    p.add_argument("--rig", default="*", help="rig name, or * for every rig (default *)")
    p.add_argument("--prefix", default="hild", help="key expression prefix of the rigs (default hild)")
    z = p.add_argument_group("Zenoh (where the rigs are)")
    z.add_argument(
        "--zenoh-connect",
        action="append",
        metavar="ENDPOINT",
        help=f"endpoint to connect to, repeatable (default {DEFAULT_LISTEN[0]}, the daemon's default, "
        "unless --zenoh-listen is given)",
    )
    z.add_argument(
        "--zenoh-listen",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="endpoint to listen on, repeatable (default none)",
    )
    z.add_argument("--zenoh-mode", choices=("peer", "client"), default="peer")
    r = p.add_argument_group("Rerun (where the plots go)")
    r.add_argument("--save", metavar="FILE.rrd", help="write a recording file (may go with one live sink)")
    live = r.add_mutually_exclusive_group()
    live.add_argument("--spawn", action="store_true", help="spawn a local viewer (the default without --save)")
    live.add_argument("--serve", action="store_true", help="serve gRPC for viewers to connect to")
    live.add_argument("--connect", metavar="URL", help="stream to a viewer, e.g. rerun+http://HOST:9876/proxy")
    r.add_argument("--bind", default="127.0.0.1", help="address --serve listens on (default 127.0.0.1)")
    r.add_argument("--port", type=_number(1, 65535, "", integer=True), default=DEFAULT_GRPC_PORT,
                   help="gRPC port of --serve/--spawn (1-65535)")
    r.add_argument(
        "--memory-limit",
        type=_memory,
        default=DEFAULT_MEMORY_LIMIT,
        help=f"viewer/server memory limit, e.g. 2GiB or 25%% (at least 64 MiB; default {DEFAULT_MEMORY_LIMIT})",
    )
    r.add_argument("--window", type=_number(0.0, MAX_WINDOW_S, "s"), default=10.0,
                   help=f"seconds shown in the scrolling plots (at most {MAX_WINDOW_S:g})")
    r.add_argument("--flush-ms", type=_number(0.0, MAX_FLUSH_MS, "ms"), default=100.0,
                   help=f"longest delay before rows are sent (ms, at most {MAX_FLUSH_MS:g})")
    p.add_argument("--duration", type=_number(0.0, MAX_VIEW_S, "s"), default=None,
                   help=f"stop after S seconds, at most {MAX_VIEW_S:g} (a year; default: Ctrl-C)")
    p.set_defaults(func=run)
    return p  # fmt: skip


def check_args(args: argparse.Namespace) -> None:
    """Raise ConfigError naming the first bad option."""
    if args.rig != "*":
        try:
            check_rig_name(args.rig)
        except SchemaError as err:
            raise ConfigError(f"--rig: {err}") from err
    check_prefix(args.prefix, "--prefix")
    for ep in (args.zenoh_connect or []) + list(args.zenoh_listen):
        check_endpoint(ep, "--zenoh-connect/--zenoh-listen")
    if args.duration is not None and not args.duration > 0:
        raise ConfigError(f"--duration {args.duration}: expected a positive number of seconds")
    if not 0 < args.port < 65536:
        raise ConfigError(f"--port {args.port}: expected 1-65535")
    if not args.flush_ms > 0:
        raise ConfigError(f"--flush-ms {args.flush_ms}: expected a positive number")
    if args.connect and not args.connect.startswith(("rerun://", "rerun+http://", "rerun+https://")):
        raise ConfigError(f"--connect {args.connect!r}: expected rerun+http://HOST:PORT/proxy")


def open_recording(args: argparse.Namespace) -> rr.RecordingStream:
    """The Rerun recording stream with the sinks the options ask for."""
    import rerun as rr

    rec = rr.RecordingStream("hild", make_default=False)
    sinks: list[Any] = []
    try:
        if args.save:
            sinks.append(rr.FileSink(args.save))
        if args.serve:
            sinks.append(rr.GrpcServerSink(bind_ip=args.bind, port=args.port, server_memory_limit=args.memory_limit))
        elif args.connect:
            host, port = _url_host_port(args.connect)
            if not port_open(port, host):  # a gRPC sink with no server behind it buffers without bound
                raise ViewerError(f"no Rerun viewer answers at {args.connect} (start one: rerun --bind ADDR)")
            sinks.append(rr.GrpcSink(args.connect))
        elif args.spawn or not args.save:
            spawn_viewer(args.port, args.memory_limit)
            sinks.append(rr.GrpcSink(f"rerun+http://127.0.0.1:{args.port}/proxy"))
        rec.set_sinks(*sinks)
    except (RuntimeError, ValueError, OSError) as err:
        raise ViewerError(f"cannot set up the Rerun sinks: {err}") from err
    if args.serve:
        log.info("serving Rerun gRPC at rerun+http://%s:%d/proxy", args.bind, args.port)
    return rec


def viewer_executable() -> str:
    """The ``rerun`` viewer executable: on PATH, else beside this Python (as the rerun-sdk wheel puts it)."""
    found = shutil.which("rerun")
    if found:
        return found
    beside = Path(sys.executable).with_name("rerun")
    if beside.exists():
        return str(beside)
    raise ViewerError("no 'rerun' viewer executable on PATH or beside this Python (pip install rerun-sdk)")


def _url_host_port(url: str) -> tuple[str, int]:
    from urllib.parse import urlsplit

    parts = urlsplit(url.replace("rerun+", "", 1).replace("rerun://", "http://", 1))
    return parts.hostname or "127.0.0.1", parts.port or DEFAULT_GRPC_PORT


def port_open(port: int, host: str = "127.0.0.1") -> bool:
    """Whether something accepts TCP connections at host:port."""
    with contextlib.suppress(OSError), socket.create_connection((host, port), timeout=0.2):
        return True
    return False


def spawn_viewer(port: int, memory_limit: str, timeout_s: float = 20.0) -> None:
    """Start a local Rerun viewer bound to 127.0.0.1:``port`` (or reuse the one there).

    ``rr.spawn`` would make the viewer's gRPC server listen on every interface; this passes ``--bind``. The
    viewer is detached on purpose: it stays open for the user after ``hild view`` ends.
    """
    if port_open(port):
        log.info("using the viewer already listening on 127.0.0.1:%d", port)
        return
    cmd = [viewer_executable(), "--bind", "127.0.0.1", "--port", str(port), "--memory-limit", memory_limit,
           "--hide-welcome-screen"]  # fmt: skip
    subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                     start_new_session=True)  # fmt: skip
    t_end = time.monotonic() + timeout_s
    while not port_open(port):
        if time.monotonic() > t_end:
            raise ViewerError(f"the Rerun viewer did not start listening on 127.0.0.1:{port} in {timeout_s:g} s")
        time.sleep(0.1)


def run(args: argparse.Namespace, stop: Callable[[], bool] | None = None) -> int:
    """Run the viewer until ``--duration``, Ctrl-C, SIGTERM or ``stop()``; return the exit status."""
    try:
        check_args(args)
        stats = serve(args, stop)
    except (ConfigError, TransportError, ViewerError) as err:
        print(f"hild view: {err}", file=sys.stderr)
        return 2
    for rig, s in stats["rigs"].items():
        print(f"hild view: rig {rig}: {s['rows']} rows in {s['batches']} batches, {s['missing']} missing, "
              f"{s['producer_lost']} lost by the producer", file=sys.stderr)  # fmt: skip
    if stats["rejected"]:
        causes = ", ".join(f"{cause}: {n}" for cause, n in stats["rejected_by_cause"].items())
        print(f"hild view: {stats['rejected']} messages rejected ({causes})", file=sys.stderr)
    return 0


def serve(args: argparse.Namespace, stop: Callable[[], bool] | None = None) -> dict[str, object]:
    """Subscribe, ingest and log until told to stop; return the ingest counters, ``cpu_s`` and ``wall_s``."""
    import zenoh

    from hild.telemetry.ingest import Ingest

    zenoh.init_log_from_env_or("error")
    connect = args.zenoh_connect
    if connect is None:  # the daemon's default endpoint, unless this viewer is the one listening
        connect = [] if args.zenoh_listen else list(DEFAULT_LISTEN)
    try:
        session = zenoh.open(zenoh_config(args.zenoh_mode, args.zenoh_listen, connect))
    except zenoh.ZError as err:
        raise TransportError(f"cannot open the Zenoh session (connect {connect}): {err}") from err
    try:
        rec = open_recording(args)
    except ViewerError:
        _close_bounded(session, 2.0)
        raise
    ingest = Ingest(rec, flush_s=args.flush_ms / 1e3, window_s=args.window)
    fifo = zenoh.handlers.FifoChannel
    # events and status first: a daemon waiting for subscribers (--wait-subscriber) sees the telemetry one last
    subs = {leaf: session.declare_subscriber(f"{args.prefix}/{args.rig}/{leaf}", fifo(CHANNEL))
            for leaf in ("events", "status", "telemetry")}  # fmt: skip
    skip = len(args.prefix) + 1
    stopped = threading.Event()
    restore = _install_sigterm(stopped)
    t0, cpu0 = time.monotonic(), time.process_time()
    t_end = t0 + args.duration if args.duration else float("inf")
    try:
        while not stopped.is_set() and time.monotonic() < t_end and not (stop and stop()):
            got = 0
            for leaf, sub in subs.items():
                for _ in range(CHANNEL):  # a key flooded faster than this takes it must not hold the loop
                    if (sample := sub.try_recv()) is None:
                        break
                    got += 1
                    rig = str(sample.key_expr)[skip:].split("/", 1)[0]
                    payload = sample.payload.to_bytes()
                    if leaf == "telemetry":
                        ingest.feed_batch(payload, rig)
                    elif leaf == "events":
                        ingest.feed_event(payload, rig)
                    else:
                        ingest.feed_status(payload, rig)
            ingest.tick()
            if not got:
                time.sleep(0.005)
    except KeyboardInterrupt:
        log.info("interrupted")
    finally:
        restore()
        ingest.flush()
        rec.flush()
        rec.disconnect()
        for sub in subs.values():
            sub.undeclare()
        _close_bounded(session, 2.0)
    stats = ingest.stats()
    stats.update(cpu_s=time.process_time() - cpu0, wall_s=time.monotonic() - t0)
    return stats


def _install_sigterm(stopped: threading.Event) -> Callable[[], None]:
    """Make SIGTERM stop the viewer cleanly (main thread only); return what restores the old handler."""
    if threading.current_thread() is not threading.main_thread():
        return lambda: None
    old = signal.signal(signal.SIGTERM, lambda _s, _f: stopped.set())

    def restore() -> None:
        signal.signal(signal.SIGTERM, old)

    return restore


def _close_bounded(session: zenoh.Session, timeout_s: float) -> None:
    done = threading.Event()

    def _close() -> None:
        try:
            session.close()
        except Exception as err:  # Zenoh raises on a close that timed out
            log.debug("zenoh close: %s", err)
        done.set()

    threading.Thread(target=_close, daemon=True).start()
    done.wait(timeout_s)


def main(argv: list[str] | None = None) -> int:
    """``python -m hild.telemetry.view`` (the same as ``hild view``)."""
    parser = argparse.ArgumentParser(prog="hild")
    add_parser(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["view", *(sys.argv[1:] if argv is None else argv)])
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    return run(args)


if __name__ == "__main__":
    raise SystemExit(main())
