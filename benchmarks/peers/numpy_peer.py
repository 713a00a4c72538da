"""NumPy, vectorized over the batch: RK4 of the full or reduced model, one array op per term.

The time-only desired motion is evaluated once per stage time for the whole batch (scalars),
and every array stays in the batch's dtype (time and step included)."""

import numpy as np

from .model import desired_of, full_rhs, reduced_rhs


def rk4(rhs, x, P, dt, n_steps):
    dtype = x[0].dtype
    dt = dtype.type(dt)
    h2, s6 = dtype.type(0.5) * dt, dt / dtype.type(6.0)
    # the trajectory parameters are the same for the whole batch
    Pt = tuple(dtype.type(np.ravel(v)[0]) for v in P)
    for i in range(n_steps):
        t = dtype.type(i) * dt
        d0, dh, d1 = desired_of(t, Pt), desired_of(t + h2, Pt), desired_of(t + dt, Pt)
        k1 = rhs(*x, *d0, P)
        k2 = rhs(*[a + h2 * b for a, b in zip(x, k1)], *dh, P)
        k3 = rhs(*[a + h2 * b for a, b in zip(x, k2)], *dh, P)
        k4 = rhs(*[a + dt * b for a, b in zip(x, k3)], *d1, P)
        x = [a + s6 * (b + 2 * (c + d) + e) for a, b, c, d, e in zip(x, k1, k2, k3, k4)]
    return x


def run_full(x0, P, dt, n_steps):
    """``x0``: six ``(B,)`` arrays; ``P``: tuple of ``(B,)`` arrays (``model.NAMES``)."""
    return rk4(full_rhs, list(x0), P, dt, n_steps)


def run_reduced(x0, P, dt, n_steps):
    return rk4(reduced_rhs, list(x0), P, dt, n_steps)
