"""XLA compile options for this machine: what cfc_jax's own programs are compiled with.

XLA's CPU backend asks LLVM for 256-bit vectors even where the CPU has 512-bit ones
(AVX-512). On a 2-core Intel Xeon with AVX-512 (``benchmarks/throughput.py``, docs/benchmarks.md),
``xla_cpu_prefer_vector_width=512`` made the full model's rollout 1.1-1.3x faster in
float64 and 1.1x in float32 (B 4096, 2 devices, the same bits), and left the reduced
model's sweep and the reverse-mode gradient as they were. So cfc_jax asks for 512-bit vectors
where the CPU has them (``avx512f`` in ``/proc/cpuinfo``), and nowhere else.

The reduced model's float64 sweep also compiles with XLA's loop emitters
(``xla_cpu_use_fusion_emitters=False``: 1.3x faster on that machine, the same bits; 1.3x
slower for float32, no gain for the full model).

``compiler_options()`` is public: a program of the user's own (``jax.jit(jax.vmap(simulate))``)
compiles with XLA's defaults unless it is given these, ``jax.jit(f, compiler_options=...)``.

One setting is not a compile option but a process-wide one, read from ``XLA_FLAGS`` when JAX's
backend starts: ``use_loop_kernels()`` asks XLA's CPU backend to compile each eligible while loop
(a rollout's, a sweep's) as one kernel instead of running the loop body's operations one by
one through its thunk executor (``benchmarks/throughput.py``, ``benchmarks/sweep_speed.py``).
"""

from __future__ import annotations

import functools
import os
import re
import shlex

import jax
import jax.numpy as jnp
import numpy as np

from ._checks import InputError, check_choice, whole_number
from ._closed_loop import MODELS

VECTOR_WIDTH = {"xla_cpu_prefer_vector_width": 512}
LOOP_EMITTERS = {"xla_cpu_use_fusion_emitters": False}


# CFC_JAX_XLA_DEFAULTS=1: compile everything with XLA's defaults (an opt-out; the choice rests
# on measurements of one Intel machine)
OPT_OUT = "CFC_JAX_XLA_DEFAULTS"
# the platforms compiler_options takes (jax.default_backend() names, and their synonyms)
PLATFORMS = ("cpu", "gpu", "cuda", "rocm", "tpu")


# XLA's CPU backend turns a while loop that accesses fewer bytes than this (its cost analysis)
# into a call compiled as one kernel (``xla/service/cpu/small_while_loop_hoisting_pass.cc``);
# the default bound is small. It is a backend option, settable through XLA_FLAGS only.
LOOP_KERNEL_OPTION = "xla_cpu_small_while_loop_byte_threshold"
LOOP_KERNEL_BYTES = 10**9
LOOP_KERNEL_FLAG = f"--xla_backend_extra_options={LOOP_KERNEL_OPTION}={LOOP_KERNEL_BYTES}"
LOOP_KERNEL_OPT_OUT = "CFC_JAX_LOOP_KERNELS"  # "0": use_loop_kernels changes nothing


def backend_started() -> bool:
    """Whether JAX's backends have started (after which ``XLA_FLAGS`` and the host device count
    are fixed). Public JAX has no query for it; ``jax_num_cpu_devices``' validator refuses a
    new value once they have, so a change and its undoing answer without changing anything."""
    current = jax.config.jax_num_cpu_devices
    try:
        jax.config.update("jax_num_cpu_devices", current + 1)
    except RuntimeError:
        return True
    jax.config.update("jax_num_cpu_devices", current)
    return False


def jaxlib_reads_the_bound() -> bool:
    # the jaxlib releases whose XLA reads the bound from XLA_FLAGS' backend options: measured
    # on 0.10.2; pyhgf sets it for 0.7 to 0.11
    try:
        import jaxlib

        major, minor = (int(v) for v in jaxlib.__version__.split(".")[:2])
    except (ImportError, ValueError):
        return False
    return (0, 7) <= (major, minor) < (0, 12)


def _backend_options(flags: str) -> dict:
    # XLA_FLAGS as XLA parses it: shell-like words (quotes stripped), and every
    # --xla_backend_extra_options merged into one map, a later value winning
    try:
        words = shlex.split(flags)
    except ValueError:
        return {}
    options = {}
    for word in words:
        if word.startswith("--xla_backend_extra_options="):
            for entry in word.partition("=")[2].split(","):
                key, _, value = entry.partition("=")
                options[key.strip()] = value.strip()
    return options


def loop_kernels() -> bool:
    """Whether ``XLA_FLAGS`` asks for loop kernels (``use_loop_kernels``) with a bound of at
    least ``LOOP_KERNEL_BYTES``, on a jaxlib whose XLA reads it. It is what XLA read if
    ``XLA_FLAGS`` has not changed since JAX's backend started."""
    value = _backend_options(os.environ.get("XLA_FLAGS", "")).get(LOOP_KERNEL_OPTION, "")
    # (XLA takes a plain integer only: no "_" separators, no exponent)
    return jaxlib_reads_the_bound() and re.fullmatch(r"[+-]?[0-9]+", value) is not None and int(
        value) >= LOOP_KERNEL_BYTES


def use_loop_kernels() -> bool:
    """Ask XLA's CPU backend to compile each eligible while loop as one kernel; returns whether
    it is in effect.

    Why: XLA's CPU runtime runs a loop body's operations one by one through its thunk
    executor, which hands independent ones to its thread pool. A rollout's step is dozens
    of small fused loops, and on the 2-core machine measured that dispatch and the pool's
    threads spinning for work cost more than the arithmetic: with loops compiled as kernels
    (XLA's ``small_while_loop_hoisting_pass`` takes a loop that accesses fewer bytes than
    ``LOOP_KERNEL_BYTES`` and holds no sort, scatter, custom call, collective or library
    dot), the full model's rollout on 2 devices ran 1.22-1.45x faster, the reduced sweep
    1.32-1.51x and gradients on one device 1.3-1.8x (``benchmarks/throughput.py``,
    ``benchmarks/sweep_speed.py``, ``benchmarks/gradients.py``).
    Results are the same to round-off (the reduced model's bit for bit in every comparison
    made; the full model's within ~1e-13 relative: LLVM contracts some multiply-adds
    differently). Compiling takes longer: the full model's gradient ~20 %, a sweep's program
    (which then also runs two steps per loop iteration) up to 1.6x.

    It is an ``XLA_FLAGS`` setting that JAX reads once, when its backend starts: call this
    before any JAX computation (``use_host_devices`` does, and so do the CLI, the scripts
    in ``sweeps/`` and the benchmarks). It then applies to every program of the process,
    the user's own too. Nothing is changed where JAX has started already, where
    ``XLA_FLAGS`` sets ``--xla_backend_extra_options`` itself (the user's choice) or names a
    file of flags, on a jaxlib outside the range it was measured for (0.7-0.11), with
    ``CFC_JAX_LOOP_KERNELS=0`` (this alone) or with ``CFC_JAX_XLA_DEFAULTS=1`` (every option
    of cfc_jax's). Subprocesses inherit both the flag and the opt-outs."""
    if (os.environ.get(OPT_OUT) == "1" or os.environ.get(LOOP_KERNEL_OPT_OUT) == "0" or not jaxlib_reads_the_bound()
            or backend_started()):
        return loop_kernels()
    flags = os.environ.get("XLA_FLAGS", "")
    # a value that does not start with "-" is a file of flags to XLA: leave it alone
    if "--xla_backend_extra_options=" not in flags and (not flags.strip() or flags.strip().startswith("-")):
        os.environ["XLA_FLAGS"] = f"{flags} {LOOP_KERNEL_FLAG}".strip()
    return loop_kernels()


def parse_cpu_flags(text: str) -> frozenset:
    """The feature flags of the first processor in ``/proc/cpuinfo`` text (x86 ``flags``, Arm
    ``Features``)."""
    for line in text.splitlines():
        key, _, value = line.partition(":")
        if key.strip() in ("flags", "Features"):
            return frozenset(value.split())
    return frozenset()


@functools.cache
def cpu_flags() -> frozenset:
    """The CPU's feature flags from ``/proc/cpuinfo`` (Linux); empty where it cannot be read."""
    try:
        with open("/proc/cpuinfo") as f:
            return parse_cpu_flags(f.read())
    except OSError:
        return frozenset()


@functools.cache
def accepted(options: tuple) -> bool:
    """Whether this XLA knows every option of ``options`` (``((name, value), ...)``): a tiny
    program compiled with them. Only an unknown option counts as no; other errors are raised."""
    try:
        jax.jit(lambda x: x + 1).lower(jnp.zeros(2)).compile(dict(options))
    except jax.errors.JaxRuntimeError as e:
        if "No such compile option" in str(e):
            return False
        raise
    return True


def compiler_options(model: str | None = None, dtype=None, platform: str | None = None) -> dict:
    """XLA compile options for cfc_jax's programs on this machine (a new dict each call).

    ``{"xla_cpu_prefer_vector_width": 512}`` where the program runs on a CPU with AVX-512, plus
    the loop emitters for the reduced model computing in float64 (``model``, ``dtype``: the
    program's; a sweep passes them; ``platform``: its devices', default JAX's default backend).
    Each option is left out where this XLA does not know it; all are with
    ``CFC_JAX_XLA_DEFAULTS=1`` in the environment. Options only change how XLA generates code:
    results are the same to round-off (bit for bit in every comparison of docs/benchmarks.md).

    Example: ``jax.jit(jax.vmap(run), compiler_options=cfc_jax.compiler_options())``.
    """
    if model is not None:
        check_choice("model", model, tuple(MODELS))
    if dtype is not None:
        try:
            ok = np.dtype(dtype) in (np.float32, np.float64)
        except TypeError:
            ok = False
        if not ok:
            raise InputError(f"dtype must be float32, float64 or None, got {dtype!r}.")
    if platform is not None:
        check_choice("platform", platform, PLATFORMS)
    if os.environ.get(OPT_OUT) == "1":
        return {}
    opts = {}
    if (platform or jax.default_backend()) == "cpu":
        if "avx512f" in cpu_flags():
            opts.update(VECTOR_WIDTH)
        # the dtype the program computes in (a Python float is float32 without x64)
        if model == "reduced" and dtype is not None and jax.dtypes.canonicalize_dtype(dtype) == jnp.float64:
            opts.update(LOOP_EMITTERS)
    return {k: v for k, v in opts.items() if accepted(((k, v),))}


def _eager_or_debugging() -> bool:
    # disable_jit runs eagerly, and debug_nans/infs re-run a failing program op by op: both
    # need jax.jit's own path
    c = jax.config
    return bool(getattr(c, "jax_disable_jit", False) or getattr(c, "jax_debug_nans", False)
                or getattr(c, "jax_debug_infs", False))


def _nested(error: ValueError) -> bool:
    # what jax.jit raises for compiler options on a jit inside another transformation
    return "compiler_options" in str(error) and "top-level" in str(error)


def jit(fun=None, *, options=None, **kwargs):
    """``jax.jit`` that compiles with ``compiler_options()`` when called at top level.

    Why not ``jax.jit(fun, compiler_options=...)`` alone: JAX refuses compiler options on a
    ``jit`` called inside another ``jit`` or ``grad`` ("``compiler_options`` can only be passed
    to top-level ``jax.jit``"), and cfc_jax's programs are called both ways (``simulate`` at
    top level and inside a user's ``jax.jit(jax.vmap(...))`` or ``jax.grad``). The options
    matter where they apply: the reduced model's float64 sweep runs 1.3x faster with the loop
    emitters (``benchmarks/sweep_speed.py``), the full model 1.1-1.3x faster with 512-bit
    vectors on an AVX-512 CPU (``benchmarks/throughput.py``). So a call is first made to the
    ``jax.jit`` with the options; where JAX refuses them (nested), to the plain one, which the
    outer program inlines and compiles with its own options.

    ``options``: a function of no arguments giving the options instead (a sweep's program
    passes its model, dtype and platform to ``compiler_options``); called once, at the first
    call, so that importing cfc_jax starts no JAX backend. Without options (another CPU,
    ``CFC_JAX_XLA_DEFAULTS=1``), under ``jax.disable_jit`` or ``debug_nans``/``debug_infs``,
    every call is the plain ``jax.jit``."""
    if fun is None:
        return functools.partial(jit, options=options, **kwargs)
    if "compiler_options" in kwargs:
        raise TypeError("cfc_jax._compile.jit chooses the compiler options itself")
    plain = functools.cache(lambda: jax.jit(fun, **kwargs))
    options = functools.cache(options or compiler_options)
    tuned = functools.cache(lambda: jax.jit(fun, compiler_options=options(), **kwargs) if options() else None)

    @functools.wraps(fun)
    def call(*args, **kw):
        program = tuned()
        if program is None or _eager_or_debugging():
            return plain()(*args, **kw)
        try:
            return program(*args, **kw)
        except ValueError as e:
            if not _nested(e):
                raise
        return plain()(*args, **kw)

    call.lower = lambda *a, **k: (tuned() or plain()).lower(*a, **k)
    call.cache_size = lambda: plain()._cache_size() + (tuned()._cache_size() if tuned() is not None else 0)
    return call


def max_host_devices() -> int:
    """The most CPU devices ``use_host_devices`` makes: 8 per core (XLA starts threads per
    device, and aborts when it cannot)."""
    return 8 * (os.cpu_count() or 1)


def use_host_devices(n: int) -> None:
    """Split this machine's CPU into ``n`` JAX devices (``jax_num_cpu_devices``), so a
    sweep's batch is sharded over ``n`` cores, and compile loops as single kernels
    (``use_loop_kernels``). Must run before any JAX computation."""
    n = whole_number("use_host_devices: n (devices)", n, 1)
    if n > max_host_devices():
        raise InputError(f"use_host_devices: n={n:,} devices is more than {max_host_devices()} (8 per core of this "
                         "machine); XLA starts a thread per device.")
    use_loop_kernels()
    if backend_started():
        if len(jax.devices("cpu")) == n:
            return
        raise RuntimeError(
            f"use_host_devices({n}) must come before any JAX computation; JAX already runs with "
            f"{len(jax.devices('cpu'))} CPU device(s)."
        )
    jax.config.update("jax_num_cpu_devices", int(n))
