"""Command line: ``cfc-jax simulate`` (also ``python -m cfc_jax``).

The default job simulates section 5.2 (the Fig 14 run) with the reduced and the full
model, prints the steady state in the cavity beside the closed form and the paper's
numbers, and writes a Fig 14 plot.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="cfc-jax",
        description="Combined force control of a manipulator on a flexible surface with defects (JAX).",
        epilog="example: cfc-jax simulate --out results --t-final 10",
    )
    sub = ap.add_subparsers(dest="command")
    sim = sub.add_parser(
        "simulate",
        help="simulate section 5.2 (reduced and full model), print the steady state, plot Fig 14",
        epilog="example: cfc-jax simulate --out results --model full --dt 1e-4",
    )
    sim.add_argument("--out", default="results", help="output folder (default: results)")
    sim.add_argument("--model", choices=("both", "reduced", "full"), default="both")
    sim.add_argument("--t-final", type=float, default=10.0, help="horizon [s] (default 10)")
    sim.add_argument("--dt", type=float, default=None, help="step [s] (default: per model, within the stability bound)")
    sim.add_argument("--dtype", choices=("float64", "float32"), default="float64")
    sim.add_argument("--json", action="store_true", help="print the summary as JSON")
    return ap


def _window_mean(r, t0, t1):
    import numpy as np

    t = np.asarray(r.t)
    m = (t >= t0) & (t <= t1)
    return {k: float(np.mean(np.asarray(getattr(r, k))[m])) for k in ("xi", "F_err", "F_en")}


def simulate_cmd(args) -> int:
    import jax

    if args.dtype == "float64":
        jax.config.update("jax_enable_x64", True)
    import cfc_jax
    from cfc_jax._plots import fig14

    p = cfc_jax.paper_params()
    os.makedirs(args.out, exist_ok=True)
    models = ("reduced", "full") if args.model == "both" else (args.model,)
    runs, summary = {}, {"params": "paper_params() (section 5.2)", "dtype": args.dtype, "jax": jax.__version__}
    t_end = args.t_final
    for m in models:
        t0 = time.perf_counter()
        r = cfc_jax.simulate(p, model=m, t_final=args.t_final, dt=args.dt)
        jax.block_until_ready(r)
        wall = time.perf_counter() - t0
        runs[m] = r
        summary[m] = {
            "dt": float(r.t[1] - r.t[0]),
            "wall_s_incl_compile": round(wall, 3),
            "diverged": bool(r.diverged),
            "cavity_steady": _window_mean(r, t_end - 1.0, t_end),
            "flat_steady": _window_mean(r, 2.5, 3.5),
        }
    ss = cfc_jax.steady_state(p)
    summary["closed_form"] = {"xi": float(ss.xi), "F_err": float(ss.F_err), "F_en": float(ss.F_en), "tau": float(ss.tau)}
    summary["paper"] = {"xi": -0.0002, "F_err": -4.8, "F_en": -5.2}
    plot = os.path.join(args.out, "fig14.png")
    if "full" in runs:
        fig14(runs["full"], runs.get("reduced"), path=plot)
    else:
        fig14(runs["reduced"], None, path=plot)
    summary["plot"] = plot
    with open(os.path.join(args.out, "summary.json"), "w") as f:
        json.dump(summary, f, indent=2)
    if args.json:
        print(json.dumps(summary, indent=2))
        return 0
    print("cfc_jax: section 5.2, 5 mm cavity from c_tau = 0.28 m (t = 4 s), k_k = 24000, k_c = 500")
    print(f"steady state in the cavity (mean over t in [{t_end - 1:g}, {t_end:g}] s):")
    print(f"  {'':14s}{'xi [m]':>14s}{'F_err [N]':>12s}{'F_en [N]':>12s}")
    print(f"  {'paper (5.2)':14s}{-0.0002:>14.6f}{-4.8:>12.4f}{-5.2:>12.4f}")
    print(f"  {'closed form':14s}{float(ss.xi):>14.6f}{float(ss.F_err):>12.4f}{float(ss.F_en):>12.4f}")
    for m in models:
        s = summary[m]["cavity_steady"]
        print(f"  {m + ' model':14s}{s['xi']:>14.6f}{s['F_err']:>12.4f}{s['F_en']:>12.4f}")
    for m in models:
        s = summary[m]
        print(f"{m}: dt = {s['dt']:g} s, {s['wall_s_incl_compile']:.2f} s wall (incl. compile), diverged = {s['diverged']}")
    print(f"wrote {plot} and {os.path.join(args.out, 'summary.json')}")
    return 0


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    ap = _parser()
    if not argv or argv[0].startswith("-") and argv[0] not in ("-h", "--help"):
        argv = ["simulate", *argv]
    args = ap.parse_args(argv)
    if args.command == "simulate":
        return simulate_cmd(args)
    ap.print_help()
    return 2


if __name__ == "__main__":
    sys.exit(main())
