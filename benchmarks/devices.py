"""Devices: the same batch sharded over 1, 2 (and all) host devices, via cfc_jax.sweep.

Each device count runs in its own subprocess (the device count is fixed at JAX start).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

CHILD = r"""
import json, sys, time
import cfc_jax
cfc_jax.use_host_devices(int(sys.argv[1]))
import jax
jax.config.update("jax_enable_x64", sys.argv[4] == "float64")
import numpy as np
B, model, n_steps = int(sys.argv[2]), sys.argv[3], int(sys.argv[5])
dt = 1e-4 if model == "full" else 1e-3
p = cfc_jax.paper_params()
grid = dict(k_k=np.linspace(1000.0, 30000.0, B))
kw = dict(model=model, t_final=n_steps * dt, dt=dt, chunk_size=B, progress=False)
t0 = time.perf_counter(); cfc_jax.sweep(p, grid, **kw); first = time.perf_counter() - t0
best = float("inf")
for _ in range(2):
    t0 = time.perf_counter(); r = cfc_jax.sweep(p, grid, **kw); best = min(best, time.perf_counter() - t0)
print(json.dumps(dict(devices=len(jax.local_devices()), batch=B, model=model, steps=n_steps, compile_s=first - best,
                      run_s=best, Msps=B * n_steps / best / 1e6)))
"""


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                 epilog="example: python benchmarks/devices.py --batches 16384 65536 --devices 1 2")
    ap.add_argument("--batches", type=int, nargs="+", default=[4096, 16384, 65536])
    ap.add_argument("--devices", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--model", default="full", choices=("reduced", "full"))
    ap.add_argument("--dtype", default="float32", choices=("float32", "float64"))
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--results", default=os.path.join(HERE, "results.jsonl"))
    args = ap.parse_args(argv)
    from _util import append_results, machine, print_table

    rows = []
    for B in args.batches:
        base = None
        for d in args.devices:
            proc = subprocess.run([sys.executable, "-c", CHILD, str(d), str(B), args.model, args.dtype, str(args.steps)],
                                  capture_output=True, text=True)
            if proc.returncode != 0:
                raise SystemExit(proc.stderr)
            row = json.loads(proc.stdout.strip().splitlines()[-1])
            base = base or row["run_s"]
            row["speedup_vs_first"] = base / row["run_s"]
            rows.append(row)
            print_table(rows[-1:], list(rows[-1]))
    append_results(args.results, rows, {"bench": "devices", "dtype": args.dtype, **machine()})
    print()
    print_table(rows, ["devices", "batch", "model", "steps", "compile_s", "run_s", "Msps", "speedup_vs_first"])


if __name__ == "__main__":
    sys.exit(main())
