r"""The flexible environment: surface profile, contact force and friction.

Eqs (13), (14), (57), (74), with the sign conventions of ``cfc_jax._params``:
the real surface is ``s(c_tau) = c_n_nom + h * shape(c_tau)`` with the nominal
surface ``c_n_nom = 0``; the normal force is ``F_en = k_e min(c_n - s, 0) <= 0``;
friction on the tool is ``-mu |F_en| sign(c_tau')``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from ._checks import reals
from ._params import Params, takes_params


def _smooth_step(z):
    # 0 -> 1 over |z| ~ 2; tanh keeps the edge analytic, so every order of derivative exists.
    return 0.5 * (1.0 + jnp.tanh(z))


def _smooth_relu(z, w):
    # w * softplus(z / w): a ramp corner rounded over a width ~ w.
    return w * jax.nn.softplus(z / w)


@takes_params
@reals("x", finite=True)
def surface(p: Params, x):
    r"""Height of the real surface ``s(x)`` [m] at path position ``x = c_tau`` [m].

    Profiles (``p.profile``, static), each differentiable in ``h, x_defect, w_edge,
    L_defect``; ``S(z) = (1 + tanh z) / 2`` is the smooth edge:

    - ``"step"``: ``h S((x - x_d)/w)``, the paper's cavity from ``x_defect`` on.
    - ``"uniform"``: ``h`` everywhere (the setting of the closed forms, eqs 49-64).
    - ``"cavity"``: ``h [S((x - x_d)/w) - S((x - x_d - L)/w)]``, length ``L_defect``.
    - ``"ramp"``: from 0 at ``x_d`` to ``h`` at ``x_d + L`` (corners rounded over ``w``).
    - ``"sine"``: waviness ``h S((x - x_d)/w) sin^2(pi (x - x_d) / L)``, wavelength ``L``.
    """
    z = x - p.x_defect
    if p.profile == "step":
        return p.h * _smooth_step(z / p.w_edge)
    if p.profile == "uniform":
        return p.h + 0.0 * x
    if p.profile == "cavity":
        return p.h * (_smooth_step(z / p.w_edge) - _smooth_step((z - p.L_defect) / p.w_edge))
    if p.profile == "ramp":
        return p.h * (_smooth_relu(z, p.w_edge) - _smooth_relu(z - p.L_defect, p.w_edge)) / p.L_defect
    if p.profile == "sine":
        return p.h * _smooth_step(z / p.w_edge) * jnp.sin(jnp.pi * z / p.L_defect) ** 2
    raise ValueError(f"unknown profile {p.profile!r}")


def surface_and_slope(p: Params, x):
    """``(s(x), ds/dx)``: height [m] and slope [-] by forward-mode differentiation."""
    return jax.jvp(lambda xx: surface(p, xx), (x,), (jnp.ones_like(x),))


def _safe_eps(eps):
    # Double-where: the smooth branch never sees eps = 0, so its gradient stays finite.
    on = eps > 0
    return on, jnp.where(on, eps, 1.0)


def _branch(eps, smooth, exact):
    """``smooth(eps)`` where ``eps > 0``, else ``exact()``, computing only what is used where
    it can: a concrete ``eps`` (a fixed field of a sweep, a constant closed over) picks the
    branch while tracing; a traced scalar one (an optimization's parameters: the same
    smoothing for the whole batch) picks it at run time (``lax.cond``: full model, 2-gain
    forward-mode gradient over 256 scenarios 1.14 s -> 0.91 s); only a batched one (a sweep
    over the smoothing itself) evaluates both and selects per sample."""
    if not isinstance(eps, jax.core.Tracer):
        e = np.asarray(eps)
        if e.ndim == 0:
            return smooth(eps) if e > 0 else exact()
    on, safe = _safe_eps(eps)
    if jnp.ndim(on) == 0:  # under vmap: unbatched
        return jax.lax.cond(on, lambda: smooth(safe), exact)
    s, x = smooth(safe), exact()
    return jax.tree_util.tree_map(lambda a, b: jnp.where(on, a, b), s, x)


@takes_params
@reals("d", finite=True)
def contact(p: Params, d):
    r"""Normal force and contact indicator for the penetration ``d = c_n - s`` [m].

    Exact (``eps_contact = 0``): ``F_en = k_e min(d, 0)`` (eq 57 in contact, zero off
    it) and ``chi = [d < 0]``. Smooth: ``F_en = -k_e eps softplus(-d / eps)`` and
    ``chi = dF_en/dd / k_e = sigmoid(-d / eps)``, which tend to the exact pair as
    ``eps -> 0``. Either way ``F_en <= 0``: the surface only pushes.

    Returns ``(F_en [N], chi [-])``; ``chi`` is the slope ``dF_en/dd`` over ``k_e``.
    """
    def exact():
        f = p.k_e * jnp.minimum(d, 0.0)
        return f, jnp.less(d, 0).astype(f.dtype)  # (jnp: d may be a Python float)

    def smooth(eps):
        return -p.k_e * eps * jax.nn.softplus(-d / eps), jax.nn.sigmoid(-d / eps)

    return _branch(p.eps_contact, smooth, exact)


def friction_sign(p: Params, v):
    """``sign(v)``, or ``tanh(v / eps_friction)`` when smoothed (eqs 14, 74)."""
    return _branch(p.eps_friction, lambda eps: jnp.tanh(v / eps), lambda: jnp.sign(v))


def friction_force(p: Params, F_en, v):
    """Tangential force of the surface on the tool [N]: ``-mu |F_en| sign(v)`` (eq 74,
    sign corrected so that friction opposes the motion)."""
    return -p.mu * jnp.abs(F_en) * friction_sign(p, v)


def in_defect(p: Params, x):
    """Whether path position ``x`` [m] lies in the defect, past its edges: from
    ``x_defect + 5 w_edge`` on (``step``, ``ramp``, ``sine``; the smooth edge has then
    risen to 99.995 % and its slope is 4e-4 of its peak), up to ``x_defect + L_defect - 5 w_edge``
    for ``cavity``, anywhere
    for ``uniform``. Windows the sweep's metrics."""
    if p.profile == "uniform":
        return jnp.ones_like(x, dtype=bool)
    past = x >= p.x_defect + 5.0 * p.w_edge
    if p.profile == "cavity":
        return past & (x <= p.x_defect + p.L_defect - 5.0 * p.w_edge)
    return past
