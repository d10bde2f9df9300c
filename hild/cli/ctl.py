"""``hild ctl``: operate a running daemon (start a test program, hold, resume, stop, abort, reset, status, watch).

Locally over the daemon's control socket (``<rig>.sock`` in the runtime directory: ``/run/hild`` for the
service, group ``hild``; see :func:`hild.paths.runtime_dir`), as ``systemctl`` does::

    hild ctl status
    hild ctl --rig rig2 start demo
    hild ctl --socket /tmp/x.sock watch

Exit status: 0 accepted, 1 refused by the daemon (the reason is printed), 2 a bad argument, 3 no daemon or no
answer within the timeout.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

COMMANDS = ("start", "hold", "resume", "stop", "abort", "reset", "load", "status", "watch")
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
        metavar="NAME",
        help="the rig: its socket is NAME.sock in the runtime directory (/run/hild for the service)",
    )
    where.add_argument("--socket", type=Path, default=None, metavar="PATH", help="the daemon's control socket")
    p.add_argument("--timeout", type=float, default=1.0, metavar="S", help="seconds to wait for an answer")
    p.add_argument("--json", action="store_true", help="print the daemon's reply as JSON")
    p.add_argument("command", choices=COMMANDS)
    p.add_argument("program", nargs="?", default=None, help="start/load: a program name or a .toml path")
    p.set_defaults(func=run)


def socket_path(args: argparse.Namespace) -> Path:
    if args.socket is not None:
        return Path(args.socket)
    from hild.paths import runtime_dir
    from hild.telemetry.schema import check_rig_name

    check_rig_name(args.rig)
    return runtime_dir() / f"{args.rig}.sock"


def request_doc(args: argparse.Namespace) -> dict[str, Any]:
    """The request line of the command line; a program path is sent absolute (the daemon reads it)."""
    from hild.errors import ConfigError

    if args.command == "load" and args.program is None:
        raise ConfigError("hild ctl load: name the program to load")
    if args.program is not None and args.command not in ("start", "load"):
        raise ConfigError(f"hild ctl {args.command}: takes no program (got {args.program!r})")
    if not 0.05 <= args.timeout <= 60.0:
        raise ConfigError(f"--timeout {args.timeout:g}: expected 0.05 to 60 s")
    doc: dict[str, Any] = {"command": args.command}
    if args.program is not None:
        prog = args.program
        if prog.endswith(".toml") or "/" in prog:
            prog = str(Path(prog).resolve())
        doc["program"] = prog
    return doc


def run(args: argparse.Namespace) -> int:
    from hild.daemon.ctlsocket import request

    doc = request_doc(args)
    path = socket_path(args)
    if args.command == "watch":
        return _watch(path, args.timeout)
    try:
        reply = request(path, doc, timeout_s=args.timeout)
    except (ConnectionError, TimeoutError) as err:
        print(f"hild ctl: {err}", file=sys.stderr)
        return EXIT_NO_DAEMON
    if args.json:
        print(json.dumps(reply, indent=2))
    elif args.command == "status":
        print(format_status(reply))
    else:
        verdict = "accepted" if reply.get("accepted") else "refused"
        print(f"{args.command}: {verdict}: {reply.get('reason', '')} (state {reply.get('state', '?')})")
    return 0 if reply.get("accepted") else EXIT_REFUSED


def format_status(reply: dict[str, Any]) -> str:
    """The daemon's status at a glance: state, fault, program progress, loop figures."""
    st = reply.get("status", {})
    lines = [f"{st.get('rig', '?')}: {reply.get('state', '?')}"]
    if st.get("fault", "NONE") != "NONE":
        lines[0] += f"  fault {st['fault']}: {st.get('reason', '')}"
    prog = st.get("program") or {}
    if prog.get("name"):
        left = prog.get("left_s")
        where = (
            f"segment {prog['segment'] + 1} of {prog.get('segments', 0)} ({prog.get('label', '')}), "
            if isinstance(prog.get("segment"), int)
            else ""
        )
        lines.append(
            f"  program   {prog['name']} ({prog.get('phase', '')}): {where}{prog.get('elapsed_s') or 0.0:.1f} s done"
            + (f", {left:.1f} s left" if isinstance(left, int | float) else ", until stopped")
        )
    elif prog.get("armed"):
        lines.append(f"  program   {prog['armed']} loaded")
    lines.append(
        f"  loop      {st.get('cycles', 0)} cycles, {st.get('overruns', 0)} overruns, max lateness "
        f"{st.get('max_lateness_us', 0.0):.0f} us"
    )
    return "\n".join(lines)


def _watch(path: Path, timeout_s: float) -> int:
    import socket

    try:
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
            s.settimeout(timeout_s)
            s.connect(str(path))
            s.sendall(b'{"command": "watch"}\n')
            f = s.makefile("rb")
            first = f.readline()
            if not first:
                raise ConnectionError(f"the daemon on {path} closed the connection")
            s.settimeout(None)
            for line in f:
                print(line.decode("utf-8", "replace").rstrip(), flush=True)
    except (FileNotFoundError, ConnectionRefusedError) as err:
        print(f"hild ctl: no daemon listens on {path}: {err.strerror}", file=sys.stderr)
        return EXIT_NO_DAEMON
    except (ConnectionError, TimeoutError) as err:
        print(f"hild ctl: {err}", file=sys.stderr)
        return EXIT_NO_DAEMON
    except KeyboardInterrupt:
        return 0
    return 0
