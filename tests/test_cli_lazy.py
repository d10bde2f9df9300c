"""The ``hild`` command imports a subcommand's dependencies only when that subcommand is asked for."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from hild.cli import COMMANDS, build_parser, command_of

ROOT = Path(__file__).resolve().parents[1]
HEAVY = ("numpy", "scipy", "can", "cantools", "zenoh", "rerun", "matplotlib", "pyarrow", "pydantic")


def _loaded_after(code: str) -> list[str]:
    """The heavy packages in ``sys.modules`` of a fresh interpreter after running ``code``."""
    probe = f"import json, sys\n{code}\nprint(json.dumps(sorted({{m.split('.')[0] for m in sys.modules}})))"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    out = subprocess.run([sys.executable, "-c", probe], env=env, capture_output=True, text=True, timeout=60, check=True)
    return [m for m in json.loads(out.stdout.splitlines()[-1]) if m in HEAVY]


def test_importing_the_cli_and_building_its_parser_imports_no_heavy_dependency() -> None:
    assert _loaded_after("import hild.cli\nhild.cli.build_parser()") == []


def test_hild_help_imports_no_heavy_dependency() -> None:
    code = "import hild.cli\ntry:\n    hild.cli.main(['--help'])\nexcept SystemExit:\n    pass"
    assert _loaded_after(code) == []


def test_a_subcommand_parser_imports_that_subcommand_only() -> None:
    """``hild simulate`` is offline: its parser brings numpy and the config models (pydantic), not the bus, Zenoh
    or Rerun, nor scipy (a law's observer design): the gains models load a law only for its section."""
    assert _loaded_after("import hild.cli\nhild.cli.build_parser(load='simulate')") == ["numpy", "pydantic"]


@pytest.mark.parametrize("name", list(COMMANDS))
def test_the_registry_help_line_is_the_subcommand_own(name: str) -> None:
    """``hild --help`` lists the registry's line; the loaded sub-parser must say the same."""

    def listed(parser: object, command: str) -> str:
        sub = next(a for a in parser._actions if a.dest == "command")  # type: ignore[attr-defined]
        return next(a.help for a in sub._choices_actions if a.dest == command)

    assert listed(build_parser(load=name), name) == COMMANDS[name].help == listed(build_parser(), name)


def test_the_parser_built_for_the_command_the_arguments_name_parses_it_in_full() -> None:
    argv = ["-v", "sim", "--duration", "2", "--controller", "pid"]
    args = build_parser(load=command_of(argv)).parse_args(argv)
    assert (args.command, args.duration, args.controller) == ("sim", 2.0, "pid")
    assert callable(args.func)


def test_a_subcommand_help_lists_that_subcommand_own_options(capsys: pytest.CaptureFixture[str]) -> None:
    from hild.cli import main

    with pytest.raises(SystemExit) as done:
        main(["sim", "--help"])
    assert done.value.code == 0
    assert "--duration" in capsys.readouterr().out


@pytest.mark.parametrize(
    ("argv", "expected"),
    [
        (["sim", "--duration", "1"], "sim"),
        (["-vv", "run", "--config", "x"], "run"),
        (["--verbose", "view"], "view"),
        (["--help"], None),
        (["nonsense"], None),
        ([], None),
    ],
)
def test_command_of(argv: list[str], expected: str | None) -> None:
    assert command_of(argv) == expected
