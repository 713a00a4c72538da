r"""Gain design by gradient descent through simulated rollouts (optax).

The paper picks ``k_k`` and ``k_c`` by hand from steady-state formulas (section 5.2).
Here a cost of the simulated response is minimized over the gains, with the gradient
taken through the ``lax.scan`` of ``simulate`` (reverse mode, checkpointed per saved
sample; forward mode on request), for either model, over many scenarios at once.

Known optimum (tested): for the steady-state window cost of the reduced model,
``J = w_F F_err^2 + w_xi xi^2`` with ``F_err = k_e h k_k / D``, ``xi = k_FP k_e h / D``,
``D = k_FP k_e + k_k``:

.. math::
    \frac{dJ}{dk_k} \propto 2 w_F k_k D - 2 (w_F k_k^2 + w_{xi} k_{FP}^2) = 0
    \;\Rightarrow\; k_k^* = \frac{w_{xi}}{w_F}\,\frac{k_{FP}}{k_e}.
"""

from __future__ import annotations

import dataclasses
import math
import sys
import time
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax

from ._params import ARRAY_FIELDS, Params, suggest
from ._rollout import Rollout, resolve_dt, simulate


def tracking_cost(w_F=1.0, w_xi=0.0, w_u=0.0, t_start=0.0, t_end=None) -> Callable[[Rollout], jax.Array]:
    r"""Time mean of ``w_F F_err^2 + w_xi xi^2 + w_u U_F^2`` over ``t_start <= t <= t_end``.

    Units: ``w_F`` [1/N^2], ``w_xi`` [1/m^2], ``w_u`` [1/N^2] make the cost dimensionless.
    Samples that are NaN (after a divergence) are left out of the mean; use the
    rollout's ``diverged`` flag to exclude the run (``optimize_gains`` does).
    """

    def cost(r: Rollout):
        t = r.t
        m = t >= t_start
        if t_end is not None:
            m = m & (t <= t_end)
        val = w_F * r.F_err**2 + w_xi * r.xi**2
        if not (isinstance(w_u, (int, float)) and w_u == 0):
            val = val + w_u * r.U_F**2
        m = m & jnp.isfinite(val)
        total = jnp.sum(jnp.where(m, val, 0.0))
        return total / jnp.maximum(jnp.sum(m.astype(val.dtype)), 1.0)

    return cost


@dataclasses.dataclass(frozen=True)
class OptimizeResult:
    """Outcome of ``optimize_gains``.

    ``params``: the optimized parameters; ``gains``: ``{name: value}``; ``loss``: final
    aggregated loss; ``loss_history`` ``(steps,)`` and ``gain_history`` ``{name: (steps,)}``
    (the loss at each step's gains, before its update); ``grad_norm``: norm of the
    final gradient w.r.t. the log-gains; ``scenario_losses`` ``(S,)`` and
    ``diverged`` ``(S,)`` at the final gains (diverged scenarios are left out of the
    aggregate and reported here); ``wall_s``.
    """

    params: Params
    gains: dict
    loss: float
    loss_history: np.ndarray
    gain_history: dict
    grad_norm: float
    scenario_losses: np.ndarray
    diverged: np.ndarray
    wall_s: float
    info: dict


def default_optimizer() -> optax.GradientTransformationExtraArgs:
    """L-BFGS with a zoom line search (``optax.lbfgs``) on the log-gains.

    Why: the loss is a deterministic, smooth (or smoothed, ``eps_contact``) function of
    a handful of parameters, not a noisy minibatch estimate. A quasi-Newton method
    with a line search converges superlinearly there and needs no step size: on the
    steady-state window cost it recovers the closed-form optimum to 1e-13 in 25
    iterations, where Adam with a cosine-decayed step (the usual default for noisy
    gradients) overshoots flat basins with its momentum and stopped 16-48 % away in 100
    steps (measured here; see ``adam_optimizer`` for the alternative). In log space
    the gains' different scales do not matter.
    """
    return optax.lbfgs()


def adam_optimizer(steps: int, learning_rate: float = 0.1) -> optax.GradientTransformationExtraArgs:
    """Adam on the log-gains with a cosine-decayed step and NaN updates zeroed: for losses
    too rough for a line search (exact contact switches, many scenarios switching)."""
    schedule = optax.cosine_decay_schedule(learning_rate, max(1, steps), alpha=0.01)
    return optax.chain(optax.zero_nans(), optax.adam(schedule))


def _aggregate(losses, ok, how: str, alpha: float):
    okf = ok.astype(losses.dtype)
    safe = jnp.where(ok, losses, 0.0)
    if how == "mean":
        return jnp.sum(safe) / jnp.maximum(jnp.sum(okf), 1.0)
    if how == "worst":
        return jnp.max(jnp.where(ok, losses, -jnp.inf))
    if how == "cvar":
        # mean of the worst ceil(alpha * S) healthy scenarios
        n = losses.shape[0]
        k = max(1, math.ceil(alpha * n))
        top = jax.lax.top_k(jnp.where(ok, losses, -jnp.inf), k)[0]
        topok = jnp.isfinite(top)
        return jnp.sum(jnp.where(topok, top, 0.0)) / jnp.maximum(jnp.sum(topok.astype(top.dtype)), 1.0)
    raise ValueError(f"aggregate must be 'mean', 'worst' or 'cvar', got {how!r}.")


def _check_names(names, what):
    for g in names:
        if g not in ARRAY_FIELDS:
            raise ValueError(f"{what} names an unknown field {g!r}." + suggest(g, ARRAY_FIELDS))


def make_loss(params: Params, cost, gains, model, scenarios, t_final, dt, save_every, aggregate, cvar_alpha):
    """``loss(log_gains) -> (objective, (aggregate, scenario_losses, diverged))``, pure and
    differentiable; ``objective`` is the aggregate, or ``inf`` while a scenario diverges."""
    scen = {k: jnp.asarray(v) for k, v in (scenarios or {}).items()}

    def one(log_g, sc):
        q = params.replace(**{g: jnp.exp(log_g[i]) for i, g in enumerate(gains)}, **sc)
        r = simulate(q, model=model, t_final=t_final, dt=dt, save_every=save_every, check_stability=False)
        c = cost(r)
        return jnp.where(r.diverged, 0.0, c), r.diverged

    def loss(log_g):
        if scen:
            losses, div = jax.vmap(one, in_axes=(None, 0))(log_g, scen)
        else:
            l0, d0 = one(log_g, {})
            losses, div = l0[None], d0[None]
        healthy = _aggregate(losses, ~div, aggregate, cvar_alpha)
        # The objective is +inf once any scenario diverges, so a line search never steps
        # into divergence (numerical or physical) to shed that scenario's cost; its
        # gradient comes from the healthy scenarios only and stays finite.
        objective = jnp.where(jnp.any(div), jnp.inf, healthy)
        return objective, (healthy, losses, div)

    return loss


def optimize_gains(
    params: Params,
    cost: Callable[[Rollout], jax.Array],
    gains=("k_k", "k_c"),
    model: str = "reduced",
    scenarios: dict | None = None,
    steps: int = 30,
    optimizer: optax.GradientTransformation | None = None,
    bounds: dict | None = None,
    t_final: float = 10.0,
    dt: float | None = None,
    save_every: int = 10,
    aggregate: str = "mean",
    cvar_alpha: float = 0.25,
    mode: str = "reverse",
    progress: bool | None = None,
    callback: Callable[[int, float, dict], Any] | None = None,
) -> OptimizeResult:
    """Minimize ``cost(simulate(params with gains))`` over ``gains`` by gradient descent.

    Args:
      params: starting point (the gains' initial values are taken from it).
      cost: ``Rollout -> scalar``, e.g. ``tracking_cost(w_F, w_xi)``.
      gains: names of ``Params`` fields to optimize; they must be positive (they are
        optimized as ``log`` values, so they stay positive).
      model, t_final, dt, save_every: as in ``simulate`` (``dt`` checked against the
        stability bound at the start point; ``None`` picks it there).
      scenarios: ``{field: (S,) values}``; the loss aggregates the ``S`` scenarios,
        vmapped inside the loss. Diverged scenarios are excluded and reported.
      aggregate: ``"mean"``, ``"worst"`` (minimax) or ``"cvar"`` (mean of the worst
        ``cvar_alpha`` fraction).
      steps: optimizer iterations (an L-BFGS iteration runs a line search: several rollouts).
      optimizer: an optax transformation on the log-gains (default ``default_optimizer()``,
        L-BFGS; ``adam_optimizer(steps)`` for rough losses).
      bounds: ``{gain: (lo, hi)}``; after each update the log-gain is clipped into range.
      mode: ``"reverse"`` (``jax.value_and_grad``) or ``"forward"`` (``jax.jacfwd``,
        cheaper in memory for a few gains).
      progress: print loss and gains per step on a terminal (default: if stderr is one).
      callback: ``callback(step, loss, gains)`` after each step.
    """
    gains = tuple(gains)
    _check_names(gains, "gains")
    _check_names((scenarios or {}).keys(), "scenarios")
    if mode not in ("reverse", "forward"):
        raise ValueError(f"mode must be 'reverse' or 'forward', got {mode!r}.")
    g0 = np.array([float(getattr(params, g)) for g in gains])
    if np.any(g0 <= 0):
        raise ValueError(f"gains must start positive (optimized in log space), got {dict(zip(gains, g0))}.")
    dt = resolve_dt(params, model, "rk4", t_final, dt, True)
    bounds = bounds or {}
    _check_names(bounds.keys(), "bounds")
    lo = np.array([math.log(bounds[g][0]) if g in bounds else -np.inf for g in gains])
    hi = np.array([math.log(bounds[g][1]) if g in bounds else np.inf for g in gains])
    loss = make_loss(params, cost, gains, model, scenarios, t_final, dt, save_every, aggregate, cvar_alpha)
    opt = optimizer or default_optimizer()

    if mode == "reverse":
        vg = jax.value_and_grad(loss, has_aux=True)
    else:
        def vg(x):
            def f(y):
                v, aux = loss(y)
                return v, (v, aux)

            grad, (v, aux) = jax.jacfwd(f, has_aux=True)(x)
            return (v, aux), grad

    lo_j, hi_j = jnp.asarray(lo), jnp.asarray(hi)

    def value_fn(x):
        return loss(x)[0]

    @jax.jit
    def step(x, state):
        (val, aux), g = vg(x)
        # extra arguments feed a line search (L-BFGS); other transformations ignore them.
        # optax's L-BFGS mixes int32 and int64 counters: it needs standard promotion.
        with jax.numpy_dtype_promotion("standard"):
            updates, state = opt.update(g, state, x, value=val, grad=g, value_fn=value_fn)
        x_new = jnp.clip(optax.apply_updates(x, updates), lo_j, hi_j)
        return x_new, state, val, g, aux

    x = jnp.clip(jnp.log(jnp.asarray(g0)), lo_j, hi_j)
    state = opt.init(x)
    show = sys.stderr.isatty() if progress is None else progress
    losses, hist = [], []  # the aggregate over healthy scenarios, per step
    t0 = time.perf_counter()
    for k in range(int(steps)):
        x_prev = x
        x, state, val, g, aux = step(x, state)
        val = aux[0]
        losses.append(float(val))
        hist.append(np.exp(np.asarray(x_prev)))
        gd = dict(zip(gains, np.exp(np.asarray(x_prev)).tolist()))
        if show:
            el = time.perf_counter() - t0
            gs = " ".join(f"{n}={v:.5g}" for n, v in gd.items())
            sys.stderr.write(f"\rstep {k + 1}/{steps}  loss {float(val):.6g}  {gs}  {(k + 1) / el:.1f} steps/s   ")
            sys.stderr.flush()
        if callback is not None:
            callback(k, float(val), gd)
    if show:
        sys.stderr.write("\n")
    (_, (val, sc_losses, div)), g = jax.jit(vg)(x)
    wall = time.perf_counter() - t0
    final = dict(zip(gains, np.exp(np.asarray(x)).tolist()))
    return OptimizeResult(
        params=params.replace(**final),
        gains=final,
        loss=float(val),
        loss_history=np.array(losses),
        gain_history={n: np.array([h[i] for h in hist]) for i, n in enumerate(gains)},
        grad_norm=float(jnp.linalg.norm(g)),
        scenario_losses=np.asarray(sc_losses),
        diverged=np.asarray(div),
        wall_s=wall,
        info=dict(model=model, dt=dt, t_final=t_final, save_every=save_every, steps=steps, mode=mode,
                  aggregate=aggregate, gains=gains, jax=jax.__version__),
    )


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
    they give: the simulated counterpart of Fig 7's trade-off.
    """
    gains = tuple(gains)
    _check_names(gains, "gains")
    dt = resolve_dt(params, model, "rk4", t_final, dt, True)
    ratios = jnp.asarray(np.asarray(ratios, dtype=float))
    opt = default_optimizer()
    g0 = jnp.log(jnp.asarray([float(getattr(params, g)) for g in gains]))

    def run_one(log_g):
        q = params.replace(**{g: jnp.exp(log_g[i]) for i, g in enumerate(gains)})
        return simulate(q, model=model, t_final=t_final, dt=dt, save_every=save_every, check_stability=False)

    def loss(log_g, ratio):
        r = run_one(log_g)
        return jnp.where(r.diverged, jnp.inf, tracking_cost(1.0, ratio, t_start=t_start, t_end=t_end)(r))

    def step(x, state, ratio):
        val, g = jax.value_and_grad(loss)(x, ratio)
        with jax.numpy_dtype_promotion("standard"):
            updates, state = opt.update(g, state, x, value=val, grad=g, value_fn=lambda y: loss(y, ratio))
        return optax.apply_updates(x, updates), state, val

    batched = jax.jit(jax.vmap(step))
    x = jnp.broadcast_to(g0, (ratios.shape[0], g0.shape[0]))
    state = jax.vmap(opt.init)(x)
    t0 = time.perf_counter()
    hist = []
    for _ in range(int(steps)):
        x, state, val = batched(x, state, ratios)
        hist.append(np.asarray(val))

    def errors(log_g):
        r = run_one(log_g)
        m = r.t >= t_start
        if t_end is not None:
            m = m & (r.t <= t_end)
        n = jnp.maximum(jnp.sum(m.astype(r.xi.dtype)), 1.0)
        return (jnp.sqrt(jnp.sum(jnp.where(m, r.F_err**2, 0.0)) / n),
                jnp.sqrt(jnp.sum(jnp.where(m, r.xi**2, 0.0)) / n))

    F, X = jax.jit(jax.vmap(errors))(x)
    return ParetoFront(
        ratios=np.asarray(ratios),
        gains={g: np.exp(np.asarray(x[:, i])) for i, g in enumerate(gains)},
        F_err=np.asarray(F),
        xi=np.asarray(X),
        loss_history=np.array(hist),
        wall_s=time.perf_counter() - t0,
    )
