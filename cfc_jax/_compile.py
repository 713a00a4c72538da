"""XLA compile options for this machine: what cfc_jax's own programs are compiled with.

XLA's CPU backend asks LLVM for 256-bit vectors even where the CPU has 512-bit ones
(AVX-512). On the 2-core Intel AVX-512 machine of BENCHMARKS.md ("Fifth session: 512-bit
vectors"), ``xla_cpu_prefer_vector_width=512`` made the full model's rollout 1.3x faster in
float64 and 1.1x in float32 (B 4096, 2 devices, the same bits), and left the reduced
model's sweep and the reverse-mode gradient as they were. So cfc_jax asks for 512-bit vectors
where the CPU has them (``avx512f`` in ``/proc/cpuinfo``), and nowhere else.

The reduced model's float64 sweep also compiles with XLA's loop emitters
(``xla_cpu_use_fusion_emitters=False``: 1.3x faster on that machine, the same bits; 1.3x
slower for float32, no gain for the full model).

``compiler_options()`` is public: a program of the user's own (``jax.jit(jax.vmap(simulate))``)
compiles with XLA's defaults unless it is given these, ``jax.jit(f, compiler_options=...)``.
"""

from __future__ import annotations

import functools
import inspect
import os

import jax
import jax.numpy as jnp

VECTOR_WIDTH = {"xla_cpu_prefer_vector_width": 512}
LOOP_EMITTERS = {"xla_cpu_use_fusion_emitters": False}


# CFC_JAX_XLA_DEFAULTS=1: compile everything with XLA's defaults (an opt-out; the choice rests
# on measurements of one Intel machine)
OPT_OUT = "CFC_JAX_XLA_DEFAULTS"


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
    results are the same to round-off (bit for bit in every comparison in BENCHMARKS.md).

    Example: ``jax.jit(jax.vmap(run), compiler_options=cfc_jax.compiler_options())``.
    """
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


def _top_level() -> bool:
    # JAX takes compiler options on a top-level jit only (a jit called inside another
    # transformation is inlined into the outer program, which compiles with the outer options)
    try:
        from jax._src.core import trace_state_clean
    except ImportError:  # another JAX: no options rather than an error
        return False
    return trace_state_clean()


def jit(fun=None, **kwargs):
    """``jax.jit`` with ``compiler_options()`` where this JAX's ``jit`` takes them and the call
    is not inside another transformation (decided per call; the options at the first call,
    so that importing cfc_jax starts no JAX backend). Inside ``jit``, ``vmap`` or ``grad`` it is
    the plain ``jax.jit``: the outer program's options apply."""
    if fun is None:
        return functools.partial(jit, **kwargs)
    if "compiler_options" in kwargs:
        raise TypeError("cfc_jax._compile.jit chooses the compiler options itself")
    # the two jit objects trace ``fun`` separately: a program used both at top level and
    # inside a transformation is traced once for each
    build = functools.cache(lambda: jax.jit(fun, **kwargs, **_jit_kwargs()))
    plain = functools.cache(lambda: jax.jit(fun, **kwargs))

    @functools.wraps(fun)
    def call(*args, **kw):
        return (build() if _top_level() else plain())(*args, **kw)

    call.jitted = build  # the jax.jit object
    call.lower = lambda *a, **k: build().lower(*a, **k)
    call._cache_size = lambda: build()._cache_size() + plain()._cache_size()
    return call


def _jit_kwargs() -> dict:
    opts = compiler_options()
    if opts and "compiler_options" in inspect.signature(jax.jit).parameters:
        return {"compiler_options": opts}
    return {}
