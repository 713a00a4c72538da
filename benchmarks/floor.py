"""The arithmetic floor of one step: XLA's own count of flops and transcendentals in the
compiled full-model step, against this CPU's measured throughput for each.

floor [ns per sample-step] = flops / (measured flop rate) + transcendentals / (measured rate),
the rates measured on this machine with every core busy (a 32-deep FMA chain and a chain of
jnp.tanh, the transcendental left in the step, on 4M elements); compared with the measured
step at several batches, with the compile time of each program.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)


def _rate(f, x, n_ops_per_elem, repeats=5):
    import jax

    jax.block_until_ready(f(x))
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(f(x))
        best = min(best, time.perf_counter() - t0)
    return x.size * n_ops_per_elem / best


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                 epilog="example: python benchmarks/floor.py --dtype float32")
    ap.add_argument("--dtype", default="float32", choices=("float32", "float64"))
    ap.add_argument("--batches", type=int, nargs="+", default=[4096, 65536, 1 << 20])
    ap.add_argument("--sample-steps", type=float, default=2e7, help="work per timed run (steps = this / batch)")
    ap.add_argument("--results", default=os.path.join(HERE, "results.jsonl"))
    args = ap.parse_args(argv)
    import jax

    jax.config.update("jax_enable_x64", args.dtype == "float64")
    import jax.numpy as jnp
    from _util import append_results, machine, print_table

    import cfc_jax

    p = cfc_jax.paper_params()
    x = jnp.linspace(0.1, 1.0, 1 << 22).astype(args.dtype)

    def fma_chain(v):
        for _ in range(32):
            v = v * 1.0001 + 0.0001
        return v

    def tanh_chain(v):
        for _ in range(8):
            v = jnp.tanh(v) + 0.5
        return v

    def sincos_chain(v):
        for _ in range(8):
            s, c = cfc_jax.sincos(v)
            v = s + c
        return v

    flop_rate = _rate(jax.jit(fma_chain), x, 64)
    trans_rate = _rate(jax.jit(tanh_chain), x, 8)
    sincos_rate = _rate(jax.jit(sincos_chain), x, 8)
    rows = []
    for B in args.batches:
        n = int(min(1000, max(10, args.sample_steps // B)))
        run = jax.jit(jax.vmap(lambda k: cfc_jax.simulate(p.replace(k_k=k), "full", t_final=n * 1e-4, dt=1e-4,
                                                          save_every=n, check_stability=False).q[-1]))
        kk = jnp.linspace(1000.0, 30000.0, B).astype(args.dtype)
        t0 = time.perf_counter()
        comp = run.lower(kk).compile()
        compile_s = time.perf_counter() - t0
        cost = comp.cost_analysis()
        cost = cost[0] if isinstance(cost, (list, tuple)) else cost
        # XLA's cost analysis counts a while loop's body once, not times its trip count: the
        # totals are one RK4 step of the whole batch (plus the set-up outside the loop)
        flops = float(cost.get("flops", 0.0)) / B
        trans = float(cost.get("transcendentals", 0.0)) / B
        jax.block_until_ready(comp(kk))
        best = float("inf")
        for _ in range(2):
            t0 = time.perf_counter()
            jax.block_until_ready(comp(kk))
            best = min(best, time.perf_counter() - t0)
        step_ns = best / (B * n) * 1e9
        floor_ns = (flops / flop_rate + trans / trans_rate) * 1e9
        rows.append(dict(dtype=args.dtype, batch=B, steps=n, compile_s=compile_s, flops_per_step=flops,
                         transcendentals_per_step=trans, flop_rate_G=flop_rate / 1e9, tanh_rate_G=trans_rate / 1e9,
                         sincos_rate_G=sincos_rate / 1e9, floor_ns=floor_ns, measured_ns=step_ns,
                         measured_over_floor=step_ns / floor_ns))
        print_table(rows[-1:], list(rows[-1]))
    append_results(args.results, rows, {"bench": "floor", **machine()})
    print()
    print_table(rows, list(rows[0]))
    print("(per sample-step counts: XLA's cost analysis of the compiled program, whose scan body (one RK4 step, four "
          "evaluations) it counts once, the conditionals' two identical branches included; rates: all cores, one "
          "JAX device, a 32-deep FMA chain, 8-deep tanh and sincos chains on 4M elements, in pairs of values/s)")


if __name__ == "__main__":
    sys.exit(main())
