"""Fixed-step integrators for ``x' = f(t, x)`` over a pytree state.

Kept apart from the physics (as trajax's ``integrators.py``): each returns the
state after one step of size ``dt``.
"""

from __future__ import annotations

import jax

_tm = jax.tree_util.tree_map


def _axpy(a, x, y):
    return _tm(lambda xi, yi: yi + a * xi, x, y)


def rk4(f, t, x, dt, k1=None, scan_stages=False):
    """Classical 4th-order Runge-Kutta; stable for ``|lambda dt| < ~2.8`` on the real axis.

    ``k1``: ``f(t, x)`` if the caller has it already (the sweep evaluates it for its metrics).
    ``scan_stages``: run the stages as a ``lax.scan`` over the nodes, so that ``f`` is traced
    and compiled once instead of four times. For the full model this compiles in 2.2 s instead
    of 3.6 s (its reverse-mode gradient in 9 s instead of 19 s) and runs faster too; the
    reduced model's small step runs faster unrolled (BENCHMARKS.md). Same arithmetic either way.
    """
    if not scan_stages:
        k1 = f(t, x) if k1 is None else k1
        k2 = f(t + 0.5 * dt, _axpy(0.5 * dt, k1, x))
        k3 = f(t + 0.5 * dt, _axpy(0.5 * dt, k2, x))
        k4 = f(t + dt, _axpy(dt, k3, x))
        return _tm(lambda xi, a, b, c, d: xi + dt / 6.0 * (a + 2.0 * (b + c) + d), x, k1, k2, k3, k4)
    dtype = jax.numpy.result_type(dt)

    def stage(k, node):
        h = node * dt
        k = f(t + h, _axpy(h, k, x))
        return k, k

    if k1 is None:
        # the first node is 0: x + 0 * k = x and t + 0 = t exactly (k starts at zero)
        _, ks = jax.lax.scan(stage, _tm(jax.numpy.zeros_like, x), jax.numpy.array([0.0, 0.5, 0.5, 1.0], dtype))
        return _tm(lambda xi, a: xi + dt / 6.0 * (a[0] + 2.0 * (a[1] + a[2]) + a[3]), x, ks)
    _, ks = jax.lax.scan(stage, k1, jax.numpy.array([0.5, 0.5, 1.0], dtype))
    return _tm(lambda xi, a0, a: xi + dt / 6.0 * (a0 + 2.0 * (a[0] + a[1]) + a[2]), x, k1, ks)


def euler(f, t, x, dt, k1=None, scan_stages=False):
    """Explicit (forward) Euler, first order; stable for ``|1 + lambda dt| <= 1``."""
    return _axpy(dt, f(t, x) if k1 is None else k1, x)


INTEGRATORS = {"rk4": rk4, "euler": euler}
ORDER = {"rk4": 4, "euler": 1}


def amplification(integrator: str, z):
    """Stability function ``R(z)`` of the integrator for ``x' = lambda x``, ``z = lambda dt``."""
    if integrator == "rk4":
        return 1 + z + z**2 / 2 + z**3 / 6 + z**4 / 24
    return 1 + z
