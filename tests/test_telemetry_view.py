"""``hild view`` and the .rrd writer: what Rerun reads back is every row, under the right entities."""

from __future__ import annotations

import argparse
import logging
import re
import struct
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import rerun as rr

from hild.telemetry import view
from hild.telemetry.ingest import Ingest, write_rrd
from hild.telemetry.rerun_log import ENTITIES
from hild.telemetry.schema import DTYPE, ROW, ROW_SIZE, encode_batch
from hild.telemetry.synthetic import synthetic_row
from tests.telemetry_support import free_port, rrd_scalar_rows

ENTITY_PATHS = [e.path for e in ENTITIES]


@pytest.fixture
def home(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A HOME of the test's own for everything Rerun (SDK and CLI, analytics disabled there)."""
    h = tmp_path / "home"
    h.mkdir()
    monkeypatch.setenv("HOME", str(h))
    return h


def _args(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="hild")
    view.add_parser(parser.add_subparsers(dest="command", required=True))
    return parser.parse_args(["view", *argv])


@pytest.fixture
def producers() -> Iterator[list[subprocess.Popen[str]]]:
    started: list[subprocess.Popen[str]] = []
    yield started
    for p in started:
        if p.poll() is None:
            p.kill()
        p.wait()


def _producer(rig: str, port: int, seconds: float) -> subprocess.Popen[str]:
    cmd = [sys.executable, "-m", "hild.app.synthetic", "--rig", rig, "--duration", str(seconds),
           "--listen", f"tcp/127.0.0.1:{port}", "--wait-subscriber", "30"]  # fmt: skip
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True)


def _cycles(p: subprocess.Popen[str]) -> tuple[int, int]:
    """(cycles run, deadlines skipped) of a synthetic producer, from its last line."""
    out, _ = p.communicate(timeout=30)
    m = re.search(r": (\d+) cycles, (\d+) overruns,", out)
    assert m, out
    return int(m.group(1)), int(m.group(2))


def test_view_save_records_every_row_of_two_live_rigs(
    tmp_path: Path, home: Path, producers: list[subprocess.Popen[str]]
) -> None:
    ports = [free_port(), free_port()]
    for rig, port in zip(("v1", "v2"), ports, strict=True):
        producers.append(_producer(rig, port, 2.5))
    out = tmp_path / "live.rrd"
    args = _args("--save", str(out), "--zenoh-connect", f"tcp/127.0.0.1:{ports[0]}",
                 "--zenoh-connect", f"tcp/127.0.0.1:{ports[1]}", "--duration", "60")  # fmt: skip
    ended: list[float] = []

    def stop() -> bool:  # one second after both producers have ended
        if not ended and all(p.poll() is not None for p in producers):
            ended.append(time.monotonic())
        return bool(ended) and time.monotonic() - ended[0] > 1.0

    assert view.run(args, stop=stop) == 0
    rows = rrd_scalar_rows(out, home)
    for rig, p in zip(("v1", "v2"), producers, strict=True):
        n, skipped = _cycles(p)
        assert n > 0 and n + skipped >= 2500  # every deadline of the 2.5 s run or skipped (a stalled host skips)
        for path in ENTITY_PATHS:
            assert rows.get(f"/rigs/{rig}/{path}") == n, (rig, path, rows)


def test_write_rrd_from_an_array_and_from_batches(tmp_path: Path, home: Path) -> None:
    raw = b"".join(ROW.pack(*synthetic_row(c, c * 1e-3)) for c in range(2500))
    arr = np.frombuffer(raw, DTYPE)
    st = write_rrd(tmp_path / "a.rrd", arr, rig="sim", chunk_rows=1000)
    assert st["rigs"]["sim"]["rows"] == 2500
    batches = [encode_batch("b1", i, raw[i * ROW_SIZE : (i + 50) * ROW_SIZE]) for i in range(0, 2500, 50)]
    write_rrd(tmp_path / "b.rrd", batches)
    for name, rig in (("a.rrd", "sim"), ("b.rrd", "b1")):
        rows = rrd_scalar_rows(tmp_path / name, home)
        assert {p: rows.get(f"/rigs/{rig}/{p}") for p in ENTITY_PATHS} == dict.fromkeys(ENTITY_PATHS, 2500)


def test_a_batch_of_another_schema_version_is_refused_and_said(
    tmp_path: Path, home: Path, caplog: pytest.LogCaptureFixture
) -> None:
    rec = rr.RecordingStream("hild-test", make_default=False)
    rec.save(str(tmp_path / "x.rrd"))
    ing = Ingest(rec)
    good = encode_batch("r", 0, ROW.pack(*synthetic_row(0, 0.0)))
    bad = bytearray(good)
    struct.pack_into("<H", bad, 4, 1)  # a producer of schema version 1 (before force, fd, segment, cycle_count)
    with caplog.at_level(logging.WARNING):
        assert ing.feed_batch(bytes(bad), "r") == 0
        assert ing.feed_batch(bytes(bad), "r") == 0
    assert ing.rejected == 2 and not ing.rigs
    said = [r.getMessage() for r in caplog.records if "schema version 1" in r.getMessage()]
    assert len(said) == 1 and "reads schema version 2" in said[0]  # said once, with the version it needs
    assert ing.feed_batch(good, "other") == 0  # a batch naming another rig than its key is refused too
    assert ing.feed_batch(good, "r") == 1 and "r" in ing.rigs
    assert ing.stats()["rejected_by_cause"] == {"another schema": 2, "bad rig name": 1}
    rec.disconnect()


def _ingest_with_a_gap(path: Path) -> tuple[rr.RecordingStream, Ingest, bytes]:
    """A recording saved to ``path`` and an Ingest fed rig g's ten rows in two batches, the second saying its
    producer lost rows 5..7 (sequence numbers 0 and 8): the recording, the Ingest and the ten rows."""
    rec = rr.RecordingStream("hild-test", make_default=False)
    rec.save(str(path))
    ing = Ingest(rec)
    rows = b"".join(ROW.pack(*synthetic_row(c, c * 1e-3)) for c in range(10))
    ing.feed_batch(encode_batch("g", 0, rows[: 5 * ROW_SIZE]))
    ing.feed_batch(encode_batch("g", 8, rows[5 * ROW_SIZE :], lost=3))  # rows 5..7 never arrived
    return rec, ing, rows


def test_gaps_and_producer_losses_are_counted(tmp_path: Path, home: Path) -> None:
    rec, ing, _ = _ingest_with_a_gap(tmp_path / "g.rrd")
    ing.flush()
    s = ing.stats()["rigs"]["g"]
    assert (s["rows"], s["missing"], s["producer_lost"], s["logged"]) == (10, 3, 3, 10)
    rec.disconnect()


def test_the_rows_a_producer_lost_before_it_restarted_stay_counted(tmp_path: Path, home: Path) -> None:
    """A restarted producer counts its losses from 0 again: the viewer's count is of the whole session."""
    rec, ing, rows = _ingest_with_a_gap(tmp_path / "r.rrd")  # its ring lost rows 5..7
    ing.feed_batch(encode_batch("g", 0, rows[: 4 * ROW_SIZE]))  # the producer restarted: seq 0, lost 0
    ing.feed_batch(encode_batch("g", 4, rows[4 * ROW_SIZE : 6 * ROW_SIZE], lost=0))
    ing.flush()
    s = ing.stats()["rigs"]["g"]
    assert (s["rows"], s["restarts"], s["missing"], s["producer_lost"]) == (16, 1, 3, 3)
    ing.feed_batch(encode_batch("g", 9, rows[6 * ROW_SIZE :], lost=3))  # and the new run lost 3 of its own
    assert ing.stats()["rigs"]["g"]["producer_lost"] == 6
    rec.disconnect()


def test_a_flood_on_a_key_does_not_keep_the_viewer_from_its_duration(
    tmp_path: Path, home: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Anyone may put on the keys, faster than the viewer takes messages: it must still stop at --duration (and
    SIGTERM, and flush its rows on time) instead of draining one channel for as long as the flood lasts."""
    import threading

    import zenoh

    flooding = threading.Event()
    flooding.set()

    class Sample:
        key_expr = "hild/r1/status"
        payload = type("Payload", (), {"to_bytes": staticmethod(lambda: b"not json")})()

    class Sub:
        def __init__(self, key: str) -> None:
            self.flood = key.endswith("/status")

        def try_recv(self) -> Sample | None:
            return Sample() if self.flood and flooding.is_set() else None

        def undeclare(self) -> None:
            pass

    class Session:
        def declare_subscriber(self, key: str, handler: object) -> Sub:
            return Sub(key)

        def close(self) -> None:
            pass

    monkeypatch.setattr(zenoh, "open", lambda _cfg: Session())
    result: dict[str, object] = {}
    args = _args("--save", str(tmp_path / "flood.rrd"), "--duration", "0.3")
    viewer = threading.Thread(target=lambda: result.update(view.serve(args)), daemon=True)
    viewer.start()
    viewer.join(timeout=15.0)
    ended = not viewer.is_alive()
    flooding.clear()  # the flood ends: a viewer still draining returns now
    viewer.join(timeout=15.0)
    assert ended, "the viewer ran on past --duration while one key was flooded"
    assert result["rejected_by_cause"] == {"not a JSON object": result["rejected"]}


@pytest.mark.parametrize(
    ("argv", "match"),
    [(["--rig", "a/b"], "--rig"), (["--connect", "http://x"], "--connect"),
     (["--zenoh-connect", "7447"], "endpoint"), (["--prefix", "/x"], "--prefix")],
)  # fmt: skip
def test_bad_options_are_named(argv: list[str], match: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert view.run(_args(*argv)) == 2
    assert match in capsys.readouterr().err


@pytest.mark.parametrize("argv", [["--duration", "0"], ["--duration", "1e12"], ["--memory-limit", "garbage"]])
def test_bad_numbers_are_refused_by_the_parser(argv: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_:
        _args(*argv)
    assert exit_.value.code == 2 and f"argument {argv[0]}: '{argv[1]}'" in capsys.readouterr().err


def test_connect_to_a_viewer_that_is_not_there_fails_at_once(home: Path, capsys: pytest.CaptureFixture[str]) -> None:
    url = f"rerun+http://127.0.0.1:{free_port()}/proxy"
    args = _args("--connect", url, "--zenoh-connect", f"tcp/127.0.0.1:{free_port()}", "--duration", "1")
    t0 = time.monotonic()
    assert view.run(args) == 2
    assert "no Rerun viewer answers at" in capsys.readouterr().err and time.monotonic() - t0 < 10


def test_serve_binds_loopback_unless_told() -> None:
    a = _args("--serve")
    assert (a.serve, a.bind, a.port, a.rig) == (True, "127.0.0.1", 9876, "*")
    assert _args("--serve", "--bind", "0.0.0.0").bind == "0.0.0.0"
    with pytest.raises(SystemExit):
        _args("--serve", "--connect", "rerun+http://127.0.0.1:9876/proxy")


def test_hild_cli_has_the_view_command_without_importing_zenoh_or_rerun() -> None:
    code = (
        "import sys; from hild.cli import build_parser; a = build_parser(load='view').parse_args(['view', '--rig', 'r1']); "
        "print(a.func.__module__, 'zenoh' in sys.modules, 'rerun' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True)
    assert out.stdout.split() == ["hild.telemetry.view", "False", "False"]
