"""The controller on a board: does the article's claim hold (sampled control, filter, noise, mismatch)?

The article's conclusion: "the control calculated at 1 kHz and the measurement performed at
10 kHz are standard solutions", so "only insignificant differences appear in practical
implementation". This script tests that claim for the article's gains (section 5.2) on the
full model:

1. Fig 14 on a board: continuous, 1 kHz control / 10 kHz sensors, and the same with
   sigma_F = 0.05 N, for the force filter this package defaults to (w_f = 2000 rad/s; the
   article gives none) and a narrower one; the largest deviation from the continuous run.
2. A map of that deviation, and of stability, over control rate x filter bandwidth, for
   three noise levels.
3. A stability map over the stiffness estimate error k_e_error x filter bandwidth: linear
   analysis (cfc_jax.modes) on a fine grid, simulation (continuous and 1 kHz) on a coarse one.
4. Gain design under noise and mismatch: optimize_gains over k_k, k_c, w_f against the
   expected cost over noise keys and k_e_error scenarios, checked on held-out keys.
"""

from __future__ import annotations

import os
import sys
import time

import numpy as np
from _common import parser, setup, write_json

# deviations are measured after the initial press (the run starts on the nominal surface with
# the full demand: a transient that depends on where the run is started, not on the board)
T_PRESS = 0.5


def _dev(a, b, t):
    """Largest |a - b| from T_PRESS on, ``inf`` where a run diverged (at any time)."""
    d = np.abs(np.asarray(a) - np.asarray(b))
    late = np.asarray(t) >= T_PRESS
    return np.where(np.isnan(d).any(axis=-1), np.inf, np.nanmax(np.where(np.isnan(d), 0, d)[..., late], axis=-1))


def fig14_board(cfc_jax, jax, jnp, args, out):
    import matplotlib.pyplot as plt

    rows = []
    fig, axes = plt.subplots(2, 2, figsize=(12, 7), sharex=True)
    p = cfc_jax.paper_params()
    kw = dict(model="full", t_final=args.t_final, dt=1e-4, save_every=10)
    w_fs = jnp.array([2000.0, args.w_f_narrow])

    def batch(q, **board):  # both filters at once (the programs of the rate map's batches)
        return jax.vmap(lambda w: cfc_jax.simulate(q.replace(w_f=w), **kw, **board))(w_fs)

    runs = (batch(p), batch(p, board=cfc_jax.Board(1e-3, 1e-4)),
            batch(p.replace(sigma_F=0.05), board=cfc_jax.Board(1e-3, 1e-4), key=jax.random.key(0)))
    for col, w_f in enumerate((2000.0, args.w_f_narrow)):
        cont, board, noisy = (jax.tree_util.tree_map(lambda v: v[col], r) for r in runs)
        t = np.asarray(cont.t)
        for r, label, style in ((cont, "continuous", "-"), (board, "1 kHz / 10 kHz", "--"),
                                (noisy, "1 kHz / 10 kHz, sigma_F = 0.05 N", ":")):
            axes[0, col].plot(t, np.asarray(r.F_en), style, label=label, lw=1)
            axes[1, col].plot(t, 1e3 * np.asarray(r.c_n), style, label=label, lw=1)
            row = {"w_f": w_f, "run": label, "diverged": bool(r.diverged),
                   "t_diverged": float(r.t_diverged) if bool(r.diverged) else None,
                   "max_dF_en_N": float(_dev(r.F_en, cont.F_en, t)), "max_dxi_m": float(_dev(r.xi, cont.xi, t)),
                   "F_err_end_N": float(r.F_err[-1])}
            rows.append(row)
        axes[1, col].plot(t, 1e3 * np.asarray(cont.surface), "k-", lw=0.6, label="surface")
        axes[0, col].set_title(f"w_f = {w_f:g} rad/s")
        axes[0, col].set_ylabel("F_en [N]")
        axes[1, col].set_ylabel("c_n [mm]")
        axes[1, col].set_xlabel("t [s]")
        axes[0, col].set_ylim(-25, 5)
        axes[1, col].set_ylim(-30, 5)
        axes[0, col].legend(fontsize=7)
    fig.suptitle("Fig 14 on a controller board (section 5.2 gains): continuous vs sampled vs noisy")
    fig.tight_layout()
    path = os.path.join(out, "fig14_board.png")
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return rows, path


def rate_map(cfc_jax, jax, jnp, args, out, p, tag, title):
    import matplotlib.pyplot as plt

    rates = np.array(args.rates, float)  # control rates [Hz]
    w_fs = np.array(args.w_fs, float)
    noises = np.array(args.noises, float)
    kw = dict(model="full", t_final=args.t_final, dt=1e-4, save_every=10)
    cont = jax.vmap(lambda w: cfc_jax.simulate(p.replace(w_f=w), **kw))(jnp.asarray(w_fs))
    dev = np.empty((len(noises), len(rates), len(w_fs)))
    for i, s in enumerate(noises):
        for j, rate in enumerate(rates):
            period = 1e-4 * max(1, round(1e4 / rate))
            q = p.replace(sigma_F=float(s))
            key = jax.random.key(1) if s > 0 else None
            r = jax.vmap(lambda w: cfc_jax.simulate(q.replace(w_f=w), board=cfc_jax.Board(period, 1e-4),
                                                    key=key, **kw))(jnp.asarray(w_fs))
            dev[i, j] = _dev(r.F_en, cont.F_en, cont.t[0])
    fig, axes = plt.subplots(1, len(noises), figsize=(4.5 * len(noises), 4), squeeze=False)
    for i, s in enumerate(noises):
        ax = axes[0, i]
        d = np.where(np.isfinite(dev[i]), dev[i], np.nan)
        im = ax.pcolormesh(np.arange(len(w_fs) + 1), np.arange(len(rates) + 1), np.log10(d), vmin=-2, vmax=1.5,
                           cmap="viridis")
        for j in range(len(rates)):
            for k in range(len(w_fs)):
                txt = "div" if not np.isfinite(dev[i, j, k]) else f"{dev[i, j, k]:.2g}"
                ax.text(k + 0.5, j + 0.5, txt, ha="center", va="center", fontsize=6,
                        color="red" if txt == "div" else "white")
        ax.set_xticks(np.arange(len(w_fs)) + 0.5, [f"{w:g}" for w in w_fs], fontsize=7, rotation=45)
        ax.set_yticks(np.arange(len(rates)) + 0.5, [f"{r / 1e3:g}" for r in rates], fontsize=7)
        ax.set_xlabel("filter bandwidth w_f [rad/s]")
        ax.set_ylabel("control rate [kHz] (sensors 10 kHz)")
        ax.set_title(f"max |F_en - continuous| [N], sigma_F = {s:g} N", fontsize=9)
    fig.colorbar(im, ax=axes[0, -1], label="log10 deviation [N]")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    path = os.path.join(out, f"rate_map_{tag}.png")
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return dict(rates_Hz=rates.tolist(), w_f=w_fs.tolist(), sigma_F=noises.tolist(),
                max_dF_en_N=np.where(np.isfinite(dev), dev, None).tolist()), path, dev


def mismatch_map(cfc_jax, jax, jnp, args, out):
    import matplotlib.pyplot as plt

    p = cfc_jax.paper_params(profile="uniform", h=-0.005)
    errs_fine = np.linspace(-0.9, 2.0, args.n_fine)
    wf_fine = np.geomspace(100.0, 4000.0, args.n_fine)

    def unstable(q):
        return max(m[0].real for m in cfc_jax.modes(q, "full", t_final=10.0)) > 0

    lin = np.array([[unstable(p.replace(k_e_error=float(e), w_f=float(w))) for w in wf_fine] for e in errs_fine])
    errs = np.linspace(-0.6, 2.0, args.n_coarse)
    wfs = np.geomspace(100.0, 4000.0, args.n_coarse)
    E, W = np.meshgrid(errs, wfs, indexing="ij")
    kw = dict(model="full", t_final=args.t_mismatch, dt=1e-4, save_every=10, check_stability=False)

    def runs(**board):
        f = jax.vmap(lambda e, w: cfc_jax.simulate(p.replace(k_e_error=e, w_f=w), **kw, **board))
        return np.asarray(f(jnp.asarray(E.ravel()), jnp.asarray(W.ravel())).diverged).reshape(E.shape)

    div_cont = runs()
    div_board = runs(board=cfc_jax.Board(1e-3, 1e-4))
    fig, ax = plt.subplots(figsize=(7, 5))
    ax.contourf(wf_fine, errs_fine, lin.astype(float), levels=[0.5, 1.5], colors=["#f4c7c3"])
    ax.contour(wf_fine, errs_fine, lin.astype(float), levels=[0.5], colors="r")
    for div, mk, label, dx in ((div_cont, "o", "continuous", 0.97), (div_board, "s", "1 kHz / 10 kHz", 1.03)):
        ax.scatter(W[~div] * dx, E[~div], marker=mk, facecolors="none", edgecolors="g", s=30, label=f"{label}: stable")
        ax.scatter(W[div] * dx, E[div], marker=mk, color="k", s=18, label=f"{label}: diverged")
    ax.set_xscale("log")
    ax.set_xlabel("filter bandwidth w_f [rad/s]")
    ax.set_ylabel("k_e_error = k_e_hat / k_e - 1")
    ax.set_title("Stability with a wrong stiffness estimate (shaded: linearly unstable, continuous)", fontsize=9)
    ax.legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    path = os.path.join(out, "mismatch_map.png")
    fig.savefig(path, dpi=110)
    plt.close(fig)
    # the underestimate each bandwidth survives, from the linear analysis (bisection)
    edges = {}
    for w in args.w_fs:
        lo, hi = -0.99, 0.0
        if unstable(p.replace(w_f=float(w))) or not unstable(p.replace(k_e_error=lo, w_f=float(w))):
            edges[f"{w:g}"] = None if unstable(p.replace(w_f=float(w))) else lo
            continue
        for _ in range(30):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if unstable(p.replace(k_e_error=mid, w_f=float(w))) else (lo, mid)
        edges[f"{w:g}"] = round(hi, 4)
    agree = float(np.mean(div_cont == np.array([[unstable(p.replace(k_e_error=float(e), w_f=float(w)))
                                                 for w in wfs] for e in errs])))
    return dict(w_f=wf_fine.tolist(), smallest_stable_k_e_error=edges, coarse_k_e_error=errs.tolist(),
                coarse_w_f=wfs.tolist(), diverged_continuous=div_cont.tolist(), diverged_1kHz=div_board.tolist(),
                linear_vs_simulation_agreement=agree), path


def design(cfc_jax, jax, jnp, args, out):
    # a short run that reaches the cavity: the tool starts at once, 5 mm before the defect
    p = cfc_jax.paper_params(w_f=500.0, sigma_F=0.05, t_c1=0.0, x_defect=0.225)
    cost = cfc_jax.tracking_cost(w_F=1.0, w_xi=1e4)
    # the stiffness known to +-20 %; designing on the +-10 % set left an optimum that 1 in 48
    # held-out noisy runs (16 in 48 with 4 design keys) drove into divergence at -10 %
    scen = {"k_e_error": np.array(args.k_e_errors, float)}
    board = dict(board=cfc_jax.Board(1e-3, 1e-4))
    keys = jax.random.split(jax.random.key(0), args.n_keys)
    res = cfc_jax.optimize_gains(p, cost, gains=("k_k", "k_c", "w_f"), model="full", scenarios=scen,
                                 steps=args.opt_steps, t_final=args.t_design, save_every=10, keys=keys,
                                 progress=False, **board)
    held = jax.random.split(jax.random.key(12345), args.n_held)
    kw = dict(model="full", t_final=args.t_design, dt=1e-4, save_every=10, **board)

    def expected(q):
        costs = []
        for e in scen["k_e_error"]:
            qq = q.replace(k_e_error=float(e))
            r = jax.vmap(lambda k: cfc_jax.simulate(qq, key=k, **kw))(held)
            c = np.asarray(jax.vmap(cost)(r))
            costs.append(np.where(np.asarray(r.diverged), np.inf, c))
        c = np.concatenate(costs)
        ok = c[np.isfinite(c)]
        se = float(np.std(ok, ddof=1) / np.sqrt(ok.size)) if ok.size > 1 else float("nan")
        return float(np.mean(c)), se, int((~np.isfinite(c)).sum())

    base = expected(p)
    best = expected(res.params)
    paper = expected(p.replace(w_f=2000.0))
    return dict(start=dict(k_k=24000.0, k_c=500.0, w_f=500.0), gains=res.gains, loss_history=res.loss_history.tolist(),
                held_out_keys=args.n_held, held_out_cost_start=base, held_out_cost_optimum=best,
                held_out_cost_paper_w_f_2000=paper, beats_start=best[0] < base[0] and best[2] == 0,
                steps=args.opt_steps, k_e_error_scenarios=list(args.k_e_errors), n_keys=args.n_keys,
                wall_s=res.wall_s)


def main(argv=None):
    ap = parser(__doc__.splitlines()[0], "python sweeps/controller_board.py --out results/board")
    ap.add_argument("--t-final", type=float, default=6.0, help="horizon of the Fig 14 runs and the rate map [s]")
    ap.add_argument("--rates", type=float, nargs="+", default=[10000, 5000, 2000, 1000, 500], help="control rates [Hz]")
    ap.add_argument("--w-fs", type=float, nargs="+", default=[100, 200, 350, 500, 700, 1000, 1400, 2000, 2800],
                    help="filter bandwidths of the rate map [rad/s]")
    ap.add_argument("--noises", type=float, nargs="+", default=[0.0, 0.05, 0.2], help="sigma_F levels [N]")
    ap.add_argument("--w-f-narrow", type=float, default=500.0, help="the narrower filter of the Fig 14 panel [rad/s]")
    ap.add_argument("--n-fine", type=int, default=40, help="linear-analysis grid per axis of the mismatch map")
    ap.add_argument("--n-coarse", type=int, default=7, help="simulated grid per axis of the mismatch map")
    ap.add_argument("--t-mismatch", type=float, default=2.0, help="horizon of the mismatch runs [s]")
    ap.add_argument("--opt-steps", type=int, default=6, help="optimizer steps of the gain design (0: skip it)")
    ap.add_argument("--n-keys", type=int, default=8, help="noise keys the design averages over")
    ap.add_argument("--k-e-errors", type=float, nargs="+", default=[-0.2, 0.0, 0.2],
                    help="stiffness-estimate scenarios of the design")
    ap.add_argument("--n-held", type=int, default=16, help="held-out keys of the check")
    ap.add_argument("--t-design", type=float, default=1.0, help="horizon of the design runs [s]")
    ap.add_argument("--quiet", action="store_true", help="no progress lines")
    args = ap.parse_args(argv)
    t0 = setup(args)

    import jax
    import jax.numpy as jnp

    import cfc_jax

    def say(msg):
        if not args.quiet:
            print(f"[board] {msg} ({time.perf_counter() - t0:.0f} s)", file=sys.stderr, flush=True)

    say("Fig 14 on a board")
    rows, p14 = fig14_board(cfc_jax, jax, jnp, args, args.out)
    say("deviation maps over control rate x filter bandwidth x noise")
    paper = cfc_jax.paper_params()
    rmap, prate, dev = rate_map(cfc_jax, jax, jnp, args, args.out, paper, "paper",
                                "section 5.2 gains (tangential k_V = 1: damping ratio 0.07)")
    k_V = 2.0 * float(np.sqrt(float(paper.k_P)))
    rmap_d, prate_d, dev_d = rate_map(cfc_jax, jax, jnp, args, args.out, paper.replace(k_V=k_V), "damped",
                                      f"section 5.2 force gains, tangential loop critically damped (k_V = {k_V:.3g} 1/s)")
    say("stability map over k_e_error x filter bandwidth")
    mmap, pmis = mismatch_map(cfc_jax, jax, jnp, args, args.out)
    des = None
    if args.opt_steps > 0:
        say("gain design under noise and mismatch")
        des = design(cfc_jax, jax, jnp, args, args.out)

    # the verdict: at 1 kHz / 10 kHz, noiseless, which bandwidths keep the deviation within
    # 1 % of |F_end| (0.1 N): "insignificant", fixed before looking at the maps
    rates, w_fs = rmap["rates_Hz"], rmap["w_f"]
    j1k = rates.index(1000.0) if 1000.0 in rates else None
    band = 0.01 * abs(float(paper.F_end))

    def at_1k(d, pred):
        return [w for k, w in enumerate(w_fs) if j1k is not None and pred(d[0, j1k, k])]

    ok_1k, div_1k = at_1k(dev, lambda v: v < band), at_1k(dev, lambda v: not np.isfinite(v))
    ok_1k_d, div_1k_d = at_1k(dev_d, lambda v: v < band), at_1k(dev_d, lambda v: not np.isfinite(v))
    best = {tag: {f"{w:g}": (None if not np.isfinite(v) else round(float(v), 4)) for w, v in zip(w_fs, d[0, j1k])}
            for tag, d in (("paper", dev), ("damped", dev_d))} if j1k is not None else {}
    paper_board = [r for r in rows if r["w_f"] == 2000.0 and r["run"] == "1 kHz / 10 kHz"][0]
    narrow_board = [r for r in rows if r["w_f"] == args.w_f_narrow and r["run"] == "1 kHz / 10 kHz"][0]
    claim = {
        "w_f_2000_1kHz": paper_board,
        f"w_f_{args.w_f_narrow:g}_1kHz": narrow_board,
        "band_N": band,
        "w_f_within_band_at_1kHz": ok_1k,
        "w_f_diverging_at_1kHz": div_1k,
        "damped_w_f_within_band_at_1kHz": ok_1k_d,
        "damped_w_f_diverging_at_1kHz": div_1k_d,
        "max_dF_en_at_1kHz_noiseless": best,
    }
    summary = {"jax": jax.__version__, "fig14_board": rows, "rate_map": rmap, "rate_map_damped": rmap_d,
               "mismatch_map": mmap, "design": des, "claim": claim, "figures": [p14, prate, prate_d, pmis],
               "wall_s": time.perf_counter() - t0}
    write_json(os.path.join(args.out, "board.json"), summary)

    def fmt(r):
        return (f"diverged at t = {r['t_diverged']:.3g} s" if r["diverged"] else
                f"max |dF_en| = {r['max_dF_en_N']:.3g} N, max |dxi| = {r['max_dxi_m']:.3g} m")

    print(f"board: 1 kHz control / 10 kHz sensors, section 5.2 gains, w_f = 2000 rad/s: {fmt(paper_board)}")
    print(f"board: same with w_f = {args.w_f_narrow:g} rad/s: {fmt(narrow_board)}")
    for r in rows:
        if "sigma_F" in r["run"]:
            print(f"board: w_f = {r['w_f']:g}, sigma_F = 0.05 N: {fmt(r)}")
    for tag, ok, div in (("section 5.2 gains", ok_1k, div_1k), ("tangential loop damped", ok_1k_d, div_1k_d)):
        devs = ", ".join(f"{w}: {v if v is not None else 'div'}" for w, v in best.get(
            "paper" if tag.startswith("section") else "damped", {}).items())
        print(f"board: 1 kHz, noiseless, {tag}: max |dF_en| after the press by w_f [N]: {devs}; within "
              f"{band:g} N for w_f in {ok or 'none'}, diverges for {div or 'none'}")
    holds = bool(ok_1k) and not paper_board["diverged"]
    print("board: the article's claim " + ("holds for its gains" if holds else
          f"does not hold for its gains with the default filter (w_f = 2000 rad/s diverges at 1 kHz); within "
          f"{band:g} N at 1 kHz only for w_f in {ok_1k or 'none'} (article's tangential gains), "
          f"{ok_1k_d or 'none'} (tangential loop damped)"))
    edge = mmap["smallest_stable_k_e_error"]
    print("board: smallest stable k_e_error (linear, continuous) by w_f [rad/s]: "
          + ", ".join(f"{w}: {e}" for w, e in edge.items())
          + f"; linear and simulated stability agree on {100 * mmap['linear_vs_simulation_agreement']:.0f} % of the "
          "coarse grid")
    if des is not None:
        g = des["gains"]
        print(f"board: design under noise and mismatch: k_k = {g['k_k']:.4g}, k_c = {g['k_c']:.4g}, w_f = {g['w_f']:.4g}; "
              f"on {des['held_out_keys']} held-out keys x {len(args.k_e_errors)} k_e_error scenarios the expected cost is "
              f"{des['held_out_cost_optimum'][0]:.4g} +- {des['held_out_cost_optimum'][1]:.2g} "
              f"({des['held_out_cost_optimum'][2]} diverged) against {des['held_out_cost_start'][0]:.4g} at the start "
              f"(paper k_k, k_c with w_f = 500; {des['held_out_cost_start'][2]} diverged) and "
              f"{des['held_out_cost_paper_w_f_2000'][0]:.4g} with the paper's gains and w_f = 2000 "
              f"({des['held_out_cost_paper_w_f_2000'][2]} diverged)")
    say(f"wrote {', '.join(summary['figures'])}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
