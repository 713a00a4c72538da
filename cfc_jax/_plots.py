"""Figures of a rollout in the layout of the paper's Fig 14 (matplotlib, no display needed)."""

from __future__ import annotations

import numpy as np
from matplotlib.figure import Figure

from ._io import atomic_write

# A bare Figure (no pyplot): drawing here never switches the caller's backend (a
# notebook keeps its own) and needs no display; Figure.savefig renders with Agg.


def _robust_ylim(ax, t, y, t_skip=0.3):
    # The press at t = 0 spikes some signals by 100x; scale to what follows it.
    if y is None or t[-1] <= 2 * t_skip:
        return
    tail = np.asarray(y)[t > t_skip]
    lo, hi = np.nanmin(tail), np.nanmax(tail)
    if np.isfinite(lo) and np.isfinite(hi):
        pad = 0.1 * max(hi - lo, 1e-9)
        ax.set_ylim(lo - pad, hi + pad)


def fig14(full, reduced=None, path=None, title="Section 5.2: combined force control"):
    """Panels a-f of Fig 14 from a full-model ``Rollout``, with the reduced model's
    curves overlaid (dashed) where given. Writes ``path`` (PNG) if given; returns the figure."""
    fig = Figure(figsize=(11, 10), layout="constrained")
    axes = fig.subplots(3, 2, sharex=True)
    t = np.asarray(full.t)
    panels = [
        ("a) model-based control $u_m$ [N]", lambda r: r.u_m, ["$u_{m1}$", "$u_{m2}$"]),
        ("b) friction compensation $F_{et}$ [N]", lambda r: r.F_et, None),
        ("c) strategy 1: $U_n$ [N]", lambda r: r.U_n, None),
        ("d) strategy 2: $U_v$ [N]", lambda r: r.U_v, None),
        ("e) normal force $F_{en}$ [N]", lambda r: r.F_en, None),
        ("f) normal position $c_n$ [m]", lambda r: r.c_n, None),
    ]
    for ax, (label, get, names) in zip(axes.flat, panels):
        y = get(full)
        if y is not None:
            y = np.asarray(y)
            if y.ndim == 2:
                for k in range(y.shape[1]):
                    ax.plot(t, y[:, k], label=f"full {names[k]}")
            else:
                ax.plot(t, y, label="full model")
        if reduced is not None:
            yr = get(reduced)
            if yr is not None and np.ndim(yr) == 1:
                ax.plot(np.asarray(reduced.t), np.asarray(yr), "--", label="reduced model")
        if label.startswith("f)"):
            ax.plot(t, np.asarray(full.surface), ":", color="k", label="real surface")
            y = np.concatenate([np.asarray(y), np.asarray(full.surface)])
            t = np.concatenate([t, t])
        _robust_ylim(ax, t, y)
        t = np.asarray(full.t)
        ax.set_title(label, loc="left", fontsize=10)
        ax.grid(True, alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=8)
    for ax in axes[-1]:
        ax.set_xlabel("t [s]")
    fig.suptitle(title)
    if path is not None:
        atomic_write(path, lambda f: fig.savefig(f, format="png", dpi=110))
    return fig
