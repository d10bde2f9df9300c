"""Hostile DBCs: text from the file never runs as code, stays data, and broken files fail with a clear line.

The corpus (:mod:`tests.hostile`) creates a marker file if any of its strings is ever executed; with the
codec that generated and exec'd source, a newline in a unit or a signal name ran it.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from drivers.codec import Protocol
from drivers.errors import ProtocolError
from hild.cli import main
from tests.hostile import CHECKED_FIELDS, HostileCase, bad_dbcs, hostile_cases, write

MARKER_NAME = "code-ran"
CASES = list(hostile_cases(Path("MARKER")))  # the ids only; each test makes its own with its tmp marker


def _case(tmp_path: Path, case_id: str) -> HostileCase:
    return next(c for c in hostile_cases(tmp_path / MARKER_NAME) if c.id == case_id)


def _pieces(payload: str) -> list[str]:
    """The parts of a payload long enough to recognise in an error message."""
    return [p.strip() for p in payload.splitlines() if len(p.strip()) >= 4]


def _exercise(proto: Protocol) -> None:
    """Pack and decode every message, so that code hidden in the fast path would run."""
    for codec in proto.values():
        values = [sig.minimum for sig in codec.layout.signals]
        frame = codec.pack(1, *values)
        assert codec.unpack(frame)[0] == 0
        codec.decode_into(frame[:-1], codec.new_buffer())


@pytest.mark.parametrize("case_id", [c.id for c in CASES])
def test_hostile_text_never_runs_and_is_data_or_a_clean_refusal(tmp_path: Path, case_id: str) -> None:
    case = _case(tmp_path, case_id)
    marker = tmp_path / MARKER_NAME
    dbc = write(tmp_path / "hostile.dbc", case.text)
    try:
        proto = Protocol.load(dbc)
    except ProtocolError as err:
        text = str(err)
        assert str(dbc) in text
        for piece in _pieces(case.payload):
            assert piece not in text, "the error echoes the file's contents"
        assert "\n" not in text and "\x1b" not in text
        assert not marker.exists()
        assert case.field in CHECKED_FIELDS or case.payload_name == "unbalanced quote", text
        return
    _exercise(proto)
    assert not marker.exists()
    assert case.payload_name != "unbalanced quote"
    assert "name" not in case.field or case.field == "node name"  # names must be identifiers
    cp1252 = case.payload.isascii() or case.payload_name == "latin-1"
    db = proto.database
    kept = {
        "unit": lambda: proto["VALVE_COMMAND"].units[0],
        "message comment": lambda: db.get_message_by_frame_id(272).comment,
        "signal comment": lambda: db.get_message_by_frame_id(272).get_signal_by_name("POS_Position").comment,
        "value label": lambda: str(db.get_message_by_frame_id(256).get_signal_by_name("VALVE_Enable").choices[1]),
        "node comment": lambda: next(n.comment for n in db.nodes if n.name == "RIG"),
        "node name": lambda: next(n.name for n in db.nodes if n.name not in ("HILD", "VALVE_AMP")),
        "version": lambda: db.version,
    }
    if cp1252 and case.field in kept:
        assert kept[case.field]() == case.payload.replace("\r", "\n")  # kept as text (read with universal newlines)


def test_a_unit_that_is_printable_is_kept(tmp_path: Path) -> None:
    case = _case(tmp_path, "unit/latin-1")
    proto = Protocol.load(write(tmp_path / "u.dbc", case.text))
    assert proto["VALVE_COMMAND"].units == ("µm °C ±ß", "-", "-")


@pytest.mark.parametrize("case_id", ["unit/newline-escape", "signal name/newline-escape", "message name/python"])
def test_hostile_names_and_units_are_refused_by_check_config(
    tmp_path: Path, case_id: str, capsys: pytest.CaptureFixture[str]
) -> None:
    case = _case(tmp_path, case_id)
    dbc = write(tmp_path / "hostile.dbc", case.text)
    assert main(["check-config", str(_config(tmp_path, dbc))]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "not" in err
    assert "__import__" not in err and not (tmp_path / MARKER_NAME).exists()


def _config(tmp_path: Path, dbc: Path) -> Path:
    cfg = tmp_path / "daemon.toml"
    cfg.write_text(f"[can]\ndbc = {str(dbc)!r}\n")
    return cfg


@pytest.fixture(scope="module")
def bad() -> dict[str, tuple[str, str]]:
    return bad_dbcs(Path(os.__file__))  # a copy of a text file of the system: the Python library's os.py


@pytest.mark.parametrize("name", list(bad_dbcs()))
def test_check_config_loads_the_dbc_as_the_daemon_does(
    tmp_path: Path, name: str, bad: dict[str, tuple[str, str]], capsys: pytest.CaptureFixture[str]
) -> None:
    text, problem = bad[name]
    dbc = write(tmp_path / "bad.dbc", text)
    assert main(["check-config", str(_config(tmp_path, dbc))]) == 2
    out, err = capsys.readouterr()
    assert "ok" not in out
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("hild check-config: error: ") and repr(str(dbc)) in lines[0]
    assert problem in lines[0]
    if name == "system text file":
        assert Path(os.__file__).read_text().splitlines()[0].strip() not in lines[0]


def test_check_config_passes_the_shipped_dbc(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    shipped = Path(__file__).resolve().parents[1] / "configs" / "hild.dbc"
    assert main(["check-config", str(_config(tmp_path, shipped))]) == 0
    assert capsys.readouterr().out.splitlines()[0].endswith(": ok")
