"""The arm's reach along the desired path: where the two-link arm cannot follow the path of
eq (77), a run of the full model (and its linearization) would compute an impossible arm."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from ._checks import InputError, is_concrete, real_number, seconds
from ._environment import surface
from ._params import ARRAY_FIELDS, Params, check_one_set, from_leaves
from ._trajectory import desired_tangential

# the fields that decide the path and the depth the tool is pressed to
PATH_FIELDS = ("c0", "v_max", "w_tau", "t_c1", "t_c2", "t_c3", "t_c4", "h", "x_defect", "w_edge", "L_defect", "F_end",
               "k_e", "l1", "l2")


def workspace_known(p: Params) -> bool:
    """Whether the fields ``check_workspace`` reads are values (not traced)."""
    return all(is_concrete(getattr(p, k)) for k in PATH_FIELDS)


@jax.jit
def _path_and_surface(p: Params, ts):
    x = desired_tangential(p, ts)[0]
    return x, surface(p, x)


def check_workspace(p: Params, t_final: float, min_sin: float = 1e-2) -> None:
    """Refuse a desired path the two-link arm cannot follow (concrete parameters only).

    The path of eq (77) over ``[0, t_final]`` at the nominal surface and at the deepest
    point the tool is pressed to must lie inside the reachable annulus, away from the
    singular configurations (stretched or folded arm, ``det J = l1 l2 sin(q2 - q1) = 0``)
    by ``|sin(q2 - q1)| >= min_sin``.
    """
    min_sin = real_number("min_sin", min_sin)
    if not 0 <= min_sin < 1:
        raise InputError(f"min_sin must be in [0, 1) (|sin(q2 - q1)| of the most folded or stretched arm allowed), "
                         f"got {min_sin!r}.")
    check_one_set(p, "check_workspace", "call it once per set")
    if not workspace_known(p):
        raise InputError("check_workspace computes with NumPy and needs the path's fields (c0, v_max, t_c1..t_c4, "
                         "the surface, F_end, k_e, l1, l2) concrete, not traced: call it outside jit, vmap or grad.")
    ts = np.linspace(0.0, seconds("t_final", t_final), 257)
    # the path's fields alone (the others may be traced: a vmap or grad over the gains)
    path = from_leaves(p.profile, [getattr(p, k) if k in PATH_FIELDS else 1.0 for k in ARRAY_FIELDS])
    with jax.ensure_compile_time_eval():  # values also under a caller's jit (parameters closed over)
        x, s_path = (np.asarray(v, dtype=float) for v in _path_and_surface(path, jnp.asarray(ts)))
    deep = float(np.min(s_path)) + min(0.0, float(p.F_end) / float(p.k_e))
    l1, l2 = float(p.l1), float(p.l2)
    for y in (0.0, deep):
        r = np.hypot(x, y)
        # law of cosines: cos(q2 - q1) = (r^2 - l1^2 - l2^2) / (2 l1 l2)
        c = (r**2 - l1**2 - l2**2) / (2 * l1 * l2)
        out = np.abs(c) >= 1.0
        if out.any():
            i = int(np.argmax(out))
            raise InputError(
                f"the desired path leaves the arm's workspace: at t = {ts[i]:.3g} s it asks for (c_tau, c_n) = "
                f"({x[i]:.4g}, {y:.3g}) m, {r[i]:.4g} m from the base; the arm reaches {abs(l1 - l2):.4g} to "
                f"{l1 + l2:.4g} m (check c0, v_max, t_c1..t_c4, l1, l2)."
            )
        s = np.sqrt(np.maximum(0.0, 1.0 - c**2))
        if s.min() < min_sin:
            i = int(np.argmin(s))
            raise InputError(
                f"the desired path passes through a singular configuration: at t = {ts[i]:.3g} s, (c_tau, c_n) = "
                f"({x[i]:.4g}, {y:.3g}) m puts the arm {'stretched' if c[i] > 0 else 'folded'} "
                f"(|sin(q2 - q1)| = {s[i]:.2g} < {min_sin:g}), where the Jacobian cannot be inverted."
            )


def path_in_workspace(p: Params, t_final, min_sin: float = 1e-2):
    """``check_workspace``'s test as a value, traceable (``jit``, ``vmap``, ``grad``; parameters
    broadcast): whether the desired path over ``[0, t_final]`` [s], at the nominal surface and at
    the deepest press, stays inside the arm's reach and ``min_sin`` away from its singular
    configurations."""
    ts = jnp.linspace(0.0, t_final, 257)
    x_all, s_all = jax.vmap(lambda t: _path_and_surface(p, t))(ts)  # (257, *batch)
    deep = jnp.min(s_all, axis=0) + jnp.minimum(0.0, p.F_end / p.k_e)

    def reachable(x):
        ok = True
        for y in (0.0, deep):
            c = (x**2 + y**2 - p.l1**2 - p.l2**2) / (2 * p.l1 * p.l2)
            ok = ok & (jnp.abs(c) < 1.0) & (jnp.sqrt(jnp.maximum(0.0, 1.0 - c**2)) >= min_sin)
        return ok

    return jnp.all(jax.vmap(reachable)(x_all), axis=0)


def check_point(p: Params, c_tau, c_n, what: str, min_sin: float = 1e-2) -> None:
    """Refuse a tool position ``(c_tau, c_n)`` [m] (concrete; arrays broadcast with ``p``'s
    fields) that the two-link arm cannot reach, or reaches only within ``min_sin`` of a singular
    configuration, where its inverse kinematics and Jacobian (eqs 65-73) are NaN or infinite.
    Traced values pass (``path_in_workspace`` is the traceable test)."""
    if not all(is_concrete(v) for v in (c_tau, c_n, p.l1, p.l2)):
        return
    x, y, l1, l2 = np.broadcast_arrays(*(np.asarray(v, dtype=float) for v in (c_tau, c_n, p.l1, p.l2)))
    with np.errstate(all="ignore"):
        c = (x**2 + y**2 - l1**2 - l2**2) / (2 * l1 * l2)
        s = np.sqrt(np.maximum(0.0, 1.0 - c**2))
    bad = ~(np.abs(c) < 1.0) | (s < min_sin)
    if np.any(bad):
        i = np.unravel_index(int(np.argmax(bad)), bad.shape) if bad.ndim else ()
        r = np.hypot(x[i], y[i])
        where = f"{what}: the tool at (c_tau, c_n) = ({x[i]:.4g}, {y[i]:.4g}) m, {r:.4g} m from the arm's base,"
        if not abs(c[i]) <= 1.0:
            raise InputError(f"{where} is out of its reach ({abs(l1[i] - l2[i]):.4g} to {l1[i] + l2[i]:.4g} m; check "
                             "c0, l1, l2).")
        raise InputError(f"{where} puts the arm {'stretched' if c[i] > 0 else 'folded'} (|sin(q2 - q1)| = {s[i]:.2g} "
                         f"< {min_sin:g}), where its Jacobian cannot be inverted (check c0, l1, l2).")
