"""Figs 5, 6, 7 from simulation: steady position and force errors over (k_e, k_k).

One sweep of the reduced model over k_e x k_k x h x k_c; each surface drawn from the
simulation beside the closed form (eqs 58-64, corrected for k_FP), with the largest
deviation and where it is. The closed form holds while contact is kept; where the cavity
is deeper than the press can follow (|F_end| < k_e |h| k_k / (k_FP k_e + k_k)) the tool
loses contact and the printed eqs 61-64 no longer apply: the region is hatched.
"""

from __future__ import annotations

import os
import sys
import time

import numpy as np
from _common import parser, setup, write_json


def main(argv=None):
    ap = parser(__doc__.splitlines()[0], "python sweeps/fig5_7_surfaces.py --out results/fig5_7 --n-ke 48 --n-kk 48")
    ap.add_argument("--n-ke", type=int, default=32, help="points along k_e (log-spaced)")
    ap.add_argument("--n-kk", type=int, default=32, help="points along k_k")
    ap.add_argument("--ke-range", type=float, nargs=2, default=(100.0, 10000.0), help="k_e range [N/m]")
    ap.add_argument("--kk-max", type=float, default=30000.0, help="largest k_k [N/m]")
    ap.add_argument("--h", type=float, nargs="+", default=(-0.005, -0.02), help="defect depths h [m]")
    ap.add_argument("--k-c", type=float, nargs="+", default=(500.0, 50.0), help="damping values k_c [kg/s]")
    ap.add_argument("--k-FP", type=float, default=1.0, help="force gain k_FP (Figs 5-7 use 1)")
    ap.add_argument("--t-final", type=float, default=10.0, help="horizon [s]; the tool rests in the cavity from 7 s")
    ap.add_argument("--chunk-size", type=int, default=None)
    ap.add_argument("--quiet", action="store_true")
    args = ap.parse_args(argv)
    t_start = setup(args)

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    import cfc_jax

    p = cfc_jax.paper_params(k_FP=args.k_FP)
    grid = dict(
        k_e=np.geomspace(*args.ke_range, args.n_ke),
        k_k=np.linspace(0.0, args.kk_max, args.n_kk),
        h=np.asarray(args.h, dtype=float),
        k_c=np.asarray(args.k_c, dtype=float),
    )
    res = cfc_jax.sweep(p, grid, model="reduced", t_final=args.t_final, chunk_size=args.chunk_size,
                        out=os.path.join(args.out, "sweep"), progress=None if not args.quiet else False)
    cf = res.closed_form
    ke, kk = grid["k_e"], grid["k_k"]
    summary = {"n_combinations": res.info["n_combinations"], "sweep_wall_s": res.info["wall_s"],
               "dt": res.info["dt"], "grid": {k: [float(v[0]), float(v[-1]), len(v)] for k, v in grid.items()},
               "jax": res.info["jax"], "dtype": res.info["dtype"], "deviation": {}}

    def largest_deviation(name, mask):
        d = np.abs(res.metrics[name] - cf[name])
        d = np.where(mask, d, -1.0)
        i = np.unravel_index(np.argmax(d), d.shape)
        where = {k: float(v[j]) for (k, v), j in zip(res.coords.items(), i)}
        return float(d[i]), where

    # when the tool enters the cavity, and whether the closed form's approach has settled by t_final
    ts = np.linspace(0.0, args.t_final, 20001)
    t_in = float(ts[np.argmax(np.asarray(cfc_jax.desired_tangential(p, ts)[0]) >= float(p.x_defect))])
    settled = 6.0 * cf["tau"] < args.t_final - t_in
    kept = cf["in_contact"]
    classes = {"contact kept, settled": kept & settled, "contact kept, not settled by t_final": kept & ~settled,
               "contact lost": ~kept}
    for name in ("xi_ss", "F_err_ss"):
        summary["deviation"][name] = {}
        for cls, mask in classes.items():
            if mask.any():
                d, w = largest_deviation(name, mask)
                summary["deviation"][name][cls] = {"max_abs": d, "at": w, "n": int(mask.sum())}

    K, E = np.meshgrid(kk, ke)  # arrays indexed [k_e, k_k]
    figs = []
    for ih, h in enumerate(grid["h"]):
        for ic, k_c in enumerate(grid["k_c"]):
            tag = f"h={h:g}_kc={k_c:g}"
            for fig_no, name, label, unit in (("5", "xi_ss", r"$\xi$", "m"), ("6", "F_err_ss", r"$\tilde F_{en}$", "N")):
                sim, ana = res.metrics[name][:, :, ih, ic], cf[name][:, :, ih, ic]
                lost = ~cf["in_contact"][:, :, ih, ic]
                fig, axs = plt.subplots(1, 3, figsize=(15, 4.4), constrained_layout=True)
                vmin, vmax = np.nanmin([sim.min(), ana.min()]), np.nanmax([sim.max(), ana.max()])
                for ax, data, title in ((axs[0], sim, "simulation (reduced model)"), (axs[1], ana, "closed form")):
                    m = ax.pcolormesh(K, E, data, shading="auto", vmin=vmin, vmax=vmax, cmap="viridis")
                    if lost.any():
                        ax.contourf(K, E, lost.astype(float), levels=[0.5, 1.5], colors="none", hatches=["//"])
                        ax.contour(K, E, lost.astype(float), levels=[0.5], colors="w", linewidths=1)
                    ax.set_title(f"Fig {fig_no}: {label} [{unit}], {title}", fontsize=10)
                    fig.colorbar(m, ax=ax)
                dev = np.abs(sim - ana)
                m = axs[2].pcolormesh(K, E, dev, shading="auto", cmap="magma")
                i = np.unravel_index(np.argmax(dev), dev.shape)
                axs[2].plot(kk[i[1]], ke[i[0]], "c*", ms=14)
                axs[2].set_title(f"|simulation - closed form|, max {dev[i]:.3g} {unit} at k_k={kk[i[1]]:.4g}, "
                                 f"k_e={ke[i[0]]:.4g}", fontsize=9)
                fig.colorbar(m, ax=axs[2])
                for ax in axs:
                    ax.set_yscale("log")
                    ax.set_xlabel("$k_k$ [N/m]")
                    ax.set_ylabel("$k_e$ [N/m]")
                fig.suptitle(f"{label} in the cavity, h = {h:g} m, k_c = {k_c:g} kg/s, k_FP = {args.k_FP:g} "
                             "(hatched: contact lost)")
                path = os.path.join(args.out, f"fig{fig_no}_{tag}.png")
                fig.savefig(path, dpi=100)
                plt.close(fig)
                figs.append(path)
            # Fig 7: force error against position error, one curve per k_e, along k_k
            fig, ax = plt.subplots(figsize=(7, 5), constrained_layout=True)
            for j in np.unique(np.linspace(0, len(ke) - 1, min(6, len(ke))).astype(int)):
                line, = ax.plot(cf["xi_ss"][j, :, ih, ic], cf["F_err_ss"][j, :, ih, ic], "-", lw=1)
                ax.plot(res.xi_ss[j, :, ih, ic], res.F_err_ss[j, :, ih, ic], "o", ms=3, color=line.get_color(),
                        label=f"k_e = {ke[j]:.4g} N/m")
            ax.set_xlabel(r"$\xi$ [m]")
            ax.set_ylabel(r"$\tilde F_{en}$ [N]")
            ax.set_title(f"Fig 7: force vs position error along k_k (lines: closed form, dots: simulation)\n"
                         f"h = {h:g} m, k_c = {k_c:g} kg/s", fontsize=10)
            ax.grid(True, alpha=0.3)
            ax.legend(fontsize=8)
            path = os.path.join(args.out, f"fig7_{tag}.png")
            fig.savefig(path, dpi=100)
            plt.close(fig)
            figs.append(path)
    summary["figures"] = figs
    summary["total_wall_s"] = time.perf_counter() - t_start
    write_json(os.path.join(args.out, "summary.json"), summary)
    print(f"fig5_7_surfaces: {res.info['n_combinations']} combinations (k_e x k_k x h x k_c = "
          f"{' x '.join(str(len(v)) for v in grid.values())}), sweep {res.info['wall_s']:.2f} s"
          f"{'' if res.info['computed'] else ' (all read back from ' + os.path.join(args.out, 'sweep') + ')'}, "
          f"total {summary['total_wall_s']:.2f} s")
    for name, d in summary["deviation"].items():
        for regime, v in d.items():
            at = ", ".join(f"{k}={x:.4g}" for k, x in v["at"].items())
            print(f"  {name:8s} {regime} ({v['n']}): largest |sim - closed form| = {v['max_abs']:.3g} at {at}")
    print(f"  wrote {len(figs)} figures and the data to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
