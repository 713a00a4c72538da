"""SciPy: one ``solve_ivp`` call per parameter combination (the MATLAB ``ode45`` habit).

Adaptive RK45 with tight tolerances and ``max_step = dt``, so its answer is checked
against the fixed-step RK4 of the others to 1e-6 relative."""

import numpy as np
from scipy.integrate import solve_ivp

from .model import desired_of, full_rhs, reduced_rhs


def run(model, X, Ps, dt, n_steps):
    rhs = full_rhs if model == "full" else reduced_rhs
    # the right-hand sides take the desired motion as arguments (see model.py)
    f = lambda t, y, P: np.array(rhs(*y, *desired_of(t, P), P))  # noqa: E731
    out = np.empty_like(X)
    T = dt * n_steps
    for b in range(X.shape[0]):
        P = Ps[b]
        sol = solve_ivp(lambda t, y: f(t, y, P), (0.0, T), X[b], method="RK45", rtol=1e-10, atol=1e-12,
                        max_step=dt)
        out[b] = sol.y[:, -1]
    return out
