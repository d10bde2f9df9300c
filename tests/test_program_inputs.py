"""Hostile program inputs: every file a `hild ctl load|start PROGRAM` or `hild sim --program` may name is read
bounded and confined, and refused with a message that names the problem and the bound, never the file's text;
the check runs in a bounded process of its own (memory, deadline, any error a refusal)."""

from __future__ import annotations

import csv
import dataclasses
import math
import json
import os
import pickle
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from hild import paths
from hild.app import programs
from hild.app.programs import checked_program, program_folders
from hild.configcore import prescan_toml, read_bounded
from hild.configcore import InputFileError
from hild.errors import ConfigError, ProgramError, ProgramLimitError
from hild.model.program import load_program, read_drive
from hild.model.program_check import MAX_CHECK_SAMPLES, check_program, program_limits
from hild.model.reference import DriveTable
from tests.daemon_support import sim_config
from tests.fakeclock import FakeClock, hild_sim_on

SECRET = "root:*:19000:0:99999:7:::SECRET-TOKEN"
HEAD = '[program]\nname = "p"\n'
HOLD = '[[segments]]\ntype = "hold"\nseconds = 0.5\n'


def _folder(tmp_path: Path) -> Path:
    d = tmp_path / "programs"
    d.mkdir()
    return d


def _refused(folder: Path, name: str) -> str:
    with pytest.raises(ProgramError) as err:
        load_program(name, folder)
    text = str(err.value)
    assert "SECRET" not in text and "root:" not in text, text
    return text


def test_hostile_program_files_are_refused_naming_the_problem_and_never_their_text(tmp_path: Path) -> None:
    d = _folder(tmp_path)
    (d / "garbage.toml").write_bytes(os.urandom(3000).replace(b"\n", b"x") + SECRET.encode())
    (d / "latin1.toml").write_bytes(HEAD.encode() + b'description = "caf\xe9 ' + SECRET.encode() + b'"\n')
    (d / "invalid.toml").write_text(f"{SECRET}\n")
    with open(d / "huge.toml", "wb") as f:  # sparse: 2 MB of size, no disk
        f.truncate(2 * 1024 * 1024)
    os.mkfifo(d / "fifo.toml")
    (d / "adir.toml").mkdir()
    (tmp_path / "outside.toml").write_text(HEAD + HOLD)
    (d / "link.toml").symlink_to(tmp_path / "outside.toml")
    (d / "dev.toml").symlink_to("/dev/zero")
    (d / "deep.toml").write_text(HEAD + "x = " + "[" * 500 + "]" * 500 + "\n")
    (d / "dotted.toml").write_text(HEAD + "a" + ".a" * 20_000 + " = 1\n")

    assert "not UTF-8 text" in _refused(d, "garbage")
    assert "not UTF-8 text (byte 0x" in _refused(d, "latin1")
    assert "not valid TOML" in _refused(d, "invalid")
    assert "2097152 bytes, more than the 1048576-byte bound of a program file" in _refused(d, "huge")
    assert "is a FIFO, not a program file" in _refused(d, "fifo")  # at once: O_NONBLOCK, fstat
    assert "is a directory, not a program file" in _refused(d, "adir")
    for name in ("link", "dev", "../outside.toml", str(tmp_path / "outside.toml"), "/etc/shadow",
                 "/proc/self/environ", "../../../../etc/passwd", "/dev/zero"):  # fmt: skip
        assert "is outside the program folder (rig.programs_dir" in _refused(d, name), name
    assert "nested more than 32 deep" in _refused(d, "deep")
    assert "a dotted key of more than 16 parts" in _refused(d, "dotted")
    assert "no such program file" in _refused(d, "nonesuch")


def test_values_of_the_wrong_kind_are_refused_with_the_key_and_the_bound_and_long_ones_are_cut(tmp_path: Path) -> None:
    d = _folder(tmp_path)
    cases = {
        "nan": ("seconds = nan", "seconds = nan"),
        "inf": ("seconds = inf", "seconds = inf"),
        "neg": ("seconds = -1.0", "seconds = -1.0: must be greater than 0"),
        "str": ('seconds = "1"', "seconds = '1': must be a valid number"),
        "table": ("seconds = {a = 1}", "seconds = {'a': 1}"),
        "long": (f'seconds = "{"x" * 5000}{SECRET}"', "(5037 characters)"),
        "bigint": ("seconds = " + "9" * 300, "(300 digits)"),
        # 20,000 bits in 5 KB of hex: an int whose decimal repr Python refuses (more than 4300 digits)
        "hexint": ("seconds = 0x" + "f" * 5000, "seconds = an integer of 20000 bits: must be a valid number [s]"),
    }
    for name, (line, expected) in cases.items():
        (d / f"{name}.toml").write_text(HEAD + f'[[segments]]\ntype = "hold"\n{line}\n')
        msg = _refused(d, name)
        assert "segments[0] (hold)" in msg and expected in msg, (name, msg)
        assert len(msg) < 400, (name, len(msg))
    # a segment's type of 20,000 bits (its decimal repr refused by Python) or a list holding one: named by its size
    for name, value in (("hextype", "0x" + "f" * 5000), ("listtype", "[0x" + "f" * 5000 + "]")):
        (d / f"{name}.toml").write_text(HEAD + f"[[segments]]\ntype = {value}\nseconds = 1.0\n")
        msg = _refused(d, name)
        assert "segments[0]: type = " in msg and "expected one of hold, ramp" in msg and len(msg) < 400, msg
    (d / "count.toml").write_text(HEAD + '[[segments]]\ntype = "repeat"\ncount = 1000000000000\n' + HOLD.replace(
        "[[segments]]", "[[segments.segments]]"))  # fmt: skip
    assert "count = 1000000000000: must be less than or equal to 10000" in _refused(d, "count")


def _drive_program(d: Path, file: str, extra: str = "") -> None:
    (d / "drv.toml").write_text(HEAD + f'[[segments]]\ntype = "drive"\nfile = "{file}"\ncutoff = 5.0\n{extra}')


def test_hostile_drive_files_are_refused_naming_the_file_as_given_and_never_their_text(tmp_path: Path) -> None:
    d = _folder(tmp_path)
    rows = "".join(f"{k * 0.01:.2f},0.001\n" for k in range(20))
    cases = {
        "shadow.csv": (SECRET + "\n" + SECRET + "\n", "line 1 is not the header 't,position'"),
        "fields.csv": ("t,position\n" + rows + f"0.5,{SECRET}\n", "line 22: position (field 2) is not a number"),
        "field.csv": ("t,position\n" + rows + '0.5,"' + "1\n" * 70_000 + '"\n', "not CSV at line"),
        "bin.csv": (None, "not UTF-8 text"),
        "commas.csv": ("t,position\n" + rows + "," * 1_000_000 + "\n", "line 22 is longer than 256 bytes"),
        "nan.csv": ("t,position\n" + rows.replace("0.05,0.001", "0.05,nan"), "not finite, the first at row 5"),
    }
    for name, (text, expected) in cases.items():
        p = d / name
        if text is None:
            p.write_bytes(b"\xff\xfe" + os.urandom(200))
        else:
            p.write_text(text)
        _drive_program(d, name)
        msg = _refused(d, "drv")
        assert f"drive file {name!r}" in msg and expected in msg, (name, msg)
    os.mkfifo(d / "fifo.csv")
    _drive_program(d, "fifo.csv")
    assert "is a FIFO, not a drive file" in _refused(d, "drv")
    with open(d / "huge.csv", "wb") as f:
        f.truncate(65 * 1024 * 1024)
    _drive_program(d, "huge.csv")
    assert "68157440 bytes, more than the 67108864-byte bound of a drive file" in _refused(d, "drv")
    (d / "zero.csv").symlink_to("/dev/zero")
    for name in ("/etc/shadow", "/proc/self/environ", "/dev/zero", "/dev/urandom", "zero.csv", "../../x.csv"):
        _drive_program(d, name)
        assert "is outside the drive folder (rig.drive_dir" in _refused(d, "drv"), name


def test_a_drive_file_name_with_a_nul_is_refused_naming_the_segment_and_key(tmp_path: Path) -> None:
    """TOML writes a NUL as \\u0000; the OS calls refuse such a name with a ValueError, which escaped the program's
    load (a daemon answered 'could not be checked (ValueError: embedded null byte)', naming no segment)."""
    d = _folder(tmp_path)
    _drive_program(d, "road\\u0000.csv")
    msg = _refused(d, "drv")
    assert "segments[0] (drive): file: a name with a NUL character" in msg, msg
    with pytest.raises(ProgramError, match="NUL"):
        load_program(str(d / "drv.toml"))  # unconfined (library use): the same


def test_a_drive_file_name_longer_than_a_path_is_refused_by_its_bound_not_echoed(tmp_path: Path) -> None:
    """A name of 100,000 characters was looked for and its whole text repeated in the refusal (100 KB, more than
    the 64 KiB line a `hild ctl` reply may be): it is refused by its length, the value cut as any other."""
    d = _folder(tmp_path)
    _drive_program(d, "a" * 100_000 + ".csv")
    msg = _refused(d, "drv")
    assert "segments[0] (drive): file = 'aaaa" in msg and "(100004 characters)" in msg and "4096" in msg, msg[:300]
    assert len(msg) < 400, len(msg)


@pytest.mark.parametrize(("step", "rate", "expected"), [
    (1e-9, 1000.0, "0 periods of the 1000 Hz loop"),  # 8 rows within 7 ns: nothing to resample
    (0.0005, 1000.0, "3 periods of the 1000 Hz loop"),  # 3.5 ms
    (0.005, 100.0, "3 periods of the 100 Hz loop"),  # 35 ms at the slowest loop rate: 4 samples
])
def test_a_drive_file_shorter_than_its_resampling_needs_is_refused_naming_the_segment(
    tmp_path: Path, step: float, rate: float, expected: str
) -> None:
    """A drive file of 8 rows (the least it may have) spanning a few loop periods was resampled before its length
    was checked: the quintic spline needs 6 samples (a scipy ValueError) and a span under one period divides by
    zero (NaN), so the compile ended in 'could not be checked (ValueError: ...)' naming no segment."""
    d = _folder(tmp_path)
    (d / "short.csv").write_text("t,position\n" + "".join(f"{k * step!r},0.001\n" for k in range(8)))
    _drive_program(d, "short.csv", "blend = 0.01\n")
    with pytest.raises(ProgramError) as err:
        load_program("drv", d).compile(0.0, rate)
    assert "segments[0] (drive): " in str(err.value) and expected in str(err.value), str(err.value)


def test_devices_fifos_and_growing_files_are_refused_by_the_bounded_reader_itself(tmp_path: Path) -> None:
    for dev, kind in (("/dev/zero", "a character device"), ("/dev/urandom", "a character device")):
        with pytest.raises(InputFileError, match=f"is {kind}, not a file"):
            read_bounded(dev, max_bytes=1024)
    with pytest.raises(ProgramError, match="is a character device"):
        read_drive("/dev/zero", shown="/dev/zero")  # unconfined (library use): still bounded
    os.mkfifo(tmp_path / "f")
    with pytest.raises(InputFileError, match="is a FIFO"):
        read_bounded(tmp_path / "f", max_bytes=1024)
    (tmp_path / "real").write_text("x")
    (tmp_path / "sym").symlink_to(tmp_path / "real")
    assert read_bounded(tmp_path / "sym", max_bytes=1024) == b"x"  # a config may be a link
    with pytest.raises(InputFileError, match="cannot be read"):  # O_NOFOLLOW on the last part
        read_bounded(tmp_path / "sym", max_bytes=1024, nofollow=True)
    assert prescan_toml('a = "' + "[" * 40 + '" # ' + "." * 40 + "\n") == ""  # in a string, a comment
    assert prescan_toml("x = [1.5, 2.25, 3.125]\n" * 10) == ""


def test_the_program_folders_default_to_the_shipped_ones_on_the_virtual_bus_and_a_documented_one_on_a_rig() -> None:
    cfg = sim_config()
    assert program_folders(cfg) == (paths.config_dir() / "programs",) * 2
    rig = dataclasses.replace(cfg, can=cfg.can.model_copy(update={"interface": "socketcan"}))
    assert program_folders(rig) == (Path("/etc/hild/programs"),) * 2
    assert load_program("demo", paths.config_dir() / "programs").name == "demo"  # shipped names keep working


def test_a_drive_segment_ends_at_its_file_end_point_and_a_walking_repeat_is_refused(tmp_path: Path) -> None:
    road = read_drive(paths.config_dir() / "programs" / "road.csv")
    table = DriveTable(road, 1000.0, 8.0)
    n = table.n
    y_last = float(np.interp(n / 1000.0 + road.t[0], road.t, road.position))
    assert abs(table.end - y_last) < 1e-9 and abs(table.start - float(road.position[0])) < 1e-9
    d = _folder(tmp_path)
    t = np.arange(0.0, 2.0 + 1e-9, 0.01)
    (d / "ramp.csv").write_text("t,position\n" + "".join(f"{a:.2f},{0.0002 * a:.7f}\n" for a in t))  # ends +0.4 mm
    (d / "walk.toml").write_text(
        HEAD + '[[segments]]\ntype = "repeat"\ncount = 6\n  [[segments.segments]]\n  type = "drive"\n'
        '  file = "ramp.csv"\n  cutoff = 5.0\n'
    )
    with pytest.raises(ProgramError, match=r"each play of the block ends \+0\.400 mm .* 6 repeats would walk the "
                       r"reference \+2\.000 mm"):  # fmt: skip
        load_program("walk", d).compile(0.0, 1000.0)


def test_a_bad_segment_in_a_long_repeat_is_reported_once(tmp_path: Path) -> None:
    d = _folder(tmp_path)
    (d / "rep.toml").write_text(
        HEAD + '[[segments]]\ntype = "repeat"\ncount = 200\n  [[segments.segments]]\n  type = "sine"\n'
        "  amplitude = 0.2\n  frequency = 1.0\n  cycles = 1\n  offset = 0.0\n"
        '  [[segments.segments]]\n  type = "ramp"\n  to = 0.3\n  velocity = 0.01\n'
    )
    cfg = sim_config()
    ref = load_program("rep", d).compile(0.0, cfg.loop.rate)
    with pytest.raises(ProgramLimitError) as err:
        check_program(ref, program_limits(cfg.safety, cfg.model.nominal), cfg.model.nominal, cfg.loop.rate)
    lines = str(err.value).splitlines()
    assert len(lines) < 12, len(lines)  # 17 before, one per kind and segment now
    assert "more of the same kind in the repeats" in lines[-1]
    # the same bad sine beside a drive file that walks: 1477 lines before (each play checked anew), one now
    t = np.arange(0.0, 2.0 + 1e-9, 0.01)
    (d / "ramp.csv").write_text("t,position\n" + "".join(f"{a:.2f},{0.0002 * a:.7f}\n" for a in t))
    (d / "rep2.toml").write_text(
        HEAD + '[[segments]]\ntype = "repeat"\ncount = 200\n  [[segments.segments]]\n  type = "sine"\n'
        "  amplitude = 0.2\n  frequency = 1.0\n  cycles = 1\n"
        '  [[segments.segments]]\n  type = "drive"\n  file = "ramp.csv"\n  cutoff = 5.0\n'
    )
    with pytest.raises(ProgramError) as walk:
        load_program("rep2", d).compile(0.0, cfg.loop.rate)
    text = str(walk.value)
    assert len(text.splitlines()) == 1 and "200 repeats would walk the reference +79.600 mm" in text


def test_repeat_blocks_whose_plays_add_nothing_compile_in_bounded_time(tmp_path: Path) -> None:
    """A ramp to where the reference already is (or a home segment at home) adds no piece, so three nested repeat
    blocks of 10,000 plays each of one are 10^12 plays that never reach the MAX_PIECES bound: the compiler
    walked every one (about 1 us each, days of CPU), and a daemon refused the program only when its checking
    process was killed at its deadline. A play that adds nothing leaves the compiler where it was, so every later
    play adds nothing too: the block ends there."""
    import signal

    d = _folder(tmp_path)
    inner = '[[segments.segments.segments.segments]]\ntype = "ramp"\nto = 0.0\nvelocity = 0.01\n'
    inner += '[[segments.segments.segments.segments]]\ntype = "home"\n'
    (d / "idle.toml").write_text(
        HEAD + HOLD + '[[segments]]\ntype = "repeat"\ncount = 10000\n'
        '[[segments.segments]]\ntype = "repeat"\ncount = 10000\n'
        '[[segments.segments.segments]]\ntype = "repeat"\ncount = 10000\n' + inner + HOLD
    )
    program = load_program("idle", d)

    def late(_signum: int, _frame: object) -> None:
        raise TimeoutError("the program still compiles after 10 s")

    old = signal.signal(signal.SIGALRM, late)
    signal.setitimer(signal.ITIMER_REAL, 10.0)
    try:
        ref = program.compile(0.0, 1000.0)
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0.0)
        signal.signal(signal.SIGALRM, old)
    assert [(type(p).__name__, p.duration) for p in ref.pieces] == [("_Rest", 0.5), ("_Rest", 0.5)]
    assert ref.pieces[1].label == "segments[2] (hold)"


def test_a_program_too_long_to_check_is_refused_before_it_is_sampled(tmp_path: Path) -> None:
    d = _folder(tmp_path)
    segs = "".join(f'[[segments]]\ntype = "sine"\namplitude = 0.001\nfrequency = 0.{k + 1}\nseconds = 3600.0\n'
                   for k in range(9))  # fmt: skip
    (d / "long.toml").write_text(HEAD + segs + "".join(
        f'[[segments]]\ntype = "hold"\nseconds = 3599.{k}\n' for k in range(15)))  # fmt: skip
    cfg = sim_config()
    ref = load_program("long", d).compile(0.0, cfg.loop.rate)
    with pytest.raises(ProgramError, match=f"above the bound of {MAX_CHECK_SAMPLES}"):
        check_program(ref, program_limits(cfg.safety, cfg.model.nominal), cfg.model.nominal, cfg.loop.rate)


# -- the checking process ------------------------------------------------------------------------------------------


@pytest.fixture()
def worker():  # type: ignore[no-untyped-def]
    yield
    programs.close_worker()  # the worker this test started, by its own handle


def test_a_checked_program_comes_from_the_checking_process_with_its_drive_digests(worker: None) -> None:
    run = checked_program(sim_config(), "demo", start=0.0)
    assert run.name == "demo" and run.reference.duration > 10.0
    ((path, digest),) = run.drives
    assert path.endswith("road.csv") and len(digest) == 64
    assert programs._worker is not None and programs._worker.poll() is None  # kept for the next check


def test_requests_naming_files_outside_the_folder_are_refused_by_the_check(worker: None) -> None:
    cfg = sim_config()
    for name in ("/etc/shadow", "../../etc/shadow", "/proc/self/environ", "/dev/zero"):
        with pytest.raises(ConfigError, match="outside the program folder"):
            checked_program(cfg, name)


def test_the_check_is_killed_at_its_deadline_and_refused(worker: None) -> None:
    with pytest.raises(ProgramError, match=r"took longer than 0\.001 s \(the bound\)"):
        checked_program(sim_config(), "demo", deadline_s=0.001)
    assert programs._worker is None  # killed with its check; the next check starts another
    assert checked_program(sim_config(), "demo").name == "demo"


def test_closing_the_worker_ends_a_check_under_way_at_once(
    worker: None, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The daemon's way out ends the worker (``close_worker``) while a request's check may hold the worker: a
    check that would answer only at its deadline must not keep the daemon's stop, and the rig's lock, that long
    (systemd's TimeoutStopSec is shorter than the 30 s deadline)."""
    got = tmp_path / "got"
    code = f"import sys; sys.stdin.buffer.read(8); open({str(got)!r}, 'w').close(); sys.stdin.buffer.read()"

    def hung_worker() -> subprocess.Popen[bytes]:  # takes the job, never answers
        return subprocess.Popen(
            [sys.executable, "-c", code], stdin=subprocess.PIPE, stdout=subprocess.PIPE, start_new_session=True
        )

    programs.close_worker()  # a worker an earlier test in this process left would take the job and answer it
    monkeypatch.setattr(programs, "_start_worker", hung_worker)
    errors: list[BaseException] = []

    def check() -> None:
        try:
            checked_program(sim_config(), "demo", deadline_s=120.0)
        except BaseException as err:  # noqa: BLE001  # what the check thread got, asserted below
            errors.append(err)

    checking = threading.Thread(target=check)
    checking.start()
    t_end = time.monotonic() + 60.0
    while not got.exists() and checking.is_alive() and time.monotonic() < t_end:
        time.sleep(0.01)
    w = programs._worker
    assert got.exists() and w is not None, errors  # the job is with the worker, the check under way
    closer = threading.Thread(target=programs.close_worker)
    closer.start()
    closer.join(20.0)
    waited = closer.is_alive()
    if waited:  # the current code: it waits for the check's deadline; end the worker by its handle
        os.killpg(w.pid, signal.SIGKILL)
        closer.join()
    checking.join(20.0)
    assert not waited, "close_worker waited for the check under way to reach its deadline"
    assert w.poll() is not None and programs._worker is None
    assert len(errors) == 1 and isinstance(errors[0], ProgramError), errors
    assert "ended without an answer" in str(errors[0])


def test_a_check_past_its_memory_bound_is_refused(worker: None) -> None:
    with pytest.raises(ProgramError, match="memory bound of 64 MiB"):
        checked_program(sim_config(), "demo", memory_bytes=64 << 20)


@pytest.mark.parametrize(
    ("error", "expected"),
    [
        (csv.Error("line contains NUL"), r"could not be checked \(Error: line contains NUL\)"),
        (RecursionError("maximum recursion depth exceeded"), "nested too deeply to check"),
        (ValueError("x must be strictly increasing"), r"could not be checked \(ValueError: x must be"),
        (MemoryError(), "needs more than the memory bound"),
        (ProgramLimitError("leaves the limits"), "leaves the limits"),
    ],
)
def test_any_error_in_the_check_is_a_refusal_with_a_message(
    monkeypatch: pytest.MonkeyPatch, error: BaseException, expected: str
) -> None:
    def fail(job: object) -> None:
        raise error

    monkeypatch.setattr(programs, "_check", fail)
    job = programs._Job("p", math.nan, 1000.0, None, None, "", "", 1 << 30, 10)  # type: ignore[arg-type]
    kind, message = pickle.loads(programs.answer(job))
    assert kind in ("config", "limit") and isinstance(message, str)
    with pytest.raises(ConfigError, match=expected):
        programs._answer_of(programs.answer(job), "p")


def test_a_requests_checker_refuses_a_program_outside_the_folder_with_a_config_error(worker: None) -> None:
    from hild.app.programs import RigPrograms

    check = RigPrograms(sim_config())  # what the start-up gives the daemon's operator to check requests with
    for name in ("/etc/shadow", "../../etc/shadow"):
        with pytest.raises(ConfigError, match="outside the program folder"):
            check(name, 0.0)


def test_hild_sim_with_a_program_outside_the_limits_exits_2(
    tmp_path: Path, worker: None, capsys: pytest.CaptureFixture[str]
) -> None:
    from hild.cli import main as hild

    d = _folder(tmp_path)
    (d / "big.toml").write_text(HEAD + '[[segments]]\ntype = "sine"\namplitude = 0.2\nfrequency = 1.0\ncycles = 2\n')
    config = tmp_path / "sim.toml"
    shipped = (paths.config_dir() / "sim.toml").read_text()
    config.write_text(shipped.replace("[rig]", f"[rig]\nprograms_dir = {str(d)!r}", 1))
    assert hild(["sim", "--config", str(config), "--program", "big"]) == 2
    assert "leaves the limits on the nominal model" in capsys.readouterr().err


def test_hild_sim_plays_a_program_named_by_path_on_its_own_command_line_from_that_folder(
    tmp_path: Path, worker: None, capsys: pytest.CaptureFixture[str]
) -> None:
    """The person at the command line names a file of theirs: its folder is the confinement (a request over the
    control plane still gets the config's folders), and a drive file beside it is found there."""
    from hild.cli import main as hild

    d = tmp_path / "mine"
    d.mkdir()
    rows = "".join(f"{k / 10},{0.001 * math.sin(math.pi * k / 10) ** 2}\n" for k in range(11))
    (d / "road.csv").write_text("t,position\n" + rows)
    (d / "p.toml").write_text(HEAD + HOLD + '[[segments]]\ntype = "drive"\nfile = "road.csv"\ncutoff = 2.0\n')
    out = tmp_path / "out.json"
    with hild_sim_on(FakeClock(read_cost_ns=2_000, keep_sleeps=False)):  # the loop as fast as it computes
        assert hild(["sim", "--program", str(d / "p.toml"), "--json", str(out)]) == 0, capsys.readouterr().err
    assert json.loads(out.read_text())["metrics"]["trajectory"] == "program p"
    (d / "q.toml").write_text(HEAD + '[[segments]]\ntype = "drive"\nfile = "../elsewhere.csv"\n')
    assert hild(["sim", "--program", str(d / "q.toml")]) == 2
    assert "outside the drive folder" in capsys.readouterr().err


def test_hostile_parquet_drive_files_are_refused_by_the_column_reader(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The Parquet side of the one column reader (hild.model.columns): garbage, a missing column, text values and
    more rows than the bound are each refused naming the file, the row bound checked from the metadata first."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from hild.model import program

    t = np.arange(20) / 100.0
    (tmp_path / "garbage.parquet").write_bytes(os.urandom(3000))
    pq.write_table(pa.table({"t": t}), tmp_path / "one.parquet")
    pq.write_table(pa.table({"t": t, "position": [SECRET] * 20}), tmp_path / "text.parquet")
    pq.write_table(pa.table({"t": t, "position": 0.001 * t}), tmp_path / "long.parquet")
    monkeypatch.setattr(program, "MAX_DRIVE_ROWS", 10)
    for name, expected in (
        ("garbage.parquet", "not a readable Parquet file with columns t and position"),
        ("one.parquet", "20 rows, above the bound 10"),
        ("text.parquet", "20 rows, above the bound 10"),
        ("long.parquet", "20 rows, above the bound 10"),
    ):
        with pytest.raises(ProgramError) as err:
            read_drive(tmp_path / name, shown=name)
        assert str(err.value).startswith(f"{name}: ") and expected in str(err.value) and "SECRET" not in str(err.value)
    monkeypatch.setattr(program, "MAX_DRIVE_ROWS", 1000)
    for name, expected in (("one.parquet", "not a readable Parquet file"), ("text.parquet", "must be numbers")):
        with pytest.raises(ProgramError, match=expected):
            read_drive(tmp_path / name, shown=name)
