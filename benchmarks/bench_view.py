"""Does ``hild view`` keep up? Rows ingested per second and its CPU, with 1 and with 4 rigs at 1 kHz.

Each rig is a synthetic producer process (``python -m hild.app.synthetic``: the paced 1 kHz loop and the
real publisher) on its own loopback port; the viewer (``hild.telemetry.view.serve``, in this process) connects
to all of them and records to an .rrd file (the same Rerun encoding path as a live viewer or a gRPC server,
without a window). Reported: rows produced, rows ingested, their ratio (1.000 = kept up), rows/s, and the
viewer's CPU as a share of one core over the run.

    python benchmarks/bench_view.py --seconds 20 --rigs 1,4
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks.harness import free_port, parser, view_rigs


def run(n_rigs: int, seconds: float, out_dir: Path) -> dict[str, float]:
    ports = [free_port() for _ in range(n_rigs)]
    procs = [
        subprocess.Popen(
            [sys.executable, "-m", "hild.app.synthetic", "--rig", f"rig{i}", "--duration", str(seconds),
             "--listen", f"tcp/127.0.0.1:{p}", "--wait-subscriber", "30"],
            stdout=subprocess.PIPE, text=True, cwd=str(Path(__file__).resolve().parent.parent),
        )
        for i, p in enumerate(ports)
    ]  # fmt: skip
    try:
        stats = view_rigs(procs, ports, out_dir / f"view{n_rigs}.rrd", seconds + 60)
        produced = 0
        for p in procs:
            out, _ = p.communicate(timeout=30)
            m = re.search(r": (\d+) cycles,", out)
            produced += int(m.group(1)) if m else 0
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
            p.wait()
    ingested = sum(r["logged"] for r in stats["rigs"].values())
    active = seconds  # rows arrive while the producers run
    return {"rigs": n_rigs, "produced": produced, "ingested": ingested, "ratio": ingested / max(produced, 1),
            "rows_per_s": ingested / active, "cpu_share": stats["cpu_s"] / stats["wall_s"],
            "cpu_per_row_us": stats["cpu_s"] / max(ingested, 1) * 1e6, "wall_s": stats["wall_s"]}  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    p = parser(__doc__)
    p.add_argument("--seconds", type=float, default=20.0)
    p.add_argument("--rigs", default="1,4")
    a = p.parse_args(argv)
    os.environ.setdefault("HOME", tempfile.mkdtemp())
    print("| rigs | rows produced | rows ingested | ingested / produced | rows/s | viewer CPU (one core) "
          "| viewer CPU per row |\n|---|---|---|---|---|---|---|")  # fmt: skip
    with tempfile.TemporaryDirectory() as d:
        for n in (int(x) for x in a.rigs.split(",")):
            r = run(n, a.seconds, Path(d))
            print(f"| {n} | {r['produced']} | {r['ingested']} | {r['ratio']:.4f} | {r['rows_per_s']:.0f} "
                  f"| {r['cpu_share']:.1%} | {r['cpu_per_row_us']:.1f} us |", flush=True)  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
