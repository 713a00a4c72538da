"""Rollouts: fixed-step integration of a closed-loop model in ``lax.scan``.

``simulate`` is unbatched and pure in ``params``: ``jax.vmap`` over any field and
``jax.grad`` through it both work. The scan is nested (outer: saved samples, inner:
``save_every`` steps) and the outer body is wrapped in ``jax.checkpoint``, so reverse
mode stores one state per saved sample and recomputes the steps in between.
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import _closed_loop
from ._integrators import INTEGRATORS
from ._params import Params, _is_concrete
from ._stability import max_stable_dt

# A state component beyond this (SI units: m, m/s, rad, rad/s, N, N/s) counts as diverged.
DIVERGENCE_LIMIT = 1e8
DEFAULT_DT = {"reduced": 1e-3, "full": 1e-4}


class Rollout(NamedTuple):
    """Time series of one run; leading axis time ``(T,)`` (vmap adds a batch axis in front).

    Common to both models: ``t`` [s], ``c_tau``, ``c_n`` [m] tool position, ``F_en`` [N]
    normal force (<= 0 presses), ``F_err = F_end - F_en`` [N] (eq 28), ``xi`` [m] and
    ``xi_dot`` [m/s] (eq 30), ``U_n``, ``U_v``, ``U_F`` [N] (eqs 26, 27, 29),
    ``in_contact`` (bool), ``surface`` [m] real surface height under the tool.
    Full model only (``None`` for the reduced one): ``q``, ``q_dot`` ``(T, 2)`` joint
    angles [rad] and rates [rad/s]; ``u_m`` ``(T, 2)`` [N] the model-based control
    ``A beta + H E theta' + B`` (Fig 14a); ``F_et`` [N] the friction compensation
    (Fig 14b); ``u`` ``(T, 2)`` [N m] joint torques. ``diverged`` (bool, scalar) and
    ``t_diverged`` [s] (``inf`` if never): a run whose state left
    ``|x| < DIVERGENCE_LIMIT`` or became non-finite; its samples from then on are NaN.
    """

    t: jax.Array
    c_tau: jax.Array
    c_n: jax.Array
    F_en: jax.Array
    F_err: jax.Array
    xi: jax.Array
    xi_dot: jax.Array
    U_n: jax.Array
    U_v: jax.Array
    U_F: jax.Array
    in_contact: jax.Array
    surface: jax.Array
    diverged: jax.Array
    t_diverged: jax.Array
    q: jax.Array | None = None
    q_dot: jax.Array | None = None
    u_m: jax.Array | None = None
    F_et: jax.Array | None = None
    u: jax.Array | None = None


def _healthy(x) -> jax.Array:
    ok = [jnp.all(jnp.isfinite(v) & (jnp.abs(v) < DIVERGENCE_LIMIT)) for v in jax.tree_util.tree_leaves(x)]
    return functools.reduce(jnp.logical_and, ok)


def integrate(p: Params, *, model: str, integrator: str, dt: float, n_seg: int, save_every: int, monitor=None,
              checkpoint: bool = True):
    """The scan shared by ``simulate`` and ``sweep`` (unbatched, not jitted).

    Runs ``n_seg * save_every`` steps and keeps the state every ``save_every`` steps.
    ``monitor = (init, update)``, if given, folds every step's signals into an
    accumulator: ``update(p, t, signals, acc) -> acc`` (skipped once diverged), so
    peaks and integrals are exact at every step without storing every step.

    Returns ``(ts, xs, diverged, t_diverged, acc)``; ``xs`` is NaN from divergence on.
    """
    rhs = _closed_loop.MODELS[model]
    step = INTEGRATORS[integrator]
    x0 = _closed_loop.initial_state(p, model)
    dtype = jnp.result_type(float)
    f = lambda t, x: rhs(p, t, x)[0]  # noqa: E731

    def one_step(carry, _):
        x, bad, t_bad, i, acc = carry
        t = i.astype(dtype) * dt
        x_new = step(f, t, x, dt)
        newly = ~_healthy(x_new) & ~bad
        t_bad = jnp.where(newly, t + dt, t_bad)
        bad = bad | newly
        # A diverged sample restarts from x0 internally (its outputs are masked to NaN),
        # so no inf/NaN arithmetic reaches its neighbours' gradients or its own.
        x_new = jax.tree_util.tree_map(lambda a, b: jnp.where(bad, a, b), x0, x_new)
        if monitor is not None:
            new_acc = monitor[1](p, t + dt, rhs(p, t + dt, x_new)[1], acc)
            acc = jax.tree_util.tree_map(lambda a, b: jnp.where(bad, a, b), acc, new_acc)
        return (x_new, bad, t_bad, i + 1, acc), None

    def segment(carry, _):
        carry, _ = jax.lax.scan(one_step, carry, None, length=save_every)
        x, bad = carry[0], carry[1]
        saved = jax.tree_util.tree_map(lambda v: jnp.where(bad, jnp.nan, v), x)
        return carry, saved

    if checkpoint:
        segment = jax.checkpoint(segment)
    acc0 = None if monitor is None else monitor[0](p, rhs(p, jnp.zeros((), dtype), x0)[1])
    init = (x0, jnp.array(False), jnp.array(jnp.inf, dtype), jnp.array(0, jnp.int32), acc0)
    (_, bad, t_bad, _, acc), xs = jax.lax.scan(segment, init, None, length=n_seg)
    xs = jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a[None], b]), x0, xs)
    ts = jnp.arange(n_seg + 1, dtype=dtype) * (save_every * dt)
    return ts, xs, bad, t_bad, acc


def signals(p: Params, model: str, ts, xs) -> dict:
    """The signals of ``Rollout`` at saved times ``ts`` and states ``xs``."""
    rhs = _closed_loop.MODELS[model]
    return jax.vmap(lambda t, x: rhs(p, t, x)[1])(ts, xs)


@functools.partial(jax.jit, static_argnames=("model", "integrator", "dt", "n_seg", "save_every", "checkpoint"))
def _run(p: Params, *, model: str, integrator: str, dt: float, n_seg: int, save_every: int,
         checkpoint: bool = True) -> Rollout:
    ts, xs, bad, t_bad, _ = integrate(p, model=model, integrator=integrator, dt=dt, n_seg=n_seg, save_every=save_every,
                                      checkpoint=checkpoint)
    return Rollout(t=ts, diverged=bad, t_diverged=t_bad, **signals(p, model, ts, xs))


def _all_concrete_scalars(p: Params) -> bool:
    leaves = jax.tree_util.tree_leaves(p)
    return all(_is_concrete(v) and np.ndim(v) == 0 for v in leaves)


def _nice_floor(x: float) -> float:
    """Largest ``{1, 2, 5} x 10^k`` not above ``x``."""
    e = math.floor(math.log10(x))
    for m in (5.0, 2.0, 1.0):
        if m * 10.0**e <= x * (1 + 1e-12):
            return m * 10.0**e
    return 10.0 ** (e - 1) * 5.0


def resolve_dt(p: Params, model: str, integrator: str, t_final: float, dt: float | None, check: bool) -> float:
    """The step size ``simulate`` uses; raises if ``dt`` exceeds the stability bound."""
    concrete = _all_concrete_scalars(p)
    if dt is not None:
        dt = float(dt)
        if not (math.isfinite(dt) and dt > 0):
            raise ValueError(f"dt must be a positive finite number of seconds, got {dt!r}.")
    if not concrete:
        return DEFAULT_DT[model] if dt is None else dt
    bound, (lam, label) = max_stable_dt(p, model, integrator, t_final)
    if dt is None:
        return min(DEFAULT_DT[model], _nice_floor(0.5 * bound))
    if check and dt > bound:
        raise ValueError(
            f"dt={dt:g} s exceeds the {integrator} stability bound dt_max={bound:.4g} s for these gains "
            f"(fastest mode {lam.real:.4g}{lam.imag:+.4g}j 1/s: {label}). Use dt <= {bound:.3g}."
        )
    return dt


def simulate(
    params: Params,
    model: str = "reduced",
    t_final: float = 10.0,
    dt: float | None = None,
    save_every: int | None = None,
    integrator: str = "rk4",
    check_stability: bool = True,
    checkpoint: bool = True,
) -> Rollout:
    """Simulate the closed loop from the start of section 5 for ``t_final`` seconds.

    Args:
      params: a ``Params`` (unbatched; ``vmap`` at the call site for batches).
      model: ``"reduced"`` (section 4, exact cancellation) or ``"full"`` (section 5.2,
        nonlinear plant with measured-force controller).
      t_final: horizon [s]; rounded to a whole number of saved samples.
      dt: step [s]. ``None``: ``1e-3`` (reduced) / ``1e-4`` (full), halved further
        where the stability bound requires (concrete parameters only).
      save_every: keep every n-th step (``None``: every step).
      integrator: ``"rk4"`` or ``"euler"`` (first order).
      check_stability: with concrete parameters, refuse a ``dt`` beyond the linear
        stability bound (``cfc_jax.max_stable_dt``) with a ``ValueError`` naming it.
      checkpoint: under reverse-mode differentiation, store one state per saved sample
        and recompute the steps between (``jax.checkpoint``); memory then grows with the
        number of saved samples, not of steps. No effect on the forward run.

    Returns:
      a ``Rollout`` of ``T = n + 1`` samples at ``t = 0, save_every*dt, ...``.
    """
    if model not in _closed_loop.MODELS:
        raise ValueError(f"model must be one of {tuple(_closed_loop.MODELS)}, got {model!r}.")
    if integrator not in INTEGRATORS:
        raise ValueError(f"integrator must be one of {tuple(INTEGRATORS)}, got {integrator!r}.")
    if not isinstance(params, Params):
        raise TypeError(f"params must be a cfc_jax.Params, got {type(params).__name__}.")
    t_final = float(t_final)
    if not (math.isfinite(t_final) and t_final > 0):
        raise ValueError(f"t_final must be a positive number of seconds, got {t_final!r}.")
    dt = resolve_dt(params, model, integrator, t_final, dt, check_stability)
    n_steps = max(1, int(round(t_final / dt)))
    save_every = 1 if save_every is None else int(save_every)
    if save_every < 1:
        raise ValueError(f"save_every must be >= 1, got {save_every}.")
    n_seg = max(1, math.ceil(n_steps / save_every))
    return _run(params, model=model, integrator=integrator, dt=dt, n_seg=n_seg, save_every=save_every,
                checkpoint=bool(checkpoint))
