"""Numba, as a careful Numba user writes it: scalar RK4 per sample, samples in parallel with
``prange`` (all cores), ``fastmath=True``, the time-only desired motion tabulated once per
stage time for the whole batch before the loop, and float32 runs computed in float32 (time,
step, literals and table included: the model's constants are recompiled as float32 globals).
"""

import types

import numba
import numpy as np

from . import model

_FNS = ("_softplus", "_sigmoid", "desired", "desired_of", "full_rhs", "reduced_rhs")


def _compile(dtype):
    # Compile the shared model source with its globals pointing at each other's compiled
    # versions and its constants in ``dtype`` (the NumPy peer runs the very same source).
    c = np.dtype(dtype).type
    ns = {"np": np, "ZERO": c(0.0), "HALF": c(0.5), "ONE": c(1.0), "TWO": c(2.0)}
    for name in _FNS:
        fn = getattr(model, name)
        ns[name] = numba.njit(fastmath=True)(types.FunctionType(fn.__code__, ns, name, fn.__defaults__))
    full, red, desired_of = ns["full_rhs"], ns["reduced_rhs"], ns["desired_of"]

    @numba.njit(fastmath=True)
    def row(Pm, b):
        # the 26 parameters of sample b as a tuple (numba needs a fixed-length tuple to unpack)
        return (Pm[b, 0], Pm[b, 1], Pm[b, 2], Pm[b, 3], Pm[b, 4], Pm[b, 5], Pm[b, 6], Pm[b, 7], Pm[b, 8], Pm[b, 9],
                Pm[b, 10], Pm[b, 11], Pm[b, 12], Pm[b, 13], Pm[b, 14], Pm[b, 15], Pm[b, 16], Pm[b, 17], Pm[b, 18],
                Pm[b, 19], Pm[b, 20], Pm[b, 21], Pm[b, 22], Pm[b, 23], Pm[b, 24], Pm[b, 25])

    @numba.njit(fastmath=True)
    def stages(tab, i):
        # the desired motion at t_i, t_i + dt/2 and t_i + dt (RK4's three stage times)
        return (tab[2 * i, 0], tab[2 * i, 1], tab[2 * i, 2], tab[2 * i + 1, 0], tab[2 * i + 1, 1],
                tab[2 * i + 1, 2], tab[2 * i + 2, 0], tab[2 * i + 2, 1], tab[2 * i + 2, 2])

    @numba.njit(fastmath=True)
    def table(P0, dt, n_steps):
        # (pos_d, vel_d, acc_d) at t_i, t_i + dt/2 for every step, and at t_n: time only
        tab = np.empty((2 * n_steps + 1, 3), dtype=P0.dtype)
        h2 = dt * c(0.5)
        P = (P0[0], P0[1], P0[2], P0[3], P0[4], P0[5], P0[6], P0[7], P0[8], P0[9], P0[10], P0[11], P0[12],
             P0[13], P0[14], P0[15], P0[16], P0[17], P0[18], P0[19], P0[20], P0[21], P0[22], P0[23], P0[24],
             P0[25])
        for i in range(n_steps + 1):
            t = c(i) * dt
            tab[2 * i, 0], tab[2 * i, 1], tab[2 * i, 2] = desired_of(t, P)
            if i < n_steps:
                tab[2 * i + 1, 0], tab[2 * i + 1, 1], tab[2 * i + 1, 2] = desired_of(t + h2, P)
        return tab

    @numba.njit(parallel=True, fastmath=True)
    def run_full(X, Pm, dt, n_steps):
        dt = c(dt)
        tab = table(Pm[0], dt, n_steps)
        out = np.empty_like(X)
        h2, s6 = dt * c(0.5), dt / c(6.0)
        for b in numba.prange(X.shape[0]):
            P = row(Pm, b)
            x0, x1, x2, x3, x4, x5 = X[b, 0], X[b, 1], X[b, 2], X[b, 3], X[b, 4], X[b, 5]
            for i in range(n_steps):
                p0, v0, a0_, ph, vh, ah, p1, v1, a1_ = stages(tab, i)
                a0, a1, a2, a3, a4, a5 = full(x0, x1, x2, x3, x4, x5, p0, v0, a0_, P)
                b0, b1, b2, b3, b4, b5 = full(x0 + h2 * a0, x1 + h2 * a1, x2 + h2 * a2, x3 + h2 * a3,
                                              x4 + h2 * a4, x5 + h2 * a5, ph, vh, ah, P)
                c0, c1, c2, c3, c4, c5 = full(x0 + h2 * b0, x1 + h2 * b1, x2 + h2 * b2, x3 + h2 * b3,
                                              x4 + h2 * b4, x5 + h2 * b5, ph, vh, ah, P)
                d0, d1, d2, d3, d4, d5 = full(x0 + dt * c0, x1 + dt * c1, x2 + dt * c2, x3 + dt * c3,
                                              x4 + dt * c4, x5 + dt * c5, p1, v1, a1_, P)
                x0 += s6 * (a0 + c(2.0) * (b0 + c0) + d0)
                x1 += s6 * (a1 + c(2.0) * (b1 + c1) + d1)
                x2 += s6 * (a2 + c(2.0) * (b2 + c2) + d2)
                x3 += s6 * (a3 + c(2.0) * (b3 + c3) + d3)
                x4 += s6 * (a4 + c(2.0) * (b4 + c4) + d4)
                x5 += s6 * (a5 + c(2.0) * (b5 + c5) + d5)
            out[b, 0], out[b, 1], out[b, 2], out[b, 3], out[b, 4], out[b, 5] = x0, x1, x2, x3, x4, x5
        return out

    @numba.njit(parallel=True, fastmath=True)
    def run_reduced(X, Pm, dt, n_steps):
        dt = c(dt)
        tab = table(Pm[0], dt, n_steps)
        out = np.empty_like(X)
        h2, s6 = dt * c(0.5), dt / c(6.0)
        for b in numba.prange(X.shape[0]):
            P = row(Pm, b)
            x0, x1, x2 = X[b, 0], X[b, 1], X[b, 2]
            for i in range(n_steps):
                p0, v0, a0_, ph, vh, ah, p1, v1, a1_ = stages(tab, i)
                a0, a1, a2 = red(x0, x1, x2, p0, v0, a0_, P)
                b0, b1, b2 = red(x0 + h2 * a0, x1 + h2 * a1, x2 + h2 * a2, ph, vh, ah, P)
                c0, c1, c2 = red(x0 + h2 * b0, x1 + h2 * b1, x2 + h2 * b2, ph, vh, ah, P)
                d0, d1, d2 = red(x0 + dt * c0, x1 + dt * c1, x2 + dt * c2, p1, v1, a1_, P)
                x0 += s6 * (a0 + c(2.0) * (b0 + c0) + d0)
                x1 += s6 * (a1 + c(2.0) * (b1 + c1) + d1)
                x2 += s6 * (a2 + c(2.0) * (b2 + c2) + d2)
            out[b, 0], out[b, 1], out[b, 2] = x0, x1, x2
        return out

    return run_full, run_reduced


_COMPILED = {}


def _get(dtype):
    key = np.dtype(dtype).name
    if key not in _COMPILED:
        _COMPILED[key] = _compile(key)
    return _COMPILED[key]


def run_full(X, Pm, dt, n_steps):
    """``X``: ``(B, 6)`` states; ``Pm``: ``(B, 26)`` parameters (``model.NAMES``), same dtype;
    the trajectory fields are taken from the first row (the same for the whole batch)."""
    return _get(X.dtype)[0](X, Pm, dt, n_steps)


def run_reduced(X, Pm, dt, n_steps):
    """``X``: ``(B, 3)`` states ``(c_tau, c_tau', c_n)``; ``Pm``: ``(B, 26)``."""
    return _get(X.dtype)[1](X, Pm, dt, n_steps)
