"""Fixed-step integrators for ``x' = f(t, x)`` over a pytree state.

Kept apart from the physics (as trajax's ``integrators.py``): each returns the
state after one step of size ``dt``.
"""

from __future__ import annotations

import jax

_tm = jax.tree_util.tree_map


def _axpy(a, x, y):
    return _tm(lambda xi, yi: yi + a * xi, x, y)


def rk4(f, t, x, dt, k1=None):
    """Classical 4th-order Runge-Kutta; stable for ``|lambda dt| < ~2.8`` on the real axis.

    ``k1``: ``f(t, x)`` if the caller has it already (the sweep evaluates it for its metrics)."""
    k1 = f(t, x) if k1 is None else k1
    k2 = f(t + 0.5 * dt, _axpy(0.5 * dt, k1, x))
    k3 = f(t + 0.5 * dt, _axpy(0.5 * dt, k2, x))
    k4 = f(t + dt, _axpy(dt, k3, x))
    return _tm(lambda xi, a, b, c, d: xi + dt / 6.0 * (a + 2.0 * (b + c) + d), x, k1, k2, k3, k4)


def euler(f, t, x, dt, k1=None):
    """Explicit (forward) Euler, first order; stable for ``|1 + lambda dt| <= 1``."""
    return _axpy(dt, f(t, x) if k1 is None else k1, x)


INTEGRATORS = {"rk4": rk4, "euler": euler}
ORDER = {"rk4": 4, "euler": 1}


def amplification(integrator: str, z):
    """Stability function ``R(z)`` of the integrator for ``x' = lambda x``, ``z = lambda dt``."""
    if integrator == "rk4":
        return 1 + z + z**2 / 2 + z**3 / 6 + z**4 / 24
    return 1 + z
