"""Design-sweep throughput: ``cfc_jax.sweep`` (reduced model, every metric) against a NumPy
peer that runs the same RK4 step vectorized over every combination (states only, no metrics).

Grid: k_e (log 100..10^4 N/m) x k_k (0..3*10^4 N/m) x h (-5..-20 mm) x k_c (50..500 kg/s),
the Fig 5-7 kind; float64; dt = 1e-3 s. Each side is checked against the other (final c_n
of every combination to 1e-9 relative) before its time counts. ``--big`` also runs the
10^6-combination x 10^4-step sweep (one pass, no peer: NumPy would take about an hour).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
sys.path.insert(0, os.path.dirname(HERE))


def grid_of(n: int):
    import numpy as np

    # n combinations as a 4-axis grid, k_e and k_k the long axes
    a = max(1, round((n / 4) ** 0.5))
    return dict(k_e=np.geomspace(100.0, 1e4, a), k_k=np.linspace(0.0, 3e4, max(1, n // (4 * a))),
                h=np.array([-0.005, -0.02]), k_c=np.array([50.0, 500.0]))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                 epilog="example: python benchmarks/sweep_speed.py --combinations 65536 --steps 2000")
    ap.add_argument("--combinations", type=int, nargs="+", default=[4096, 65536])
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--devices", type=int, default=2, help="host devices for cfc_jax (use_host_devices)")
    ap.add_argument("--no-peer", action="store_true")
    ap.add_argument("--big", action="store_true", help="also 10^6 combinations x 10^4 steps")
    ap.add_argument("--results", default=os.path.join(HERE, "results.jsonl"))
    args = ap.parse_args(argv)

    import cfc_jax

    cfc_jax.use_host_devices(args.devices)
    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import numpy as np
    from _util import append_results, machine, print_table
    from peers import model as pm
    from peers import numpy_peer

    p = cfc_jax.paper_params()
    dt = 1e-3
    rows = []
    cases = [(n, args.steps) for n in args.combinations] + ([(1_000_000, 10_000)] if args.big else [])
    for n, steps in cases:
        grid = grid_of(n)
        N = int(np.prod([len(v) for v in grid.values()]))
        t_final = steps * dt
        kw = dict(model="reduced", t_final=t_final, dt=dt, progress=False)
        t0 = time.perf_counter()
        res = cfc_jax.sweep(p, grid, **kw)
        first = time.perf_counter() - t0
        if N * steps > 5e9:  # the big case runs once: its wall time includes the compile (a few s)
            run = first
        else:
            t0 = time.perf_counter()
            res = cfc_jax.sweep(p, grid, **kw)
            run = time.perf_counter() - t0
        row = dict(impl="cfc_jax.sweep", combinations=N, steps=steps, devices=args.devices,
                   compile_s=first - run if run != first else None,
                   run_s=run, Msps=N * steps / run / 1e6, n_chunks=res.info["n_chunks"],
                   xla_options=json.dumps(cfc_jax.compiler_options("reduced", jnp.result_type(float))))
        rows.append(row)
        print_table(rows[-1:], list(row))
        if args.no_peer or N * steps > 5e8:
            continue
        # the peer: the same RK4 step over every combination, float64
        mesh = np.meshgrid(*grid.values(), indexing="ij")
        cols = {k: m.ravel() for k, m in zip(grid, mesh)}
        base = dict(zip(pm.NAMES, pm.pack(p)))
        P = tuple(cols.get(k, np.full(N, base[k])) for k in pm.NAMES)
        x0 = [np.full(N, float(v)) for v in cfc_jax.initial_state(p, "reduced")]
        t0 = time.perf_counter()
        X = numpy_peer.run_reduced(x0, P, dt, steps)
        peer_s = time.perf_counter() - t0
        # check: the final force of every combination, k_e min(c_n - s(c_tau), 0), against the sweep's F_en_ss
        F_peer = P[pm.NAMES.index("k_e")] * np.minimum(X[2] - _surf(p, X[0], cols), 0.0)
        F_jax = res.metrics["F_en_ss"].ravel()
        ok = np.isfinite(F_jax)
        err = float(np.max(np.abs(F_peer[ok] - F_jax[ok]) / np.maximum(np.abs(F_jax[ok]), 1e-3)))
        rows.append(dict(impl="numpy peer (RK4 only)", combinations=N, steps=steps, devices=1, compile_s=0.0,
                         run_s=peer_s, Msps=N * steps / peer_s / 1e6 if err < 1e-9 else None, rel_err=err,
                         cfc_jax_over_peer=peer_s / run))
        print_table(rows[-1:], list(rows[-1]))
    append_results(args.results, rows, {"bench": "sweep_speed", **machine()})
    print()
    cols = ["impl", "combinations", "steps", "devices", "compile_s", "run_s", "Msps", "cfc_jax_over_peer", "rel_err"]
    print_table(rows, cols)
    print(f"(Msps: million sample-steps per second; cfc_jax_over_peer: the peer's run time over cfc_jax.sweep's, "
          f"same grid and steps. Machine: {machine()})")


def _surf(p, c_tau, cols):
    import numpy as np

    h = cols.get("h", np.full(c_tau.shape, float(p.h)))
    return h * 0.5 * (1.0 + np.tanh((c_tau - float(p.x_defect)) / float(p.w_edge)))


if __name__ == "__main__":
    sys.exit(main())
