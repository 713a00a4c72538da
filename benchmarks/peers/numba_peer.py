"""Numba: scalar RK4 per sample, samples in parallel with ``prange`` (all cores)."""

import types

import numba
import numpy as np

from . import model

# Compile the shared model functions with their globals pointing at each other's
# compiled versions (the NumPy peer runs the very same source).
_ns = {"np": np}
for _name in ("_softplus", "_sigmoid", "desired", "full_rhs", "reduced_rhs"):
    _fn = getattr(model, _name)
    _ns[_name] = numba.njit(types.FunctionType(_fn.__code__, _ns, _name, _fn.__defaults__))
_full, _red = _ns["full_rhs"], _ns["reduced_rhs"]


@numba.njit
def _row(Pm, b):
    # the 26 parameters of sample b as a tuple (numba needs a fixed-length tuple to unpack)
    return (Pm[b, 0], Pm[b, 1], Pm[b, 2], Pm[b, 3], Pm[b, 4], Pm[b, 5], Pm[b, 6], Pm[b, 7], Pm[b, 8], Pm[b, 9],
            Pm[b, 10], Pm[b, 11], Pm[b, 12], Pm[b, 13], Pm[b, 14], Pm[b, 15], Pm[b, 16], Pm[b, 17], Pm[b, 18],
            Pm[b, 19], Pm[b, 20], Pm[b, 21], Pm[b, 22], Pm[b, 23], Pm[b, 24], Pm[b, 25])


@numba.njit(parallel=True)
def run_full(X, Pm, dt, n_steps):
    """``X``: ``(B, 6)`` states; ``Pm``: ``(B, 26)`` parameters (``model.NAMES``)."""
    out = np.empty_like(X)
    for b in numba.prange(X.shape[0]):
        P = _row(Pm, b)
        x0, x1, x2, x3, x4, x5 = X[b, 0], X[b, 1], X[b, 2], X[b, 3], X[b, 4], X[b, 5]
        t = 0.0
        h2 = 0.5 * dt
        for _ in range(n_steps):
            a0, a1, a2, a3, a4, a5 = _full(t, x0, x1, x2, x3, x4, x5, P)
            b0, b1, b2, b3, b4, b5 = _full(t + h2, x0 + h2 * a0, x1 + h2 * a1, x2 + h2 * a2, x3 + h2 * a3,
                                           x4 + h2 * a4, x5 + h2 * a5, P)
            c0, c1, c2, c3, c4, c5 = _full(t + h2, x0 + h2 * b0, x1 + h2 * b1, x2 + h2 * b2, x3 + h2 * b3,
                                           x4 + h2 * b4, x5 + h2 * b5, P)
            d0, d1, d2, d3, d4, d5 = _full(t + dt, x0 + dt * c0, x1 + dt * c1, x2 + dt * c2, x3 + dt * c3,
                                           x4 + dt * c4, x5 + dt * c5, P)
            s = dt / 6.0
            x0 += s * (a0 + 2.0 * (b0 + c0) + d0)
            x1 += s * (a1 + 2.0 * (b1 + c1) + d1)
            x2 += s * (a2 + 2.0 * (b2 + c2) + d2)
            x3 += s * (a3 + 2.0 * (b3 + c3) + d3)
            x4 += s * (a4 + 2.0 * (b4 + c4) + d4)
            x5 += s * (a5 + 2.0 * (b5 + c5) + d5)
            t += dt
        out[b, 0], out[b, 1], out[b, 2], out[b, 3], out[b, 4], out[b, 5] = x0, x1, x2, x3, x4, x5
    return out


@numba.njit(parallel=True)
def run_reduced(X, Pm, dt, n_steps):
    """``X``: ``(B, 3)`` states ``(c_tau, c_tau', c_n)``; ``Pm``: ``(B, 26)``."""
    out = np.empty_like(X)
    for b in numba.prange(X.shape[0]):
        P = _row(Pm, b)
        x0, x1, x2 = X[b, 0], X[b, 1], X[b, 2]
        t = 0.0
        h2 = 0.5 * dt
        for _ in range(n_steps):
            a0, a1, a2 = _red(t, x0, x1, x2, P)
            b0, b1, b2 = _red(t + h2, x0 + h2 * a0, x1 + h2 * a1, x2 + h2 * a2, P)
            c0, c1, c2 = _red(t + h2, x0 + h2 * b0, x1 + h2 * b1, x2 + h2 * b2, P)
            d0, d1, d2 = _red(t + dt, x0 + dt * c0, x1 + dt * c1, x2 + dt * c2, P)
            s = dt / 6.0
            x0 += s * (a0 + 2.0 * (b0 + c0) + d0)
            x1 += s * (a1 + 2.0 * (b1 + c1) + d1)
            x2 += s * (a2 + 2.0 * (b2 + c2) + d2)
            t += dt
        out[b, 0], out[b, 1], out[b, 2] = x0, x1, x2
    return out
