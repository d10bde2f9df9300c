"""Test programs for a daemon: loaded, compiled at the loop's rate and checked against its config, off the loop.

``checked_program`` is what ``hild ctl start PROGRAM`` / ``load PROGRAM`` and ``hild sim --program`` call: the
program file (a name or a path in the configured ``[rig] programs_dir``), compiled from the rig's measured
position, checked against the daemon's ``[safety]`` envelope and the nominal plant's capability (what ``hild
excite`` checks), and handed to the loop as a :class:`~hild.daemon.operation.ProgramRun`. A program that does not
fit is refused with the segment and the limit named (``ConfigError``), and nothing is armed.

The work is done off the daemon's process: a worker (``python -m hild.app.programs``, a fresh interpreter started
with the control plane before the loop runs, not a fork of the daemon, whose 1 kHz loop thread may hold a lock)
forks one process per check (the worker has no thread: its fork is safe). The checking process runs with a
budget: address space :data:`CHECK_MEMORY_BYTES` (``RLIMIT_AS``) and CPU time (``RLIMIT_CPU``), under SCHED_IDLE
(the worker at nice 10), off the loop's CPUs (``[realtime] cpus``); after
:data:`CHECK_DEADLINE_S` of wall time the worker and its check are killed and the program refused. The daemon's
thread waits on the pipe in select/read (the GIL released) and unpickles the answer: a compiled program is a few
numbers a segment and its drive tables (at most ``MAX_TABLE_SAMPLES`` x 48 bytes); an answer over
:data:`MAX_RESULT_BYTES` is refused. Every
failure in the checking process, expected or not (a ``_csv.Error``, a scipy error, ``MemoryError``,
``RecursionError``), comes back as a :class:`~hild.errors.ProgramError` naming the program, never as a traceback.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import math
import os
import pickle
import resource
import select
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

from hild import paths
from hild.configcore import read_bounded
from hild.configcore import InputFileError
from hild.daemon.config import DaemonConfig
from hild.daemon.operation import ProgramRun
from hild.errors import ConfigError, ExcitationError, ProgramError, ProgramLimitError
from hild.model.envelope import Limits
from hild.model.params import PlantParams
from hild.model.program import MAX_PROGRAM_BYTES, Program, load_program, program_events
from hild.model.program_check import ForceLimits, check_program, program_limits
from hild.model.reference import ProgramReference

#: The checking process's address space [bytes]: "no process past 1 GB". The worker's imports (numpy,
#: scipy, pydantic) take some 300 MB of it; the check samples in blocks and the drive tables are bounded, so a
#: program within the bounds of :mod:`hild.model.program` fits in the rest.
CHECK_MEMORY_BYTES = 1 << 30
#: Wall time a check may take [s] before its process is killed and the program refused. The longest check the
#: bounds allow (``MAX_CHECK_SAMPLES`` at about 1 us a sample) takes some 10 s of CPU.
CHECK_DEADLINE_S = 30.0
#: The pickled answer of a checking process [bytes].
MAX_RESULT_BYTES = 64 << 20
#: Where a rig (any bus but ``virtual``) keeps its programs unless ``[rig] programs_dir`` says otherwise.
RIG_PROGRAMS_DIR = "/etc/hild/programs"

log = logging.getLogger(__name__)

_lock = threading.Lock()
_worker: subprocess.Popen[bytes] | None = None
_worker_err: IO[bytes] | None = None
_HEADER = 8  # the length of every message on the worker's pipes, big-endian


def program_folders(cfg: DaemonConfig) -> tuple[Path, Path]:
    """``(programs folder, drive-file folder)`` of ``cfg``: ``[rig] programs_dir`` and ``drive_dir`` (relative to
    the config file's folder), by default the shipped ``configs/programs`` on the virtual bus and
    :data:`RIG_PROGRAMS_DIR` on a real one, drive files in the programs folder."""
    base = Path(cfg.source).parent if cfg.source and not str(cfg.source).startswith("<") else Path.cwd()
    if cfg.rig.programs_dir:
        programs = base / cfg.rig.programs_dir
    elif cfg.can.interface == "virtual":
        programs = paths.config_dir() / "programs"
    else:
        programs = Path(RIG_PROGRAMS_DIR)
    drives = base / cfg.rig.drive_dir if cfg.rig.drive_dir else programs
    return programs, drives


@dataclass(frozen=True)
class _Job:
    """What the checking process needs: plain data (no config object crosses the pipe)."""

    name: str
    start: float
    rate: float
    limits: Limits
    nominal: PlantParams
    programs_dir: str
    drive_dir: str
    memory_bytes: int
    cpu_s: int
    loop_cpus: tuple[int, ...] = ()
    #: what force segments are checked against (the rig's force law and [safety] force_max)
    force: ForceLimits = ForceLimits()
    #: on the virtual bus, the emulated plant's scenario (``[sim] scenario``, its key named in ``sim_key``): a
    #: force segment needs its ``[specimen]``, the only thing a load cell there reads ("": a rig's own cell)
    sim_scenario: str = ""
    sim_key: str = ""
    rig_io: bool = False  # the config reads the rig I/O node: a program's ``input`` events may watch it
    #: the rest of a test from this point is checked too: (piece, count, position [m]) of
    #: :meth:`~hild.model.reference.ProgramReference.resumed` (hild.app.resume)
    resume: tuple[int, int, float] | None = None


def checked_program(
    cfg: DaemonConfig,
    name: str,
    start: float = math.nan,
    *,
    deadline_s: float = CHECK_DEADLINE_S,
    memory_bytes: int = CHECK_MEMORY_BYTES,
    folders: tuple[Path, Path] | None = None,
    resume: tuple[int, int, float] | None = None,
) -> ProgramRun:
    """The program ``name`` compiled from ``start`` [m] (its home when unknown) and checked for ``cfg``, in a
    process of its own within ``memory_bytes`` and ``deadline_s``; :class:`ProgramError` (a ``ConfigError``) or
    :class:`ProgramLimitError` naming what is wrong otherwise. ``folders``: the (programs, drive files) folders
    it is confined to, default :func:`program_folders` of ``cfg`` (a request's confinement); a person's own
    command line may name its own. ``resume``: (piece, count, position [m]) of a test resumed at its count, whose
    rest (:meth:`~hild.model.reference.ProgramReference.resumed`: its first cyclic piece faded in and out over
    less time than it was) is checked as well as the whole program."""
    if not isinstance(name, str) or not 0 < len(name) <= 4096:
        raise ProgramError("program: a name or a path of 1 to 4096 characters")
    programs, drives = folders or program_folders(cfg)
    job = _Job(
        name,
        float(start) if isinstance(start, int | float) else math.nan,
        float(cfg.loop.rate),
        program_limits(cfg.safety, cfg.model.nominal, source=str(cfg.source)),
        cfg.model.nominal,
        str(programs),
        str(drives),
        int(memory_bytes),
        max(1, math.ceil(deadline_s) + 1),
        tuple(cfg.realtime.cpus),
        force_limits(cfg),
        *_emulated(cfg),
        cfg.interlocks.reads_rig_io,
        None if resume is None else (int(resume[0]), int(resume[1]), float(resume[2])),
    )
    return _run_job(job, deadline_s)


def _emulated(cfg: DaemonConfig) -> tuple[str, str]:
    """``(scenario, its key)`` of the plant a config on the virtual bus runs against, else ``("", "")``."""
    if cfg.can.interface != "virtual":
        return "", ""
    where = f" of {cfg.source}" if cfg.source else ""
    return str(cfg.sim.scenario), f"sim.scenario{where}"


def force_limits(cfg: DaemonConfig) -> ForceLimits:
    """What ``cfg``'s rig checks a program's force segments against: its ``[safety] force_max``, and a refusal
    when it has no force law (``[control] force_controller``) to play them with."""
    where = f" of {cfg.source}" if cfg.source else ""
    refused = "" if cfg.control.force_controller else (
        f"this rig has no force law to play it (control.force_controller{where} is not set)")
    return ForceLimits(float(cfg.safety.force_max), f"safety.force_max{where}", refused)


def _with_load_cell(job: _Job, ref: ProgramReference) -> ForceLimits:
    """``job.force`` for ``ref``, refusing its force segments when the emulated plant has no specimen (no load
    cell reads a force there)."""
    force = job.force
    if job.sim_scenario and not force.refused and any(p.mode == "force" for p in ref.pieces):
        from hild.model.scenario import load_scenario  # the checking process's: a scenario file, parsed here

        try:
            scenario = load_scenario(job.sim_scenario)
        except ConfigError as err:
            raise ProgramError(f"{job.sim_key} = {job.sim_scenario!r}: {err}") from err
        if scenario.specimen is None:
            return dataclasses.replace(
                force,
                refused=f"the emulated plant ({job.sim_key} = {job.sim_scenario!r}) has no [specimen]: no load cell "
                "reads a force there",
            )
    return force


class RigPrograms:
    """The daemon's :class:`~hild.daemon.operator.ProgramChecker` for ``cfg``: :func:`checked_program`, confined
    to the config's program folders (a request's confinement)."""

    def __init__(self, cfg: DaemonConfig) -> None:
        self.cfg = cfg

    def __call__(self, name: str, start: float, resume: tuple[int, int, float] | None = None) -> ProgramRun:
        return checked_program(self.cfg, name, start=start, resume=resume)


def _stderr_file() -> int:
    """A new anonymous file for the worker's standard error, kept in :data:`_worker_err` (the last one closed)."""
    global _worker_err
    if _worker_err is not None:
        _worker_err.close()
    _worker_err = tempfile.TemporaryFile()
    return _worker_err.fileno()


def _start_worker() -> subprocess.Popen[bytes]:
    root = str(Path(__file__).resolve().parents[2])
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([root, *filter(None, [env.get("PYTHONPATH", "")])])
    return subprocess.Popen(  # a fresh interpreter (no fork of this process), in a session of its own
        # nice 10 before its imports too (the seconds of them run beside a daemon starting up)
        [sys.executable, "-c", "import os, runpy; os.nice(10); runpy.run_module('hild.app.programs', run_name='__main__')"],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=_stderr_file(),  # what it says if it dies (logged); a file: a pipe nobody reads could fill up
        env=env,
        start_new_session=True,
        close_fds=True,
    )


def start_worker() -> None:
    """Start the checking worker now (its imports take a second or two, at nice 10), on the calling thread's CPUs
    (a worker already running is moved to them), so that the first ``load`` is answered as fast as the next ones;
    a daemon with a control plane calls it as it opens, before its loop runs: starting a process is a fork of the
    daemon, with the GIL held for milliseconds (a first ``load`` that started it cost the loop one 6 ms stall), so
    it is not done beside the running loop but after a check was killed at its deadline."""
    global _worker
    with _lock:
        if _worker is None or _worker.poll() is not None:
            _stop_worker()
            _worker = _start_worker()
        elif hasattr(os, "sched_setaffinity"):  # kept (a check before the daemon opened started it): it goes to the
            with contextlib.suppress(OSError):  # caller's CPUs, as one started now would (a daemon's: off its loop's)
                os.sched_setaffinity(_worker.pid, os.sched_getaffinity(0))


def close_worker() -> None:
    """End the checking worker (and a check under way); the next check starts another."""
    w = _worker
    if w is not None and w.returncode is None:  # a check under way holds the lock until its deadline: end it now
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(w.pid, signal.SIGKILL)  # its thread reads the end of the pipe: refused, the worker reaped
    with _lock:
        _stop_worker()


def _stop_worker() -> None:
    global _worker
    w, _worker = _worker, None
    if w is None:
        return
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(w.pid, signal.SIGKILL)  # the worker and the check it forked
    for f in (w.stdin, w.stdout):
        with contextlib.suppress(OSError):
            f.close()  # type: ignore[union-attr]
    w.wait()


def _run_job(job: _Job, deadline_s: float) -> ProgramRun:
    """One check by the worker, within ``deadline_s``: the worker is killed (and started again at the next
    check) when the answer does not come in time. One check at a time."""
    global _worker
    end = time.monotonic() + deadline_s
    with _lock:
        if _worker is None or _worker.poll() is not None:
            _stop_worker()
            _worker = _start_worker()
        w = _worker
        assert w.stdin is not None and w.stdout is not None
        try:
            payload = pickle.dumps(job)
            w.stdin.write(len(payload).to_bytes(_HEADER, "big") + payload)
            w.stdin.flush()
            head = _read(w.stdout.fileno(), _HEADER, end)
            size = int.from_bytes(head, "big") if len(head) == _HEADER else -1
            if size < 0:
                _log_last_words(w)
                raise ProgramError(f"program {job.name!r}: the checking process ended without an answer: refused")
            if size > MAX_RESULT_BYTES:
                raise ProgramError(
                    f"program {job.name!r}: its compiled form is larger than {MAX_RESULT_BYTES >> 20} MiB: refused"
                )
            data = _read(w.stdout.fileno(), size, end)
            if len(data) != size:
                raise ProgramError(f"program {job.name!r}: the checking process ended without an answer: refused")
        except TimeoutError as err:
            _stop_worker()
            raise ProgramError(
                f"program {job.name!r}: its check took longer than {deadline_s:g} s (the bound): refused, the "
                "checking process killed"
            ) from err
        except BaseException:
            _stop_worker()
            raise
    return _answer_of(data, job.name)


def _log_last_words(w: subprocess.Popen[bytes]) -> None:
    """Log the end of what a worker that died wrote on its standard error (its own messages, not a file's)."""
    with contextlib.suppress(OSError, ValueError, subprocess.TimeoutExpired):
        code = w.wait(timeout=1.0)
        err = _worker_err
        if err is not None:
            err.seek(max(0, err.seek(0, os.SEEK_END) - 2000))
            tail = err.read().decode("utf-8", "replace").strip().splitlines()[-5:]
            log.error("the checking worker (pid %d) ended with %s: %s", w.pid, code, " | ".join(tail) or "nothing said")


def _read(fd: int, n: int, end: float) -> bytes:
    """``n`` bytes from ``fd`` (fewer at end of file), waiting until ``end`` (monotonic) at most; ``TimeoutError``
    after. The thread waits in select and read, the GIL released."""
    chunks: list[bytes] = []
    got = 0
    while got < n:
        left = end - time.monotonic()
        if left <= 0.0 or not select.select([fd], [], [], left)[0]:
            raise TimeoutError
        chunk = os.read(fd, min(n - got, 1 << 20))
        if not chunk:
            break
        chunks.append(chunk)
        got += len(chunk)
    return b"".join(chunks)


def _answer_of(data: bytes, name: str) -> ProgramRun:
    kind, value = pickle.loads(data)  # noqa: S301  # from our own checking process, over its own pipe
    if kind == "ok":
        assert isinstance(value, ProgramRun)
        return value
    cls = {"limit": ProgramLimitError, "config": ProgramError}.get(kind, ProgramError)
    raise cls(str(value))


def _serve() -> None:
    """The worker: one job at a time from stdin, each checked in a process forked for it (this process has no
    thread: a fork is safe), bounded, its answer relayed to stdout; it ends at the end of stdin. Started at nice
    10 (:func:`_start_worker`); each check runs under SCHED_IDLE."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # a Ctrl-C at the terminal is for the daemon; EOF ends this
    inp, out = sys.stdin.buffer, sys.stdout.buffer
    while True:
        head = inp.read(_HEADER)
        if len(head) < _HEADER:
            return
        job = pickle.loads(inp.read(int.from_bytes(head, "big")))  # noqa: S301  # from the daemon
        r, w = os.pipe()
        pid = os.fork()
        if pid == 0:  # the check
            os.close(r)
            code = 0
            try:
                _bound(job)
                data = answer(job)
                with os.fdopen(w, "wb") as f:
                    f.write(data)
            except BaseException:  # noqa: BLE001  # nothing may run past this in the forked child
                code = 1
            os._exit(code)
        os.close(w)
        with os.fdopen(r, "rb") as f:
            data = f.read(MAX_RESULT_BYTES + 1)
        _, status = os.waitpid(pid, 0)
        if not data:
            why = f"signal {os.WTERMSIG(status)}" if os.WIFSIGNALED(status) else f"exit code {os.WEXITSTATUS(status)}"
            data = pickle.dumps(("config", f"program {job.name!r}: the checking process ended without an answer "
                                 f"({why}; its bounds: {job.memory_bytes >> 20} MiB, {job.cpu_s} s of CPU): refused"))
        out.write(len(data).to_bytes(_HEADER, "big") + data)
        out.flush()


def _bound(job: _Job) -> None:
    with contextlib.suppress(OSError, AttributeError):  # the lowest class there is: only a CPU nothing else wants
        os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
    resource.setrlimit(resource.RLIMIT_AS, (job.memory_bytes, job.memory_bytes))
    resource.setrlimit(resource.RLIMIT_CPU, (job.cpu_s, job.cpu_s + 1))
    others = os.sched_getaffinity(0) - set(job.loop_cpus)
    if job.loop_cpus and others:  # off the CPUs the loop is pinned to
        os.sched_setaffinity(0, others)


def answer(job: _Job) -> bytes:
    """The pickled ``(kind, value)`` of a check: ``("ok", ProgramRun)``, or ``("limit" | "config", message)``."""
    try:
        out: tuple[str, Any] = ("ok", _check(job))
        data = pickle.dumps(out, protocol=pickle.HIGHEST_PROTOCOL)
        if len(data) > MAX_RESULT_BYTES:
            raise ProgramError(
                f"program {job.name!r}: its compiled form takes {len(data)} bytes, above {MAX_RESULT_BYTES} bytes"
            )
        return data
    except ProgramLimitError as err:
        out = ("limit", str(err))
    except (ConfigError, ExcitationError) as err:
        out = ("config", str(err))
    except MemoryError:
        out = ("config", f"program {job.name!r}: checking it needs more than the memory bound of "
                         f"{job.memory_bytes >> 20} MiB: refused")  # fmt: skip
    except RecursionError:
        out = ("config", f"program {job.name!r}: nested too deeply to check: refused")
    except Exception as err:  # noqa: BLE001  # a scipy or csv error on a hostile file: a refusal, not a crash
        what = str(err).splitlines()[0][:200] if str(err) else ""
        out = ("config", f"program {job.name!r} could not be checked ({type(err).__name__}: {what}): refused")
    return pickle.dumps(out)


def input_events_refused(program: Program, rig_io: bool, shown: str) -> None:
    """:class:`ProgramError` naming each ``input`` event of ``program`` if the config reads no rig I/O node."""
    if rig_io:
        return
    where = [f"{at}: input = {ev.input!r}" for at, ev in program_events(program.segments) if ev.input is not None]
    if where:
        raise ProgramError(
            f"{shown}: {'; '.join(where)}: this config reads no rig I/O node ([interlocks] estop = false and guard = "
            "'ignore'): an input event would never see its input; refused"
        )


def _check(job: _Job) -> ProgramRun:
    program = load_program(job.name, job.programs_dir, job.drive_dir)
    input_events_refused(program, job.rig_io, job.name)
    ref = program.compile(start=job.start if math.isfinite(job.start) else None, rate=job.rate)
    check_program(ref, job.limits, job.nominal, job.rate, _with_load_cell(job, ref))
    if job.resume is not None:  # the rest of a test: its first piece's fades are shorter than the checked ones
        try:
            rest = ref.resumed(*job.resume)
        except ValueError:  # not a point of this program: the resumer, which builds the same rest, says so
            rest = None
        if rest is not None:
            check_program(rest, job.limits, job.nominal, job.rate, _with_load_cell(job, rest))
    text = b""
    if not program.source.startswith("<"):  # what the run record keeps; the digest is of these bytes
        try:
            text = read_bounded(
                program.source, max_bytes=MAX_PROGRAM_BYTES, what="program file", shown=job.name, nofollow=True
            )
        except InputFileError as err:
            raise ProgramError(str(err)) from err
    return ProgramRun(
        program.name,
        ref,
        source=program.source,
        file=text,
        drives=tuple((path, series.sha256) for path, series in program.drives),
        acquisition=program.acquisition,
    )


if __name__ == "__main__":
    import numpy  # noqa: F401  # imported once by the worker, not by each check
    import scipy.interpolate  # noqa: F401
    import scipy.signal  # noqa: F401

    _serve()
