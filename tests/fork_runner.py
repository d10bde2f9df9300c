"""Run command lines as ``python -m MODULE ARGS...`` would, each in a process of its own forked from this one.

    python -m tests.fork_runner [--preload MODULE ...] [--jobs N]   (requests on stdin, one JSON object a line)

A request is ``{"id": ..., "argv": [MODULE, ARG, ...], "stdout": PATH, "stderr": PATH, "memory": BYTES,
"timeout": S}``, with an optional ``"cwd": PATH`` (the child's working directory; else this process's). This
process imports the ``--preload`` modules once; each request is a child forked from it that sets its
address-space limit (``RLIMIT_AS``, over the whole inherited address space), sends its fds 1 and 2 to the
request's files, and runs MODULE as ``__main__`` with ``sys.argv`` as ``-m`` sets it (``runpy``, the
interpreter's handling of ``SystemExit`` and of an uncaught exception, whose traceback goes to stderr). A child
still running after ``timeout`` seconds is killed by its pid. Up to ``--jobs`` children run at once; each
answer is a JSON line ``{"id": ..., "returncode": RC, "timed_out": BOOL}`` on stdout (a negative RC: the
signal that ended it), in the order they end. The runner exits once stdin is closed and every child is reaped.

What is saved is the interpreter's start and the imports the command lines share, paid once instead of per
command line; what each command line does after its imports is its own, in its own process.
"""

from __future__ import annotations

import argparse
import atexit
import importlib
import json
import os
import resource
import runpy
import select
import signal
import subprocess
import sys
import time
import traceback
from typing import Any


def _child(req: dict[str, Any]) -> None:
    """In the forked child: never returns."""
    code = 1
    try:
        resource.setrlimit(resource.RLIMIT_AS, (req["memory"], req["memory"]))
        if "cwd" in req:
            os.chdir(req["cwd"])
        for fd, path in ((1, req["stdout"]), (2, req["stderr"])):
            f = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
            os.dup2(f, fd)
            os.close(f)
        sys.stdin = open(os.devnull)  # as subprocess.run without input: nothing to read
        module, *args = req["argv"]
        sys.argv = [module, *args]  # runpy puts the module's file in argv[0], as -m does
        try:
            runpy.run_module(module, run_name="__main__", alter_sys=True)
            code = 0
        except SystemExit as exit_:  # the interpreter's handling of sys.exit(x)
            if exit_.code is None:
                code = 0
            elif isinstance(exit_.code, int):
                code = exit_.code
            else:
                print(exit_.code, file=sys.stderr)
                code = 1
        except BaseException:  # an uncaught exception: its traceback on stderr, exit 1
            traceback.print_exc()
            code = 1
        atexit._run_exitfuncs()
        sys.stdout.flush()
        sys.stderr.flush()
    except BaseException:
        os.write(2, traceback.format_exc().encode(errors="replace"))  # the set-up itself failed
        code = 1
    os._exit(code & 0xFF)


def run_forked(
    requests: list[dict[str, Any]],
    preload: tuple[str, ...],
    jobs: int,
    env: dict[str, str],
    cwd: str | os.PathLike[str],
    timeout: float,
) -> dict[str, subprocess.CompletedProcess[str]]:
    """Every request run by one runner (this module as ``python -m``, ``jobs`` at a time, ``preload`` imported
    once), ended by its handle within ``timeout`` s: each request's finished process (its argv, return code and
    the text of its stdout and stderr files) by its id. Asserts that the runner ended well, that every request
    was answered and that none was still running at its own timeout."""
    runner = subprocess.Popen(
        [sys.executable, "-m", "tests.fork_runner", "--jobs", str(jobs), "--preload", *preload],
        env=env, cwd=cwd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        answers, err = runner.communicate("".join(json.dumps(r) + "\n" for r in requests), timeout=timeout)
    finally:
        if runner.poll() is None:
            runner.kill()
            runner.wait()
    assert runner.returncode == 0, err
    done = {a["id"]: a for a in map(json.loads, answers.splitlines())}
    assert set(done) == {r["id"] for r in requests}, answers
    out = {}
    for r in requests:
        a = done[r["id"]]
        assert not a["timed_out"], f"{r['argv']}: still running after {r['timeout']} s"
        with open(r["stdout"]) as so, open(r["stderr"]) as se:
            out[r["id"]] = subprocess.CompletedProcess(r["argv"], a["returncode"], so.read(), se.read())
    return out


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--preload", nargs="*", default=[])
    ap.add_argument("--jobs", type=int, default=4)
    a = ap.parse_args()
    for name in a.preload:
        importlib.import_module(name)
    requests = [json.loads(line) for line in sys.stdin if line.strip()]
    running: dict[int, tuple[dict[str, Any], float]] = {}
    answer = sys.stdout

    def reap(pid: int, status: int, timed_out: bool) -> None:
        req, _ = running.pop(pid)
        rc = -os.WTERMSIG(status) if os.WIFSIGNALED(status) else os.WEXITSTATUS(status)
        answer.write(json.dumps({"id": req["id"], "returncode": rc, "timed_out": timed_out}) + "\n")
        answer.flush()

    killed: set[int] = set()
    pidfds: dict[int, int] = {}  # pidfd -> pid: readable once the child has ended
    while requests or running:
        while requests and len(running) < a.jobs:
            req = requests.pop(0)
            sys.stdout.flush()
            sys.stderr.flush()
            pid = os.fork()
            if pid == 0:
                _child(req)
            running[pid] = (req, time.monotonic() + float(req["timeout"]))
            pidfds[os.pidfd_open(pid)] = pid
        first = min(deadline for _, deadline in running.values())
        wait = None if first == float("inf") else max(0.0, first - time.monotonic())
        ready, _, _ = select.select(list(pidfds), [], [], wait)
        for fd in ready:
            pid = pidfds.pop(fd)
            os.close(fd)
            _, status = os.waitpid(pid, 0)
            reap(pid, status, pid in killed)
        now = time.monotonic()
        for pid, (_, deadline) in running.items():
            if now >= deadline and pid not in killed:
                os.kill(pid, signal.SIGKILL)  # its own child, by its pid
                killed.add(pid)
                running[pid] = (running[pid][0], float("inf"))  # reaped when its pidfd turns readable
    return 0


if __name__ == "__main__":
    sys.exit(main())
