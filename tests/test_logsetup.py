"""Log lines carry their syslog priority when the log stream is the journal's (JOURNAL_STREAM), else plain."""

from __future__ import annotations

import io
import logging
import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest

from hild.host.logsetup import JournalFormatter, configure_logging, is_journal_stream, syslog_priority


@contextmanager
def bare_root() -> Iterator[logging.Logger]:
    """The root logger without handlers, so that configure_logging acts; pytest's own are put back after (they
    are attached around the test's body, so this runs inside it)."""
    root = logging.getLogger()
    saved, level = root.handlers[:], root.level
    root.handlers = []
    try:
        yield root
    finally:
        for h in root.handlers:
            h.close()
        root.handlers, root.level = saved, level


def _log_everything() -> None:
    log = logging.getLogger("hild.test")
    log.debug("a debug line")
    log.info("an info line")
    log.warning("a warning line")
    log.error("FAULT POSITION_STALE: no frame for 5 ms")
    try:
        raise RuntimeError("boom")
    except RuntimeError:
        log.exception("an exception")


def _journal_env(path: Path) -> dict[str, str]:
    st = os.stat(path)
    return {"JOURNAL_STREAM": f"{st.st_dev}:{st.st_ino}"}


def test_every_line_has_its_priority_when_the_stream_is_the_journals(tmp_path: Path) -> None:
    path = tmp_path / "journal"
    with bare_root(), path.open("w") as stream:
        configure_logging(logging.DEBUG, stream=stream, environ=_journal_env(path))
        _log_everything()
    lines = path.read_text().splitlines()
    assert lines[:4] == [
        "<7>DEBUG hild.test: a debug line",
        "<6>INFO hild.test: an info line",
        "<4>WARNING hild.test: a warning line",
        "<3>ERROR hild.test: FAULT POSITION_STALE: no frame for 5 ms",
    ]
    assert len(lines) > 6 and all(line.startswith("<3>") for line in lines[4:])  # the traceback too
    assert lines[-1] == "<3>RuntimeError: boom"


@pytest.mark.parametrize("env", [{}, {"JOURNAL_STREAM": "1:2"}, {"JOURNAL_STREAM": "garbage"}])
def test_plain_lines_without_the_journal(tmp_path: Path, env: dict[str, str]) -> None:
    path = tmp_path / "stderr"
    with bare_root(), path.open("w") as stream:
        configure_logging(logging.INFO, stream=stream, environ=env)
        _log_everything()
    lines = path.read_text().splitlines()
    assert not any(line.startswith("<") for line in lines)
    assert lines[0].endswith(" INFO hild.test: an info line") and lines[0][:4].isdigit()  # asctime first
    assert "a debug line" not in path.read_text()


def test_a_stream_without_a_file_descriptor_is_not_the_journal() -> None:
    assert not is_journal_stream(io.StringIO(), {"JOURNAL_STREAM": "1:2"})


def test_priorities_of_the_levels() -> None:
    assert [syslog_priority(lv) for lv in (5, 10, 15, 20, 25, 30, 40, 50, 60)] == [7, 7, 7, 6, 6, 4, 3, 2, 2]
    record = logging.LogRecord("x", logging.WARNING, __file__, 1, "two\nlines", None, None)
    assert JournalFormatter().format(record) == "<4>WARNING x: two\n<4>lines"


def test_hild_configures_logging_through_it(tmp_path: Path) -> None:
    from hild.cli import main

    path = tmp_path / "journal"
    with bare_root(), path.open("w") as stream, pytest.MonkeyPatch.context() as mp:
        mp.setattr("sys.stderr", stream)
        mp.setenv("JOURNAL_STREAM", _journal_env(path)["JOURNAL_STREAM"])
        bad = tmp_path / "bad.toml"
        bad.write_text("[loop]\nrate = 'fast'\n")
        assert main(["-v", "check-config", str(bad)]) == 2
        logging.getLogger("hild.test").error("after main")
    assert "<3>ERROR hild.test: after main" in path.read_text().splitlines()
