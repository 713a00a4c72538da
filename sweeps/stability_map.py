"""Stability map: where in (k_k, k_c) (and k_FV) the full nonlinear model stays bounded.

For a chosen k_e, one sweep of the full model over k_k x k_c x k_FV at a fixed step.
Each cell shows the simulated outcome (bounded, or diverged and when), the linear
analysis of the closed loop (a continuous-time mode in the right half plane: the loop
itself is unstable) and the step-size bound of RK4 (left of/below the line the step
dt is too large for the fastest mode: numerical, not physical, divergence).
"""

from __future__ import annotations

import os
import sys
import time

import numpy as np
from _common import parser, setup, write_json


def main(argv=None):
    ap = parser(__doc__.splitlines()[0], "python sweeps/stability_map.py --out results/stability --k-e 5000")
    ap.add_argument("--k-e", type=float, default=1000.0, help="environment stiffness [N/m]")
    ap.add_argument("--n", type=int, default=12, help="points along k_k and along k_c (log-spaced)")
    ap.add_argument("--kk-range", type=float, nargs=2, default=(1e2, 1e6), help="k_k range [N/m]")
    ap.add_argument("--kc-range", type=float, nargs=2, default=(1.0, 1e4), help="k_c range [kg/s]")
    ap.add_argument("--k-FV", type=float, nargs="+", default=(0.001, 0.01, 0.1), help="k_FV values [s]")
    ap.add_argument("--t-final", type=float, default=5.0, help="horizon [s] (the cavity starts at 4 s)")
    ap.add_argument("--dt", type=float, default=1e-4, help="fixed step [s]")
    ap.add_argument("--quiet", action="store_true")
    args = ap.parse_args(argv)
    t0 = setup(args)

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    import cfc_jax

    p = cfc_jax.paper_params(k_e=args.k_e)
    grid = dict(k_k=np.geomspace(*args.kk_range, args.n), k_c=np.geomspace(*args.kc_range, args.n),
                k_FV=np.asarray(args.k_FV, dtype=float))
    # the map's point is to show where a fixed step diverges: flag, do not refuse
    res = cfc_jax.sweep(p, grid, model="full", t_final=args.t_final, dt=args.dt, check_stability=False,
                        out=os.path.join(args.out, "sweep"), progress=None if not args.quiet else False)
    shape = res.shape
    re_max = np.empty(shape)
    dt_max = np.empty(shape)
    for idx in np.ndindex(shape):
        q = p.replace(**{k: float(v[i]) for (k, v), i in zip(res.coords.items(), idx)})
        re_max[idx] = max(m[0].real for m in cfc_jax.modes(q, "full", args.t_final))
        dt_max[idx] = cfc_jax.max_stable_dt(q, "full", "rk4", args.t_final)[0]
    kk, kc = grid["k_k"], grid["k_c"]
    KC, KK = np.meshgrid(kc, kk)
    fig, axs = plt.subplots(1, len(grid["k_FV"]), figsize=(5.2 * len(grid["k_FV"]), 4.6), constrained_layout=True,
                            squeeze=False)
    rows = []
    for j, kfv in enumerate(grid["k_FV"]):
        ax = axs[0, j]
        div = res.diverged[:, :, j]
        tdiv = np.where(div, res.t_diverged[:, :, j], np.nan)
        ax.pcolormesh(KC, KK, div.astype(float), shading="auto", cmap="RdYlGn_r", vmin=0, vmax=1.6)
        for (a, b), d in np.ndenumerate(div):
            if d:
                ax.text(kc[b], kk[a], f"{tdiv[a, b]:.2g}", ha="center", va="center", fontsize=6)
        ax.contour(KC, KK, dt_max[:, :, j], levels=[args.dt], colors="b", linewidths=1.5)
        unstable = re_max[:, :, j] > 1e-9
        if unstable.any():
            ax.contourf(KC, KK, unstable.astype(float), levels=[0.5, 1.5], colors="none", hatches=["xx"])
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("$k_c$ [kg/s]")
        ax.set_ylabel("$k_k$ [N/m]")
        ax.set_title(f"k_FV = {kfv:g} s: red diverged (label: when [s])\nblue: RK4 bound = dt, "
                     "hatched: linear loop unstable", fontsize=9)
        rows.append({"k_FV": float(kfv), "diverged": int(div.sum()), "linear_unstable": int(unstable.sum()),
                     "beyond_dt_bound": int((dt_max[:, :, j] < args.dt).sum()),
                     "diverged_within_dt_bound": int((div & (dt_max[:, :, j] >= args.dt)).sum()),
                     "cells": int(div.size)})
    fig.suptitle(f"Full model, k_e = {args.k_e:g} N/m, dt = {args.dt:g} s, {args.t_final:g} s of the section 5.2 path")
    path = os.path.join(args.out, f"stability_ke={args.k_e:g}.png")
    fig.savefig(path, dpi=100)
    plt.close(fig)
    summary = {"png": path, "k_e": args.k_e, "dt": args.dt, "n_combinations": res.info["n_combinations"],
               "sweep_wall_s": res.info["wall_s"], "by_k_FV": rows, "wall_s": time.perf_counter() - t0}
    write_json(os.path.join(args.out, "stability.json"), summary)
    print(f"stability_map: k_e = {args.k_e:g} N/m, {res.info['n_combinations']} combinations, "
          f"sweep {res.info['wall_s']:.1f} s")
    for r in rows:
        print(f"  k_FV = {r['k_FV']:g}: {r['diverged']}/{r['cells']} diverged, {r['beyond_dt_bound']} beyond the RK4 "
              f"bound, {r['linear_unstable']} linearly unstable, {r['diverged_within_dt_bound']} diverged inside the bound")
    print(f"  wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
