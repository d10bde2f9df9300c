"""The report of a run as one self-contained HTML page (``hild report``), and its PDF through headless Chromium.

The page needs nothing but itself: its style is inline, its plots are PNG images in ``data:`` URLs, and its
Content-Security-Policy lets it load nothing else and run no script. Every string that came from a run's files
(the program's name and text, the reason, a path) is HTML-escaped where it is put in.
"""

from __future__ import annotations

import base64
import contextlib
import html
import io
import math
import os
import shutil
import signal
import subprocess
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from hild import __version__
from hild.app.runreport import AcquiredPeaks, Cycles, Report
from hild.errors import OutputError

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

#: Cycles listed in the peak/valley table in full; a longer test lists its first and last half of these.
TABLE_CYCLES = 200
#: The colour of a program event's line in the plots (matplotlib's olive, 188 189 34).
EVENT_COLOUR = "tab:olive"
#: Longest a Chromium rendering of the page to PDF may take [s].
PDF_TIMEOUT_S = 120.0

_CSS = """
body { font-family: DejaVu Sans, Helvetica, Arial, sans-serif; margin: 24px 32px; color: #111; max-width: 1200px; }
h1 { font-size: 22px; border-bottom: 2px solid #333; padding-bottom: 4px; }
h2 { font-size: 17px; margin-top: 28px; border-bottom: 1px solid #aaa; }
table { border-collapse: collapse; font-size: 13px; margin: 6px 0; }
th, td { border: 1px solid #bbb; padding: 2px 8px; text-align: left; vertical-align: top; }
td.n { text-align: right; font-variant-numeric: tabular-nums; }
th { background: #eee; }
.outcome-done { color: #064; font-weight: bold; }
.outcome-bad { color: #a00; font-weight: bold; }
.note { color: #555; font-size: 12px; }
pre { background: #f6f6f6; border: 1px solid #ddd; padding: 6px; font-size: 12px; white-space: pre-wrap; }
img { max-width: 100%; }
tr.ev-program td:first-child { border-left: 8px solid #bcbd22; }
tr.ev-detector td:first-child { border-left: 8px solid #d62728; }
code { font-size: 12px; }
@media print { h2 { break-after: avoid; } img { break-inside: avoid; } }
"""
_CSP = "default-src 'none'; img-src data:; style-src 'unsafe-inline'"


def _e(x: Any) -> str:
    return html.escape(str(x), quote=True)


def _num(v: float, fmt: str = ".4f") -> str:
    return format(v, fmt) if math.isfinite(v) else "–"


def _table(
    head: list[str] | None,
    rows: list[list[Any]],
    numeric: frozenset[int] | set[int] = frozenset(),
    classes: list[str] | None = None,
) -> str:
    """A table; ``classes``: each row's CSS class ("" none), one of the page's own (never text from a file)."""
    out = ["<table>"]
    if head:
        out += ["<tr>", *(f"<th>{_e(h)}</th>" for h in head), "</tr>"]
    for k, row in enumerate(rows):
        out.append(f"<tr class='{_e(classes[k])}'>" if classes and classes[k] else "<tr>")
        out.extend(f"<td class='n'>{_e(c)}</td>" if i in numeric else f"<td>{_e(c)}</td>" for i, c in enumerate(row))
        out.append("</tr>")
    out.append("</table>")
    return "".join(out)


def _png(fig: Figure) -> str:
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    plt.close(fig)
    return f"<img alt='plot' src='data:image/png;base64,{base64.b64encode(buf.getvalue()).decode('ascii')}'>"


def _figure(rows: int = 1, height: float = 3.0) -> tuple[Any, Any]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(rows, 1, figsize=(12, height * rows), sharex=True, squeeze=False)
    return fig, axes[:, 0]


def _marks(ax: Axes, rep: Report) -> None:
    for b in rep.boundaries:
        ax.axvline(b, color="0.3", ls="--", lw=0.8)
    for ev in rep.events:
        if ev.fault:
            ax.axvline(ev.t, color="tab:red", lw=0.8, alpha=0.7)
    for pe in rep.program_events:
        if pe.source == "program":
            ax.axvline(pe.t, color=EVENT_COLOUR, lw=1.6)


def _signal(ax: Axes, rep: Report, key: str, **style: Any) -> None:
    xs, ys = rep.signals[key].polyline()
    ax.plot(xs, ys, **style)


def _time_plots(rep: Report) -> str:
    fig, (a0, a1, a2, a3) = _figure(4, 2.6)
    q, unit = rep.quantity, rep.unit
    if rep.rows > 10 * rep.signals["y"].buckets:  # dense: bands, the reference's behind, the feedback's over it
        _signal(a0, rep, "yd", color="0.45", lw=0.8, label="reference")
        _signal(a0, rep, "y", color="tab:blue", lw=0.6, alpha=0.85, label=f"{q} (feedback)")
    else:  # lines: the reference dashed over the feedback
        _signal(a0, rep, "y", color="tab:blue", lw=1.6, label=f"{q} (feedback)")
        _signal(a0, rep, "yd", color="black", lw=0.7, ls="--", label="reference")
    a0.set_ylabel(f"{q} [{unit}]")
    a0.legend(loc="upper right", fontsize=8)
    _signal(a1, rep, "e", color="tab:purple", lw=0.7)
    a1.set_ylabel(f"tracking error [{unit}]")
    _signal(a2, rep, "u", color="tab:green", lw=0.7)
    a2.set_ylabel("command [V]")
    _signal(a3, rep, "p1", color="tab:red", lw=0.7, label="P1")
    _signal(a3, rep, "p2", color="tab:orange", lw=0.7, label="P2")
    a3.set_ylabel("pressure [MPa]")
    a3.legend(loc="upper right", fontsize=8)
    a3.set_xlabel("test time [s]")
    for ax in (a0, a1, a2, a3):
        ax.grid(True, alpha=0.3)
        _marks(ax, rep)
    fig.tight_layout()
    return _png(fig)


def _cycle_plots(c: Cycles, scale: float = 1e3, unit: str = "mm") -> str:
    fig, (a0, a1) = _figure(2, 2.8)
    n = np.arange(1, c.n + 1)
    style = {"ms": 3 if c.n < 2000 else 1, "lw": 0}
    a0.plot(n, c.ref_peak * scale, "v", color="0.5", label="reference peak", **style)
    a0.plot(n, c.fb_peak * scale, "o", color="tab:blue", label="feedback peak", mfc="none", **style)
    a0.plot(n, c.ref_valley * scale, "^", color="0.5", label="reference valley", **style)
    a0.plot(n, c.fb_valley * scale, "o", color="tab:red", label="feedback valley", mfc="none", **style)
    a0.set_ylabel(f"turning point [{unit}]")
    a0.legend(loc="upper right", fontsize=8, ncol=2)
    a1.plot(n, (c.fb_peak - c.ref_peak) * scale, ".", color="tab:blue", label="peak error", **style)
    a1.plot(n, (c.fb_valley - c.ref_valley) * scale, ".", color="tab:red", label="valley error", **style)
    a1.axhline(0.0, color="0.3", lw=0.6)
    a1.set_ylabel(f"feedback - reference [{unit}]")
    a1.set_xlabel("cycle")
    a1.legend(loc="upper right", fontsize=8)
    for ax in (a0, a1):
        ax.grid(True, alpha=0.3)
    fig.tight_layout()
    return _png(fig)


def _cycles_table(n: int, head: list[str], row: Callable[[int], list[Any]]) -> str:
    """A table of ``n`` cycles, ``row(i)`` the i-th's cells (every column numeric): over :data:`TABLE_CYCLES`,
    the first and last half of them with a row of ellipses between and a note saying so."""
    idx = list(range(n))
    note = ""
    if n > TABLE_CYCLES:
        half = TABLE_CYCLES // 2
        idx = idx[:half] + idx[-half:]
        note = f"<p class='note'>{n} cycles: the first and last {half} are listed; the plot above shows every one."
    rows = [row(i) for i in idx]
    if len(idx) < n:
        rows.insert(len(idx) // 2, ["…"] * len(head))
    return _table(head, rows, numeric=set(range(len(head)))) + (note + "</p>" if note else "")


def _cycle_table(c: Cycles, scale: float = 1e3, unit: str = "mm") -> str:
    def row(i: int) -> list[Any]:
        rng_ref = c.ref_peak[i] - c.ref_valley[i]
        rng_fb = c.fb_peak[i] - c.fb_valley[i]
        ratio = 100.0 * rng_fb / rng_ref if math.isfinite(rng_ref) and rng_ref > 0 else math.nan
        return [
            i + 1,
            _num(c.t[i], ".3f"),
            _num(c.ref_peak[i] * scale),
            _num(c.fb_peak[i] * scale),
            _num((c.fb_peak[i] - c.ref_peak[i]) * scale),
            _num(c.ref_valley[i] * scale),
            _num(c.fb_valley[i] * scale),
            _num((c.fb_valley[i] - c.ref_valley[i]) * scale),
            _num(ratio, ".2f"),
        ]

    head = [
        "cycle", "t [s]", f"ref peak [{unit}]", f"fb peak [{unit}]", f"peak err [{unit}]", f"ref valley [{unit}]",
        f"fb valley [{unit}]", f"valley err [{unit}]", "fb range / ref range [%]",
    ]  # fmt: skip
    return _cycles_table(c.n, head, row)


def _acquired_plots(acq: AcquiredPeaks, rep: Report) -> str:
    """The acquisition's peaks and valleys against the test's cycle with their targets, and their errors in % of
    the target's half-range; a program event's cycle marked."""
    fig, (a0, a1) = _figure(2, 2.8)
    sc, unit = rep.scale, rep.unit
    n = acq.cycle
    style = {"ms": 3 if acq.n < 2000 else 1, "lw": 0}
    a0.plot(n, acq.target_peak * sc, "-", color="black", lw=1.0, label="target peak")
    a0.plot(n, acq.target_valley * sc, "--", color="black", lw=1.0, label="target valley")
    a0.plot(n, acq.peak * sc, "o", color="tab:blue", label="feedback peak", **style)
    a0.plot(n, acq.valley * sc, "o", color="tab:red", label="feedback valley", **style)
    a0.set_ylabel(f"{rep.quantity} [{unit}]")
    a0.legend(loc="center right", fontsize=8, ncol=2)  # between the peaks and the valleys
    pe, ve = acq.errors_pct()
    a1.plot(n, pe, ".", color="tab:blue", label="peak error", **style)
    a1.plot(n, ve, ".", color="tab:red", label="valley error", **style)
    a1.axhline(0.0, color="0.3", lw=0.6)
    a1.set_ylabel("feedback - target [% of amplitude]")
    a1.set_xlabel("cycle (the test's count)")
    a1.legend(loc="upper right", fontsize=8)
    for ax in (a0, a1):
        ax.grid(True, alpha=0.3)
        for ev in rep.program_events:
            if ev.source == "program":
                ax.axvline(ev.cycle, color=EVENT_COLOUR, lw=1.6)
    fig.tight_layout()
    return _png(fig)


def _acquired_table(acq: AcquiredPeaks, rep: Report) -> str:
    sc, unit = rep.scale, rep.unit
    pe, ve = acq.errors_pct()

    def row(i: int) -> list[Any]:
        return [
            int(acq.cycle[i]), int(acq.segment[i]), _num(acq.target_peak[i] * sc), _num(acq.peak[i] * sc),
            _num(pe[i], ".3f"), _num(acq.target_valley[i] * sc), _num(acq.valley[i] * sc), _num(ve[i], ".3f"),
        ]  # fmt: skip

    head = [
        "cycle", "segment", f"target peak [{unit}]", f"peak [{unit}]", "peak err [%]", f"target valley [{unit}]",
        f"valley [{unit}]", "valley err [%]",
    ]  # fmt: skip
    return _cycles_table(acq.n, head, row)


def _acquired(rep: Report) -> str:
    acq = rep.acquired
    if acq is None:
        return ""
    head = (
        "<h3>The run's peak/valley table (acquisition)</h3><p>Each measured cycle's peak and valley of the "
        f"{rep.quantity} as the run's acquisition tabled them, against their segment's targets (the program's: "
        "a sine's offset plus and minus its amplitude); errors in % of the amplitude. "
        "<span style='color:#bcbd22'>Olive lines</span>: a program event's cycle.</p>"
    )
    if not acq.n:
        return head + "<p>No cycle measured.</p>"
    return head + _acquired_plots(acq, rep) + _acquired_table(acq, rep)


def _program_events(rep: Report) -> str:
    if not rep.program_events_recorded:
        return "<p>No events table recorded with the run (a record of before events were archived).</p>"
    if not rep.program_events:
        return "<p>No program event fired and no detector tripped in the run.</p>"
    rows = [
        [_num(ev.t, ".3f"), ev.cycle, ev.segment or "–", ev.segment_cycle if ev.source == "program" else "–",
         rep.runs[ev.run].stem, ev.source, ev.name or "–", ev.condition, ev.action, ev.reason]
        for ev in rep.program_events
    ]  # fmt: skip
    more = rep.program_events_dropped
    note = f"<p class='note'>{more} more events not listed.</p>" if more else ""
    head = ["test time [s]", "cycle (test)", "segment", "segment cycles measured", "run", "source", "name",
            "condition", "action", "reason"]  # fmt: skip
    classes = ["ev-program" if ev.source == "program" else "ev-detector" for ev in rep.program_events]
    key = (
        "<p class='note'>Each program event that fired (olive, as its line in the plots) and each [[detectors]] "
        "trip and clear (red), from the runs' events tables; the cycle is the test's count when it fired.</p>"
    )
    return key + _table(head, rows, numeric={0, 1, 2, 3}, classes=classes) + note


def _segment_rows(segments: Any, prefix: str = "") -> list[list[str]]:
    rows: list[list[str]] = []
    if not isinstance(segments, list):
        return [[prefix or "-", "?", f"not a list of segments: {type(segments).__name__}"]]
    for i, s in enumerate(segments[:1000], 1):
        label = f"{prefix}{i}"
        if not isinstance(s, dict):
            rows.append([label, "?", type(s).__name__])
            continue
        keys = ", ".join(f"{k} = {_short(v)}" for k, v in s.items() if k not in ("type", "segments"))
        rows.append([label, _short(s.get("type", "?")), keys])
        if "segments" in s:
            rows.extend(_segment_rows(s["segments"], label + "."))
    return rows


def _short(v: Any) -> str:
    text = repr(v) if not isinstance(v, str) else v
    return text if len(text) <= 200 else text[:200] + "…"


def _program(rep: Report) -> str:
    out = []
    for k, (stem, table, text) in enumerate(rep.programs):
        if k and text == rep.programs[0][2]:
            continue  # the same program file in every run of the test: shown once
        run = rep.runs[k]
        if table is None:
            out.append(
                f"<p>Program <b>{_e(run.doc['program'])}</b>: its file was not recorded with the run "
                f"({_e(stem)}): the config's own reference, or a program not read from a file.</p>"
            )
            continue
        head = table.get("program", {})
        meta = [[k2, _short(v)] for k2, v in head.items()] if isinstance(head, dict) else []
        out.append(f"<p>Program file of {_e(stem)}:</p>")
        if meta:
            out.append(_table(["key", "value"], meta))
        out.append(_table(["segment", "type", "keys"], _segment_rows(table.get("segments", []))))
        out.append(f"<details><summary>the program file as recorded</summary><pre>{_e(text)}</pre></details>")
    return "".join(out)


def _digests(rep: Report) -> str:
    rows = []
    drives = []
    for r in rep.runs:
        d = r.doc
        rows.append([r.stem, "config", d["config"], d["config_sha256"] or "none"])
        rows.append([r.stem, "program", d["program_source"], d["program_sha256"] or "none (not read from a file)"])
        for f in d["drive_files"]:
            copy = f.get("file", "") or f.get("not_copied", "")
            drives.append([r.stem, f.get("source", ""), f.get("sha256", ""), copy])
    out = [_table(["run", "what", "file", "sha256"], rows)]
    if drives:
        out.append("<p>Drive files:</p>" + _table(["run", "source", "sha256", "copy (or why not copied)"], drives))
    cal = [(r.stem, c) for r in rep.runs for c in r.calibrations]
    out.append("<h3>Transducer calibrations</h3>")
    if cal:
        keys = sorted({k for _, c in cal for k in c})
        out.append(_table(["run", *keys], [[s, *(c.get(k, "") for k in keys)] for s, c in cal]))
    else:
        out.append("<p>none recorded.</p>")
    return "".join(out)


def _events(rep: Report) -> str:
    if not rep.events_recorded:
        return "<p>No telemetry rows recorded with the run: no events.</p>"
    rows = [[_num(ev.t, ".3f"), ev.cycle, rep.runs[ev.run].stem, ev.what] for ev in rep.events]
    note = f"<p class='note'>{rep.events_dropped} more events not listed.</p>" if rep.events_dropped else ""
    return _table(["test time [s]", "loop cycle", "run", "event"], rows, numeric={0, 1}) + note


def _counted(counters: dict[str, int]) -> str:
    """A run's share of its test's count: ``from -> to`` (– for a record without counters)."""
    if "total_cycles" not in counters:
        return "–"
    return f"{counters.get('cycles_start', 0)} → {counters['total_cycles']}"


def render(rep: Report) -> str:
    """The page."""
    first, last = rep.runs[0].doc, rep.runs[-1].doc
    n = max(rep.rows, 1)
    title = f"hild run report: {first['rig']} / {first['program']} / {first['start_utc']}"
    outcome = last["outcome"]
    cls = "outcome-done" if outcome == "done" else "outcome-bad"
    summary = [
        ["rig", first["rig"]],
        ["program", first["program"]],
        ["runs", ", ".join(r.stem for r in rep.runs)],
        ["start / end (UTC)", f"{first['start_utc']} / {last['end_utc']}"],
        ["controlled time", f"{rep.duration_s:.3f} s"],
        ["controlled rows", f"{rep.rows}"],
        ["controlled quantity", f"{rep.quantity} [{rep.unit}]"],
        ["rows lost", f"{sum(r.doc['rows_lost'] for r in rep.runs)}"],
        ["cycles (reference)", f"{rep.cycles.n}"],
    ]
    if rep.test_id:  # the test's own count, over its resumed runs (the records' counters)
        summary.insert(2, ["test", f"{rep.test_id} ({len(rep.runs)} run(s))"])
        summary.append(["cycles counted (test)", f"{rep.test_cycles} of {rep.programmed_cycles} programmed"])
    per_run = [
        [r.stem, r.doc["outcome"], r.doc["reason"], r.doc["start_cycle"], r.doc["end_cycle"], r.doc["rows"],
         r.doc["rows_lost"], _counted(r.doc["counters"])]
        for r in rep.runs
    ]  # fmt: skip
    sc, unit = rep.scale, rep.unit
    err = [
        [f"mean |e| [{unit}]", _num(rep.error_abs_sum / n * sc)],
        [f"max |e| [{unit}]", _num(rep.error_max * sc)],
        [f"RMS e [{unit}]", _num(math.sqrt(rep.error_sq_sum / n) * sc)],
    ]
    err_runs = [
        [r.stem, pr["rows"], _num(pr["mean"] * sc), _num(pr["max"] * sc), _num(pr["rms"] * sc)]
        for r, pr in zip(rep.runs, rep.per_run, strict=True)
    ]
    b = rep.signals["y"].buckets
    decimation = (
        f"{rep.rows} rows drawn as the minimum and maximum of each of {b} buckets of about {rep.rows / b:.0f} "
        "consecutive rows (every peak kept)."
        if rep.decimated
        else f"all {rep.rows} rows drawn."
    )
    marks = " Grey dashed lines: the boundaries between runs." if rep.boundaries else ""
    if any(ev.fault for ev in rep.events):
        marks += " Red lines: a fault latched."
    if any(ev.source == "program" for ev in rep.program_events):
        marks += " Olive lines: a program event (its mark, hold, stop, end or jump)."
    cycles = rep.cycles
    pv = (
        f"<p>Turning points of the reference and of the feedback ({rep.quantity}) with a hysteresis of "
        f"{rep.hysteresis * sc:.4g} {unit}; a cycle is a reference peak and the valley after it, each matched with "
        "the feedback's turning point of the same kind nearest in time within the reference's half-cycles "
        "around it (– where the feedback had none). "
        + ("These are computed here" if rep.acquired is not None else "No peak/valley table was recorded with the "
           "run: these are computed")
        + f" from its {rep.quantity} and reference.</p>"
    )
    if rep.turning_dropped:
        pv += f"<p class='note'>{rep.turning_dropped} turning points past the bound were not kept.</p>"
    pv += (_cycle_plots(cycles, sc, unit) + _cycle_table(cycles, sc, unit)) if cycles.n else "<p>No complete cycle in the run.</p>"
    made = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    parts = [
        "<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'>",
        f"<meta http-equiv='Content-Security-Policy' content=\"{_CSP}\">",
        f"<title>{_e(title)}</title><style>{_CSS}</style></head><body>",
        f"<h1>{_e(title)}</h1>",
        _table(None, summary),
        "<h2>Outcome</h2>",
        f"<p class='{cls}'>{_e(outcome)}: {_e(last['reason'])}</p>",
        _table(
            ["run", "outcome", "reason", "start cycle", "end cycle", "rows", "rows lost", "test cycles"],
            per_run,
            {3, 4, 5, 6},
        ),
        "<h2>Tracking error</h2>",
        _table(["over the test", ""], err, {1}),
        _table(["run", "rows", f"mean |e| [{unit}]", f"max |e| [{unit}]", f"RMS [{unit}]"], err_runs, {1, 2, 3, 4})
        if len(rep.runs) > 1
        else "",
        f"<h2>{rep.quantity.capitalize()}, reference, error, command, pressures</h2>",
        f"<p class='note'>{_e(decimation)}{_e(marks)}</p>",
        _time_plots(rep),
        "<h2>Peaks and valleys per cycle</h2>",
        _acquired(rep),
        "<h3>Reference against feedback</h3>" if rep.acquired is not None else "",
        pv,
        "<h2>Program events and marks</h2>",
        _program_events(rep),
        "<h2>Events</h2>",
        _events(rep),
        "<h2>Program</h2>",
        _program(rep),
        "<h2>Digests</h2>",
        _digests(rep),
        f"<p class='note'>hild {_e(__version__)}, report made {_e(made)}.</p>",
        "</body></html>\n",
    ]
    return "".join(parts)


def write_atomic(path: Path, data: bytes) -> None:
    """``data`` to a temporary file beside ``path``, then renamed onto it: never half a report."""
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=str(path.parent or Path(".")))
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        umask = os.umask(0o022)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # as a file the command opened itself would be, not mkstemp's 0600
        os.replace(tmp, path)
    finally:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)


def chromium() -> str | None:
    """The headless Chromium a PDF is printed with, if installed."""
    for name in ("chromium", "chromium-browser", "google-chrome"):
        found = shutil.which(name)
        if found:
            return found
    return None


def print_pdf(page: str, out: Path, timeout_s: float = PDF_TIMEOUT_S) -> None:
    """Print ``page`` to the PDF ``out`` with headless Chromium (its own profile in a temporary directory, ended
    by its handle on a timeout); :class:`OutputError` if it fails."""
    exe = chromium()
    if exe is None:
        raise OutputError(f"--pdf {out}: needs Chromium (Debian's chromium package); not found on PATH")
    with tempfile.TemporaryDirectory(prefix="hild-report-") as tmp:
        src = Path(tmp) / "report.html"
        src.write_text(page, encoding="utf-8")
        pdf = Path(tmp) / "report.pdf"
        argv = [exe, "--headless", "--disable-gpu", f"--user-data-dir={tmp}/profile", "--no-pdf-header-footer",
                f"--print-to-pdf={pdf}", src.as_uri()]  # fmt: skip
        if os.geteuid() == 0:
            argv.insert(2, "--no-sandbox")  # Chromium's sandbox refuses to run as root
        # a session of its own: on a timeout its renderer and GPU processes end with it (its process group)
        proc = subprocess.Popen(
            argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, stdin=subprocess.DEVNULL, start_new_session=True
        )
        try:
            _, err = proc.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
            proc.communicate()
            raise OutputError(f"--pdf {out}: Chromium did not print the page within {timeout_s:g} s") from None
        data = pdf.read_bytes() if pdf.is_file() else b""
        if proc.returncode != 0 or not data.startswith(b"%PDF"):
            last = (err or b"").decode("utf-8", "replace").strip().splitlines()[-1:] or [""]
            raise OutputError(f"--pdf {out}: Chromium failed (exit {proc.returncode}): {last[0][:200]}")
        write_atomic(out, data)
