"""Outputs written after a run: checked before it (a regular file, or ``-`` for the standard output; a FIFO or a
device refused up front), and a write that fails after it (a full disk, a standard output whose reader went away)
ends the command with one line and its documented code, never a traceback or a hang. The run itself has ended
as it would have (the daemon nulls the valve on every way out); this is only its output."""

from __future__ import annotations

import errno
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from hild.cli import EXIT_BROKEN_PIPE, main
from hild.cli.common import check_output, write_output
from hild.errors import ConfigError, OutputError

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize(
    ("command", "special"),
    [("sim", "fifo"), ("sim", "/dev/full"), ("run", "fifo"), ("run", "/dev/full"), ("identify", "fifo")],
)
def test_an_output_that_is_not_a_regular_file_is_refused_before_the_run(
    tmp_path: Path, command: str, special: str, capsys: pytest.CaptureFixture[str]
) -> None:
    if special == "fifo":
        out = tmp_path / "out.json"
        os.mkfifo(out)
    else:
        out = Path(special)
    argv = {
        "sim": ["sim", "--duration", "0.2", "--json", str(out)],
        "run": ["run", "--config", "vcan", "--json", str(out)],
        "identify": ["identify", str(tmp_path / "r.csv"), "--json", str(out)],
    }[command]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    kind = "is a FIFO" if special == "fifo" else "is not a regular file"
    assert len(err) == 1 and f"--json {out}: {kind}" in err[0], err


def test_a_full_disk_after_the_run_is_one_line_and_exit_1(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "report.json"

    def full(self: Path, *args: object, **kwargs: object) -> int:
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(Path, "write_text", full)
    assert main(["sim", "--duration", "0.2", "--json", str(out)]) == 1
    captured = capsys.readouterr()
    assert "hild sim: " in captured.out  # the run ran and printed its summary
    errors = [line for line in captured.err.splitlines() if "error" in line]
    assert errors == [
        f"hild sim: error: --json {out}: not written (No space left on device); the run itself had ended"
    ], captured.err
    assert "Traceback" not in captured.err


def test_the_report_can_go_to_the_standard_output(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["sim", "--duration", "0.2", "--json", "-"]) == 0
    out = capsys.readouterr().out
    report = json.loads(out[out.index("\n{") + 1 :])
    assert report["metrics"]["duration"] == pytest.approx(0.2)


def test_a_standard_output_whose_reader_went_away_ends_quietly_with_141(tmp_path: Path) -> None:
    """``hild sim | head -c1``: the reader goes away; here its end is closed before the run, so that every write
    fails (with head, whether one does depends on timing)."""
    r, w = os.pipe()
    os.close(r)
    try:
        done = subprocess.run(
            [sys.executable, "-m", "hild", "sim", "--duration", "0.2"],
            stdout=w, stderr=subprocess.PIPE, text=True, timeout=120, check=False, cwd=tmp_path,
            env={**os.environ, "PYTHONPATH": str(ROOT)},
        )  # fmt: skip
    finally:
        os.close(w)
    assert done.returncode == EXIT_BROKEN_PIPE == 141
    assert "Traceback" not in done.stderr and "BrokenPipe" not in done.stderr and "error" not in done.stderr


def test_check_output_and_write_output(tmp_path: Path) -> None:
    fifo = tmp_path / "p"
    os.mkfifo(fifo)
    with pytest.raises(ConfigError, match="is a FIFO; an output is a regular file$"):
        check_output("--out", fifo)
    check_output("--json", Path("-"), stdout=True)
    with pytest.raises(ConfigError, match="directory - does not exist|expected"):
        check_output("--out", Path("-"), (".toml",))
    with pytest.raises(OutputError, match=r"--json /dev/full: not written \(No space left on device\)"):
        write_output("--json", Path("/dev/full"), "x" * 10_000)


@pytest.mark.parametrize("special", ["fifo", "oversized", "/dev/zero"])
def test_identify_reads_only_a_bounded_regular_recording(
    tmp_path: Path, special: str, capsys: pytest.CaptureFixture[str]
) -> None:
    """A 1 GB CSV took identify 2.2 GB; a FIFO hung it. An oversized file is refused by its size (sparse here:
    nothing is read), a FIFO or a device without being opened."""
    from hild.cli.identify import MAX_RECORDING_BYTES

    if special == "fifo":
        rec = tmp_path / "r.csv"
        os.mkfifo(rec)
        expected = "not a regular file"
    elif special == "oversized":
        rec = tmp_path / "big.csv"
        with rec.open("wb") as f:
            f.truncate(MAX_RECORDING_BYTES + 1)
        expected = f"{MAX_RECORDING_BYTES + 1} bytes, more than the 256 MiB bound of a recording"
    else:
        rec, expected = Path(special), "not a regular file"
    assert main(["identify", str(rec)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"recording {rec}: {expected}" in err[0], err
