"""Gain design by gradient descent: the paper's case, a robust multi-scenario case, a Pareto front.

The paper (section 5.2) picks k_k = 24000 from an admissible xi = 0.0002 m and k_c = 500
from a velocity limit. Here the same trade-off is a cost of the simulated response,
  J = mean over the cavity passage of  w_F F_err^2 + w_xi xi^2 + w_v xi'^2,
minimized over (k_k, k_c) through the rollout (L-BFGS on log-gains). With
w_xi / w_F = 2.4e7 N^2/m^2 the steady-state optimum is the paper's k_k = 24000
(k_k* = (w_xi / w_F) k_FP / k_e); w_v prices the transient speed that k_c limits.
"""

from __future__ import annotations

import os
import sys
import time

import numpy as np
from _common import parser, setup, write_json


def main(argv=None):
    ap = parser(__doc__.splitlines()[0], "python sweeps/optimize_gains.py --out results/optimize --steps 20")
    from cfc_jax import AGGREGATES, MODELS

    ap.add_argument("--model", choices=tuple(MODELS), default="reduced")
    ap.add_argument("--steps", type=int, default=15, help="L-BFGS iterations per optimization")
    ap.add_argument("--w-F", type=float, default=1.0, help="weight of F_err^2 [1/N^2]")
    ap.add_argument("--w-xi", type=float, default=2.4e7, help="weight of xi^2 [1/m^2]")
    ap.add_argument("--w-v", type=float, default=1e6, help="weight of xi'^2 [s^2/m^2]")
    ap.add_argument("--t-start", type=float, default=3.5, help="cost window start [s] (the cavity begins at 4 s)")
    ap.add_argument("--t-final", type=float, default=10.0, help="horizon [s]")
    ap.add_argument("--dt", type=float, default=None, help="step [s] (default 1e-3 reduced, 1e-4 full)")
    ap.add_argument("--start", type=float, nargs=2, default=(5000.0, 100.0), help="initial k_k [N/m], k_c [kg/s]")
    ap.add_argument("--aggregate", choices=AGGREGATES, default="cvar", help="robust case aggregate")
    ap.add_argument("--n-pareto", type=int, default=8, help="weight ratios on the Pareto front (0: no front)")
    ap.add_argument("--quiet", action="store_true")
    args = ap.parse_args(argv)
    t0 = setup(args)

    import jax
    import jax.numpy as jnp
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    import cfc_jax

    dt = args.dt or (1e-3 if args.model == "reduced" else 1e-4)
    save_every = max(1, int(round(1e-3 / dt)) * 2)
    base = cfc_jax.tracking_cost(args.w_F, args.w_xi, t_start=args.t_start)

    def cost(r):
        m = r.t >= args.t_start
        speed = jnp.sum(jnp.where(m & jnp.isfinite(r.xi_dot), r.xi_dot**2, 0.0)) / jnp.maximum(jnp.sum(m.astype(r.t.dtype)), 1.0)
        return base(r) + args.w_v * speed

    p0 = cfc_jax.paper_params(k_k=args.start[0], k_c=args.start[1])
    kw = dict(model=args.model, t_final=args.t_final, dt=dt, save_every=save_every, steps=args.steps,
              progress=None if not args.quiet else False, bounds=dict(k_k=(10.0, 1e6), k_c=(1.0, 1e4)))
    summary = {"jax": jax.__version__, "model": args.model, "dt": dt, "weights": dict(w_F=args.w_F, w_xi=args.w_xi,
               w_v=args.w_v), "start": dict(k_k=args.start[0], k_c=args.start[1])}

    # 1. the paper's case
    t1 = time.perf_counter()
    res = cfc_jax.optimize_gains(p0, cost, gains=("k_k", "k_c"), **kw)
    paper = cfc_jax.paper_params()
    J = jax.jit(lambda q: cost(cfc_jax.simulate(q, args.model, t_final=args.t_final, dt=dt, save_every=save_every)))
    summary["paper_case"] = dict(gains=res.gains, loss=res.loss, loss_start=float(res.loss_history[0]),
                                 grad_norm=res.grad_norm, wall_s=time.perf_counter() - t1,
                                 loss_at_paper_gains=float(J(paper)))
    # 2. robust: cavities of 2-10 mm in environments of 500-2000 N/m
    hs, kes = np.meshgrid([-0.002, -0.005, -0.01], [500.0, 1000.0, 2000.0])
    scenarios = dict(h=hs.ravel(), k_e=kes.ravel())
    t2 = time.perf_counter()
    rob = cfc_jax.optimize_gains(p0, cost, gains=("k_k", "k_c"), scenarios=scenarios, aggregate=args.aggregate, **kw)
    summary["robust_case"] = dict(gains=rob.gains, loss=rob.loss, aggregate=args.aggregate,
                                  scenarios={k: v.tolist() for k, v in scenarios.items()},
                                  scenario_losses=rob.scenario_losses.tolist(), diverged=rob.diverged.tolist(),
                                  wall_s=time.perf_counter() - t2)
    # 3. Pareto front of the steady state in the cavity: the cavity under the tool from the
    #    start (profile "uniform"), the cost over t in [1.5, 2.5] s once the loop has settled (k_c = 50 makes
    #    it settle fast; the steady state does not depend on k_c)
    ratios = np.geomspace(1e5, 1e8, args.n_pareto)
    t3 = time.perf_counter()
    front = None
    if args.n_pareto > 0:
        front = cfc_jax.pareto_front(cfc_jax.paper_params(k_k=3000.0, k_c=50.0, profile="uniform"), ratios,
                                     gains=("k_k",), model=args.model, t_start=1.5, t_final=2.5, dt=dt,
                                     save_every=save_every, steps=args.steps)
        summary["pareto"] = dict(ratios=ratios.tolist(), k_k=front.gains["k_k"].tolist(),
                                 k_k_closed_form=(ratios * float(paper.k_FP) / float(paper.k_e)).tolist(),
                                 F_err_rms=front.F_err.tolist(), xi_rms=front.xi.tolist(),
                                 wall_s=time.perf_counter() - t3)

    # figures
    fig, axs = plt.subplots(1, 3, figsize=(15, 4), constrained_layout=True)
    for r, name in ((res, "paper case"), (rob, f"robust ({args.aggregate}, 9 scenarios)")):
        axs[0].semilogy(r.loss_history, label=name)
        axs[1].loglog(r.gain_history["k_k"], r.gain_history["k_c"], "o-", ms=3, label=name)
    axs[1].plot([24000.0], [500.0], "k*", ms=12, label="paper's choice")
    axs[0].set_xlabel("L-BFGS iteration")
    axs[0].set_ylabel("loss")
    axs[0].set_title("loss")
    axs[1].set_xlabel("$k_k$ [N/m]")
    axs[1].set_ylabel("$k_c$ [kg/s]")
    axs[1].set_title("gain trajectories")
    for ax in axs[:2]:
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
    h, ke = float(paper.h), float(paper.k_e)
    xs = np.linspace(h, 0.0, 100)
    axs[2].plot(np.abs(xs), np.abs(ke * (h - xs)), "k-", lw=1, label="Fig 7 trade-off $k_e(h - \\xi)$")
    if front is not None:
        axs[2].plot(front.xi, front.F_err, "o", label="optimized, one per $w_\\xi/w_F$")
        for x_, f_, r_ in zip(front.xi, front.F_err, ratios):
            axs[2].annotate(f"{r_:.0e}", (x_, f_), fontsize=7)
    axs[2].set_xlabel(r"$|\xi|$ RMS [m]")
    axs[2].set_ylabel(r"$|\tilde F_{en}|$ RMS [N]")
    axs[2].set_title("Pareto front (steady state in the cavity)")
    axs[2].grid(True, alpha=0.3)
    axs[2].legend(fontsize=8)
    p_opt = os.path.join(args.out, "optimization.png")
    fig.savefig(p_opt, dpi=100)
    plt.close(fig)

    before = cfc_jax.simulate(p0, args.model, t_final=args.t_final, dt=dt, save_every=save_every)
    after = cfc_jax.simulate(res.params, args.model, t_final=args.t_final, dt=dt, save_every=save_every)
    at_paper = cfc_jax.simulate(paper, args.model, t_final=args.t_final, dt=dt, save_every=save_every)
    fig, axs = plt.subplots(1, 2, figsize=(13, 4), constrained_layout=True)
    for r, lab in ((before, f"start k_k={args.start[0]:g}, k_c={args.start[1]:g}"),
                   (at_paper, "paper k_k=24000, k_c=500"),
                   (after, f"optimized k_k={res.gains['k_k']:.4g}, k_c={res.gains['k_c']:.4g}")):
        axs[0].plot(np.asarray(r.t), np.asarray(r.F_en), label=lab)
        axs[1].plot(np.asarray(r.t), np.asarray(r.xi), label=lab)
    axs[0].set_ylabel("$F_{en}$ [N]")
    axs[1].set_ylabel(r"$\xi$ [m]")
    for ax in axs:
        ax.set_xlabel("t [s]")
        ax.set_xlim(3.5, args.t_final)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(f"Response before and after ({args.model} model)")
    p_resp = os.path.join(args.out, "response.png")
    fig.savefig(p_resp, dpi=100)
    plt.close(fig)
    summary["figures"] = [p_opt, p_resp]
    summary["wall_s"] = time.perf_counter() - t0
    write_json(os.path.join(args.out, "optimize.json"), summary)

    pc, rc = summary["paper_case"], summary["robust_case"]
    print(f"optimize_gains ({args.model} model, dt = {dt:g} s, weights w_F={args.w_F:g}, w_xi={args.w_xi:g}, "
          f"w_v={args.w_v:g}):")
    print(f"  paper case: k_k = {pc['gains']['k_k']:.5g} N/m, k_c = {pc['gains']['k_c']:.5g} kg/s, "
          f"loss {pc['loss_start']:.5g} -> {pc['loss']:.5g} (paper's gains: {pc['loss_at_paper_gains']:.5g}), "
          f"|grad| {pc['grad_norm']:.2g}, {pc['wall_s']:.1f} s")
    print(f"  robust ({args.aggregate} of 9 scenarios): k_k = {rc['gains']['k_k']:.5g}, k_c = {rc['gains']['k_c']:.5g}, "
          f"loss {rc['loss']:.5g}, diverged {sum(rc['diverged'])}, {rc['wall_s']:.1f} s")
    if front is not None:
        print(f"  Pareto front ({len(ratios)} ratios at once): k_k from {front.gains['k_k'][0]:.4g} to "
              f"{front.gains['k_k'][-1]:.4g} (closed form {summary['pareto']['k_k_closed_form'][0]:.4g} to "
              f"{summary['pareto']['k_k_closed_form'][-1]:.4g}), {summary['pareto']['wall_s']:.1f} s")
    print(f"  wrote {p_opt}, {p_resp} and optimize.json to {args.out}; total {summary['wall_s']:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
