"""What the test suite's compile settings cost: tracing, lowering and XLA compile time of the
programs that dominate the suite (a full-model rollout, the reverse-mode gradient of both
models), each setting in a fresh process, settings interleaved over several rounds.

The settings (``tests/conftest.py`` chooses among them):
  suite      the loop emitters and LLVM at -O0 (``--xla_cpu_use_fusion_emitters=false
             --xla_backend_optimization_level=0``)
  no-meta    suite, and no alias, noalias or invariant-load metadata in the LLVM IR
             (``--xla_llvm_enable_*_metadata=false``): LLVM at -O0 hardly reads it, and
             keeping it unique costs compile time
  no-meta+gc no-meta, and Python's cyclic garbage collector started less often
             (``gc.freeze()``, ``gc.set_threshold(50000, 20, 100)``): tracing makes many
             short-lived objects

Prints the median and range of each column over the rounds, in seconds.

  python benchmarks/suite_compile.py --rounds 4
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

SUITE = "--xla_cpu_use_fusion_emitters=false --xla_backend_optimization_level=0"
NO_META = ("--xla_llvm_enable_alias_scope_metadata=false --xla_llvm_enable_noalias_metadata=false "
           "--xla_llvm_enable_invariant_load_metadata=false")
SETTINGS = {"suite": (SUITE, False), "no-meta": (f"{SUITE} {NO_META}", False), "no-meta+gc": (f"{SUITE} {NO_META}", True)}

PROGRAMS = """
import gc, json, sys, time
if sys.argv[1] == "1":
    gc.freeze()
    gc.set_threshold(50000, 20, 100)
from cfc_jax import use_loop_kernels
use_loop_kernels()
import jax
jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp
import cfc_jax
from cfc_jax import _rollout

p = cfc_jax.paper_params()
out = {}

def timed(name, traced):
    t0 = time.perf_counter(); tr = traced(); t1 = time.perf_counter()
    lo = tr.lower(); t2 = time.perf_counter(); lo.compile(); t3 = time.perf_counter()
    out[name] = (t1 - t0, t2 - t1, t3 - t2)

timed("full rollout", lambda: jax.jit(_rollout._run, static_argnames=("model", "integrator", "n_seg", "save_every")).trace(
    p, jnp.asarray(1e-4), model="full", integrator="rk4", n_seg=101, save_every=10))
for model in ("reduced", "full"):
    loss = lambda q, m=model: cfc_jax.simulate(q, m, t_final=0.2, save_every=10).F_err.sum()
    timed(f"{model} gradient", lambda: jax.jit(jax.grad(loss)).trace(p))
print(json.dumps(out))
"""


def one(setting: str) -> dict:
    flags, gc_tuned = SETTINGS[setting]
    env = {**os.environ, "XLA_FLAGS": flags}
    proc = subprocess.run([sys.executable, "-c", PROGRAMS, "1" if gc_tuned else "0"], capture_output=True, text=True,
                          env=env, check=True)
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], epilog="example: python benchmarks/suite_compile.py")
    ap.add_argument("--rounds", type=int, default=4)
    args = ap.parse_args(argv)
    got = {s: [] for s in SETTINGS}
    for _ in range(args.rounds):
        for s in SETTINGS:
            got[s].append(one(s))
    from _util import machine, print_table

    rows = []
    for s, runs in got.items():
        row = {"setting": s}
        for what, i in (("trace", 0), ("lower", 1), ("compile", 2)):
            per_round = [sum(r[name][i] for name in r) for r in runs]
            row[what] = f"{statistics.median(per_round):.2f} ({min(per_round):.2f}-{max(per_round):.2f})"
        totals = [sum(sum(v) for v in r.values()) for r in runs]
        row["total"] = f"{statistics.median(totals):.2f} ({min(totals):.2f}-{max(totals):.2f})"
        rows.append(row)
    m = machine()
    print(f"{m['cpu']}, {m['cores']} cores, jax {m['jax']}; {args.rounds} rounds; seconds summed over "
          f"{', '.join(next(iter(got.values()))[0])}")
    print_table(rows, ["setting", "trace", "lower", "compile", "total"])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
