"""The real daemon's telemetry: its cost to the 1 kHz loop, its delivery, and ``hild view`` keeping up with rigs.

Section ``daemon``: the daemon on the ``hild sim`` path (lock-step emulator, realistic scenario, sine, the shipped
sim config) with telemetry off and on, each run a child process (``_daemon_child.py run``), interleaved in
rounds (off/on, then on/off, ...) so the machine's stolen time falls on both. With telemetry on, the daemon
connects to one subscriber process that lives for the whole section and counts every row. Reported per mode:
the loop's wake-up lateness p50/p90/p99/p99.9 over every cycle of every slice pooled, overruns and skipped
deadlines, the cycle's compute time, CPU of the loop thread, of Zenoh's threads and of any other thread as a
share of one core; the ratio on/off of the p99, pooled and per round; rows received / rows produced; the
publisher's CPU (its calls in the loop, timed one by one, plus Zenoh's threads); payload and TCP bytes per second
on the telemetry connection (``ss``'s counters: Zenoh framing included, IP/TCP headers not).

Section ``view``: 1 and 4 ``hild sim --telemetry`` rigs at once (each its own process, name and port), and
``hild view`` (``hild.telemetry.view.serve`` in this process, recording to an .rrd file: the same Rerun encoding
as a live viewer) connected to all of them: rows produced, rows ingested, rows/s, the viewer's CPU.

    python benchmarks/bench_daemon_telemetry.py --seconds 60 --rounds 6 --json bench-daemon-telemetry.json
    python benchmarks/bench_daemon_telemetry.py --sections view --view-seconds 20 --view-rigs 1,4
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from benchmarks import harness  # noqa: E402
from benchmarks.harness import free_port, parser, view_rigs, write_json  # noqa: E402
from hild.telemetry.publisher import WORK_BUDGET_NS  # noqa: E402

CHILD = str(Path(__file__).resolve().parent / "_daemon_child.py")
#: Lateness thresholds [µs] whose exceedances per 10k cycles are reported (a tail measure that, unlike a p99 of a
#: few µs, does not turn µs of noise into large ratios).
LATE_US = (50, 100, 500)


def quantiles_us(ns: np.ndarray) -> dict[str, float]:
    """The harness's nearest-rank quantiles [µs] of integer ns samples."""
    return harness.quantiles_us(ns.tolist())


def run_slice(mode: str, seconds: float, out_dir: Path, k: int, sub_ep: str, config: str) -> dict[str, Any]:
    npz = out_dir / f"{mode}{k}.npz"
    argv = [sys.executable, CHILD, "run", "--seconds", str(seconds), "--out", str(npz), "--config", config]
    if mode == "on":
        argv += ["--rig", f"bench{k}", "--connect", sub_ep]
    p = subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, timeout=seconds + 180)
    if p.returncode != 0:
        raise RuntimeError(f"{mode} slice {k} failed: {p.stderr[-2000:]}")
    r = json.loads(p.stdout.strip().splitlines()[-1])
    with np.load(npz) as z:
        r["lateness_ns"], r["compute_ns"], r["service_ns"] = z["lateness_ns"], z["compute_ns"], z["service_ns"]
    r["rig"] = f"bench{k}" if mode == "on" else None
    return r


def daemon_section(a: argparse.Namespace, out_dir: Path) -> dict[str, Any]:
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    sub = subprocess.Popen([sys.executable, CHILD, "sub", "--listen", ep], cwd=ROOT, stdout=subprocess.PIPE, text=True)
    slices: dict[str, list[dict[str, Any]]] = {"off": [], "on": []}
    try:
        assert sub.stdout is not None
        if sub.stdout.readline().strip() != "READY":
            raise RuntimeError("the subscriber did not start")
        seconds = a.seconds / a.rounds
        for rnd in range(a.rounds):
            for mode in ("off", "on") if rnd % 2 == 0 else ("on", "off"):
                r = run_slice(mode, seconds, out_dir, rnd, ep, a.config)
                slices[mode].append(r)
                lat = quantiles_us(r["lateness_ns"])
                print(f"round {rnd} {mode}: p99 {lat['p99']:.0f} us, {r['overruns']} overruns, "
                      f"{r['skipped']} skipped, {r['final_state']} {r['fault']}",
                      file=sys.stderr, flush=True)  # fmt: skip
        time.sleep(1.0)
        sub.send_signal(signal.SIGTERM)
        sub_out, _ = sub.communicate(timeout=30)
        received = json.loads(sub_out.strip().splitlines()[-1])
    finally:
        if sub.poll() is None:
            sub.kill()
            sub.wait()
    return summarize(slices, received)


def summarize(slices: dict[str, list[dict[str, Any]]], received: dict[str, Any]) -> dict[str, Any]:
    res: dict[str, Any] = {}
    for mode, rs in slices.items():
        wall = sum(r["wall_s"] for r in rs)
        cpu = {k: sum(r["cpu_s"][k] for r in rs) / wall for k in ("loop", "zenoh", "other")}
        lat = np.concatenate([r["lateness_ns"] for r in rs])
        res[mode] = {
            "slices": len(rs),
            "cycles": sum(r["cycles"] for r in rs),
            "overruns": sum(r["overruns"] for r in rs),
            "skipped": sum(r["skipped"] for r in rs),
            "max_overrun_streak": max(r["max_overrun_streak"] for r in rs),
            "faults": [r["fault"] for r in rs if r["fault"] != "NONE"],
            "lateness_us": quantiles_us(lat),
            "late_per_10k": {f">{k} us": float((lat > k * 1000).sum()) / max(lat.size, 1) * 1e4 for k in LATE_US},
            "compute_us": quantiles_us(np.concatenate([r["compute_ns"] for r in rs])),
            "wall_s": wall,
            "cpu": cpu,
            "per_slice_p99_us": [quantiles_us(r["lateness_ns"])["p99"] for r in rs],
            "wait": rs[0]["wait"],
        }
    on, off, ons = res["on"], res["off"], slices["on"]
    produced = sum(r["telemetry"]["rows_written"] for r in ons)
    per_rig = received["rigs"]
    got = sum(per_rig.get(r["rig"], {}).get("rows", 0) for r in ons)
    service = np.concatenate([r["service_ns"] for r in ons])
    in_loop = (service.sum() * 1e-9 + sum(r["status_s"] for r in ons)) / on["wall_s"]
    ratios = [a / max(b, 1e-3) for a, b in zip(on["per_slice_p99_us"], off["per_slice_p99_us"], strict=True)]
    res["telemetry"] = {
        "rows_produced": produced,
        "rows_received": got,
        "received_over_produced": got / max(produced, 1),
        "sequence_gaps": sum(per_rig.get(r["rig"], {}).get("gaps", 0) for r in ons),
        "first_seq_of_each_run": [per_rig.get(r["rig"], {}).get("first_seq") for r in ons],
        "rows_lost_in_ring": sum(r["telemetry"]["rows_lost"] for r in ons),
        "put_errors": sum(r["telemetry"]["put_errors"] for r in ons),
        "payload_bytes_per_s": sum(r["telemetry"]["bytes_sent"] for r in ons) / on["wall_s"],
        "tcp_bytes_per_s": sum(r["tcp"].get("bytes_acked", 0) for r in ons) / on["wall_s"],
        "tcp_bytes_back_per_s": sum(r["tcp"].get("bytes_received", 0) for r in ons) / on["wall_s"],
        "publisher_cpu_in_loop": in_loop,
        "publisher_cpu_zenoh_threads": on["cpu"]["zenoh"],
        "publisher_cpu": in_loop + on["cpu"]["zenoh"],
        "service_us": quantiles_us(service),
        # calls longer than the publisher's work budget: the only ones that can push the next wake-up late
        "service_over_budget": int((service > WORK_BUDGET_NS).sum()),
        "p99_ratio_pooled": on["lateness_us"]["p99"] / max(off["lateness_us"]["p99"], 1e-3),
        "p99_difference_us": on["lateness_us"]["p99"] - off["lateness_us"]["p99"],
        "late_ratio": {k: on["late_per_10k"][k] / max(off["late_per_10k"][k], 1e-9) for k in on["late_per_10k"]},
        "p99_ratio_per_round_median": statistics.median(ratios),
        "p99_ratio_per_round": ratios,
        "subscriber_cpu_s": received["cpu_s"],
    }
    return res


def daemon_table(res: dict[str, Any]) -> str:
    """Markdown: one row per mode, then the telemetry figures."""
    lines = ["| telemetry | cycles | lateness p50 | p90 | p99 | p99.9 (µs) | overruns | skipped | max streak | "
             "late > 50 / 100 / 500 µs per 10k | compute p50 / p99 (µs) | loop thread CPU | Zenoh threads CPU | "
             "other threads CPU | slices ending in a fault | p99 / off p99 |", "|" + "---|" * 16]  # fmt: skip
    for mode in ("off", "on"):
        m, lat, c, cpu = res[mode], res[mode]["lateness_us"], res[mode]["compute_us"], res[mode]["cpu"]
        late = " / ".join(f"{v:.1f}" for v in m["late_per_10k"].values())
        ratio = lat["p99"] / max(res["off"]["lateness_us"]["p99"], 1e-3)
        cells = [mode, m["cycles"], f"{lat['p50']:.1f}", f"{lat['p90']:.1f}", f"{lat['p99']:.0f}",
                 f"{lat['p999']:.0f}", m["overruns"], m["skipped"], m["max_overrun_streak"], late,
                 f"{c['p50']:.1f} / {c['p99']:.0f}", f"{cpu['loop']:.1%}", f"{cpu['zenoh']:.2%}",
                 f"{cpu['other']:.1%}", " ".join(m["faults"]) or "0", f"{ratio:.2f}"]  # fmt: skip
        lines.append("| " + " | ".join(map(str, cells)) + " |")
    t, sv = res["telemetry"], res["telemetry"]["service_us"]
    per_round = t["p99_ratio_per_round"]
    cells = [
        f"{t['received_over_produced']:.4f} ({t['rows_received']}/{t['rows_produced']})",
        t["sequence_gaps"],
        f"{t['p99_ratio_pooled']:.2f} ({t['p99_difference_us']:+.0f} µs), {t['p99_ratio_per_round_median']:.2f} "
        f"({min(per_round):.2f}-{max(per_round):.2f})",
        " / ".join(f"{v:.2f}" for v in t["late_ratio"].values()),
        f"{t['publisher_cpu']:.2%} = {t['publisher_cpu_in_loop']:.2%} + {t['publisher_cpu_zenoh_threads']:.2%}",
        f"{sv['p50']:.1f} / {sv['p99']:.0f} / {sv['p999']:.0f} / {sv['max']:.0f}",
        t["service_over_budget"],
        f"{t['payload_bytes_per_s']:.0f}",
        f"{t['tcp_bytes_per_s']:.0f} / {t['tcp_bytes_back_per_s']:.0f}",
    ]
    lines += ["", "| rows received / produced | gaps | p99 on / off: pooled (difference), per-round median (min-max) "
              "| late > 50 / 100 / 500 µs, on / off | publisher CPU: in the loop + Zenoh threads "
              "| service() p50 / p99 / p99.9 / max (µs) | service() > 300 µs | payload B/s "
              "| TCP B/s to the subscriber / back |", "|" + "---|" * 9,
              "| " + " | ".join(map(str, cells)) + " |"]  # fmt: skip
    return "\n".join(lines)


def view_run(n_rigs: int, seconds: float, out_dir: Path) -> dict[str, Any]:
    ports = [free_port() for _ in range(n_rigs)]
    jsons = [out_dir / f"view{n_rigs}-{i}.json" for i in range(n_rigs)]
    sims = [
        subprocess.Popen([sys.executable, "-m", "hild", "sim", "--duration", str(seconds), "--telemetry",
                          "--rig", f"rig{i}", "--zenoh-listen", f"tcp/127.0.0.1:{p}", "--wait-subscriber", "60",
                          "--json", str(j)], cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        for i, (p, j) in enumerate(zip(ports, jsons, strict=True))
    ]  # fmt: skip
    try:
        stats = view_rigs(sims, ports, out_dir / f"view{n_rigs}.rrd", seconds + 120)
        for p in sims:
            _, err = p.communicate(timeout=60)
            if p.returncode != 0:
                raise RuntimeError(f"hild sim failed: {err[-2000:]}")
    finally:
        for p in sims:
            if p.poll() is None:
                p.kill()
            p.wait()
    outs = [json.loads(j.read_text()) for j in jsons]
    produced = sum(o["telemetry"]["rows_written"] for o in outs)
    ingested = sum(r["logged"] for r in stats["rigs"].values())
    return {"rigs": n_rigs, "produced": produced, "ingested": ingested, "ratio": ingested / max(produced, 1),
            "missing": sum(r["missing"] for r in stats["rigs"].values()), "rows_per_s": ingested / seconds,
            "viewer_cpu": stats["cpu_s"] / stats["wall_s"], "cpu_per_row_us": stats["cpu_s"] / max(ingested, 1) * 1e6,
            "sim_overruns": [o["loop"]["overruns"] for o in outs], "sim_skipped": [o["loop"]["skipped"] for o in outs],
            "sim_faults": [o["supervisor"]["fault"] for o in outs]}  # fmt: skip


def view_table(rows: list[dict[str, Any]]) -> str:
    lines = ["| rigs | rows produced | rows ingested | ingested / produced | missing | rows/s | viewer CPU (one core) "
             "| CPU per row | rigs' overruns / skipped | rigs' faults |", "|" + "---|" * 10]  # fmt: skip
    for r in rows:
        lines.append(f"| {r['rigs']} | {r['produced']} | {r['ingested']} | {r['ratio']:.4f} | {r['missing']} "
                     f"| {r['rows_per_s']:.0f} | {r['viewer_cpu']:.1%} | {r['cpu_per_row_us']:.0f} µs "
                     f"| {'/'.join(map(str, r['sim_overruns']))} / {'/'.join(map(str, r['sim_skipped']))} "
                     f"| {' '.join(r['sim_faults'])} |")  # fmt: skip
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = parser(__doc__, json_help="write every figure here")
    p.add_argument("--seconds", type=float, default=60.0, help="seconds of loop per mode (default 60)")
    p.add_argument("--rounds", type=int, default=6, help="rounds: each mode runs seconds/rounds per round")
    p.add_argument("--view-seconds", type=float, default=20.0, help="length of each view run (default 20)")
    p.add_argument("--view-rigs", default="1,4", help="rig counts of the view runs (default 1,4)")
    p.add_argument("--sections", default="daemon,view", help="daemon, view or both (default)")
    p.add_argument("--config", default="sim", help="daemon config of the daemon section (default: the shipped sim)")
    a = p.parse_args(argv)
    os.environ.setdefault("HOME", tempfile.mkdtemp(prefix="bench-home-"))  # Rerun's files, not the user's
    result: dict[str, Any] = {"args": vars(a) | {"json": str(a.json)}}
    with tempfile.TemporaryDirectory() as d:
        if "daemon" in a.sections:
            res = daemon_section(a, Path(d))
            result["daemon"] = res
            print(f"\nthe daemon on the hild sim path, {a.rounds} rounds x {a.seconds / a.rounds:g} s per mode, "
                  f"wait {res['on']['wait']}\n")  # fmt: skip
            print(daemon_table(res), flush=True)
        if "view" in a.sections:
            rows = [view_run(int(n), a.view_seconds, Path(d)) for n in a.view_rigs.split(",")]
            result["view"] = rows
            print(f"\nhild view with hild sim --telemetry rigs, {a.view_seconds:g} s each\n")
            print(view_table(rows), flush=True)
    if a.json:
        write_json(a.json, result)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
