"""What the controller on a board costs: the full model, continuous against sampled control.

Batches of the section 5.2 run over w_f (``vmap(simulate)``), RK4, dt = 1e-4 s: the
continuous controller, the board at 1 kHz control / 10 kHz sensors, the same with force
noise (one key per batch member), and the board at 10 kHz control. Compile time (first
call) apart from run time (best of ``--repeats``), ``jax.block_until_ready`` on the outputs.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                 epilog="example: python benchmarks/board_speed.py --batches 256 4096 --devices 2")
    ap.add_argument("--batches", type=int, nargs="+", default=[256, 4096])
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--float32", action="store_true")
    ap.add_argument("--devices", type=int, default=1, help="host devices (the batch is sharded over them)")
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args(argv)

    import cfc_jax

    if args.devices > 1:
        cfc_jax.use_host_devices(args.devices)
    import jax
    import jax.numpy as jnp
    import numpy as np

    if not args.float32:
        jax.config.update("jax_enable_x64", True)
    dt = 1e-4
    p = cfc_jax.paper_params(w_f=500.0)
    kw = dict(model="full", t_final=args.steps * dt, dt=dt, save_every=args.steps // 10, check_stability=False)
    cases = {
        "continuous": dict(),
        "board 1 kHz / 10 kHz": dict(board=cfc_jax.Board(1e-3, 1e-4)),
        "board 1 kHz / 10 kHz, noise": dict(board=cfc_jax.Board(1e-3, 1e-4), noise=True),
        "board 10 kHz / 10 kHz": dict(board=cfc_jax.Board(1e-4, 1e-4)),
    }
    devices = jax.devices()
    print(f"jax {jax.__version__}, {'float32' if args.float32 else 'float64'}, {len(devices)} device(s), "
          f"{args.steps} steps")
    print("| case | batch | compile [s] | run [s] | M sample-steps/s | vs continuous |")
    print("|---|---|---|---|---|---|")
    for B in args.batches:
        w = jnp.linspace(300.0, 700.0, B)
        keys = jax.random.split(jax.random.key(0), B)
        if len(devices) > 1:
            sh = jax.sharding.NamedSharding(jax.sharding.Mesh(np.array(devices), ("b",)), jax.sharding.PartitionSpec("b"))
            w, keys = jax.device_put(w, sh), jax.device_put(keys, sh)
        base = None
        for name, board in cases.items():
            board = dict(board)
            noise = board.pop("noise", False)
            q = p.replace(sigma_F=0.05) if noise else p

            @jax.jit
            def run(w, keys, board=tuple(board.items()), noise=noise, q=q):
                def one(wf, k):
                    r = cfc_jax.simulate(q.replace(w_f=wf), key=k if noise else None, **kw, **dict(board))
                    return r.F_en[-1]
                return jax.vmap(one)(w, keys)

            t0 = time.perf_counter()
            jax.block_until_ready(run(w, keys))
            compile_s = time.perf_counter() - t0
            best = np.inf
            for _ in range(args.repeats):
                t0 = time.perf_counter()
                jax.block_until_ready(run(w, keys))
                best = min(best, time.perf_counter() - t0)
            rate = B * args.steps / best / 1e6
            base = rate if base is None else base
            print(f"| {name} | {B} | {compile_s:.1f} | {best:.3f} | {rate:.2f} | {rate / base:.2f}x |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
