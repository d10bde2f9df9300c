"""Files refused before a parser sees them: configs, scenarios and DBCs are read within a size bound, from a
regular file only (a FIFO cannot hang a command, /dev/zero cannot grow one), and a TOML text is pre-scanned for
nesting and dotted keys that would make ``tomllib`` recurse or take gigabytes. Every refusal is one line and
exit 2 in each command that reads the file."""

from __future__ import annotations

import os
import re
import resource
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from drivers.codec import MAX_DBC_BYTES, Protocol
from drivers.errors import ProtocolError
from hild.cli import main
from hild.configcore import MAX_FILE_BYTES, MAX_TOML_DEPTH, MAX_TOML_KEY_PARTS, prescan_toml, read_bounded
from hild.configcore import InputFileError
from hild.daemon.config import load_config
from hild.errors import ConfigError
from hild.tables import load_toml
from tests.fork_runner import run_forked
from tests.hostile import SHIPPED, bad_dbcs, write

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def fifo(tmp_path: Path) -> Iterator[Path]:
    path = tmp_path / "pipe"
    os.mkfifo(path)
    yield path


# --- TOML ------------------------------------------------------------------------------------------------------


def test_a_dotted_key_of_20000_parts_is_refused_before_tomllib_runs(tmp_path: Path) -> None:
    """tomllib takes 1.6 GB and 12 s for this 40 KB file; the pre-scan refuses it in milliseconds."""
    cfg = write(tmp_path / "dotted.toml", "[rig]\n" + ".".join(["a"] * 20_000) + " = 1\n")
    t0 = time.process_time()
    with pytest.raises(ConfigError, match=rf"line 2: a dotted key of more than {MAX_TOML_KEY_PARTS} parts"):
        load_config(cfg)
    assert time.process_time() - t0 < 1.0


@pytest.mark.parametrize("opener", ["[", "{a = "])
def test_nesting_500_deep_is_refused_not_a_recursion_error(tmp_path: Path, opener: str) -> None:
    closer = "]" if opener == "[" else "}"
    cfg = write(tmp_path / "deep.toml", "x = " + opener * 500 + "1" + closer * 500 + "\n")
    with pytest.raises(ConfigError, match=rf"nested more than {MAX_TOML_DEPTH} deep"):
        load_toml(cfg)


def test_a_header_of_many_parts_is_refused(tmp_path: Path) -> None:
    cfg = write(tmp_path / "h.toml", "[" + ".".join(f"'k{i}'" for i in range(40)) + "]\nx = 1\n")
    with pytest.raises(ConfigError, match="dotted key of more than"):
        load_toml(cfg)


def test_strings_comments_and_ordinary_files_pass_the_prescan() -> None:
    for name in ("sim", "rig", "vcan", "excite"):
        assert prescan_toml((ROOT / "configs" / f"{name}.toml").read_text()) == ""
    for sub in ("scenarios", "gains", "programs"):
        for f in (ROOT / "configs" / sub).glob("*.toml"):
            assert prescan_toml(f.read_text()) == "", f
    tricky = (
        'a = "[[[[ . . . . {{{{ \\" ]]"\n'
        "b = '[[[[[[ . . . .'\n"
        'c = """\n[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[\n. . . . . . . . . . . . . . . . . . . .\n"""\n'
        "d = '''[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[['''\n"
        "# [[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[ a.b.c.d.e.f.g.h.i.j.k.l.m.n.o.p.q.r\n"
        "e = [1.5, 2.25, 3.125, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0, 10.0, 11.0, 12.0, 13.0, 14.0, 15.0, 16.0, 17.0]\n"
        "f = {x = 1.5, y.z = 2.5}\n"
        '"g.h.i.j.k.l.m.n.o.p.q.r.s.t.u.v.w" = 1\n'
    )
    assert prescan_toml(tricky) == ""
    import tomllib

    assert tomllib.loads(tricky)["f"] == {"x": 1.5, "y": {"z": 2.5}}


def test_a_dotted_key_hidden_after_a_string_is_still_counted() -> None:
    assert "dotted key" in prescan_toml('a = "x"\n' + ".".join(["k"] * 40) + " = 1\n")
    assert "dotted key" in prescan_toml("t = {" + ".".join(["k"] * 40) + " = 1}\n")
    assert "nested" in prescan_toml('a = ["]", ' + "[" * 40 + "]" * 40 + "]\n")


@pytest.mark.parametrize("special", ["fifo", "/dev/zero", "/dev/urandom", "directory"])
def test_a_config_that_is_not_a_regular_file_is_refused_without_reading_it(
    tmp_path: Path, fifo: Path, special: str
) -> None:
    path = {"fifo": fifo, "directory": tmp_path}.get(special, Path(special))
    kind = {"fifo": "a FIFO", "directory": "a directory"}.get(special, "a character device")
    with pytest.raises(ConfigError, match=f"is {kind}, not a daemon config"):
        load_config(path)


def test_an_oversized_config_is_refused_by_its_size(tmp_path: Path) -> None:
    """A 100 MB description: refused by fstat before a byte is read."""
    cfg = tmp_path / "big.toml"
    with cfg.open("w") as f:
        f.write('[rig]\ndescription = "')
        f.truncate(100 << 20)
    with pytest.raises(ConfigError, match=rf"{100 << 20} bytes, more than the {MAX_FILE_BYTES}-byte bound"):
        load_config(cfg)


def test_a_long_description_or_name_is_refused_by_the_model(tmp_path: Path) -> None:
    cfg = write(tmp_path / "d.toml", f'[rig]\ndescription = "{"x" * 5000}"\n')
    with pytest.raises(ConfigError, match="rig.description"):
        load_config(cfg)
    cfg = write(tmp_path / "n.toml", f'[rig]\nname = "{"r" * 100}"\n')
    with pytest.raises(ConfigError, match="rig.name"):
        load_config(cfg)


def test_a_file_that_grows_past_the_bound_while_read_is_refused(tmp_path: Path) -> None:
    f = write(tmp_path / "x", "a" * 100)
    with pytest.raises(InputFileError, match="100 bytes, more than the 10-byte bound"):
        read_bounded(f, max_bytes=10)
    assert read_bounded(f, max_bytes=100) == b"a" * 100


@pytest.mark.parametrize("command", ["check-config", "run", "sim"])
def test_a_toml_bomb_is_one_line_and_exit_2_in_every_command(
    tmp_path: Path, command: str, capsys: pytest.CaptureFixture[str]
) -> None:
    cfg = write(tmp_path / "bomb.toml", "x = " + "[" * 600 + "]" * 600 + "\n")
    argv = [command, str(cfg)] if command == "check-config" else [command, "--config", str(cfg)]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "nested more than" in err[0], err


@pytest.mark.parametrize("command", ["check-config", "run", "sim"])
def test_an_integer_longer_than_python_reads_is_one_line_and_exit_2_in_every_command(
    tmp_path: Path, command: str, capsys: pytest.CaptureFixture[str]
) -> None:
    """tomllib turns a decimal integer into an int with int(), which refuses more than sys.get_int_max_str_digits()
    digits with a plain ValueError (not a TOMLDecodeError): a 5 KB file must be refused as any malformed one."""
    cfg = write(tmp_path / "long.toml", "[loop]\nrate = 1" + "0" * 5000 + "\n")
    refused = rf"{re.escape(str(cfg))}: not valid TOML: an integer of more than \d+ digits"
    with pytest.raises(ConfigError, match=refused):
        load_toml(cfg)
    argv = [command, str(cfg)] if command == "check-config" else [command, "--config", str(cfg)]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "an integer of more than" in err[0], err


def test_a_scenario_bomb_is_refused_by_name(tmp_path: Path) -> None:
    sc = write(tmp_path / "s.toml", ".".join(["n"] * 30_000) + " = 1\n")
    cfg = write(tmp_path / "c.toml", f"[control]\nmodel = {str(sc)!r}\n")
    with pytest.raises(ConfigError, match=r"control\.model = .*dotted key of more than"):
        load_config(cfg)


# --- DBC -------------------------------------------------------------------------------------------------------


def _daemon_config(tmp_path: Path, dbc: Path) -> Path:
    text = f'[can]\ninterface = "virtual"\ndbc = {str(dbc)!r}\n[loop]\nduration = 0.1\n'
    return write(tmp_path / "daemon.toml", text)


@pytest.mark.parametrize("special", ["fifo", "/dev/zero", "oversized"])
def test_a_dbc_that_is_not_a_bounded_regular_file_is_refused(tmp_path: Path, fifo: Path, special: str) -> None:
    if special == "oversized":
        path = write(tmp_path / "big.dbc", SHIPPED.read_text() + "CM_ \"" + "x" * MAX_DBC_BYTES + "\";\n")
        expected = f"more than the {MAX_DBC_BYTES}-byte bound of a DBC"
    else:
        path = fifo if special == "fifo" else Path(special)
        expected = "is a FIFO, not a DBC" if special == "fifo" else "is a character device, not a DBC"
    with pytest.raises(ProtocolError, match=expected):
        Protocol.load(path)


MEMORY_LIMIT = 1 << 30


def _limit_memory() -> None:
    resource.setrlimit(resource.RLIMIT_AS, (MEMORY_LIMIT, MEMORY_LIMIT))


def _cli(argv: list[str], tmp_path: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        argv, cwd=tmp_path, capture_output=True, text=True, timeout=120, check=False, preexec_fn=_limit_memory,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    )  # fmt: skip


HOSTILE_COMMANDS = ["check-config", "run", "sim", "hild-sim", "identify", "excite"]
HOSTILE_DBCS = ["factor 1e400", "fifo", "/dev/zero"]
#: The hostile DBC every command meets in a ``python -m`` of its own (its entry point from the interpreter's
#: start); the others go through one runner that made the imports they share and forks each command line
#: (``tests.fork_runner``: ``python -m`` semantics, the same address-space limit, over the inherited space too).
IN_A_FRESH_INTERPRETER = "factor 1e400"
#: What the forked command lines import before they load their DBC, once, in the runner.
PRELOAD = ("hild.cli", "hild.cli.check_config", "hild.cli.run", "hild.cli.sim", "hild.cli.identify",
           "hild.cli.excite", "hild.app.rig", "sim_target.runner", "sim_target.emulator")  # fmt: skip


def _hostile_case(tmp_path: Path, command: str, bad: str) -> tuple[Path, list[str]]:
    """The hostile DBC of a case in ``tmp_path`` (its own folder) and its command line, the module first (what
    follows ``python -m``)."""
    if bad == "fifo":
        dbc = tmp_path / "pipe.dbc"
        os.mkfifo(dbc)
    elif bad == "/dev/zero":
        dbc = Path(bad)
    else:
        dbc = write(tmp_path / "bad.dbc", bad_dbcs()[bad][0])
    cfg = _daemon_config(tmp_path, dbc)
    argv = {
        "check-config": ["hild", "check-config", str(cfg)],
        "run": ["hild", "run", "--config", str(cfg)],
        "sim": ["hild", "sim", "--config", str(cfg)],
        "hild-sim": ["hild.cli.emulator", "--config", str(cfg), "--duration", "0.1"],
        "identify": ["hild", "identify", str(write(tmp_path / "r.log", "(0.0) vcan0 100#00\n")), "--dbc", str(dbc)],
        "excite": ["hild", "excite", "--sim", "--config", str(cfg), "--out", str(tmp_path / "rec.csv")],
    }[command]
    return dbc, argv


@pytest.fixture(scope="module")
def forked(tmp_path_factory: pytest.TempPathFactory) -> dict[tuple[str, str], tuple[Path, Any]]:
    """Every (bad, command) case but :data:`IN_A_FRESH_INTERPRETER`'s, each a process forked by one runner, two
    at a time, in a folder of its own: (the DBC, the finished process) by case."""
    cases, requests = {}, []
    for bad in HOSTILE_DBCS:
        for command in HOSTILE_COMMANDS:
            if bad == IN_A_FRESH_INTERPRETER:
                continue
            tmp = tmp_path_factory.mktemp("hostile-dbc")
            dbc, argv = _hostile_case(tmp, command, bad)
            cases[bad, command] = dbc, argv, tmp
            requests.append({"id": f"{bad}|{command}", "argv": argv, "memory": MEMORY_LIMIT, "timeout": 120,
                             "stdout": str(tmp / "out"), "stderr": str(tmp / "err"), "cwd": str(tmp)})  # fmt: skip
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    done = run_forked(requests, PRELOAD, 2, env, ROOT, 4 * 120)
    return {(bad, command): (dbc, done[f"{bad}|{command}"]) for (bad, command), (dbc, _, _) in cases.items()}


@pytest.mark.parametrize("command", HOSTILE_COMMANDS)
@pytest.mark.parametrize("bad", HOSTILE_DBCS)
def test_a_hostile_dbc_is_one_line_and_exit_2_in_every_command_that_loads_one(
    tmp_path: Path, forked: dict[tuple[str, str], tuple[Path, Any]], command: str, bad: str
) -> None:
    if bad == IN_A_FRESH_INTERPRETER:
        dbc, argv = _hostile_case(tmp_path, command, bad)
        done = _cli([sys.executable, "-m", *argv], tmp_path)
    else:
        dbc, done = forked[bad, command]
    assert done.returncode == 2, (done.stdout, done.stderr)
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in done.stderr, done.stderr
    assert str(dbc) in lines[0]
    expected = {"factor 1e400": "factor inf is not finite", "fifo": "FIFO", "/dev/zero": "device"}[bad]
    assert expected in lines[0] or (bad != "factor 1e400" and "not a regular file" in lines[0]), lines[0]
