"""Multi-process sweep scaling: one ``cfc_jax.sweep`` run by 1 process, by 2 processes
(``jax.distributed`` on this machine, gloo collectives, one CPU device each), and by 1 process
with 2 host devices, on the same grid; the results are checked equal bit for bit.

Reduced model, every metric, float64, dt = 1e-3 s, the grid of ``sweep_speed.py``. Each
process first runs a one-chunk sweep of the same shape (the compile), then the timed one:
``run_s`` is the timed sweep's wall time on process 0 (chunks plus the per-round gathers),
``start_s`` the time to import JAX and join the processes, ``compile_s`` the warm-up's.
"pinned": each process restricted to its own core (``os.sched_setaffinity``, what
``taskset`` or SLURM's ``srun --cpu-bind=cores`` do); unpinned, each XLA process keeps more
than one thread busy (1.4 cores of CPU time per core of wall time measured here) and two of
them on two cores slow each other down.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
sys.path.insert(0, os.path.dirname(HERE))


def worker(args):
    t0 = time.perf_counter()
    if args.pin:  # this process's share of the cores, as taskset or srun --cpu-bind=cores gives
        cores = sorted(os.sched_getaffinity(0))
        share = len(cores) // args.n
        os.sched_setaffinity(0, cores[args.rank * share:(args.rank + 1) * share])
    import cfc_jax

    if args.n > 1:
        cfc_jax.start_processes(f"127.0.0.1:{args.port}", args.n, args.rank, host_devices=args.devices)
    else:
        cfc_jax.use_host_devices(args.devices)
    import jax
    import numpy as np

    jax.config.update("jax_enable_x64", True)
    from sweep_speed import grid_of

    p = cfc_jax.paper_params()
    grid = grid_of(args.combinations)
    kw = dict(model="reduced", t_final=args.steps * 1e-3, dt=1e-3, progress=False, chunk_size=args.chunk)
    start = time.perf_counter() - t0
    t0 = time.perf_counter()
    # one chunk for every process (each compiles its program here, not in the timed sweep)
    per_k_e = int(np.prod([len(v) for k, v in grid.items() if k != "k_e"]))
    warm = dict(grid, k_e=grid["k_e"][: -(-args.n * args.chunk // per_k_e)])
    cfc_jax.sweep(p, warm, **kw)
    compile_s = time.perf_counter() - t0
    res = cfc_jax.sweep(p, grid, **kw)
    if args.rank == 0:
        np.savez(args.save, **res.metrics)
        print(json.dumps(dict(start_s=start, compile_s=compile_s, run_s=res.info["wall_s"],
                              n_chunks=res.info["n_chunks"], combinations=res.info["n_combinations"])))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                 epilog="example: python benchmarks/processes.py --combinations 65536 --steps 2000")
    ap.add_argument("--combinations", type=int, default=65536)
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--chunk", type=int, default=8192, help="chunk size (the unit divided among processes)")
    ap.add_argument("--repeats", type=int, default=2, help="runs of each configuration (the best counts)")
    ap.add_argument("--results", default=os.path.join(HERE, "results.jsonl"))
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--rank", type=int, default=0, help=argparse.SUPPRESS)
    ap.add_argument("--n", type=int, default=1, help=argparse.SUPPRESS)
    ap.add_argument("--port", type=int, default=0, help=argparse.SUPPRESS)
    ap.add_argument("--devices", type=int, default=1, help=argparse.SUPPRESS)
    ap.add_argument("--save", default="", help=argparse.SUPPRESS)
    ap.add_argument("--pin", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        return worker(args)

    import tempfile

    import numpy as np
    from _util import append_results, git_rev, machine, print_table

    configs = [("1 process x 1 device", 1, 1, False), ("2 processes x 1 device", 2, 1, False),
               ("2 processes x 1 device, pinned", 2, 1, True), ("1 process x 2 devices", 1, 2, False)]
    rows, saved = [], {}
    tmp = tempfile.mkdtemp(prefix="cfc_jax_processes_")
    common = ["--combinations", str(args.combinations), "--steps", str(args.steps), "--chunk", str(args.chunk)]
    for label, n, d, pin in configs:
        best = None
        for rep in range(args.repeats):
            with socket.socket() as s:
                s.bind(("127.0.0.1", 0))
                port = s.getsockname()[1]
            save = os.path.join(tmp, f"{n}x{d}.npz")
            procs = [subprocess.Popen([sys.executable, os.path.abspath(__file__), "--worker", "--rank", str(i),
                                       "--n", str(n), "--port", str(port), "--devices", str(d), "--save", save,
                                       *common, *(["--pin"] if pin else [])],
                                      stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
                     for i in range(n)]
            outs = [p.communicate()[0] for p in procs]
            if any(p.returncode for p in procs):
                raise SystemExit(f"{label}: a process failed (exit codes {[p.returncode for p in procs]})")
            r = json.loads(outs[0].strip().splitlines()[-1])
            if best is None or r["run_s"] < best["run_s"]:
                best = r
        saved[label] = dict(np.load(save))
        rows.append(dict(config=label, processes=n, devices_per_process=d, pinned=pin, **best,
                         Msps=best["combinations"] * args.steps / best["run_s"] / 1e6))
        print_table(rows[-1:], list(rows[-1]))
    ref = saved[configs[0][0]]
    for row in rows:
        got = saved[row["config"]]
        row["equal_bits"] = all(np.asarray(got[k]).tobytes() == np.asarray(ref[k]).tobytes() for k in ref)
        row["speedup"] = rows[0]["run_s"] / row["run_s"]
    append_results(args.results, rows, {"bench": "processes", "commit": git_rev(), **machine()})
    print()
    print_table(rows, ["config", "combinations", "n_chunks", "start_s", "compile_s", "run_s", "Msps", "speedup",
                       "equal_bits"])
    print(f"(reduced model sweep, {args.steps} steps, float64; run_s: the timed sweep on process 0, best of "
          f"{args.repeats}; speedup over 1 process x 1 device. Machine: {machine()})")


if __name__ == "__main__":
    sys.exit(main())
