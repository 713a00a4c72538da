"""Figs 10, 11, 12 (section 5.1): the case studies of the reduced (linear) model.

Fig 10: k_c = 50 and several k_k; Fig 11: k_k = 500 and several k_c; Fig 12: a 5 cm
cavity (h = -0.05 m) and several k_k, where contact is lost. Panels as the captions
list them: a) normal force F_en, b) normal position c_n (with the real surface and the
target c_n_nom + xi_0), c) U_n of strategy 1, d) U_v of strategy 2. Each family is one
vmapped run; the closed-form steady state in the cavity is marked on the right edge.
"""

from __future__ import annotations

import os
import sys
import time

import numpy as np
from _common import parser, setup, write_json

FIGURES = {
    "fig10": dict(field="k_k", values=(0.0, 500.0, 5000.0), fixed=dict(k_c=50.0), what="k_c = 50 kg/s"),
    "fig11": dict(field="k_c", values=(10.0, 50.0, 250.0), fixed=dict(k_k=500.0), what="k_k = 500 N/m"),
    "fig12": dict(field="k_k", values=(0.0, 500.0, 5000.0), fixed=dict(k_c=50.0, h=-0.05), what="h = -0.05 m (5 cm cavity)"),
}


def main(argv=None):
    ap = parser(__doc__.splitlines()[0], "python sweeps/fig10_12_case_studies.py --out results/case_studies")
    ap.add_argument("--t-final", type=float, default=10.0, help="horizon [s]")
    ap.add_argument("--dt", type=float, default=1e-3, help="step [s]")
    args = ap.parse_args(argv)
    t0 = setup(args)

    import jax
    import jax.numpy as jnp
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    import cfc_jax

    summary = {"jax": jax.__version__, "figures": {}}
    for name, spec in FIGURES.items():
        p = cfc_jax.case_study_params(**spec["fixed"])
        values = jnp.asarray(spec["values"], dtype=jnp.result_type(float))
        for v in spec["values"]:  # validation and the step-size bound, per member
            cfc_jax.simulate(p.replace(**{spec["field"]: v}), t_final=0.01, dt=args.dt)
        runs = jax.vmap(lambda v: cfc_jax.simulate(p.replace(**{spec["field"]: v}), t_final=args.t_final, dt=args.dt,
                                                   save_every=5))(values)
        fig, axs = plt.subplots(2, 2, figsize=(12, 8), sharex=True, constrained_layout=True)
        panels = (("a) normal force $F_{en}$ [N]", "F_en"), ("b) normal position $c_n$ [m]", "c_n"),
                  ("c) strategy 1: $U_n = k_{FP}\\tilde F_{en} + k_{FV}\\dot{\\tilde F}_{en}$ [N]", "U_n"),
                  ("d) strategy 2: $U_v = k_k\\xi + k_c\\dot\\xi$ [N]", "U_v"))
        rows = []
        for i, v in enumerate(spec["values"]):
            q = p.replace(**{spec["field"]: v})
            ss = cfc_jax.steady_state(q)
            t = np.asarray(runs.t[i])
            for ax, (title, key) in zip(axs.flat, panels):
                line, = ax.plot(t, np.asarray(getattr(runs, key)[i]), label=f"{spec['field']} = {v:g}")
                target = {"F_en": ss.F_en, "c_n": ss.c_n}.get(key)
                if target is not None and np.isfinite(float(target)):
                    ax.plot([t[-1]], [float(target)], "<", color=line.get_color(), ms=8)
            lost = ~np.asarray(runs.in_contact[i])
            d = np.asarray(runs.c_tau[i]) >= float(p.x_defect)
            rows.append({spec["field"]: v, "F_en_end": float(runs.F_en[i][-1]), "c_n_end": float(runs.c_n[i][-1]),
                         "xi_end": float(runs.xi[i][-1]), "closed_form_F_en": float(ss.F_en),
                         "closed_form_xi": float(ss.xi), "contact_lost_fraction_in_defect": float(lost[d].mean())})
        ax = axs.flat[1]
        ax.plot(t, np.asarray(runs.surface[0]), "k:", label="real surface")
        ax.axhline(float(cfc_jax.xi_0(p)), color="gray", ls="--", lw=0.8, label=r"$c_{n,nom} + \xi_0$")
        for ax, (title, _) in zip(axs.flat, panels):
            ax.set_title(title, loc="left", fontsize=10)
            ax.grid(True, alpha=0.3)
            ax.legend(fontsize=8)
        for ax in axs[-1]:
            ax.set_xlabel("t [s]")
        fig.suptitle(f"{name[:3].capitalize()} {name[3:]}: reduced model, {spec['what']} "
                     "(triangles: closed-form steady state in the cavity)")
        path = os.path.join(args.out, f"{name}.png")
        fig.savefig(path, dpi=100)
        plt.close(fig)
        summary["figures"][name] = {"png": path, "runs": rows}
        print(f"{name}: " + "; ".join(
            f"{spec['field']}={r[spec['field']]:g}: F_en={r['F_en_end']:.3f} N (closed form {r['closed_form_F_en']:.3f}), "
            f"off contact {100 * r['contact_lost_fraction_in_defect']:.0f} % of the defect" for r in rows))
    summary["wall_s"] = time.perf_counter() - t0
    write_json(os.path.join(args.out, "case_studies.json"), summary)
    print(f"wrote {len(FIGURES)} figures to {args.out} in {summary['wall_s']:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
