"""Throughput: sample-steps per second of the full and reduced models, cfc_jax against peers.

Every peer is checked against cfc_jax (float64) on the same case before its time counts:
the state after N steps must agree to 1e-6 relative. Compile (first-call) time is
reported apart from the run time (best of repeats).
"""

from __future__ import annotations

import argparse
import json
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import numpy as np  # noqa: E402


def _rel(got, ref):
    # error per state component relative to that component's scale over the batch
    # (joint rates pass near zero: a pointwise relative error there means nothing)
    scale = np.maximum(np.max(np.abs(ref), axis=0), 1e-12)
    return float(np.max(np.abs(got - ref) / scale))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                 epilog="example: python benchmarks/throughput.py --batches 1 4096 --peers numpy numba")
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 256, 4096, 65536])
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--dt", type=float, default=1e-4)
    ap.add_argument("--models", nargs="+", default=["full", "reduced"])
    ap.add_argument("--dtypes", nargs="+", default=["float32", "float64"])
    ap.add_argument("--integrators", nargs="+", default=["rk4", "euler"])
    ap.add_argument("--peers", nargs="*", default=["numpy", "numba", "scipy"])
    ap.add_argument("--peer-max-batch", type=int, default=4096, help="largest batch the NumPy/Numba peers run")
    ap.add_argument("--scipy-batch", type=int, default=8, help="combinations for the per-combination SciPy loop")
    ap.add_argument("--devices", type=int, default=1,
                    help="host devices for cfc_jax (use_host_devices): the batch is sharded over them")
    ap.add_argument("--repeats", type=int, default=5,
                    help="timed runs of cfc_jax and of the Numba peer; the best counts (this machine's runs vary)")
    ap.add_argument("--xla-defaults", action="store_true",
                    help="compile cfc_jax's programs with XLA's defaults instead of cfc_jax.compiler_options()")
    ap.add_argument("--results", default=os.path.join(os.path.dirname(__file__), "results.jsonl"))
    args = ap.parse_args(argv)

    import cfc_jax

    cfc_jax.use_host_devices(args.devices)
    import jax

    jax.config.update("jax_enable_x64", True)  # float64 available; float32 runs cast explicitly
    import jax.numpy as jnp
    from _util import append_results, machine, print_table, timed
    from peers import model as pm


    p = cfc_jax.paper_params()
    rows = []
    ref_cache = {}

    def case(B, dtype):
        kk = np.linspace(1000.0, 30000.0, B).astype(dtype)
        return kk

    def xla_options():
        return {} if args.xla_defaults else cfc_jax.compiler_options()

    def jax_final(model, integrator, dtype, B):
        # the library's own path: vmap of simulate over k_k, params closed over
        dt, n = args.dt, args.steps
        with jax.enable_x64(dtype == "float64"):
            q = cfc_jax.paper_params()

            def one(k):
                r = cfc_jax.simulate(q.replace(k_k=k), model, t_final=n * dt, dt=dt, save_every=n, integrator=integrator,
                                     check_stability=False)
                if model == "full":
                    return jnp.stack([r.q[-1, 0], r.q[-1, 1], r.q_dot[-1, 0], r.q_dot[-1, 1]])
                return jnp.stack([r.c_tau[-1], r.c_n[-1]])

            # as simulate itself compiles (cfc_jax.compiler_options(); --xla-defaults: without)
            f = jax.jit(jax.vmap(one), compiler_options=xla_options() or None)
            kk = jnp.asarray(case(B, dtype))
            if args.devices > 1 and B % args.devices == 0:
                mesh = jax.sharding.Mesh(np.array(jax.devices()), ("batch",))
                kk = jax.device_put(kk, jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("batch")))
            first, best, out = timed(f, kk, repeats=args.repeats, block=jax.block_until_ready)
            return first, best, np.asarray(out, dtype=float)

    def reference(model, integrator, B):
        key = (model, integrator, B)
        if key not in ref_cache:
            ref_cache[key] = jax_final(model, integrator, "float64", B)[2]
        return ref_cache[key]

    def peer_states(model, X):
        X = np.asarray(X)
        if model == "full":
            return X[:, :4]
        return X[:, [0, 2]]

    for model in args.models:
        x0 = cfc_jax.initial_state(p, model)
        x0 = np.array([float(v) for v in x0])
        for integrator in args.integrators:
            for dtype in args.dtypes:
                for B in args.batches:
                    first, best, out = jax_final(model, integrator, dtype, B)
                    ref = reference(model, integrator, B)
                    err = _rel(out, ref)
                    rows.append(dict(impl=f"cfc_jax ({args.devices} dev)", model=model, integrator=integrator,
                                     dtype=dtype, batch=B, steps=args.steps, compile_s=first - best, run_s=best,
                                     Msps=B * args.steps / best / 1e6, rel_err_vs_f64=err,
                                     xla_options=json.dumps(xla_options())))
                    print_table(rows[-1:], list(rows[-1]))
                    if integrator != "rk4":
                        continue
                    kk = case(B, dtype)
                    Pm = np.tile(np.array(pm.pack(p), dtype=dtype), (B, 1))
                    Pm[:, pm.NAMES.index("k_k")] = kk
                    X0 = np.tile(x0.astype(dtype), (B, 1))
                    for peer in args.peers:
                        if peer in ("numpy", "numba") and B > args.peer_max_batch:
                            continue
                        if peer == "numpy":
                            from peers import numpy_peer

                            runner = numpy_peer.run_full if model == "full" else numpy_peer.run_reduced
                            P = tuple(Pm[:, i] for i in range(Pm.shape[1]))
                            fn = lambda: np.stack(runner(list(X0.T), P, args.dt, args.steps), axis=1)  # noqa: E731
                            first, best, outp = timed(fn, repeats=1)
                            Bp = B
                        elif peer == "numba":
                            from peers import numba_peer

                            runner = numba_peer.run_full if model == "full" else numba_peer.run_reduced
                            fn = lambda: runner(X0, Pm, args.dt, args.steps)  # noqa: E731
                            first, best, outp = timed(fn, repeats=args.repeats)
                            Bp = B
                        elif peer == "scipy":
                            if B != max(b for b in args.batches if b <= args.peer_max_batch) or dtype != "float64":
                                continue
                            from peers import scipy_peer

                            Bp = min(B, args.scipy_batch)
                            Ps = [tuple(Pm[b]) for b in range(Bp)]
                            fn = lambda: scipy_peer.run(model, X0[:Bp], Ps, args.dt, args.steps)  # noqa: E731
                            first, best, outp = timed(fn, repeats=0) if False else (None, None, None)
                            import time as _t

                            t0 = _t.perf_counter()
                            outp = fn()
                            best = _t.perf_counter() - t0
                            first = best
                        else:
                            raise SystemExit(f"unknown peer {peer}")
                        got = peer_states(model, outp)
                        err = _rel(got, ref[:Bp])
                        ok = err < 1e-6 if dtype == "float64" else err < 1e-2
                        rows.append(dict(impl=peer, model=model, integrator="rk4" if peer != "scipy" else "RK45",
                                         dtype=dtype, batch=Bp, steps=args.steps, compile_s=max(first - best, 0.0),
                                         run_s=best, Msps=Bp * args.steps / best / 1e6 if ok else None,
                                         rel_err_vs_f64=err))
                        print_table(rows[-1:], list(rows[-1]))
    append_results(args.results, rows, {"bench": "throughput", **machine()})
    print()
    print_table(rows, ["impl", "model", "integrator", "dtype", "batch", "steps", "compile_s", "run_s", "Msps",
                       "rel_err_vs_f64"])
    print(f"(Msps: million sample-steps per second; a peer whose state differs from cfc_jax float64 by more "
          f"than 1e-6 relative to each component's scale (1e-2 in float32) gets no Msps). Machine: {machine()}")


if __name__ == "__main__":
    sys.exit(main())
