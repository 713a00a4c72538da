"""Fig 14 (section 5.2): the full nonlinear model with the reduced model's curves overlaid.

Panels a-f as the caption lists them: a) model-based control u_m = A beta + H E theta' + B,
b) friction compensation F_et, c) U_n, d) U_v, e) normal force F_en, f) normal position
c_n (with the real surface). Prints the steady state in the cavity and the largest
difference between the two models after the initial press.
"""

from __future__ import annotations

import os
import sys
import time

import numpy as np
from _common import parser, setup, write_json


def main(argv=None):
    ap = parser(__doc__.splitlines()[0], "python sweeps/fig14_full_model.py --out results/fig14 --dt 1e-4")
    ap.add_argument("--t-final", type=float, default=10.0, help="horizon [s]")
    ap.add_argument("--dt", type=float, default=1e-4, help="step of the full model [s] (the reduced one uses 1e-3)")
    args = ap.parse_args(argv)
    t0 = setup(args)

    import jax

    import cfc_jax
    from cfc_jax._plots import fig14

    p = cfc_jax.paper_params()
    every = max(1, int(round(1e-3 / args.dt)))
    full = cfc_jax.simulate(p, "full", t_final=args.t_final, dt=args.dt, save_every=every)
    red = cfc_jax.simulate(p, "reduced", t_final=args.t_final, dt=args.dt * every)
    jax.block_until_ready((full, red))
    path = os.path.join(args.out, "fig14.png")
    fig14(full, red, path=path, title="Fig 14: section 5.2, full model (solid) and reduced model (dashed)")
    t = np.asarray(full.t)
    after = t > 0.5
    # the closed form of what the full run ends in (the surface under the tool at t_final)
    tw = cfc_jax.twin(p, "full", args.t_final)
    ss = tw.steady
    out = {
        "jax": jax.__version__, "png": path, "dt_full": args.dt, "diverged": bool(full.diverged),
        "full_end": {k: float(getattr(full, k)[-1]) for k in ("xi", "F_err", "F_en")},
        "reduced_end": {k: float(getattr(red, k)[-1]) for k in ("xi", "F_err", "F_en")},
        "closed_form": {"xi": float(ss.xi), "F_err": float(ss.F_err), "F_en": float(ss.F_en),
                        "h_end": float(tw.h_end), "at_rest": bool(tw.at_rest)},
        "max_abs_difference_after_0.5s": {
            k: float(np.max(np.abs(np.asarray(getattr(full, k))[after] - np.asarray(getattr(red, k))[after])))
            for k in ("F_en", "xi", "U_n", "U_v")
        },
        "wall_s": time.perf_counter() - t0,
    }
    write_json(os.path.join(args.out, "fig14.json"), out)
    f, r = out["full_end"], out["reduced_end"]
    print(f"fig14: at t = {args.t_final:g} s full xi = {f['xi']:.6g} m, F_err = {f['F_err']:.5g} N; reduced xi = "
          f"{r['xi']:.6g} m, F_err = {r['F_err']:.5g} N; closed form {ss.xi:.6g} m, {ss.F_err:.5g} N")
    print("  largest |full - reduced| after t = 0.5 s: " + ", ".join(
        f"{k} {v:.3g}" for k, v in out["max_abs_difference_after_0.5s"].items()))
    print(f"  wrote {path} in {out['wall_s']:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
