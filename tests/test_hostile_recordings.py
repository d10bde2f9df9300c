"""Hostile recordings given to ``hild identify``: candump logs, CSV, Parquet and .rrd files that are empty, garbage,
cut short, not UTF-8, non-finite, out of order or huge. Each is refused with exit status 2 and one line that names
the file and what is wrong: no traceback, no hang, bounded memory."""

from __future__ import annotations

import json
import os
import resource
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest

HEADER = b"t_s,u_V,y_m,p1_Pa,p2_Pa\n"


def _rows(line: Callable[[int], bytes], n: int = 500) -> bytes:
    return HEADER + b"".join(line(i) for i in range(n))


CORPUS: dict[str, Callable[[], bytes]] = {
    "empty.log": lambda: b"",
    "garbage.log": lambda: b"hello world\nthis is not candump\n",
    "bad-hex.log": lambda: b"(1.000000) vcan0 110#ZZ11223344\n",
    "nan-time.log": lambda: b"(nan) vcan0 110#0011223344\n" * 100,
    "inf-time.log": lambda: b"(1e400) vcan0 110#0011223344\n" * 100,
    "long-line.log": lambda: b"(1.0) vcan0 110#" + b"00" * 500_000 + b"\n",
    "binary.log": lambda: os.urandom(4096),
    "bad-crc.log": lambda: b"".join(
        b"(%d.%06d) vcan0 110#0011223344\n" % (i // 1000, i % 1000 * 1000) for i in range(2000)
    ),
    "empty.rrd": lambda: b"",
    "random.rrd": lambda: os.urandom(10_000),
    "text.rrd": lambda: b"not an rrd\n",
    "random.parquet": lambda: os.urandom(5000),
    "header-only.csv": lambda: HEADER,
    "no-header.csv": lambda: b"",
    "latin1.csv": lambda: HEADER + "0,1,\xe9,3,4\n".encode("latin-1"),
    "nan.csv": lambda: _rows(lambda i: b"%f,nan,0,1e6,1e6\n" % (i / 1000)),
    "inf.csv": lambda: _rows(lambda i: b"%f,1e400,0,1e6,1e6\n" % (i / 1000)),
    "backwards.csv": lambda: _rows(lambda i: b"%f,0.1,0,1e6,1e6\n" % (-i / 1000)),
    "huge-values.csv": lambda: _rows(lambda i: b"%f,1,1e300,1e6,1e6\n" % (i / 1000)),
    "short-rows.csv": lambda: _rows(lambda i: b"%f,1\n" % (i / 1000)),
    "unknown-columns.csv": lambda: b"a,b,c\n1,2,3\n",
}
#: Address space the child that refuses them all may use [bytes] (RLIMIT_AS): the long line is 1 MB.
MEMORY_BOUND = 3 * 1024**3
CHILD = """
import contextlib, io, json, sys
from hild.cli import main
out = {}
for path in sys.argv[1:]:
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        code = main(["identify", "--quiet", path])
    out[path] = [code, err.getvalue()]
print(json.dumps(out))
"""


def _limit_memory() -> None:
    resource.setrlimit(resource.RLIMIT_AS, (MEMORY_BOUND, MEMORY_BOUND))


@pytest.fixture(scope="module")
def refused(tmp_path_factory: pytest.TempPathFactory) -> dict[str, tuple[int, str, Path]]:
    """Every file of the corpus given to ``hild identify`` in one child process with bounded memory and time."""
    d = tmp_path_factory.mktemp("hostile-recordings")
    paths = []
    for name, make in CORPUS.items():
        (d / name).write_bytes(make())
        paths.append(str(d / name))
    root = Path(__file__).resolve().parents[1]
    proc = subprocess.run(
        [sys.executable, "-c", CHILD, *paths],
        capture_output=True,
        text=True,
        timeout=600,
        env={**os.environ, "PYTHONPATH": str(root)},
        preexec_fn=_limit_memory,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]  # the child itself never died of one of them
    result = json.loads(proc.stdout.splitlines()[-1])
    assert sorted(p.name for p in d.iterdir()) == sorted(CORPUS)  # nothing written beside them
    return {Path(k).name: (v[0], v[1], Path(k)) for k, v in result.items()}


@pytest.mark.parametrize("name", sorted(CORPUS))
def test_a_hostile_recording_is_refused_by_name(name: str, refused: dict[str, tuple[int, str, Path]]) -> None:
    code, err, path = refused[name]
    line = next(ln for ln in err.splitlines() if ln.startswith("hild identify: error:"))
    assert code == 2, err
    assert str(path) in line and "Traceback" not in err
