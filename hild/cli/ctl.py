"""``hild ctl``: operate a running daemon (start a test program, hold, resume, stop, abort, reset, status, watch).

Locally over the daemon's control socket (``<rig>.sock`` in the runtime directory: ``/run/hild`` for the
service, group ``hild``; see :func:`hild.paths.runtime_dir`), as ``systemctl`` does::

    hild ctl status
    hild ctl --rig rig2 start demo
    hild ctl --socket /tmp/x.sock watch

Remotely over Zenoh with mutual TLS, when the rig serves remote control (``[remote]``, docs/operating.md)::

    hild ctl --zenoh-connect tls/rig1.lab:7447 --ca ca.pem --cert op.pem --key op.key --rig rig1 start demo

The command goes to the operator's own key ``hild/<rig>/ctl/<cn>/<command>``, ``<cn>`` read from ``--cert`` (or
``--cn``); the rig's access control lets only that certificate query there. ``watch`` subscribes to
``hild/<rig>/events`` (any certificate of the rig's CA may).

Exit status: 0 accepted, 1 refused by the daemon (the reason is printed), 2 a bad argument, 3 no daemon or no
answer within the timeout.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from hild.cli.common import rig_name
from hild.daemon.commands import SPECS, Command

#: The daemon's commands (its table, :data:`hild.daemon.commands.SPECS`), and ``watch`` (the events, served by
#: the socket itself).
COMMANDS = (*(c.value for c in SPECS), "watch")
EXIT_REFUSED = 1
EXIT_NO_DAEMON = 3


def add_parser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser(
        "ctl",
        help="operate a running daemon: start, hold, resume, stop, abort, reset, status, watch",
        description="Send an operator command to a running daemon over its control socket. Exit status: 0 "
        "accepted, 1 refused (the reason is printed), 2 a bad argument, 3 no daemon or no answer.",
    )
    where = p.add_mutually_exclusive_group()
    where.add_argument(
        "--rig",
        default="rig1",
        type=rig_name,  # a safe pattern (it names a socket file): ../../etc is a bad argument, exit 2
        metavar="NAME",
        help="the rig: its socket is NAME.sock in the runtime directory (/run/hild for the service)",
    )
    where.add_argument("--socket", type=Path, default=None, metavar="PATH", help="the daemon's control socket")
    p.add_argument(
        "--timeout",
        type=float,
        default=5.0,
        metavar="S",
        help="seconds to wait for an answer (0.05 to 60, default 5); the daemon is told, and withdraws a request "
        "it cannot answer within them, so a command reported as not answered is never carried out",
    )
    z = p.add_argument_group("remote control over Zenoh (mutual TLS)")
    z.add_argument("--zenoh-connect", default=None, metavar="tls/HOST:PORT", help="the rig's remote-control endpoint")
    z.add_argument("--ca", default=None, metavar="PEM", help="the lab CA's certificate")
    z.add_argument("--cert", default=None, metavar="PEM", help="your certificate (its common name is who you are)")
    z.add_argument("--key", default=None, metavar="PEM", help="your private key")
    z.add_argument(
        "--cn", default=None, metavar="NAME", help="your certificate's common name (default: read from --cert)"
    )
    p.add_argument("--json", action="store_true", help="print the daemon's reply as JSON")
    p.add_argument(
        "ctl_command",
        choices=COMMANDS,
        metavar="COMMAND",
        help="; ".join(f"{c.value}: {spec.help}" for c, spec in SPECS.items()) + "; watch: print the events",
    )
    takes = "/".join(c.value for c, spec in SPECS.items() if spec.argument is not None)
    p.add_argument("program", nargs="?", default=None, help=f"{takes}: its argument (a program: a name or a path)")
    p.set_defaults(func=run)


def socket_path(args: argparse.Namespace) -> Path:
    if args.socket is not None:
        return Path(args.socket)
    from hild.paths import runtime_dir
    from hild.telemetry.schema import check_rig_name

    check_rig_name(args.rig)
    return runtime_dir() / f"{args.rig}.sock"


def request_doc(args: argparse.Namespace) -> dict[str, object]:
    """The request line of the command line; a program path is sent absolute (the daemon reads it)."""
    from hild.errors import ConfigError

    name = args.ctl_command
    spec = SPECS[Command(name)] if name != "watch" else None
    arg = spec.argument if spec is not None else None
    if arg is None and args.program is not None:
        raise ConfigError(f"hild ctl {name}: takes no program (got {args.program!r})")
    if spec is not None and spec.required and args.program is None:
        raise ConfigError(f"hild ctl {name}: name the {arg.key if arg else 'argument'} to {name}")
    if not 0.05 <= args.timeout <= 60.0:  # NaN fails too
        raise ConfigError(f"--timeout {args.timeout:g}: expected 0.05 to 60 s")
    doc: dict[str, Any] = {"command": args.ctl_command}
    if args.ctl_command != "watch":
        doc["timeout_s"] = args.timeout
    if arg is not None and args.program is not None:
        try:
            doc[arg.key] = arg.of_cli(args.program)  # a path is the client's: sent absolute (the daemon checks it)
        except ValueError as err:
            raise ConfigError(f"hild ctl {name} {args.program[:80]!r}: {err}") from err
    return doc


def remote_args(args: argparse.Namespace) -> tuple[str, str, str, str, str]:
    """``(endpoint, ca, cert, key, cn)`` of a remote command, each checked; ConfigError naming the option."""
    from hild.errors import ConfigError
    from hild.telemetry.config import check_endpoint
    from hild.telemetry.remote import check_common_name, common_name
    from hild.telemetry.schema import check_rig_name

    if args.socket is not None:
        raise ConfigError("--socket and --zenoh-connect: give one (the local socket or the rig's Zenoh endpoint)")
    check_rig_name(args.rig)
    ep = str(args.zenoh_connect)
    try:
        check_endpoint(ep, "connect")
    except ConfigError as err:
        raise ConfigError(f"--zenoh-connect {ep!r}: expected tls/HOST:PORT") from err
    if not ep.startswith("tls/"):
        raise ConfigError(f"--zenoh-connect {ep!r}: remote control is served over mutual TLS only: use tls/HOST:PORT")
    files = {"--ca": args.ca, "--cert": args.cert, "--key": args.key}
    for opt, path in files.items():
        if path is None:
            raise ConfigError(f"--zenoh-connect needs {opt} (a PEM file)")
        if not Path(path).is_file():
            raise ConfigError(f"{opt} {path!r}: no such file")
    cn = check_common_name(args.cn, "--cn") if args.cn is not None else common_name(args.cert)
    return ep, str(args.ca), str(args.cert), str(args.key), cn


def run(args: argparse.Namespace) -> int:
    from hild.daemon.ctlsocket import request

    doc = request_doc(args)
    if args.zenoh_connect is not None:
        return _remote(args, doc)
    path = socket_path(args)
    if args.ctl_command == "watch":
        return _watch(path, args.timeout)
    try:
        reply = request(path, doc, timeout_s=args.timeout)
    except (ConnectionError, TimeoutError) as err:
        print(f"hild ctl: {err}", file=sys.stderr)
        return EXIT_NO_DAEMON
    return _print_reply(args, reply)


def _remote(args: argparse.Namespace, doc: dict[str, Any]) -> int:
    from hild.telemetry import remote

    ep, ca, cert, key, cn = remote_args(args)
    if args.ctl_command == "watch":
        return _watch_zenoh(args, ep, ca, cert, key)
    try:
        reply = remote.request(ep, ca, cert, key, args.rig, cn, doc, timeout_s=args.timeout)
    except (ConnectionError, TimeoutError) as err:
        print(f"hild ctl: {err}", file=sys.stderr)
        return EXIT_NO_DAEMON
    return _print_reply(args, reply)


def _print_reply(args: argparse.Namespace, reply: dict[str, Any]) -> int:
    if args.json:
        print(json.dumps(reply, indent=2))
    elif args.ctl_command == "status" and reply.get("accepted"):  # a refusal has no status: its reason is said
        print(format_status(reply))
    else:
        verdict = "accepted" if reply.get("accepted") else "refused"
        print(f"{args.ctl_command}: {verdict}: {reply.get('reason', '')} (state {reply.get('state', '?')})")
    return 0 if reply.get("accepted") else EXIT_REFUSED


def _watch_zenoh(args: argparse.Namespace, ep: str, ca: str, cert: str, key: str) -> int:
    """Print the rig's events (one JSON object a line) until interrupted."""
    import zenoh

    from hild.telemetry.remote import open_client

    try:
        session = open_client(ep, ca, cert, key, args.timeout)
    except ConnectionError as err:
        print(f"hild ctl: {err}", file=sys.stderr)
        return EXIT_NO_DAEMON
    try:
        sub = session.declare_subscriber(f"hild/{args.rig}/events", zenoh.handlers.FifoChannel(1024))
        while True:
            sample = sub.recv()
            print(sample.payload.to_bytes().decode("utf-8", "replace"), flush=True)
    except KeyboardInterrupt:
        return 0
    finally:
        session.close()


def _counters_line(c: object) -> list[str]:
    """The test's counters (``program.counters``), one line; none for a daemon that has run no counted test."""
    if not isinstance(c, dict) or not isinstance(c.get("total_cycles"), int) or not c.get("programmed_cycles"):
        return []
    text = f"  cycles    {c['total_cycles']} of {c['programmed_cycles']} (test"
    text += f" {str(c['test_id'])[:8]}, run {c.get('run')})" if c.get("test_id") else ")"
    if isinstance(c.get("segment"), int) and c.get("segment_programmed"):
        text += f"; segment {c['segment']}: {c.get('segment_cycles')} of {c['segment_programmed']}"
    if c.get("block_play"):
        text += f"; block play {c['block_play']} of {c.get('block_plays')}: {c.get('block_cycles')} cycles"
    return [text]


def format_status(reply: Mapping[str, object]) -> str:
    """The daemon's status at a glance: state, fault, program progress, loop figures (from the status document of
    ``Operator.status``: its ``program`` is ``Motion.progress``, ``segment`` 1-based of ``segments``)."""
    st = reply.get("status") or {}
    lines = [f"{st.get('rig', '?')}: {reply.get('state', '?')}"]
    if st.get("fault", "NONE") != "NONE":
        lines[0] += f"  fault {st['fault']}: {st.get('reason', '')}"
    prog = st.get("program") or {}
    if prog.get("name"):
        seg, segs = prog.get("segment"), prog.get("segments")
        where = ""
        if isinstance(seg, int) and isinstance(segs, int):
            where = f"segment {seg} of {segs}" if seg <= segs else f"going home after {segs} segments"
            if prog.get("segment_name") and seg <= segs:
                where += f" ({prog['segment_name']})"
            if prog.get("cycles"):
                where += f", {prog.get('cycles_done', 0)} of {prog['cycles']} cycles"
            where += ", "
        left = prog.get("seconds_left")
        finite = isinstance(left, int | float) and left == left and left < 1e9
        lines.append(
            f"  program   {prog['name']} ({prog.get('phase', '')}): {where}{prog.get('elapsed_s') or 0.0:.1f} s done"
            + (f", {left:.1f} s left" if finite else ", until stopped")
        )
    if prog.get("armed"):
        lines.append(f"  loaded    {prog['armed']}")
    lines += _counters_line(prog.get("counters"))
    hyd = st.get("hydraulics")
    if isinstance(hyd, dict) and hyd.get("mode") not in (None, "always"):
        fault = f", {str(hyd.get('fault'))[:200]}" if hyd.get("fault") else ""
        lines.append(f"  hydraulics {str(hyd.get('state', '?'))[:16]} ({str(hyd.get('mode'))[:16]}){fault}")
    lock = st.get("interlock")
    if isinstance(lock, dict) and lock.get("level") not in (None, "NONE"):
        lines.append(f"  interlock {str(lock.get('level'))[:16]}: {str(lock.get('reason', ''))[:200]}")
    tripped = st.get("detectors")
    if isinstance(tripped, list) and tripped:
        lines.append(f"  detectors {', '.join(str(t) for t in tripped[:64])} tripped (reset clears them)")
    lines.append(
        f"  loop      {st.get('cycles', 0)} cycles, {st.get('overruns', 0)} overruns, max lateness "
        f"{st.get('max_lateness_us', 0.0):.0f} us"
    )
    return "\n".join(lines)


def _watch(path: Path, timeout_s: float) -> int:
    import socket
    import time

    from hild.daemon.ctlsocket import _connect

    try:
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
            s.settimeout(timeout_s)
            _connect(s, path, time.monotonic() + timeout_s)  # tried again while the daemon's backlog is full
            s.sendall(b'{"command": "watch"}\n')
            f = s.makefile("rb")
            first = f.readline()
            if not first:
                raise ConnectionError(f"the daemon on {path} closed the connection")
            try:
                said = json.loads(first)
            except ValueError as err:
                raise ConnectionError(f"the daemon on {path} answered with something that is not JSON") from err
            if not (isinstance(said, dict) and said.get("watching") is True):  # refused (too many watch clients)
                said = said if isinstance(said, dict) else {}
                print(f"watch: refused: {said.get('reason', '')} (state {said.get('state', '?')})")
                return EXIT_REFUSED
            s.settimeout(None)
            for line in f:
                print(line.decode("utf-8", "replace").rstrip(), flush=True)
    except (FileNotFoundError, ConnectionRefusedError) as err:
        print(f"hild ctl: no daemon listens on {path}: {err.strerror}", file=sys.stderr)
        return EXIT_NO_DAEMON
    except PermissionError:
        print(f"hild ctl: {path}: permission denied (are you in group hild?)", file=sys.stderr)
        return EXIT_NO_DAEMON
    except (ConnectionError, TimeoutError) as err:
        print(f"hild ctl: {err}", file=sys.stderr)
        return EXIT_NO_DAEMON
    except KeyboardInterrupt:
        return 0
    return 0
