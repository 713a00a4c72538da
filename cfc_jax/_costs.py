r"""Costs of a simulated response: the tracking cost, the aggregate over scenarios, and the
loss ``optimize_gains`` minimizes.

Known optimum (tested): for the steady-state window cost of the reduced model,
``J = w_F F_err^2 + w_xi xi^2`` with ``F_err = k_e h k_k / D``, ``xi = k_FP k_e h / D``,
``D = k_FP k_e + k_k``:

.. math::
    \frac{dJ}{dk_k} \propto 2 w_F k_k D - 2 (w_F k_k^2 + w_{xi} k_{FP}^2) = 0
    \;\Rightarrow\; k_k^* = \frac{w_{xi}}{w_F}\,\frac{k_{FP}}{k_e}.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from ._checks import InputError, check_choice, real_dtype, suggest
from ._params import ARRAY_FIELDS
from ._planning import checked_beforehand
from ._rollout import Rollout, simulate

AGGREGATES = ("mean", "worst", "cvar")


class TrackingCost:
    r"""Time mean of ``w_F F_err^2 + w_xi xi^2 + w_u U_F^2`` over ``t_start <= t <= t_end``.

    Units: ``w_F`` [1/N^2], ``w_xi`` [1/m^2], ``w_u`` [1/N^2] make the cost dimensionless.
    Samples that are NaN (after a divergence) are left out of the mean; use the
    rollout's ``diverged`` flag to exclude the run (``optimize_gains`` does). Where the
    window holds no finite sample the cost is NaN. The window is an attribute, so
    ``optimize_gains`` refuses a window that holds no saved sample.
    """

    def __init__(self, w_F=1.0, w_xi=0.0, w_u=0.0, t_start=0.0, t_end=None):
        for name, w in (("w_F", w_F), ("w_xi", w_xi), ("w_u", w_u)):
            real_dtype(f"tracking_cost: {name}", w)
            if not isinstance(w, jax.core.Tracer):
                v = np.asarray(w, dtype=float)
                if v.shape != () or not np.isfinite(v) or v < 0:
                    raise InputError(f"tracking_cost: {name} must be a finite number >= 0, got {w!r}.")
                fin = jnp.finfo(jnp.result_type(float))
                if v > float(fin.max) or 0 < v < float(fin.tiny):
                    raise InputError(f"tracking_cost: {name} = {float(v):g} {'overflows' if v > 1 else 'computes as 0 in'} "
                                     f"{jnp.result_type(float)}, the precision JAX computes in (jax_enable_x64 for "
                                     "float64); scale the weights together.")
        times = []
        for name, t in (("t_start", t_start), ("t_end", t_end)):
            if isinstance(t, (np.ndarray, np.generic, jax.Array)) and not isinstance(t, jax.core.Tracer) and t.ndim == 0 \
                    and np.asarray(t).dtype.kind in "iuf":
                t = float(t)  # a 0-d array of a time is the time
            times.append(t)
            if (t is not None or name == "t_start") and not (
                    isinstance(t, (int, float, np.integer, np.floating)) and not isinstance(t, bool) and math.isfinite(t)):
                raise InputError(f"tracking_cost: {name} must be a finite number of seconds, got {t!r}.")
        t_start, t_end = times
        if t_end is not None and t_end < t_start:
            raise InputError(f"tracking_cost: t_end={t_end} s is before t_start={t_start} s.")
        self.w_F, self.w_xi, self.w_u, self.t_start, self.t_end = w_F, w_xi, w_u, t_start, t_end

    def window_mask(self, t):
        m = t >= self.t_start
        if self.t_end is not None:
            m = m & (t <= self.t_end)
        return m

    def __call__(self, r: Rollout):
        if not isinstance(r, Rollout):
            raise InputError(f"a tracking_cost takes a cfc_jax.Rollout (what simulate returns), got {type(r).__name__}.")
        if np.ndim(r.t) != 1:
            raise InputError(f"a tracking_cost scores one run (t of shape (T,)), but this Rollout is batched (t of shape "
                             f"{np.shape(r.t)}): jax.vmap(cost)(rollouts) gives one cost per run.")
        m = self.window_mask(r.t)
        val = self.w_F * r.F_err**2 + self.w_xi * r.xi**2 + self.w_u * r.U_F**2
        m = m & jnp.isfinite(val)
        total = jnp.sum(jnp.where(m, val, 0.0))
        n = jnp.sum(m.astype(val.dtype))
        # no finite sample in the window: no mean (NaN), not 0; the division stays safe so that
        # a derivative through a scenario set aside (jnp.where) is 0, not 0 * inf
        return jnp.where(n > 0, total / jnp.maximum(n, 1.0), jnp.nan)

    def __repr__(self):
        return (f"tracking_cost(w_F={self.w_F!r}, w_xi={self.w_xi!r}, w_u={self.w_u!r}, t_start={self.t_start!r}, "
                f"t_end={self.t_end!r})")


def _tc_flatten(c: TrackingCost):
    # weights and window are leaves: a new weight reuses the compiled optimization
    return (c.w_F, c.w_xi, c.w_u, c.t_start, c.t_end), None


def _tc_unflatten(_, children) -> TrackingCost:
    c = object.__new__(TrackingCost)
    c.w_F, c.w_xi, c.w_u, c.t_start, c.t_end = children
    return c


jax.tree_util.register_pytree_node(TrackingCost, _tc_flatten, _tc_unflatten)


def tracking_cost(w_F=1.0, w_xi=0.0, w_u=0.0, t_start=0.0, t_end=None) -> TrackingCost:
    r"""Time mean of ``w_F F_err^2 + w_xi xi^2 + w_u U_F^2`` over ``t_start <= t <= t_end``
    (a ``TrackingCost``; weights must be ``>= 0``)."""
    return TrackingCost(w_F, w_xi, w_u, t_start, t_end)


def aggregate_losses(losses, ok, aggregate: str, alpha: float):
    """The scenarios' ``losses`` ``(S,)`` where ``ok`` aggregated by ``aggregate`` (``AGGREGATES``):
    their mean, the worst, or the mean of the worst ``ceil(alpha S)`` (CVaR)."""
    okf = ok.astype(losses.dtype)
    safe = jnp.where(ok, losses, 0.0)
    if aggregate == "mean":
        return jnp.sum(safe) / jnp.maximum(jnp.sum(okf), 1.0)
    if aggregate == "worst":
        return jnp.max(jnp.where(ok, losses, -jnp.inf))
    if aggregate == "cvar":
        # mean of the worst ceil(alpha * S) healthy scenarios
        n = losses.shape[0]
        k = max(1, math.ceil(alpha * n))
        top = jax.lax.top_k(jnp.where(ok, losses, -jnp.inf), k)[0]
        topok = jnp.isfinite(top)
        return jnp.sum(jnp.where(topok, top, 0.0)) / jnp.maximum(jnp.sum(topok.astype(top.dtype)), 1.0)
    check_choice("aggregate", aggregate, AGGREGATES)


def start_gains(params, gains) -> np.ndarray:
    """The gains' start values ``(G,)``, refused unless positive: they are optimized as
    logarithms, and ``log 0 = -inf`` would leave a gain stuck at 0 with a zero gradient."""
    g0 = np.array([float(getattr(params, g)) for g in gains])
    if np.any(g0 <= 0):
        raise InputError(f"gains must start positive (optimized in log space), got {dict(zip(gains, g0.tolist()))}.")
    return g0


def check_names(names, what):
    """Refuse a name in ``names`` that is not a ``Params`` array field."""
    for g in names:
        if g not in ARRAY_FIELDS:
            raise InputError(f"{what} names an unknown field {g!r}." + suggest(g, ARRAY_FIELDS))


def check_cost_value(c):
    """A cost function's value: one real floating-point number per run (a bool, a complex
    number or anything else is refused while tracing, naming what came back)."""
    if type(c) in (float, int):  # a constant: a number all the same
        c = jnp.asarray(float(c))
    dtype = getattr(c, "dtype", None)
    if dtype is None or not jnp.issubdtype(dtype, jnp.floating) or np.shape(c) != ():
        got = type(c).__name__ if dtype is None else f"{dtype} of shape {np.shape(c)}"
        raise InputError(f"cost must return a scalar: one real floating-point number per run (a jnp float), got "
                         f"{got}; a comparison is a bool (use jnp.where), a sum over a batch has a shape.")
    return c


def make_loss(gains, model, t_final, dt, save_every, aggregate, cvar_alpha, cost=None, board=None, key_impl=None,
              checkpoint=True):
    """``loss(log_gains, exclude, params, scenarios, cost) -> (objective, (aggregate,
    scenario_losses, diverged))``, pure and differentiable. Parameters, scenario values and
    (for a ``TrackingCost``) the cost's weights are arguments, so one compiled program
    serves every call of the same structure. ``objective`` is the aggregate over the
    healthy scenarios, or ``inf`` while a scenario not in ``exclude`` ``(S,)`` diverges.
    A ``cost`` given here (any callable) is closed over instead of passed. ``board``: the
    controller on a board (``Board``) for ``simulate``; a scenario column ``"_key"`` (raw key
    data of the implementation ``key_impl``) is the noise key of each scenario."""
    fixed_cost = cost
    key_impl = key_impl or "threefry2x32"

    def loss(log_g, exclude, params, scen, cost):
        cost = fixed_cost if fixed_cost is not None else cost

        def one(sc):
            sc = dict(sc)
            key = sc.pop("_key", None)
            if key is not None:
                key = jax.random.wrap_key_data(key, impl=key_impl)
            q = params.replace(**{g: jnp.exp(log_g[i]) for i, g in enumerate(gains)}, **sc)
            with checked_beforehand():  # (plan_optimize checked the scenarios' values)
                r = simulate(q, model=model, t_final=t_final, dt=dt, save_every=save_every, check_stability=False,
                             key=key, checkpoint=checkpoint, board=board)
            c = check_cost_value(cost(r))
            return jnp.where(r.diverged, 0.0, c), r.diverged

        if scen:
            losses, div = jax.vmap(one)(scen)
        else:
            l0, d0 = one({})
            losses, div = l0[None], d0[None]
        healthy = aggregate_losses(losses, ~div & ~exclude, aggregate, cvar_alpha)
        # The objective is +inf once a scenario that was healthy at the start diverges,
        # so a line search never steps into divergence (numerical or physical) to shed
        # that scenario's cost; its gradient comes from the healthy scenarios only and
        # stays finite (the rollout's NaN are constants: see Rollout).
        objective = jnp.where(jnp.any(div & ~exclude), jnp.inf, healthy)
        return objective, (healthy, losses, div)

    return loss
