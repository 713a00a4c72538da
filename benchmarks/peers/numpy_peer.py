"""NumPy, vectorized over the batch: RK4 of the full or reduced model, one array op per term."""


from .model import full_rhs, reduced_rhs


def rk4(rhs, x, P, dt, n_steps, t0=0.0):
    t = t0
    for _ in range(n_steps):
        k1 = rhs(t, *x, P)
        k2 = rhs(t + 0.5 * dt, *[a + 0.5 * dt * b for a, b in zip(x, k1)], P)
        k3 = rhs(t + 0.5 * dt, *[a + 0.5 * dt * b for a, b in zip(x, k2)], P)
        k4 = rhs(t + dt, *[a + dt * b for a, b in zip(x, k3)], P)
        x = [a + dt / 6.0 * (b + 2.0 * (c + d) + e) for a, b, c, d, e in zip(x, k1, k2, k3, k4)]
        t = t + dt
    return x


def run_full(x0, P, dt, n_steps):
    """``x0``: six ``(B,)`` arrays; ``P``: tuple of floats or ``(B,)`` arrays."""
    return rk4(full_rhs, list(x0), P, dt, n_steps)


def run_reduced(x0, P, dt, n_steps):
    return rk4(reduced_rhs, list(x0), P, dt, n_steps)
