"""Plain-text tables and the comparison figure of ``hild simulate``."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from hild.model.metrics import PAPER_TABLE1
from hild.model.simulate import RunResult

COLUMNS = (
    ("scenario", "scenario", "{}"),
    ("trajectory", "trajectory", "{}"),
    ("controller", "controller", "{}"),
    ("gains", "gains", "{}"),
    ("mu_mm", "mu mm", "{:.4f}"),
    ("sigma_mm", "sigma mm", "{:.4f}"),
    ("E_mm", "E mm", "{:.4f}"),
    ("max_mm", "max mm", "{:.3f}"),
    ("max_ss_mm", "max>=1s", "{:.3f}"),
    ("u_rms", "u rms V", "{:.3f}"),
    ("chatter", "chatter V", "{:.4f}"),
    ("hf_mm", "e hf mm", "{:.4f}"),
)


#: The columns of a force law's rows (errors in N).
FORCE_COLUMNS = (
    ("scenario", "scenario", "{}"),
    ("trajectory", "trajectory", "{}"),
    ("controller", "controller", "{}"),
    ("gains", "gains", "{}"),
    ("mu_N", "mu N", "{:.2f}"),
    ("sigma_N", "sigma N", "{:.2f}"),
    ("E_N", "E N", "{:.2f}"),
    ("max_N", "max N", "{:.1f}"),
    ("max_ss_N", "max>=1s N", "{:.1f}"),
    ("u_rms", "u rms V", "{:.3f}"),
    ("chatter", "chatter V", "{:.4f}"),
    ("hf_N", "e hf N", "{:.2f}"),
)


def table(rows: Sequence[Mapping[str, object]], columns: Sequence[tuple[str, str, str]] = COLUMNS) -> str:
    """Align ``rows`` (dicts) under ``columns`` (key, header, format)."""
    cells = [[h for _, h, _ in columns]]
    for r in rows:
        cells.append([_fmt(fmt, r.get(key, "")) for key, _, fmt in columns])
    widths = [max(len(c[i]) for c in cells) for i in range(len(columns))]
    lines = []
    for j, c in enumerate(cells):
        lines.append("  ".join(v.rjust(w) if j and _numeric(v) else v.ljust(w) for v, w in zip(c, widths, strict=True)))
        if j == 0:
            lines.append("  ".join("-" * w for w in widths))
    return "\n".join(line.rstrip() for line in lines)


def _fmt(fmt: str, v: Any) -> str:
    if isinstance(v, float) and not math.isfinite(v):
        return "nan" if math.isnan(v) else "inf"
    try:
        return fmt.format(v)
    except (ValueError, TypeError):
        return str(v)


def _numeric(v: str) -> bool:
    try:
        float(v)
    except ValueError:
        return False
    return True


def paper_note(rows: Sequence[Mapping[str, object]]) -> str:
    """How each sine row compares with the paper's Table 1 (mu)."""
    out = []
    for r in rows:
        if r.get("trajectory") == "sine" and r.get("controller") in PAPER_TABLE1 and math.isfinite(r["mu_mm"]):
            ref = PAPER_TABLE1[r["controller"]][0]
            verdict = "beats" if r["mu_mm"] < ref else "does not beat"
            out.append(
                f"  {r['scenario']}/{r['gains']} {r['controller']}: mu {r['mu_mm']:.4f} mm {verdict} the paper's "
                f"{ref:.4f} mm ({r['mu_mm'] / ref:.2f}x)"
            )
    return ("Against the paper's Table 1 (sine, mu):\n" + "\n".join(out)) if out else ""


def plot(runs: Sequence[RunResult], path: str | Path, title: str = "") -> None:
    """The paper's Fig. 2-5 in one figure: tracking, error, command, disturbance estimates vs the truth."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(5, 1, figsize=(11, 14), sharex=True)
    colors = {"pid": "tab:red", "backstepping": "tab:orange", "eso-bsmc": "tab:blue"}
    first = runs[0].traces
    assert first is not None
    axes[0].plot(first.t, first.yd * 1e3, "k--", lw=1.2, label="reference")
    for r in runs:
        tr = r.traces
        assert tr is not None
        c = colors.get(r.controller)
        axes[0].plot(tr.t, tr.y * 1e3, color=c, lw=0.9, label=r.controller)
        axes[1].plot(tr.t, (tr.y - tr.yd) * 1e3, color=c, lw=0.7, label=r.controller)
        axes[2].plot(tr.t, tr.u, color=c, lw=0.6, label=r.controller)
    axes[0].set_ylabel("position [mm]")
    axes[0].set_title("tracking (Fig. 2)")
    axes[1].set_ylabel("error [mm]")
    axes[1].set_title("tracking error (Fig. 3)")
    axes[2].set_ylabel("command [V]")
    axes[2].set_title("control signal (Fig. 5)")
    eso = [r for r in runs if r.controller == "eso-bsmc"]
    if eso and eso[0].traces is not None:
        tr = eso[0].traces
        axes[3].plot(tr.t, tr.d2_true, "k", lw=1.0, label="true d2")
        axes[3].plot(tr.t, tr.d2_hat, color="tab:blue", lw=0.8, label="ESO d2_hat")
        axes[4].plot(tr.t, tr.d3_true, "k", lw=1.0, label="true d3")
        axes[4].plot(tr.t, tr.d3_hat, color="tab:blue", lw=0.8, label="ESO d3_hat")
        # Keep the start-up transient from flattening the rest.
        for ax, sig in ((axes[3], tr.d2_true), (axes[4], tr.d3_true)):
            sel = tr.t >= 0.2
            lo, hi = float(sig[sel].min()), float(sig[sel].max())
            pad = 0.3 * (hi - lo + 1e-9)
            ax.set_ylim(lo - pad, hi + pad)
    axes[3].set_ylabel("d2 [m/s^2]")
    axes[3].set_title("lumped disturbance d2 and its estimate (Fig. 4)")
    axes[4].set_ylabel("d3 [m/s^3]")
    axes[4].set_title("lumped disturbance d3 and its estimate (Fig. 4)")
    axes[4].set_xlabel("t [s]")
    for ax in axes:
        ax.grid(True, alpha=0.3)
        ax.legend(loc="upper right", fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
