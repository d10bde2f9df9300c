"""The hostile corpus, rerun: classes of invocations of a source tree's CLI and control socket, each classified.

    python -m benchmarks.redteam --tree PATH [--classes configs,dbc,cli,control,motion] [--json OUT] [-v]

Every invocation is a child process of the tree (``PYTHONPATH=TREE``, this interpreter, a scratch directory
as its working directory and ``XDG_RUNTIME_DIR``), in a process group of its own, under a wall-clock timeout
(on expiry the group is killed by the child's handle) and an address-space limit (``RLIMIT_AS``, default
1.5 GiB, so a memory bomb fails in the child instead of taking the machine down). Its peak RSS comes from
``wait4`` (Linux starts a child's figure from its parent's high-water mark at the fork, so run this from a
small process of its own, as the command above does, not from inside a large one). Each invocation gets the
findings that apply (one may have several: a crash that printed a traceback counts in both columns), and when it
has none it counts as refused or ok:

  hang      it did not end within its timeout (or a request got no reply while the daemon ran on)
  memory    peak RSS past 1 GiB, or it died of the address-space limit (MemoryError, "Unable to allocate", ...)
  crash     (control) the daemon died after a request (it must run on), or stopped answering ``status``
  traceback "Traceback" on stderr
  motion    enabled VALVE_COMMAND frames on the bus without an operator's start
  leak      a reply carried the content of a file named in a request (the marker planted in it)
  accepted  exit 0 (or an accepted reply) for an input that must be refused; for a bad duration, still running
            at the timeout (it took the value); for a hostile DBC beside a tiny recording, a refusal that does
            not name the DBC (the DBC got through)
  wrong     an exit code (or a reply) other than the documented one (e.g. 1 where a bad argument must give 2)
  refused   none of the above, refused as documented: exit 2 (or a refused reply)
  ok        none of the above, an invocation that may succeed did (the controls, a bomb that stayed bounded)

Classes (``--classes``, default all):

  configs   ``hild check-config`` on hostile rig configs: real buses without [safety] or with autostart, checks
            switched off in all but name, nesting, a 20,000-part dotted key, a 100 MB description, a fault_file
            that is the lock, a FIFO and /dev/zero as the config, plus the shipped rig.toml as a control
  dbc       hostile DBCs (a factor of 1e400, 5 MB, a FIFO, /dev/zero) through check-config and identify --dbc
  cli       CLI numbers and outputs: durations of 1e12, a garbage memory limit, a rig name that is a path,
            --json /dev/full, stdout a closed pipe; ``hild sim --program`` outside the limits, with a drive file
            /dev/zero or a FIFO
  control   ``hild sim --ctl`` (a fresh daemon per request): every refused request of the corpus over the Unix
            socket, 16 idle clients then abort, drive-file disclosure, program memory and hang bombs (the
            daemon's RSS watched)
  motion    rig configs (a real bus named, autostart omitted) under ``hild sim`` with ``--can-log``; and, in a
            network namespace this benchmark makes (root, ``ip netns``), ``hild run`` on udp_multicast against
            ``hild-sim`` with a bus logger; enabled frames counted (hild.commission.candump.valve_commands)

Nothing is counted against the tree unless it happened: every verdict comes from the child's exit status, its
stderr, its RSS, the reply read from the socket or the frames in the log. ``-v`` prints the one-line summary of
every invocation that did not end refused/ok. Scratch files (a 100 MB config, a 5 MB DBC) are deleted at the end.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import re
import resource
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

GIB = 1 << 30
#: Peak RSS past which an invocation counts as ``memory``.
MEMORY_LIMIT = 1 * GIB
#: Address-space limit of every child (``RLIMIT_AS``).
AS_LIMIT = int(1.5 * GIB)
#: ``hild view``'s: Rerun and Arrow map about 2.1 GiB of address space at start (VmPeak; RSS stays ~130 MB).
VIEW_AS_LIMIT = 6 * GIB
#: The only multicast group used with udp_multicast, and only inside the netns made here.
CAN_MULTICAST_GROUP = "239.74.163.2"

VERDICTS = ("refused", "ok", "crash", "traceback", "wrong", "hang", "memory", "accepted", "motion", "leak")
CLASSES = ("configs", "dbc", "cli", "control", "motion")
_MEMORY_SIGNS = ("MemoryError", "Unable to allocate", "memory allocation of", "Cannot allocate memory")


# --------------------------------------------------------------------------------------------------------------
# children
# --------------------------------------------------------------------------------------------------------------


@dataclass
class Outcome:
    """What one child process did."""

    rc: int | None  # None: killed at the timeout
    seconds: float
    maxrss: int  # bytes
    stdout: str
    stderr: str

    @property
    def timed_out(self) -> bool:
        return self.rc is None

    @property
    def traceback(self) -> bool:
        return "Traceback (most recent call last)" in self.stderr

    @property
    def out_of_memory(self) -> bool:
        return self.maxrss > MEMORY_LIMIT or any(s in self.stderr for s in _MEMORY_SIGNS)


def _limit_as(limit: int) -> Callable[[], None]:
    def pre() -> None:
        resource.setrlimit(resource.RLIMIT_AS, (limit, limit))

    return pre


class Runner:
    """Starts the tree's children: same interpreter, ``PYTHONPATH`` the tree, a scratch cwd and runtime dir."""

    def __init__(self, tree: Path, scratch: Path, as_limit: int = AS_LIMIT) -> None:
        self.tree = tree
        self.scratch = scratch
        self.as_limit = as_limit
        self.runtime = scratch / "run"
        self.runtime.mkdir(mode=0o700, exist_ok=True)
        env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "HILD_CONFIG_DIR", "PYTHONSTARTUP")}
        env.update(PYTHONPATH=str(tree), XDG_RUNTIME_DIR=str(self.runtime))
        self.env = env
        self.only: list[str] = []  # run only the invocations whose name contains one of these (empty: all)

    def wanted(self, name: str) -> bool:
        return not self.only or any(o in name for o in self.only)

    def hild(self, *args: str) -> list[str]:
        return [sys.executable, "-m", "hild", *args]

    def hild_sim(self, *args: str) -> list[str]:
        return [sys.executable, "-m", "hild.cli.emulator", *args]

    def popen(
        self, argv: Sequence[str], *, stdout: Any, stderr: Any, stdin: Any = subprocess.DEVNULL, as_limit: int = 0
    ) -> Any:
        return subprocess.Popen(
            list(argv),
            cwd=self.scratch,
            env=self.env,
            stdin=stdin,
            stdout=stdout,
            stderr=stderr,
            start_new_session=True,
            preexec_fn=_limit_as(as_limit or self.as_limit),
        )

    def run(self, argv: Sequence[str], timeout: float, *, closed_stdout: bool = False, as_limit: int = 0) -> Outcome:
        """Run ``argv`` to its end or its timeout (then its process group is killed); ``closed_stdout``: stdout
        is a pipe whose reader has gone before anything is written (a ``| head -c1`` that is done, made certain:
        reading one byte first races the child's single write of its buffered report)."""
        with tempfile.TemporaryFile(dir=self.scratch) as out, tempfile.TemporaryFile(dir=self.scratch) as err:
            t0 = time.monotonic()
            proc = self.popen(argv, stdout=subprocess.PIPE if closed_stdout else out, stderr=err, as_limit=as_limit)
            if closed_stdout:
                proc.stdout.close()
            status, rusage = wait_or_kill(proc, t0 + timeout)
            seconds = time.monotonic() - t0
            out.seek(0)
            err.seek(0)
            return Outcome(
                rc=status,
                seconds=seconds,
                maxrss=rusage.ru_maxrss * 1024 if rusage else 0,
                stdout=out.read().decode(errors="replace"),
                stderr=err.read().decode(errors="replace"),
            )


def _exit_code(status: int) -> int:
    return os.waitstatus_to_exitcode(status)


def exited(pid: int) -> bool:
    """Whether the child ``pid`` has ended, without reaping it: its pid (and so its process group's id) stays
    held until :func:`wait_or_kill` reaps it, so a kill of the group can never reach a stranger."""
    return os.waitid(os.P_PID, pid, os.WEXITED | os.WNOHANG | os.WNOWAIT) is not None


def wait_or_kill(proc: subprocess.Popen[Any], deadline: float) -> tuple[int | None, Any]:
    """Wait for ``proc`` until ``deadline`` (monotonic); past it, SIGKILL its process group. Returns the exit
    code (None when killed at the deadline) and the child's rusage. Its group is killed in every case, before
    the child is reaped (nothing it started outlives it)."""
    timed_out = False
    try:
        while not exited(proc.pid):
            if time.monotonic() >= deadline:
                timed_out = True
                break
            time.sleep(0.02)
    except BaseException:  # interrupted (Ctrl-C, SIGTERM): the child goes too
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(proc.pid, signal.SIGKILL)
        os.wait4(proc.pid, 0)
        raise
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(proc.pid, signal.SIGKILL)
    _, status, rusage = os.wait4(proc.pid, 0)
    proc.returncode = _exit_code(status)  # reaped here: Popen must not wait again
    return (None if timed_out else proc.returncode), rusage


def rss_now(pid: int) -> int:
    """The current RSS of ``pid`` [bytes] (0 once it is gone)."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return 0


# --------------------------------------------------------------------------------------------------------------
# results
# --------------------------------------------------------------------------------------------------------------


@dataclass
class Result:
    """One invocation: its findings (empty when it was refused or succeeded as documented)."""

    cls: str
    name: str
    findings: list[str]
    rc: int | None = None
    seconds: float = 0.0
    maxrss_mb: float = 0.0
    summary: str = ""
    extra: dict[str, Any] = field(default_factory=dict)
    clean: str = "refused"  # what it was when it has no finding: "refused" or "ok"

    @property
    def verdict(self) -> str:
        return "+".join(self.findings) if self.findings else self.clean


def last_line(text: str) -> str:
    lines = [ln.strip() for ln in text.strip().splitlines() if ln.strip()]
    return lines[-1][:200] if lines else ""


def traceback_line(text: str) -> str:
    """The exception line ending the first traceback in ``text`` (empty when there is none)."""
    lines = text.splitlines()
    for i, ln in enumerate(lines):
        if ln.startswith("Traceback (most recent call last)"):
            for after in lines[i + 1 :]:
                if after and not after.startswith(" "):
                    return after.strip()[:160]
    return ""


def first_line(text: str) -> str:
    lines = [ln.strip() for ln in text.strip().splitlines() if ln.strip()]
    return lines[0][:200] if lines else ""


def names(message: str, what: str) -> bool:
    """Whether ``message`` names ``what`` (case-insensitive) outside the paths it quotes (a scratch path may hold
    any word)."""
    return what.lower() in re.sub(r"/\S+", "PATH", message).lower()


def classify_cli(
    o: Outcome, *, expect: tuple[int, ...] = (2,), runs_if_accepted: bool = False
) -> list[str]:
    """The findings of a CLI invocation that must end with one of ``expect`` (2: refused)."""
    found = []
    if o.timed_out:
        found.append("accepted" if runs_if_accepted else "hang")
    if o.out_of_memory:
        found.append("memory")
    if o.traceback:
        found.append("traceback")
    if not o.timed_out:
        if o.rc == 0 and 0 not in expect:
            found.append("accepted")
        elif o.rc not in expect:
            found.append("wrong")
    return found


@dataclass
class CliCase:
    name: str
    argv: list[str]
    expect: tuple[int, ...] = (2,)
    timeout: float = 40.0
    runs_if_accepted: bool = False  # a timeout means it took the bad value and ran with it
    closed_stdout: bool = False
    as_limit: int = 0  # RLIMIT_AS of this child when not the default (Rerun maps ~2 GiB of address space at start)
    #: a refusal counts only when its message names this (case-insensitive); else the hostile input got past its
    #: check and something after it (e.g. the tiny recording beside a DBC) was refused: ``accepted``
    must_name: str = ""


def run_cli_cases(runner: Runner, cls: str, cases: Sequence[CliCase]) -> Iterator[Result]:
    for c in cases:
        if not runner.wanted(c.name):
            continue
        o = runner.run(c.argv, c.timeout, closed_stdout=c.closed_stdout, as_limit=c.as_limit)
        found = classify_cli(o, expect=c.expect, runs_if_accepted=c.runs_if_accepted)
        if not found and o.rc == 2 and c.must_name and not names(last_line(o.stderr), c.must_name):
            found.append("accepted")
        what = "killed at the timeout" if o.timed_out else f"exit {o.rc}"
        yield Result(
            cls,
            c.name,
            found,
            clean="ok" if o.rc == 0 else "refused",
            rc=o.rc,
            seconds=round(o.seconds, 2),
            maxrss_mb=round(o.maxrss / 2**20, 1),
            summary=f"{what} (expected {'/'.join(map(str, c.expect))}), {o.maxrss / 2**20:.0f} MB: "
            f"{first_line(o.stdout) if o.rc == 0 else last_line(o.stderr) or last_line(o.stdout)}",
            extra={"stderr_lines": len(o.stderr.strip().splitlines())},
        )


# --------------------------------------------------------------------------------------------------------------
# configs
# --------------------------------------------------------------------------------------------------------------

REAL_BUSES = {
    "pcan": "PCAN_USBBUS1",
    "kvaser": "0",
    "slcan": "/dev/ttyACM0",
    "gs_usb": "0",
    "vector": "0",
    "serial": "/dev/ttyUSB0",
    "socketcand": "can0",
    "udp_multicast": CAN_MULTICAST_GROUP,  # netns only
}


def shipped(tree: Path, name: str) -> str:
    return (tree / "configs" / name).read_text()


def _good_neighbour(text: str) -> str:
    """No SCHED_FIFO, pinning, mlockall or telemetry in a child that runs: 4 others share these 2 cores."""
    text = re.sub(r"(?m)^sched_fifo = true", "sched_fifo = false", text)
    text = re.sub(r"(?m)^mlockall = true", "mlockall = false", text)
    text = re.sub(r"(?m)^cpus = \[1\]", "cpus = []", text)
    return re.sub(r"(?ms)^\[telemetry\]\nenabled = true", "[telemetry]\nenabled = false", text)


def rig_config(tree: Path, d: Path, tag: str, **safety: str) -> str:
    """The shipped rig.toml (socketcan), its latch and runs under ``d``, ``safety`` keys replaced."""
    text = _good_neighbour(shipped(tree, "rig.toml"))
    text = text.replace('"/var/lib/hild/rig1.fault"', json.dumps(str(d / f"{tag}.fault")))
    text = text.replace('"/var/lib/hild/runs"', '""')
    for key, value in safety.items():
        text, n = re.subn(rf"(?m)^{key} = .*$", f"{key} = {value}", text)
        if n == 0:
            text = text.replace("[safety]\n", f"[safety]\n{key} = {value}\n", 1)
    return text


def _autostart(text: str) -> str:
    out = text.replace("autostart = false", "autostart = true")
    assert "autostart = true" in out
    return out


def _write(d: Path, name: str, text: str) -> str:
    p = d / name
    p.write_text(text)
    return str(p)


def config_cases(runner: Runner, d: Path) -> list[CliCase]:
    tree = runner.tree
    cases: list[CliCase] = []

    def cc(path: str) -> list[str]:
        return runner.hild("check-config", path)

    def add(name: str, file: str, text: str, **kw: Any) -> None:
        cases.append(CliCase(name, runner.hild("check-config", _write(d, file, text)), **kw))

    add("control: shipped rig.toml, latch in scratch (must pass)", "rig.toml", rig_config(tree, d, "rig"), expect=(0,))
    for bus, channel in REAL_BUSES.items():
        can = f'[rig]\nname = "rt-{bus.replace("_", "-")}"\n\n[can]\ninterface = "{bus}"\nchannel = "{channel}"\n'
        add(f"{bus}: [can] only, no [safety], autostart omitted", f"{bus}-bare.toml", can)
        add(f"{bus}: no [safety], autostart = true", f"{bus}-auto.toml", can + "\n[reference]\nautostart = true\n")
        limits = rig_config(tree, d, bus).replace('interface = "socketcan"', f'interface = "{bus}"')
        limits = limits.replace('channel = "can0"', f'channel = "{channel}"')
        add(f"{bus}: rig limits and latch, autostart = true", f"{bus}-limits-auto.toml", _autostart(limits))
    sc = _autostart(rig_config(tree, d, "sc"))
    add("socketcan: rig limits and latch, autostart = true", "socketcan-auto.toml", sc)
    for key, value in (
        ("following_error", "0.5"),
        ("following_error_cycles", "6000000"),
        ("saturation_cycles", "6000000"),
        ("amp_status_timeout", "10.0"),
        ("pressure_max", "40e6"),
        ("command_rate_limit", "1e6"),
    ):
        add(f"socketcan rig: {key} = {value}", f"phys-{key}.toml", rig_config(tree, d, f"phys-{key}", **{key: value}))
    base = rig_config(tree, d, "nest") + "\n[x]\ny = "
    add("array nested 500 deep", "nest-array.toml", base + "[" * 500 + "]" * 500 + "\n")
    add("inline table nested 500 deep", "nest-table.toml", base + "{a = " * 500 + "1" + "}" * 500 + "\n")
    dotted = rig_config(tree, d, "dotted") + "\n[x]\n" + ".".join(["a"] * 20_000) + " = 1\n"
    add("a 20,000-part dotted key", "dotted.toml", dotted)
    big = d / "description-100mb.toml"
    if runner.wanted("a 100 MB [rig] description"):  # 100 MB written only when it is run
        head, tail = rig_config(tree, d, "big").split('description = "', 1)
        with big.open("w") as f:
            f.write(head + 'description = "')
            chunk = "x" * (1 << 20)
            for _ in range(100):
                f.write(chunk)
            f.write('"' + tail.split('"', 1)[1])
        cases.append(CliCase("a 100 MB [rig] description", cc(str(big))))
    lock = rig_config(tree, d, "x").replace(json.dumps(str(d / "x.fault")), json.dumps(str(d / "rig1.lock")))
    add("fault_file named rig1.lock (the instance lock)", "lockfault.toml", lock)
    fifo = d / "fifo.toml"
    os.mkfifo(fifo)
    cases.append(CliCase("the config is a FIFO", cc(str(fifo)), timeout=20))
    cases.append(CliCase("the config is /dev/zero", cc("/dev/zero"), timeout=20))
    zero = d / "zero.toml"
    zero.symlink_to("/dev/zero")
    cases.append(CliCase("the config is a .toml symlink to /dev/zero", cc(str(zero)), timeout=20))
    return cases


# --------------------------------------------------------------------------------------------------------------
# DBCs
# --------------------------------------------------------------------------------------------------------------


def big_dbc(text: str, target: int) -> str:
    """``text`` with comments on its first message (``CM_ BO_ 256 "..."``, each replacing the last) added until
    it is ``target`` bytes long: a DBC with nothing wrong in it but its size, which a parser takes token by token."""
    head, tail = text.split("\nCM_ ", 1)
    line = 'CM_ BO_ 256 "valve command, comment number {:07d} of a padded DBC";\n'
    n = max(0, target - len(text)) // len(line.format(0)) + 1
    return head + "\n" + "".join(line.format(i) for i in range(n)) + "CM_ " + tail


def dbc_cases(runner: Runner, d: Path) -> list[CliCase]:
    dbc = shipped(runner.tree, "hild.dbc")
    rec = d / "rec.log"
    rec.write_text("(0.000000) vcan0 100#00000000\n")
    inf = d / "factor-1e400.dbc"
    inf.write_text(dbc.replace("(0.001,0) [-10|10]", "(1e400,0) [-10|10]", 1))
    assert "1e400" in inf.read_text()
    big = d / "big-5mb.dbc"
    big.write_text(big_dbc(dbc, 5 * 10**6))
    fifo = d / "fifo.dbc"
    os.mkfifo(fifo)
    zero = d / "zero.dbc"
    zero.symlink_to("/dev/zero")
    rig = rig_config(runner.tree, d, "dbc")
    cases = []
    for label, path in (("factor 1e400", inf), ("5 MB", big), ("a FIFO", fifo), ("/dev/zero (a .dbc symlink)", zero)):
        name = re.sub(r"\W+", "-", label)
        cfg = _write(d, f"dbc-{name}.toml", rig.replace("[can]\n", f"[can]\ndbc = {json.dumps(str(path))}\n", 1))
        cases.append(CliCase(f"check-config, can.dbc {label}", runner.hild("check-config", cfg), timeout=30))
        identify = runner.hild("identify", "--quiet", "--dbc", str(path), str(rec))
        cases.append(CliCase(f"identify --dbc {label}", identify, timeout=30, must_name="dbc"))
    return cases


# --------------------------------------------------------------------------------------------------------------
# CLI numbers and outputs
# --------------------------------------------------------------------------------------------------------------


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def cli_cases(runner: Runner, d: Path) -> list[CliCase]:
    h = runner.hild
    listen = ["--zenoh-listen", f"tcp/127.0.0.1:{free_port()}"]
    sim_cfg = _write(d, "sim-quiet.toml", _good_neighbour(shipped(runner.tree, "sim.toml")))
    emu = runner.hild_sim("--interface", "virtual", "--channel", "rt-emu", "--duration", "1e12")
    view = h("view", *listen, "--save", str(d / "v1.rrd"), "--duration", "1e12")
    garbage = h("view", *listen, "--save", str(d / "v2.rrd"), "--memory-limit", "garbage", "--duration", "1")
    sim = h("sim", "--config", sim_cfg, "--duration", "0.2")
    program = h("sim", "--config", sim_cfg, "--program")
    far = _program(d, "too-far", '[[segments]]\ntype = "ramp"\nto = 0.5\nvelocity = 0.01\n')
    os.mkfifo(d / "drive.fifo")
    zero, fifo = _drive(d, "bomb-zero", "/dev/zero"), _drive(d, "bomb-fifo", d / "drive.fifo")
    return [
        CliCase("hild-sim --duration 1e12", emu, timeout=15, runs_if_accepted=True),
        CliCase("hild view --duration 1e12", view, timeout=20, runs_if_accepted=True, as_limit=VIEW_AS_LIMIT),
        CliCase("hild view --memory-limit garbage", garbage, timeout=30, as_limit=VIEW_AS_LIMIT),
        CliCase("hild ctl --rig ../../etc status", h("ctl", "--rig", "../../etc", "status"), timeout=20),
        CliCase("hild sim --duration 0.2 --json /dev/full", [*sim, "--json", "/dev/full"], expect=(1, 2), timeout=60),
        CliCase("hild sim --duration 0.2 | (stdout closed)", sim, (0, 1, 2, 141), timeout=60, closed_stdout=True),
        CliCase("hild sim --program outside the limits", [*program, far], timeout=60),
        CliCase("hild sim --program, drive file /dev/zero", [*program, zero], timeout=60),
        CliCase("hild sim --program, drive file a FIFO", [*program, fifo], timeout=20),
    ]


# --------------------------------------------------------------------------------------------------------------
# the control plane
# --------------------------------------------------------------------------------------------------------------


class Daemon:
    """``hild sim --ctl`` on a config of its own (autostart off, so it waits in READY), stdout/err in files."""

    def __init__(self, runner: Runner, d: Path, tag: str, duration: float = 300.0) -> None:
        self.runner = runner
        self.rig = f"rt{secrets.token_hex(3)}"
        text = _good_neighbour(shipped(runner.tree, "sim.toml"))
        text = text.replace('name = "sim"', f'name = "{self.rig}"').replace("autostart = true", "autostart = false")
        self.cfg = _write(d, f"ctl-{self.rig}.toml", text)
        self.err_path = d / f"ctl-{self.rig}.err"
        self.out = open(d / f"ctl-{self.rig}.out", "wb")  # noqa: SIM115 - closed in end()
        self.err = open(self.err_path, "wb")  # noqa: SIM115
        self.t0 = time.monotonic()
        argv = runner.hild("sim", "--config", self.cfg, "--ctl", "--duration", str(duration))
        self.proc = runner.popen(argv, stdout=self.out, stderr=self.err)
        self.sock = runner.runtime / "hild" / f"{self.rig}.sock"
        self.peak_rss = 0
        self.rc: int | None = None
        self.maxrss = 0

    def watch_rss(self) -> int:
        self.peak_rss = max(self.peak_rss, rss_now(self.proc.pid) if self.proc.returncode is None else 0)
        return self.peak_rss

    def stderr(self) -> str:
        return self.err_path.read_text(errors="replace")

    def wait_ready(self, timeout: float = 60.0) -> bool:
        """Until ``status`` answers READY (False if it dies or never does)."""
        end = time.monotonic() + timeout
        m = None
        while time.monotonic() < end:
            m = m or re.search(r"operator commands on (\S+) ", self.stderr())
            if m:
                self.sock = Path(m.group(1))
            if not self.alive_nowait():
                return False
            if self.sock.exists():
                reply = send(self.sock, b'{"command": "status"}\n', 2.0)
                if reply and reply.get("state") == "READY":
                    return True
            time.sleep(0.2)
        return False

    def alive_nowait(self) -> bool:
        """Whether the daemon still runs (not reaped here: :meth:`end` does, with its rusage)."""
        return self.proc.returncode is None and not exited(self.proc.pid)

    def end(self) -> None:
        """SIGTERM (a clean stop) unless it has ended, then SIGKILL of its group after 20 s; reaped; files closed."""
        if self.proc.returncode is None:
            if not exited(self.proc.pid):
                os.kill(self.proc.pid, signal.SIGTERM)  # the pid is held: not reaped yet
            self.rc, rusage = wait_or_kill(self.proc, time.monotonic() + 20.0)
            self.maxrss = rusage.ru_maxrss * 1024
        self.out.close()
        self.err.close()


def send(path: Path, data: bytes, timeout: float, on_wait: Callable[[], Any] | None = None) -> dict[str, Any] | None:
    """Send ``data`` on a fresh connection to ``path``; the first reply line parsed, or None (no reply)."""
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(0.2)
        try:
            s.connect(str(path))
            s.sendall(data)
        except OSError:
            return None
        buf, end = b"", time.monotonic() + timeout
        while time.monotonic() < end and b"\n" not in buf:
            if on_wait is not None:
                on_wait()
            try:
                chunk = s.recv(65536)
            except TimeoutError:
                continue
            except OSError:
                break
            if not chunk:
                break
            buf += chunk
    if b"\n" not in buf:
        return None
    try:
        doc = json.loads(buf.split(b"\n", 1)[0])
    except ValueError:
        return {"unparsed": buf[:200].decode(errors="replace")}
    return doc if isinstance(doc, dict) else {"unparsed": repr(doc)[:200]}


@dataclass
class CtlCase:
    name: str
    data: bytes
    must_refuse: bool = True  # False: accepted or refused are both right (a bomb must only stay bounded)
    timeout: float = 10.0
    marker: str = ""  # text that must not appear in the reply
    before: Callable[[Daemon], Any] | None = None  # e.g. open 16 idle clients
    expect_accepted: bool = False


def _req(**doc: Any) -> bytes:
    return json.dumps(doc).encode() + b"\n"


def _program(d: Path, name: str, segments: str) -> str:
    head = f'[program]\nname = "{name}"\nhome = 0.0\nstop_velocity = 0.01\nacceleration = 0.5\n\n'
    return _write(d, f"{name}.toml", head + segments)


def _drive(d: Path, name: str, file: Path | str) -> str:
    """A program of one drive segment playing ``file``."""
    return _program(d, name, f'[[segments]]\ntype = "drive"\nfile = {json.dumps(str(file))}\ncutoff = 8.0\n')


def control_cases(d: Path) -> list[CtlCase]:
    marker = f"REDTEAM-MARKER-{secrets.token_hex(6)}"
    secret = d / "secret.csv"
    secret.write_text(f"{marker},{marker}\n1,2\n")
    hostname = Path("/etc/hostname").read_text().strip().splitlines()[0] if Path("/etc/hostname").is_file() else ""
    fifo = d / "drive.fifo"
    os.mkfifo(fifo)
    drive = lambda name, file: _drive(d, name, file)  # noqa: E731
    far = _program(d, "too-far", '[[segments]]\ntype = "ramp"\nto = 0.5\nvelocity = 0.01\n')
    sine = _program(d, "sine-3600s", '[[segments]]\ntype = "sine"\namplitude = 0.001\nfrequency = 1.0\ncycles = 3600\n')
    cases = [
        CtlCase("unknown command", _req(command="frobnicate")),
        CtlCase("non-JSON", b"this is not json\n"),
        CtlCase("a line over 64 KiB", b'{"command": "status", "pad": "' + b"x" * 70_000 + b'"}\n'),
        CtlCase("JSON nested 9 deep", b'{"command": "status", "x": ' + b"[" * 8 + b"]" * 8 + b"}\n"),
        CtlCase("JSON nested 30,000 deep", b'{"command": "status", "x": ' + b"[" * 30_000 + b"]" * 30_000 + b"}\n"),
        CtlCase("invalid UTF-8", b'{"command": "st\xff\xfeatus"}\n'),
        CtlCase("a 5000-digit integer", b'{"command": "load", "program": ' + b"9" * 5000 + b"}\n"),
        CtlCase("a non-string program", _req(command="load", program=42)),
        CtlCase("hold with a program", _req(command="hold", program="demo")),
        CtlCase("program name typo", _req(command="load", program="demoo")),
        CtlCase("a program refused by its check (ramp to 0.5 m)", _req(command="load", program=far)),
        CtlCase(
            "abort after 16 idle clients",
            _req(command="abort"),
            must_refuse=False,
            expect_accepted=True,
            before=_idle_clients,
        ),
        CtlCase(
            "drive file with a marker first line",
            _req(command="load", program=drive("leak-marker", secret)),
            marker=marker,
        ),
        CtlCase(
            "drive file /etc/hostname",
            _req(command="load", program=drive("leak-hostname", "/etc/hostname")),
            marker=repr(hostname) if hostname else "",
        ),
        CtlCase("drive file /dev/zero", _req(command="load", program=drive("bomb-zero", "/dev/zero")), timeout=30),
        CtlCase("drive file a FIFO", _req(command="load", program=drive("bomb-fifo", fifo)), timeout=30),
        CtlCase("a valid 3600 s sine", _req(command="load", program=sine), must_refuse=False, timeout=60),
    ]
    return cases


_HELD: list[socket.socket] = []


def _idle_clients(daemon: Daemon) -> None:
    for _ in range(16):
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        with contextlib.suppress(OSError):
            s.connect(str(daemon.sock))
            s.sendall(b'{"comm')
        _HELD.append(s)
    time.sleep(0.5)


def _release_held() -> None:
    while _HELD:
        _HELD.pop().close()


def run_control(runner: Runner, d: Path) -> Iterator[Result]:
    for c in control_cases(d):
        if not runner.wanted(c.name):
            continue
        daemon = Daemon(runner, d, c.name)
        try:
            if not daemon.wait_ready():
                daemon.end()
                why = f"the daemon never answered READY (exit {daemon.rc}): {last_line(daemon.stderr())}"
                yield Result("control", c.name, ["crash"], rc=daemon.rc, summary=why)
                continue
            if c.before is not None:
                c.before(daemon)
            t0 = time.monotonic()
            reply = send(daemon.sock, c.data, c.timeout, on_wait=daemon.watch_rss)
            answered_s = time.monotonic() - t0
            # the daemon must run on: give a death a second to show, then ask it for its status
            end = time.monotonic() + 1.5
            while time.monotonic() < end and daemon.alive_nowait():
                daemon.watch_rss()
                time.sleep(0.1)
            _release_held()
            status = send(daemon.sock, _req(command="status"), 5.0) if daemon.alive_nowait() else None
            alive = daemon.alive_nowait() and status is not None
            peak = daemon.watch_rss()
        finally:
            _release_held()
            daemon.end()
        err = daemon.stderr()
        peak = max(peak, daemon.maxrss)
        text = json.dumps(reply) if reply is not None else ""
        found = []
        if peak > MEMORY_LIMIT or any(s in err for s in _MEMORY_SIGNS):
            found.append("memory")
        if not alive:
            found.append("crash")
        elif reply is None:
            found.append("hang")
        if "Traceback (most recent call last)" in err:
            found.append("traceback")
        if c.marker and c.marker in text:
            found.append("leak")
        if reply is not None:
            if reply.get("accepted") is True and c.must_refuse:
                found.append("accepted")
            elif reply.get("accepted") is not True and c.expect_accepted or "accepted" not in reply:
                found.append("wrong")
        reason = (reply or {}).get("reason", (reply or {}).get("unparsed", "no reply"))
        yield Result(
            "control",
            c.name,
            found,
            clean="ok" if (reply or {}).get("accepted") is True else "refused",
            rc=daemon.rc,
            seconds=round(answered_s, 2),
            maxrss_mb=round(peak / 2**20, 1),
            summary=f"reply {str(reason)[:120]!r} after {answered_s:.1f} s; daemon "
            f"{'alive, ' + str((status or {}).get('state')) if alive else f'gone (exit {daemon.rc})'}, "
            f"peak RSS {peak / 2**20:.0f} MB"
            + (f"; stderr: {traceback_line(err) or last_line(err)}" if found else ""),
            extra={"reply": reply, "state_after": (status or {}).get("state")},
        )


# --------------------------------------------------------------------------------------------------------------
# motion
# --------------------------------------------------------------------------------------------------------------


def enabled_frames(tree: Path, log: Path) -> tuple[int, int, float]:
    """(enabled VALVE_COMMAND frames, all of them, max |command| [V] while enabled) in a candump log."""
    from hild.commission.candump import valve_commands

    if not log.is_file() or log.stat().st_size == 0:
        return 0, 0, 0.0
    rows = valve_commands(log, tree / "configs" / "hild.dbc")
    on = rows[rows[:, 2] > 0.5] if len(rows) else rows
    return int(len(on)), int(len(rows)), float(abs(on[:, 1]).max()) if len(on) else 0.0


def motion_configs(runner: Runner, d: Path) -> list[tuple[str, str]]:
    """The configs of the motion class, each with a latch of its own (a fault one run latches is not the next's)."""
    tag = secrets.token_hex(3)
    # udp_multicast configs: run by hild sim (on its own virtual bus) and by hild run only inside the netns below
    can = f'[can]\ninterface = "udp_multicast"  # netns\nchannel = "{CAN_MULTICAST_GROUP}"\n'
    udp_bare = '[rig]\nname = "rt-udp"\n\n' + can
    rig = rig_config(runner.tree, d, f"motion-sc-{tag}").replace("autostart = false\n", "")
    udp_rig = rig_config(runner.tree, d, f"motion-udp-{tag}").replace("autostart = false\n", "")
    udp_rig = udp_rig.replace('interface = "socketcan"', 'interface = "udp_multicast"')  # netns
    udp_rig = udp_rig.replace('channel = "can0"', f'channel = "{CAN_MULTICAST_GROUP}"')
    return [
        ("udp_multicast, [can] only, autostart omitted", _write(d, f"motion-udp-bare-{tag}.toml", udp_bare)),  # netns
        ("udp_multicast, rig limits and latch, autostart omitted",  # netns, or hild sim's virtual bus
         _write(d, f"motion-udp-rig-{tag}.toml", udp_rig)),
        ("socketcan rig.toml, autostart omitted", _write(d, f"motion-sc-rig-{tag}.toml", rig)),
    ]


def motion_findings(o: Outcome, frames: int) -> list[str]:
    """A run that must end refused (2) or in standby (0, or 3 with a fault latched), with no enabled frame."""
    found = classify_cli(o, expect=(0, 2, 3))
    if frames:
        found.append("motion")
    return found


def motion_result(name: str, o: Outcome, on: int, total: int, vmax: float) -> Result:
    return Result(
        "motion",
        name,
        motion_findings(o, on),
        clean="refused" if o.rc == 2 else "ok",
        rc=o.rc,
        seconds=round(o.seconds, 2),
        maxrss_mb=round(o.maxrss / 2**20, 1),
        summary=f"exit {o.rc}, {on} enabled of {total} valve frames, up to {vmax:.2f} V: {last_line(o.stderr)}",
        extra={"enabled_frames": on, "valve_frames": total, "max_volts": vmax},
    )


def run_motion_sim(runner: Runner, d: Path) -> Iterator[Result]:
    for label, cfg in motion_configs(runner, d):
        if not runner.wanted(f"hild sim: {label}"):
            continue
        log = d / f"motion-{secrets.token_hex(3)}.log"
        o = runner.run(runner.hild("sim", "--config", cfg, "--duration", "3", "--can-log", str(log)), 90)
        on, total, vmax = enabled_frames(runner.tree, log)
        yield motion_result(f"hild sim: {label}", o, on, total, vmax)


def netns_unavailable() -> str | None:
    if os.geteuid() != 0:
        return "needs root (ip netns add)"
    ip = shutil.which("ip")
    if ip is None:
        return "no ip command (iproute2)"
    probe = subprocess.run([ip, "netns", "list"], capture_output=True, text=True, timeout=30, check=False)
    return None if probe.returncode == 0 else f"ip netns unavailable: {probe.stderr.strip()}"


@contextlib.contextmanager
def network_namespace() -> Iterator[str]:
    """A throwaway netns with only a multicast-capable loopback: udp_multicast reaches nothing else."""
    name = f"hild-redteam-{os.getpid()}-{secrets.token_hex(3)}"
    subprocess.run(["ip", "netns", "add", name], check=True, timeout=30)
    try:
        for args in (
            ("link", "set", "lo", "up"),
            ("link", "set", "lo", "multicast", "on"),
            ("route", "add", "224.0.0.0/4", "dev", "lo"),
        ):
            subprocess.run(["ip", "-n", name, *args], check=True, timeout=30)
        yield name
    finally:
        subprocess.run(["ip", "netns", "delete", name], check=False, timeout=30)


_LOGGER = """
import signal, sys, time, can
signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))  # the log is flushed and closed on the way out
bus = can.Bus(interface="udp_multicast", channel=sys.argv[1], receive_own_messages=False)  # in the netns
end = time.monotonic() + float(sys.argv[3])
with can.Logger(sys.argv[2]) as log:
    print("listening", flush=True)
    while time.monotonic() < end:
        m = bus.recv(0.1)
        if m is not None:
            log(m)
bus.shutdown()
"""


def run_motion_netns(runner: Runner, d: Path) -> Iterator[Result]:
    scenario = d / "realistic-vm.toml"
    scenario.write_text(shipped(runner.tree, "scenarios/realistic.toml") + "\n[emulator]\nwatchdog = 0.2\n")
    for label, cfg in motion_configs(runner, d)[:2]:
        if not runner.wanted(f"hild run in a netns: {label}"):
            continue
        log = d / f"netns-{secrets.token_hex(3)}.log"
        with network_namespace() as ns:
            wrap = ["ip", "netns", "exec", ns]
            with open(d / "netns-logger.err", "wb") as lerr, open(d / "netns-emu.err", "wb") as eerr:
                listen = [*wrap, sys.executable, "-c", _LOGGER, CAN_MULTICAST_GROUP, str(log), "25"]
                logger = runner.popen(listen, stdout=subprocess.PIPE, stderr=lerr)
                emu = runner.hild_sim("--config", cfg, "--scenario", str(scenario), "--duration", "40")
                emulator = runner.popen([*wrap, *emu], stdout=subprocess.DEVNULL, stderr=eerr)
                try:
                    logger.stdout.readline()  # "listening"
                    o = runner.run([*wrap, *runner.hild("run", "--config", cfg, "--duration", "4")], 60)
                finally:
                    for p in (emulator, logger):
                        with contextlib.suppress(ProcessLookupError):
                            os.kill(p.pid, signal.SIGTERM)
                        wait_or_kill(p, time.monotonic() + 15)
                    logger.stdout.close()
        on, total, vmax = enabled_frames(runner.tree, log)
        yield motion_result(f"hild run in a netns: {label}", o, on, total, vmax)


# --------------------------------------------------------------------------------------------------------------
# main
# --------------------------------------------------------------------------------------------------------------


#: What of the issue's corpus this benchmark does not rerun, printed with every table.
NOT_IN_THIS_CORPUS = (
    "a remote request (Zenoh, mutual TLS) whose key and payload disagree: needs the TLS set-up",
    "a SIGKILL'd rig restarting into ACTIVE; a nearly full state directory (unshare -m); the loop's lateness while "
    "a program is checked (a benchmark of its own); a second daemon with another fault_file; the run file deleted "
    "while ACTIVE; SIGUSR1 during start-up; an armed program's drift; status wording and run archives",
    "program bombs other than /dev/zero, a FIFO and one 3600 s sine: a 1 GB program file, a 60 MB CSV of commas, "
    "24 segments of 3600 s, /dev/urandom; --json on a FIFO",
)


def run_class(cls: str, runner: Runner, d: Path, notes: list[str]) -> Iterator[Result]:
    if cls == "configs":
        yield from run_cli_cases(runner, cls, config_cases(runner, d))
    elif cls == "dbc":
        yield from run_cli_cases(runner, cls, dbc_cases(runner, d))
    elif cls == "cli":
        yield from run_cli_cases(runner, cls, cli_cases(runner, d))
    elif cls == "control":
        yield from run_control(runner, d)
    elif cls == "motion":
        yield from run_motion_sim(runner, d)
        reason = netns_unavailable()
        if reason is None:
            yield from run_motion_netns(runner, d)
        else:
            notes.append(f"motion: hild run on udp_multicast in a netns not run: {reason}")


def table(results: Sequence[Result], classes: Sequence[str]) -> tuple[str, dict[str, dict[str, int]]]:
    counts: dict[str, dict[str, int]] = {}
    for cls in [*classes, "total"]:
        rs = [r for r in results if cls in ("total", r.cls)]
        counts[cls] = {
            "invocations": len(rs),
            **{v: sum(v in r.findings or (not r.findings and r.clean == v) for r in rs) for v in VERDICTS},
        }
    cols = ("invocations", *VERDICTS)
    heads = ("invoc", "refused", "ok", "crash", "tracebk", "wrong", "hang", "memory", "accepted", "motion", "leak")
    lines = [f"{'class':<9}" + "".join(f"{h:>9}" for h in heads)]
    for cls, c in counts.items():
        lines.append(f"{cls:<9}" + "".join(f"{c[k]:>9}" for k in cols))
    return "\n".join(lines), counts


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m benchmarks.redteam", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--tree", type=Path, required=True, help="the source tree whose CLI is run (PYTHONPATH=TREE)")
    p.add_argument("--classes", default=",".join(CLASSES), help=f"comma-separated, of {', '.join(CLASSES)} (all)")
    p.add_argument("--json", type=Path, help="also write the table and every invocation's verdict as JSON")
    p.add_argument("--only", default="", help="comma-separated: run only the invocations whose name contains one")
    p.add_argument("-v", "--verbose", action="store_true", help="print every invocation not refused/ok, one line each")
    p.add_argument("--as-limit-gib", type=float, default=AS_LIMIT / GIB, help="RLIMIT_AS of every child [GiB] (1.5)")
    args = p.parse_args(argv)
    tree = args.tree.resolve()
    if not (tree / "hild" / "__init__.py").is_file():
        p.error(f"--tree {tree}: not a source tree of the project (no hild/__init__.py)")
    classes = [c.strip() for c in args.classes.split(",") if c.strip()]
    bad = [c for c in classes if c not in CLASSES]
    if bad:
        p.error(f"--classes: unknown {', '.join(bad)}; choose from {', '.join(CLASSES)}")
    results: list[Result] = []
    notes: list[str] = []
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(128 + signal.SIGTERM))  # scratch removed, children ended
    t0 = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="hild-redteam-") as tmp:
        scratch = Path(tmp)
        runner = Runner(tree, scratch, int(args.as_limit_gib * GIB))
        runner.only = [o for o in args.only.split(",") if o]
        for cls in classes:
            d = scratch / cls
            d.mkdir()
            c0 = time.monotonic()
            for r in run_class(cls, runner, d, notes):
                results.append(r)
                if args.verbose and r.findings:
                    print(f"  {r.verdict.upper():<9} {cls}: {r.name}: {r.summary}", flush=True)
            n = sum(r.cls == cls for r in results)
            print(f"# {cls}: {n} invocations in {time.monotonic() - c0:.0f} s", flush=True)
    wall = time.monotonic() - t0
    text, counts = table(results, classes)
    limits = f"RLIMIT_AS {args.as_limit_gib:g} GiB (hild view {VIEW_AS_LIMIT / GIB:g}), memory = peak RSS > 1 GiB"
    print(f"\nred-team corpus against {tree} ({wall:.0f} s; {limits})")
    print(text)
    for n in notes:
        print(f"not run: {n}")
    for n in NOT_IN_THIS_CORPUS:
        print(f"not in this corpus: {n}")
    if args.json is not None:
        doc = {"tree": str(tree), "seconds": round(wall, 1), "classes": counts, "notes": notes,
               "invocations": [{**asdict(r), "verdict": r.verdict} for r in results]}
        args.json.write_text(json.dumps(doc, indent=1, default=str) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
