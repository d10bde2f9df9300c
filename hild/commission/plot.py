"""The identification figure: measured against simulated position and load pressure, command, misfit."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from hild.commission.recording import Recording

if TYPE_CHECKING:
    from matplotlib.axes import Axes

    from hild.commission.identify import Identification


def _segments(ax: Axes, t: np.ndarray, x: np.ndarray, **style: Any) -> None:
    """Plot each segment as its own line (no line across segment boundaries)."""
    label = style.pop("label", None)
    for i in range(t.shape[0]):
        ax.plot(t[i], x[i], label=label if i == 0 else None, **style)


def plot_identification(ident: Identification, rec: Recording, path: str | Path, title: str = "") -> None:
    """Write the PNG: four panels sharing the time axis."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    r = ident.response
    fig, axes = plt.subplots(4, 1, figsize=(12, 12), sharex=True)
    fit = ident.fit.get(ident.method, {})
    axes[0].plot(rec.t, rec.y * 1e3, color="0.6", lw=0.8, label="measured")
    _segments(axes[0], r.t, r.y_sim * 1e3, color="tab:blue", lw=1.0, label="model (1 segment per start)")
    axes[0].set_ylabel("position [mm]")
    axes[0].set_title(f"position: nrmse {fit.get('nrmse_y', float('nan')):.3f}", fontsize=9, loc="right")
    axes[1].plot(rec.t, rec.p_l / 1e6, color="0.6", lw=0.8, label="measured")
    _segments(axes[1], r.t, r.p_l_sim / 1e6, color="tab:red", lw=1.0, label="model")
    axes[1].set_ylabel("load pressure [MPa]")
    axes[1].set_title(f"load pressure: nrmse {fit.get('nrmse_p_l', float('nan')):.3f}", fontsize=9, loc="right")
    axes[2].plot(rec.t, rec.u, color="tab:green", lw=0.6)
    axes[2].set_ylabel("command [V]")
    _segments(axes[3], r.t, (r.y_sim - r.y) * 1e3, color="tab:blue", lw=0.6, label="position [mm]")
    ax2 = axes[3].twinx()
    _segments(ax2, r.t, (r.p_l_sim - r.p_l) / 1e6, color="tab:red", lw=0.6, alpha=0.6, label="load pressure [MPa]")
    axes[3].set_ylabel("model - measured [mm]")
    ax2.set_ylabel("model - measured [MPa]")
    axes[3].set_xlabel("t [s]")
    for ax in axes[:2]:
        ax.legend(loc="upper right", fontsize=8)
    for ax in axes:
        ax.grid(True, alpha=0.3)
    fig.suptitle(title or f"identification of {ident.source} ({ident.method})")
    fig.tight_layout()
    fig.savefig(str(path), dpi=110)
    plt.close(fig)
