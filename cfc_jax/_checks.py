"""The checks every entry point shares: one home for each rule about a user's input.

Every refusal is an ``InputError`` (a ``ValueError``) with one line that names the value and
what would be accepted; the command line exits 2 on it and 1 on anything else.
"""

from __future__ import annotations

import difflib
import functools
import inspect
import math
import os
from typing import Any

import jax
import numpy as np


class InputError(ValueError):
    """A value given by the user that cannot run: the message names it and what would do."""


def is_concrete(x: Any) -> bool:
    """Whether ``x`` is a value rather than a tracer of ``jit``, ``vmap`` or ``grad``."""
    return not isinstance(x, jax.core.Tracer)


def _described(value) -> str:
    dtype = getattr(value, "dtype", None)
    if dtype is not None and jax.dtypes.issubdtype(dtype, jax.dtypes.prng_key):
        return "a jax.random key"
    if dtype is not None and getattr(value, "shape", ()) != ():
        return f"an array of {dtype}"
    return f"{value!r}" if dtype is None else f"{value!r} ({dtype})"


def real_dtype(name: str, value) -> None:
    """Refuse ``value`` (concrete or traced) unless its type is a real number or an array of
    integers or floats: booleans, strings, complex numbers, ``None`` and object arrays are
    refused, never cast (NumPy would drop an imaginary part with only a warning)."""
    if value is None or isinstance(value, (bool, np.bool_, str, bytes, complex, np.complexfloating)):
        raise InputError(f"{name} must be a real number or an array of them, got {_described(value)}.")
    if isinstance(value, (list, tuple)):  # NumPy would turn [1.0, True] into [1.0, 1.0]
        for v in value:
            if type(v) is int and not -1e308 < v < 1e308:
                raise InputError(f"{name} must be a real number or an array of them, got an integer beyond the "
                                 "float range.")
            if type(v) not in (float, int):  # the common case, ~30 ns an element
                real_dtype(name, v)
        return
    if isinstance(value, np.ma.MaskedArray):  # its masked entries would be used as numbers
        raise InputError(f"{name} must be a real number or an array of them, got a masked array (fill it: "
                         "np.ma.filled(a, value), or drop the masked entries).")
    if isinstance(value, jax.ShapeDtypeStruct):
        raise InputError(f"{name} must be a real number or an array of them, got a shape-and-dtype description "
                         f"({value}).")
    if isinstance(value, int) and not -1e308 < value < 1e308:
        raise InputError(f"{name} must be a real number or an array of them, got an integer beyond the float range.")
    if isinstance(value, int) and not -2**63 <= value < 2**63:  # a real number (reals() passes it as a float)
        return
    dtype = getattr(value, "dtype", None)
    if dtype is None:
        try:
            dtype = np.asarray(value).dtype
        except (TypeError, ValueError):
            raise InputError(f"{name} must be a real number or an array of them, got {_described(value)}.") from None
    try:
        kind = np.dtype(dtype).kind
    except TypeError:  # a jax.random key's dtype
        kind = "V"
    if kind == "V" and dtype == jax.numpy.bfloat16:  # (NumPy does not know it as a float)
        kind = "f"
    if kind not in "iuf":
        raise InputError(f"{name} must be a real number or an array of them, got {_described(value)}.")


def reals(*names: str, finite: bool = False):
    """Decorate a function so that its arguments ``names`` (where given) pass ``real_dtype``
    before it runs, under tracing too; ``None`` passes where it is the argument's default. A
    list or tuple is passed on as a NumPy array; ``finite``: concrete values must be finite.
    The wrapped function keeps its name, docstring and signature."""

    def wrap(fn):
        sig = inspect.signature(fn)
        none_ok = {n for n in names if sig.parameters[n].default is None}

        @functools.wraps(fn)
        def checked(*args, **kwargs):
            bound = sig.bind(*args, **kwargs)
            given = bound.arguments
            for name in names:
                if name in given and not (given[name] is None and name in none_ok):
                    v = given[name]
                    real_dtype(name, v)
                    if isinstance(v, (list, tuple)):
                        given[name] = v = np.asarray(v, dtype=float)
                    if type(v) is int and not -2**63 <= v < 2**63:  # (JAX takes no integer beyond 64 bits)
                        given[name] = v = float(v)
                    if finite and is_concrete(v) and not np.all(np.isfinite(np.asarray(v))):
                        raise InputError(f"{name} must be finite, got {_described(v)}.")
                    if finite and is_concrete(v) and not isinstance(v, jax.Array):  # JAX converts it to its float
                        top = float(jax.numpy.finfo(jax.numpy.result_type(float)).max)
                        if np.any(np.abs(np.asarray(v, dtype=float)) > top):
                            raise InputError(f"{name} overflows {jax.numpy.result_type(float)}, JAX's float "
                                             f"(jax_enable_x64 is off): got {_described(v)}.")
            return fn(*bound.args, **bound.kwargs)

        return checked

    return wrap


def real_array(name: str, value) -> np.ndarray:
    """``value`` (concrete) as a float NumPy array, after ``real_dtype``'s refusals."""
    real_dtype(name, value)
    return np.asarray(value, dtype=float)


def real_number(name: str, value) -> float:
    """``value`` as one real ``float`` (a Python, NumPy or 0-d JAX number), after ``real_dtype``."""
    real_dtype(name, value)
    if not is_concrete(value):
        raise InputError(f"{name} must be a concrete number, not a value traced by jax.jit, vmap or grad.")
    if np.ndim(value) != 0:
        raise InputError(f"{name} must be one number, got an array of shape {np.shape(value)}.")
    return float(value)


def suggest(name: str, choices) -> str:
    """`` Did you mean 'x'?`` for the choices closest to ``name`` (case folded first), or ``""``."""
    choices = tuple(choices)
    folded = [c for c in choices if c.lower() == str(name).lower()]
    close = folded or difflib.get_close_matches(str(name), choices, n=3, cutoff=0.5)
    return f" Did you mean {', '.join(repr(c) for c in close)}?" if close else ""


def check_choice(what: str, value, choices) -> None:
    """Refuse ``value`` unless it is one of ``choices`` (names exact, case included)."""
    choices = tuple(choices)
    if not isinstance(value, str) or value not in choices:
        raise InputError(f"{what} must be one of {choices}, got {value!r}." + suggest(str(value), choices))


def flag(name: str, value, none_ok: bool = False) -> bool | None:
    """``value`` as a ``bool`` (Python or NumPy); ``None`` too with ``none_ok``. Anything else is
    refused: a string ``"no"`` is true to Python, so a flag is never read by its truth value."""
    if value is None and none_ok:
        return None
    if not isinstance(value, (bool, np.bool_)):
        raise InputError(f"{name} must be True or False{' or None' if none_ok else ''}, got {value!r}.")
    return bool(value)


def whole_number(name: str, value, minimum: int = 0, integral_floats: bool = False) -> int:
    """``value`` as an ``int >= minimum``; booleans are refused. ``integral_floats``: a float
    with an integral value (``5.0``) is taken too."""
    ok = not isinstance(value, bool) and isinstance(value, (int, np.integer))
    if not ok and integral_floats and isinstance(value, (float, np.floating)):
        try:
            ok = float(value).is_integer()
        except (TypeError, ValueError, OverflowError):
            ok = False
    n = (int(float(value)) if integral_floats else int(value)) if ok else None
    if n is None or n < minimum:
        raise InputError(f"{name} must be a whole number >= {minimum}, got {value!r}.")
    return n


def seconds(name: str, value, accepted: str = "") -> float:
    """``value`` as a positive finite number of seconds; ``accepted`` names what else the
    caller takes (``", None or 'auto'"``)."""
    if not is_concrete(value):
        raise InputError(f"{name} must be a concrete number of seconds (it decides the run's length or steps), not a "
                         "value traced by jax.jit, vmap or grad: close over it, or mark it static.")
    bad = InputError(f"{name} must be a positive finite number of seconds{accepted}, got {value!r}.")
    try:
        v = real_number(name, value)
    except InputError:
        raise bad from None
    if not (math.isfinite(v) and v > 0):
        raise bad
    return v


def mem_available() -> float:
    """Bytes of memory this machine has free (``MemAvailable``; ``inf`` where unknown)."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return float(line.split()[1]) * 1024.0
    except OSError:
        pass
    try:
        return float(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_AVPHYS_PAGES"))
    except (ValueError, OSError, AttributeError):
        return float("inf")


def check_memory(n_bytes: float, what: str, hint: str) -> None:
    """Refuse work whose arrays would not fit in the memory this machine has free."""
    avail = mem_available()
    if n_bytes > 0.8 * avail:
        raise InputError(f"{what} would need about {n_bytes / 2**30:.3g} GiB of memory and "
                         f"{avail / 2**30:.3g} GiB are free; {hint}.")
