"""The force-position trade-off of Fig 7, optimized: ``pareto_front`` runs one optimization per
weight ratio ``w_xi / w_F`` at once (``vmap`` over the whole L-BFGS iteration)."""

from __future__ import annotations

import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax

from . import _board, _compile
from ._checks import InputError, check_choice, real_array, whole_number
from ._closed_loop import MODELS
from ._costs import check_names, start_gains, tracking_cost
from ._optimize import auto_mode, checkpoint_for, default_optimizer, forward_value, forward_value_and_grad, strongly_typed
from ._params import Params
from ._planning import check_scale, check_unbatched, checked_beforehand, plan_steps, resolve_dt, warn_reduced_limits
from ._rollout import simulate
from ._workspace import check_workspace


@dataclasses.dataclass(frozen=True)
class ParetoFront:
    """Optimized gains and the resulting errors for each weight ratio ``w_xi / w_F``.

    ``ratios`` ``(R,)`` [N^2/m^2]; ``gains`` ``{name: (R,)}``; ``F_err`` and ``xi`` ``(R,)``:
    root-mean-square force error [N] and position error [m] over the cost window at
    the optimized gains; ``loss_history`` ``(steps, R)``.
    """

    ratios: np.ndarray
    gains: dict
    F_err: np.ndarray
    xi: np.ndarray
    loss_history: np.ndarray
    wall_s: float


_PARETO: dict = {}


def _pareto_programs(key):
    """``(optimizer, step, errors)`` of ``pareto_front``, built once per structure ``key``
    ``(gains, model, t_final, dt, save_every, t_start, t_end, remat, forward)``: the
    parameters and ratios are arguments, so a front for other parameter values or ratios
    (of the same count) compiles nothing."""
    if key in _PARETO:
        return _PARETO[key]
    gains, model, t_final, dt, save_every, t_start, t_end, remat, forward = key
    opt = default_optimizer()

    def run_one(log_g, params):
        q = params.replace(**{g: jnp.exp(log_g[i]) for i, g in enumerate(gains)})
        with checked_beforehand():  # (pareto_front checked the parameters' values)
            return simulate(q, model=model, t_final=t_final, dt=dt, save_every=save_every, check_stability=False,
                            checkpoint=remat)

    def loss(log_g, ratio, params):
        r = run_one(log_g, params)
        return jnp.where(r.diverged, jnp.inf, tracking_cost(1.0, ratio, t_start=t_start, t_end=t_end)(r))

    def loss_aux(log_g, ratio, params):
        return loss(log_g, ratio, params), None

    def step(x, state, ratio, params):
        if forward:
            (val, _), g = forward_value_and_grad(loss_aux, x, ratio, params)
            value_fn = lambda y: forward_value(loss_aux, y, ratio, params)  # noqa: E731
        else:
            val, g = jax.value_and_grad(loss)(x, ratio, params)
            value_fn = lambda y: loss(y, ratio, params)  # noqa: E731
        with jax.numpy_dtype_promotion("standard"):
            updates, state = opt.update(g, state, x, value=val, grad=g, value_fn=value_fn)
        return optax.apply_updates(x, updates), state, val

    def errors(log_g, params):
        r = run_one(log_g, params)
        m = r.t >= t_start
        if t_end is not None:
            m = m & (r.t <= t_end)
        n = jnp.maximum(jnp.sum(m.astype(r.xi.dtype)), 1.0)
        return (jnp.sqrt(jnp.sum(jnp.where(m, r.F_err**2, 0.0)) / n),
                jnp.sqrt(jnp.sum(jnp.where(m, r.xi**2, 0.0)) / n))

    _PARETO[key] = (opt, _compile.jit(jax.vmap(step, in_axes=(0, 0, 0, None))),
                    _compile.jit(jax.vmap(errors, in_axes=(0, None))))
    return _PARETO[key]


def pareto_front(
    params: Params,
    ratios,
    gains=("k_k",),
    model: str = "reduced",
    steps: int = 30,
    t_start: float = 0.0,
    t_end: float | None = None,
    t_final: float = 10.0,
    dt: float | None = None,
    save_every: int = 10,
) -> ParetoFront:
    """Optimize the gains for every ratio ``w_xi / w_F`` at once (``vmap`` over the whole
    optimization) with ``tracking_cost(1, ratio, t_start=..., t_end=...)``.

    Returns the optimized gains per ratio and the (force error, position error) pairs
    they give: the simulated counterpart of Fig 7's trade-off. Gradients (line search
    included) in forward mode for up to ``FORWARD_MAX_GAINS[model]`` gains, as
    ``optimize_gains``' ``mode="auto"``; reverse mode beyond, storing what
    ``reverse_checkpoint`` chooses.
    """
    gains = (gains,) if isinstance(gains, str) else tuple(gains)  # one name, not its letters
    check_names(gains, "gains")
    check_choice("model", model, MODELS)
    check_unbatched(params, "pareto_front")
    steps = whole_number("steps", steps, 0)
    dt = resolve_dt(params, model, "rk4", t_final, dt, True)
    t_final, _, save_every, n_seg = plan_steps(t_final, dt, save_every)
    r_np = real_array("ratios", ratios)
    if r_np.ndim != 1 or r_np.size == 0 or not np.all(np.isfinite(r_np)) or np.any(r_np <= 0):
        raise InputError(f"ratios must be a non-empty 1-D array of positive weights w_xi / w_F, got {ratios!r}.")
    window = tracking_cost(1.0, 1.0, t_start=t_start, t_end=t_end)
    if not np.any(np.asarray(window.window_mask(np.arange(n_seg + 1) * save_every * dt))):
        raise InputError(f"the cost window t in [{t_start:g}, {t_end if t_end is not None else t_final:g}] s holds no "
                         f"saved sample of the run (0 to {n_seg * save_every * dt:g} s).")
    ratios = jnp.asarray(r_np)
    # what simulate checks on concrete parameters, here, where they still are (inside the
    # programs they are arguments): noise is refused, the reduced model's limits are warned of
    _board.plan(params, model, dt, t_final)
    warn_reduced_limits(params, model)
    check_scale(params, model)
    if model == "full":
        check_workspace(params, t_final)
    g0 = jnp.log(jnp.asarray(start_gains(params, gains)))
    forward = auto_mode(model, len(gains)) == "forward"  # as optimize_gains' mode="auto"
    remat = checkpoint_for(forward, False, model, ratios.shape[0], n_seg * save_every)
    opt, batched, errors = _pareto_programs((gains, model, t_final, dt, save_every, t_start, t_end, remat, forward))
    x = jnp.broadcast_to(g0, (ratios.shape[0], g0.shape[0]))
    state = strongly_typed(jax.vmap(opt.init)(x))
    t0 = time.perf_counter()
    hist = []
    for _ in range(steps):
        x, state, val = batched(x, state, ratios, params)
        hist.append(np.asarray(val))
    F, X = errors(x, params)
    return ParetoFront(
        ratios=np.asarray(ratios),
        gains={g: np.exp(np.asarray(x[:, i])) for i, g in enumerate(gains)},
        F_err=np.asarray(F),
        xi=np.asarray(X),
        loss_history=np.array(hist),
        wall_s=time.perf_counter() - t0,
    )
