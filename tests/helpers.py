"""Shared helpers of the suite: fits and comparisons, and running code in other processes.

A process started here inherits this one's environment, as tests/conftest.py prepared it (the
XLA flags, the loop-kernel setting, the persistent compilation cache): it compiles what the
suite compiles, in the same way, so that a store written by one process is resumed by another
and a program compiled once is loaded from the cache by the others."""

import json
import os
import signal
import socket
import subprocess
import sys
import time

import numpy as np

# XLA's defaults (xla/debug_options_flags.cc), which a user's process compiles with; the suite
# compiles with cheaper settings (tests/conftest.py)
USERS_XLA = {"xla_cpu_use_fusion_emitters": True, "xla_backend_optimization_level": 3,
             "xla_llvm_enable_alias_scope_metadata": True, "xla_llvm_enable_noalias_metadata": True,
             "xla_llvm_enable_invariant_load_metadata": True}


def fit_time_constant(t, y, y_inf, lo=1e-5, hi=0.3):
    """Time constant of an exponential approach y -> y_inf from the log-linear slope of
    |y - y_inf|, over the stretch where it lies between lo and hi of its first value."""
    t, e = np.asarray(t), np.abs(np.asarray(y) - y_inf)
    e0 = e[0] if e[0] > 0 else e.max()
    m = (e < hi * e0) & (e > lo * e0)
    slope = np.polyfit(t[m], np.log(e[m]), 1)[0]
    return -1.0 / slope


def rel(a, b):
    return abs(float(a) - float(b)) / abs(float(b))


# ---------------------------------------------------------------- one fresh interpreter

# the command line as a user runs it: ``[*CLI, "sweep", ...]``
CLI = [sys.executable, "-m", "cfc_jax"]


def suite_env(changes=None):
    """This process's environment with ``changes`` (a value ``None`` removes the variable)."""
    env = dict(os.environ)
    for k, v in (changes or {}).items():
        if v is None:
            env.pop(k, None)
        else:
            env[k] = v
    return env


def run_python(code, *args, env=None, timeout=300):
    """Run the Python snippet ``code`` in a fresh interpreter (``sys.argv[1:]`` = ``args``) with
    the suite's environment, changed by ``env`` (see ``suite_env``); returns the finished
    ``subprocess.CompletedProcess``, its stdout and stderr as text."""
    return subprocess.run([sys.executable, "-c", code, *map(str, args)], capture_output=True, text=True,
                          env=suite_env(env), timeout=timeout)


def run_cli(*args, cwd=None, timeout=300):
    """``python -m cfc_jax ARGS`` in a fresh interpreter, as a user runs it; returns the finished
    ``subprocess.CompletedProcess``, its stdout and stderr as text."""
    return subprocess.run([*CLI, *map(str, args)], capture_output=True, text=True, cwd=cwd, timeout=timeout)


# A sweep of cfc_jax.case_study_params() over two host devices (cfc_jax.use_host_devices(2)),
# in a fresh process: argv is the grid and sweep's keyword arguments (JSON), and the .npz file
# its metrics and chunk count are saved to.
TWO_DEVICES = """
import json, sys, jax, cfc_jax
cfc_jax.use_host_devices(2)
jax.config.update("jax_enable_x64", True)
import numpy as np
assert len(jax.local_devices()) == 2
grid, kw = json.loads(sys.argv[1]), json.loads(sys.argv[2])
res = cfc_jax.sweep(cfc_jax.case_study_params(), {k: np.array(v) for k, v in grid.items()}, **kw)
assert len(res.info["devices"]) == 2
np.savez(sys.argv[3], n_chunks=res.info["n_chunks"], **res.metrics)
"""


def sweep_on_two_devices(grid, npz, **kw):
    """``cfc_jax.sweep(case_study_params(), grid, **kw)`` on two host devices in a fresh
    process; its metrics and ``n_chunks`` are saved to ``npz``."""
    grid = {k: np.asarray(v, dtype=float).tolist() for k, v in grid.items()}  # floats round-trip JSON exactly
    proc = run_python(TWO_DEVICES, json.dumps(grid), json.dumps(kw), npz)
    assert proc.returncode == 0, proc.stderr


# ---------------------------------------------------------------- processes to kill


def wait_while_running(proc, done, timeout=180, poll=0.002):
    """Wait until ``done()`` holds, ``proc`` has exited or ``timeout`` seconds have passed."""
    deadline = time.time() + timeout
    while time.time() < deadline and not done() and proc.poll() is None:
        time.sleep(poll)


def kill_when(cmd, done, timeout=180, poll=0.002):
    """Start ``cmd`` and SIGKILL it once ``done()`` holds (or it exited, or ``timeout`` passed)."""
    proc = subprocess.Popen(cmd)
    wait_while_running(proc, done, timeout, poll)
    proc.send_signal(signal.SIGKILL)
    proc.wait()


def kill_after_chunks(cmd, chunks, n=2, timeout=180):
    """Start ``cmd``, SIGKILL it once ``chunks`` (a folder) holds ``n`` finished chunk
    files, and return how many it holds then."""

    def count():
        return len([f for f in os.listdir(chunks) if f.endswith(".npz")]) if os.path.isdir(chunks) else 0

    kill_when(cmd, lambda: count() >= n, timeout)
    return count()


# ---------------------------------------------------------------- several processes at once


def free_port() -> int:
    """A TCP port free on 127.0.0.1 now (for a jax.distributed coordinator)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def launch(cmds, cwd):
    """Start every command in ``cwd``; process i's stdout goes to out_i.txt, its stderr to
    log_i.txt. Returns the processes and the open log files (for ``finish``)."""
    logs = [(open(os.path.join(cwd, f"out_{i}.txt"), "w"), open(os.path.join(cwd, f"log_{i}.txt"), "w"))
            for i in range(len(cmds))]
    procs = [subprocess.Popen(c, cwd=cwd, stdout=o, stderr=e) for c, (o, e) in zip(cmds, logs)]
    return procs, [f for pair in logs for f in pair]


def finish(procs, logs, timeout=240):
    """Wait for every process (killing one still running after ``timeout`` seconds), close
    the logs, and return the exit codes."""
    rcs = []
    for p in procs:
        try:
            rcs.append(p.wait(timeout=timeout))
        except subprocess.TimeoutExpired:
            p.kill()
            rcs.append(p.wait())
    for f in logs:
        f.close()
    return rcs


def run_all(cmds, cwd, timeout=240):
    """``launch`` then ``finish``: the exit codes of the commands run side by side."""
    return finish(*launch(cmds, cwd), timeout=timeout)


def read_log(cwd, i, name="log"):
    """What process i of ``launch`` wrote to stderr (``name="log"``) or stdout (``"out"``)."""
    with open(os.path.join(cwd, f"{name}_{i}.txt")) as f:
        return f.read()


def enable_x64(on: bool):
    """``jax.enable_x64(on)``, the context manager (``jax.experimental.enable_x64`` before jax 0.7)."""
    import jax

    if hasattr(jax, "enable_x64"):
        return jax.enable_x64(on)
    from jax.experimental import disable_x64
    from jax.experimental import enable_x64 as on_x64

    return on_x64() if on else disable_x64()
