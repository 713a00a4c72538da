r"""Gain design by gradient descent through simulated rollouts (optax).

The paper picks ``k_k`` and ``k_c`` by hand from steady-state formulas (section 5.2).
Here a cost of the simulated response is minimized over the gains, with the gradient
taken through the ``lax.scan`` of ``simulate`` (forward mode for a few gains, reverse mode
beyond, storing one state per step where that fits, else per saved sample), for either model,
over many scenarios at once.

Known optimum (tested): for the steady-state window cost of the reduced model,
``J = w_F F_err^2 + w_xi xi^2`` with ``F_err = k_e h k_k / D``, ``xi = k_FP k_e h / D``,
``D = k_FP k_e + k_k``:

.. math::
    \frac{dJ}{dk_k} \propto 2 w_F k_k D - 2 (w_F k_k^2 + w_{xi} k_{FP}^2) = 0
    \;\Rightarrow\; k_k^* = \frac{w_{xi}}{w_F}\,\frac{k_{FP}}{k_e}.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import math
import os
import time
import warnings
import zipfile
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax

from . import _compile, _sampled
from ._closed_loop import MODELS
from ._io import CfcWarning, Progress, code_version, write_npz
from ._params import ARRAY_FIELDS, Params, check_choice, suggest, with_fields
from ._rollout import (
    Rollout,
    check_unbatched,
    check_workspace,
    plan_steps,
    resolve_dt,
    reverse_checkpoint,
    seconds,
    simulate,
    warn_reduced_limits,
)
from ._stability import max_stable_dts

AGGREGATES = ("mean", "worst", "cvar")


class TrackingCost:
    r"""Time mean of ``w_F F_err^2 + w_xi xi^2 + w_u U_F^2`` over ``t_start <= t <= t_end``.

    Units: ``w_F`` [1/N^2], ``w_xi`` [1/m^2], ``w_u`` [1/N^2] make the cost dimensionless.
    Samples that are NaN (after a divergence) are left out of the mean; use the
    rollout's ``diverged`` flag to exclude the run (``optimize_gains`` does). The window
    is an attribute, so ``optimize_gains`` refuses a window that holds no saved sample.
    """

    def __init__(self, w_F=1.0, w_xi=0.0, w_u=0.0, t_start=0.0, t_end=None):
        for name, w in (("w_F", w_F), ("w_xi", w_xi), ("w_u", w_u)):
            if not isinstance(w, jax.core.Tracer):
                v = np.asarray(w, dtype=float)
                if v.shape != () or not np.isfinite(v) or v < 0:
                    raise ValueError(f"tracking_cost: {name} must be a finite number >= 0, got {w!r}.")
        for name, t in (("t_start", t_start), ("t_end", t_end)):
            if t is not None and not (isinstance(t, (int, float)) and not isinstance(t, bool) and math.isfinite(t)):
                raise ValueError(f"tracking_cost: {name} must be a finite number of seconds, got {t!r}.")
        if t_end is not None and t_end < t_start:
            raise ValueError(f"tracking_cost: t_end={t_end} s is before t_start={t_start} s.")
        self.w_F, self.w_xi, self.w_u, self.t_start, self.t_end = w_F, w_xi, w_u, t_start, t_end

    def window_mask(self, t):
        m = t >= self.t_start
        if self.t_end is not None:
            m = m & (t <= self.t_end)
        return m

    def __call__(self, r: Rollout):
        m = self.window_mask(r.t)
        val = self.w_F * r.F_err**2 + self.w_xi * r.xi**2 + self.w_u * r.U_F**2
        m = m & jnp.isfinite(val)
        total = jnp.sum(jnp.where(m, val, 0.0))
        return total / jnp.maximum(jnp.sum(m.astype(val.dtype)), 1.0)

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


@dataclasses.dataclass(frozen=True)
class OptimizeResult:
    """Outcome of ``optimize_gains``.

    ``params``: the optimized parameters; ``gains``: ``{name: value}``; ``loss``: final
    aggregated loss; ``loss_history`` ``(steps,)`` and ``gain_history`` ``{name: (steps,)}``
    (the loss at each step's gains, before its update); ``grad_norm``: norm of the
    final gradient w.r.t. the log-gains; ``scenario_losses`` ``(S,)`` and
    ``diverged`` ``(S,)`` at the final gains (diverged scenarios are left out of the
    aggregate and reported here); ``wall_s``; ``info``: the settings, ``resumed_from_step``,
    ``steps_done``, ``stopped`` (why it ended early, or ``None``), ``excluded_at_start``
    and the code version.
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
    check_choice("aggregate", how, AGGREGATES)


def _check_names(names, what):
    for g in names:
        if g not in ARRAY_FIELDS:
            raise ValueError(f"{what} names an unknown field {g!r}." + suggest(g, ARRAY_FIELDS))


def make_loss(gains, model, t_final, dt, save_every, aggregate, cvar_alpha, cost=None, board=(), checkpoint=True):
    """``loss(log_gains, exclude, params, scenarios, cost) -> (objective, (aggregate,
    scenario_losses, diverged))``, pure and differentiable. Parameters, scenario values and
    (for a ``TrackingCost``) the cost's weights are arguments, so one compiled program
    serves every call of the same structure. ``objective`` is the aggregate over the
    healthy scenarios, or ``inf`` while a scenario not in ``exclude`` ``(S,)`` diverges.
    A ``cost`` given here (any callable) is closed over instead of passed. ``board``: the
    sampled controller's settings ``((name, value), ...)`` for ``simulate``; a scenario column
    ``"_key"`` (raw key data) is the noise key of each scenario."""
    fixed_cost = cost
    board = dict(board)
    key_impl = board.pop("key_impl", "threefry2x32")

    def loss(log_g, exclude, params, scen, cost):
        cost = fixed_cost if fixed_cost is not None else cost

        def one(sc):
            sc = dict(sc)
            key = sc.pop("_key", None)
            if key is not None:
                key = jax.random.wrap_key_data(key, impl=key_impl)
            q = params.replace(**{g: jnp.exp(log_g[i]) for i, g in enumerate(gains)}, **sc)
            r = simulate(q, model=model, t_final=t_final, dt=dt, save_every=save_every, check_stability=False,
                         key=key, checkpoint=checkpoint, **board)
            c = cost(r)
            return jnp.where(r.diverged, 0.0, c), r.diverged

        if scen:
            losses, div = jax.vmap(one)(scen)
        else:
            l0, d0 = one({})
            losses, div = l0[None], d0[None]
        healthy = _aggregate(losses, ~div & ~exclude, aggregate, cvar_alpha)
        # The objective is +inf once a scenario that was healthy at the start diverges,
        # so a line search never steps into divergence (numerical or physical) to shed
        # that scenario's cost; its gradient comes from the healthy scenarios only and
        # stays finite (the rollout's NaN are constants: see Rollout).
        objective = jnp.where(jnp.any(div & ~exclude), jnp.inf, healthy)
        return objective, (healthy, losses, div)

    return loss


_DEFAULT_OPT = None
# ``mode="auto"``: forward mode up to this many gains, reverse mode beyond. Measured
# (``benchmarks/gradients.py --shared-gains``: B 256 scenarios, 2000 steps, f64, one core;
# each over a forward evaluation; BENCHMARKS.md seventh session): full model, forward
# mode 2.83x / 3.21x / 5.21x for 2 / 3 / 4 gains against reverse 4.66x / 4.07x / 4.46x storing
# steps and 5.92x / 3.72x / 5.57x storing segments; reduced model, forward 1.70x / 1.91x /
# 2.69x / 3.05x for 2 / 4 / 5 / 6 gains against 2.69x / 2.81x / 3.12x / 3.37x storing steps.
FORWARD_MAX_GAINS = {"full": 3, "reduced": 6}
# (one number per model, not per checkpoint: the choice must not depend on free memory, which
# would make the same call another optimization, refused on resume; for 4 gains on the full
# model where reverse mode stores segments, forward mode would be 1.07x faster)


def _auto_mode(model: str, n_gains: int) -> str:
    """``mode="auto"``: the faster mode for ``n_gains`` gains (``FORWARD_MAX_GAINS``)."""
    return "forward" if n_gains <= FORWARD_MAX_GAINS[model] else "reverse"


def _checkpoint_for(forward: bool, sampled: bool, model: str, n_rollouts: int, n_steps: int) -> str:
    """``simulate``'s ``checkpoint`` for an optimization's gradients: in reverse mode one state
    per step where that fits (faster; the continuous models only, since the board's state holds
    its buffers too), else one per saved sample; in forward mode the default, since
    ``"steps"`` is reverse mode only (``rk4_adjoint``) and forward mode stores nothing anyway
    (one program key for forward mode)."""
    if forward or sampled:
        return "segments"
    return reverse_checkpoint(model, n_rollouts, n_steps)


_PROGRAMS: dict = {}


def _forward_value_and_grad(loss, x, *args):
    """``((value, aux), grad)`` of ``loss(x, *args)`` by forward mode (``jax.jacfwd``)."""
    def f(y):
        v, aux = loss(y, *args)
        return v, (v, aux)

    grad, (v, aux) = jax.jacfwd(f, has_aux=True)(x)
    return (v, aux), grad


def _forward_value(loss, x, *args):
    """``loss(x, *args)[0]`` whose reverse-mode rule is the forward-mode gradient.

    optax's zoom line search differentiates the ``value_fn`` it is given with
    ``jax.value_and_grad``; through this function that derivative is computed by
    ``jax.jacfwd`` instead, so that an optimization in forward mode stays in forward mode
    inside the line search too (tested: no reverse scan in the program)."""
    @jax.custom_vjp
    def f(z):
        return loss(z, *args)[0]

    def f_fwd(z):
        (v, _), g = _forward_value_and_grad(loss, z, *args)
        return v, g

    f.defvjp(f_fwd, lambda g, ct: (ct * g,))
    return f(x)


def _strongly_typed(state):
    """``state`` with its weakly typed leaves made strong. optax's init states hold weakly
    typed scalars that its updates return strongly typed: a jitted step would compile twice,
    once for the first step and once for the rest."""
    return jax.tree_util.tree_map(lambda v: jnp.asarray(v, dtype=jnp.result_type(v)), state)


def _programs(key, gains, model, t_final, dt, save_every, aggregate, cvar_alpha, mode, opt, cost, board=(),
              checkpoint=True):
    """``(loss, probe, value_and_grad, step)``, compiled once per structure ``key`` and reused
    by later calls: an optimization rerun with other parameter values, scenario values or
    tracking weights (or resumed from its checkpoint) compiles nothing."""
    if key in _PROGRAMS:
        return _PROGRAMS[key]
    loss = make_loss(gains, model, t_final, dt, save_every, aggregate, cvar_alpha,
                     cost=None if isinstance(cost, TrackingCost) else cost, board=board, checkpoint=checkpoint)
    if mode == "reverse":
        vg = jax.value_and_grad(loss, has_aux=True)

        def value_fn(y, *args):
            return loss(y, *args)[0]

    else:
        vg = functools.partial(_forward_value_and_grad, loss)

        def value_fn(y, *args):
            return _forward_value(loss, y, *args)

    value_and_grad = _compile.jit(vg)  # ((objective, aux), gradient) at x

    @_compile.jit
    def step(x, state, val, g, exclude, params, scen, cost, lo, hi):
        # val, g: the objective and its gradient at x (from value_and_grad, or what the line
        # search of the step before computed there). Extra arguments feed a line search
        # (L-BFGS); other transformations ignore them. optax's L-BFGS mixes int32 and int64
        # counters: it needs standard promotion.
        with jax.numpy_dtype_promotion("standard"):
            updates, state = opt.update(g, state, x, value=val, grad=g,
                                        value_fn=lambda y: value_fn(y, exclude, params, scen, cost))
        moved = optax.apply_updates(x, updates)
        x_new = jnp.clip(moved, lo, hi)
        return x_new, state, jnp.any(x_new != moved)

    @_compile.jit
    def probe(x, exclude, params, scen, cost):
        return loss(x, exclude, params, scen, cost)[1][2]

    if len(_PROGRAMS) >= 8:
        _PROGRAMS.pop(next(iter(_PROGRAMS)))
    _PROGRAMS[key] = (loss, probe, value_and_grad, step)
    return _PROGRAMS[key]


_LINE_SEARCHES = (optax.ScaleByZoomLinesearchState, optax.ScaleByBacktrackingLinesearchState)


def _from_line_search(state, clipped):
    """``(objective, gradient)`` at the point a step accepted, as the line search computed
    them (optax keeps both in its state: ``optax.value_and_grad_from_state``), or ``None``.

    Only where the line search is the last transformation of a chain (``optax.lbfgs``,
    ``optax.chain(..., scale_by_zoom_linesearch(...))``): its update is then the one applied, and
    the point it evaluated is the new iterate. Anything after it (a scale, a wrapper) moves the
    iterate elsewhere, so there, and where the values are missing (no line search, no stored
    gradient), not finite, or off the point (the step was clipped to the bounds), ``None``:
    the caller evaluates afresh. Reusing them saves one gradient evaluation per step."""
    last = state[-1] if type(state) is tuple and state else None
    if not isinstance(last, _LINE_SEARCHES) or last.grad is None or bool(clipped):
        return None
    if not np.isfinite(float(last.value)):
        return None
    return last.value, last.grad


def _check_keys(keys):
    """``((K, n) uint32 key data, the key implementation's name)``, or ``(None, None)``."""
    if keys is None:
        return None, None
    impl, a = _sampled.key_parts(keys) if hasattr(keys, "dtype") else ("threefry2x32", np.asarray(keys))
    if a.dtype != np.uint32 or a.ndim != 2 or a.shape[0] < 1 or (impl == "threefry2x32" and a.shape[1] != 2):
        raise ValueError(f"keys must be (K,) jax.random keys, e.g. jax.random.split(jax.random.key(0), 8), "
                         f"got an array of {a.dtype} {a.shape}.")
    return a, impl


def _n_scenarios(scenarios) -> int:
    if not scenarios:
        return 1
    return int(np.shape(next(iter(scenarios.values())))[0])


def _check_scenarios(params: Params, scenarios, gains=()) -> dict:
    if scenarios is None:
        return {}
    if not isinstance(scenarios, dict):
        raise ValueError(f"scenarios must be a dict {{field: (S,) values}}, got {type(scenarios).__name__}.")
    _check_names(scenarios.keys(), "scenarios")
    out, sizes = {}, set()
    for k, v in scenarios.items():
        if k in gains:
            raise ValueError(f"scenarios[{k!r}]: {k} is one of the gains being optimized; it cannot also vary by scenario.")
        try:
            a = np.asarray(v, dtype=float)
        except (TypeError, ValueError):
            raise ValueError(f"scenarios[{k!r}] must be a 1-D array of numbers, got {v!r}.") from None
        if a.ndim != 1 or a.size == 0:
            raise ValueError(f"scenarios[{k!r}] must be a non-empty 1-D array, got shape {a.shape}.")
        params.replace(**{k: a})  # validates every value, naming the field
        out[k] = a
        sizes.add(a.size)
    if len(sizes) > 1:
        raise ValueError(f"scenarios must all have one length, got lengths {sorted(sizes)}.")
    return out


def _check_bounds(bounds, gains) -> dict:
    if bounds is not None and not isinstance(bounds, dict):
        raise ValueError(f"bounds must be a dict {{gain: (lo, hi)}}, got {bounds!r}.")
    bounds = dict(bounds or {})
    _check_names(bounds.keys(), "bounds")
    for g, b in bounds.items():
        if g not in gains:
            raise ValueError(f"bounds names {g!r}, which is not among the gains {gains}.")
        try:
            lo, hi = (float(v) for v in b)
        except (TypeError, ValueError):
            raise ValueError(f"bounds[{g!r}] must be a pair (lo, hi), got {b!r}.") from None
        if not (0 < lo <= hi and math.isfinite(hi)):
            raise ValueError(f"bounds[{g!r}] = ({lo:g}, {hi:g}) must satisfy 0 < lo <= hi < inf "
                             "(gains are optimized as logarithms).")
        bounds[g] = (lo, hi)
    return bounds


def _fingerprint(fn) -> str:
    """Stable across processes: module, name and compiled code of a function (not its address)."""
    code = getattr(fn, "__code__", None)
    if code is None:
        return f"{type(fn).__module__}.{type(fn).__qualname__}"
    h = hashlib.sha256(code.co_code + repr((code.co_consts, code.co_names)).encode()).hexdigest()[:16]
    return f"{getattr(fn, '__module__', '?')}.{getattr(fn, '__qualname__', '?')}:{h}"


def _identity(params, cost, gains, model, scenarios, t_final, dt, save_every, aggregate, cvar_alpha, mode, bounds,
              opt, state_def, board=()) -> str:
    if isinstance(cost, TrackingCost):
        cost_id = ["tracking_cost"] + [None if v is None else float(v) for v in jax.tree_util.tree_leaves(
            cost, is_leaf=lambda x: x is None)]
    else:
        cost_id = _fingerprint(cost)
    ident = dict(params={k: np.asarray(getattr(params, k)).tolist() for k in ARRAY_FIELDS}, profile=params.profile,
                 cost=cost_id, gains=list(gains), model=model, scenarios={k: v.tolist() for k, v in scenarios.items()},
                 t_final=t_final, dt=dt, save_every=save_every, aggregate=aggregate, cvar_alpha=float(cvar_alpha),
                 mode=mode, bounds={k: list(v) for k, v in sorted(bounds.items())},
                 optimizer=["default" if opt is _DEFAULT_OPT else _fingerprint(opt.update), state_def],
                 dtype=str(jnp.result_type(float)), code=code_version(), board=[list(b) for b in board])
    ident["code"] = {k: v for k, v in ident["code"].items() if k != "commit"}
    return hashlib.sha256(json.dumps(ident, sort_keys=True, default=str).encode()).hexdigest()


def _load_checkpoint(path, ident, treedef, n_leaves):
    why = None
    try:
        with open(path, "rb") as fh, np.load(fh) as z:
            if str(z["identity_sha256"]) != ident:
                why = "it belongs to another optimization (other parameters, gains, cost, settings or code)"
            else:
                leaves = [np.asarray(z[f"state_{i}"]) for i in range(n_leaves)]
                saved = dict(x=np.asarray(z["x"]), step=int(z["step"]), exclude=np.asarray(z["exclude"]),
                             losses=z["losses"].tolist(), hist=[np.asarray(h) for h in z["gain_history"]],
                             value=np.asarray(z["value"]), grad=np.asarray(z["grad"]),
                             healthy=float(z["healthy"]))
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as e:
        why = f"it cannot be read ({type(e).__name__}: {e})"
    if why:
        raise ValueError(f"checkpoint file {path} cannot be resumed: {why}. Delete it, or use another path "
                         "(the CLI: --force) to start over.")
    saved["state"] = jax.tree_util.tree_unflatten(treedef, [jnp.asarray(v) for v in leaves])
    return saved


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
    dt: float | str | None = None,
    save_every: int = 10,
    aggregate: str = "mean",
    cvar_alpha: float = 0.25,
    mode: str = "auto",
    progress: bool | None = None,
    callback: Callable[[int, float, dict], Any] | None = None,
    checkpoint: str | None = None,
    control_period: float | None = None,
    sensor_period: float | None = None,
    delay: int = 0,
    keys=None,
    _plan_only: bool = False,
) -> OptimizeResult:
    """Minimize ``cost(simulate(params with gains))`` over ``gains`` by gradient descent.

    Args:
      params: starting point (the gains' initial values are taken from it).
      cost: ``Rollout -> scalar``, e.g. ``tracking_cost(w_F, w_xi)``.
      gains: names of ``Params`` fields to optimize; they must be positive (they are
        optimized as ``log`` values, so they stay positive).
      model, t_final, dt, save_every: as in ``simulate``. ``dt`` is fixed for the whole
        optimization (``None``: the model's default; ``"auto"``: from the stability bound
        at the start) and checked against the bound at the start and at every accepted
        iterate for every scenario: an iterate beyond it stops the optimization at the
        previous one, with the reason in ``info["stopped"]`` and a warning.
      scenarios: ``{field: (S,) values}``; the loss aggregates the ``S`` scenarios,
        vmapped inside the loss. Scenarios that diverge at the start are excluded (and
        reported in ``diverged``); if all do, ``ValueError``. A scenario healthy at the
        start that diverges makes the objective infinite, so no step is taken into it.
      aggregate: ``"mean"``, ``"worst"`` (minimax) or ``"cvar"`` (mean of the worst
        ``cvar_alpha`` fraction).
      steps: optimizer iterations, ``>= 0`` (an L-BFGS iteration runs a line search:
        several rollouts).
      optimizer: an optax transformation on the log-gains (default ``default_optimizer()``,
        L-BFGS; ``adam_optimizer(steps)`` for rough losses). Where the chain ends in one of
        optax's line searches (zoom, as ``optax.lbfgs``; backtracking with
        ``store_grad=True``), the next step starts from the objective and gradient it computed
        at the accepted point instead of evaluating them again.
      bounds: ``{gain: (lo, hi)}`` with ``0 < lo <= hi``; after each update the log-gain
        is clipped into range.
      mode: ``"reverse"`` (``jax.value_and_grad``), ``"forward"`` (``jax.jacfwd``; the
        line search then runs in forward mode too), or ``"auto"`` (default): forward for up
        to ``FORWARD_MAX_GAINS`` gains (full model: 3, reduced model: 6), reverse beyond,
        as measured (B 256 scenarios, 2000 steps,
        f64; ``benchmarks/gradients.py --shared-gains``, BENCHMARKS.md seventh session): full
        model, 2 gains, forward mode 2.8x a rollout against 4.7x for reverse. ``info["mode"]``
        records the mode used. Reverse mode stores one state per step where that fits in
        memory (``simulate``'s ``checkpoint="steps"``, ``reverse_checkpoint``; continuous
        models), one per saved sample otherwise: ``info["reverse_checkpoint"]``.
      progress: print loss and gains per step on a terminal (default: if stderr is one).
      callback: ``callback(step, loss, gains)`` after each step: ``loss`` at the gains
        the step started from, ``gains`` after its update.
      checkpoint: a ``.npz`` path. After every step the iterate, the optimizer's whole
        state (L-BFGS memory and line-search state included), the objective and gradient at
        the iterate, the excluded scenarios and the histories are written there atomically;
        a call with the same arguments and an existing file continues from it, and gives the same result, bit for bit,
        as a run that was never interrupted (same code, same machine). A file from
        another optimization (other parameters, scenarios, gains, bounds, settings, cost
        weights or cost code, optimizer kind, package code) or a damaged one is refused,
        naming it. Not detected: another optimizer of the same kind with other
        hyperparameters (an optax closure has no stable identity): use a new path.
      control_period, sensor_period, delay: the sampled controller, as in ``simulate``
        (full model).
      keys: ``(K,)`` ``jax.random`` keys (or raw key data ``(K, 2)``) for the measurement
        noise (``sigma_F``, ``sigma_q``): every scenario runs with each key, and the loss
        aggregates the ``S x K`` runs (``"mean"``: the expected cost over the noise, estimated
        on fixed keys, so that the gradient is that of one deterministic function).
        ``scenario_losses`` and ``diverged`` are then ``(S x K,)``, scenario-major.
    """
    gains = tuple(gains)
    _check_names(gains, "gains")
    if not gains or len(set(gains)) != len(gains):
        raise ValueError(f"gains must name distinct fields, got {gains}.")
    check_choice("model", model, MODELS)
    check_choice("mode", mode, ("auto", "reverse", "forward"))
    check_choice("aggregate", aggregate, AGGREGATES)
    if isinstance(steps, bool) or not isinstance(steps, (int, np.integer)) or steps < 0:
        raise ValueError(f"steps must be a whole number >= 0, got {steps!r}.")
    if not (0 < float(cvar_alpha) <= 1):
        raise ValueError(f"cvar_alpha must be in (0, 1], got {cvar_alpha!r}.")
    check_unbatched(params, "optimize_gains")
    scenarios = _check_scenarios(params, scenarios, gains)
    g0 = np.array([float(getattr(params, g)) for g in gains])
    if np.any(g0 <= 0):
        raise ValueError(f"gains must start positive (optimized in log space), got {dict(zip(gains, g0))}.")
    bounds = _check_bounds(bounds, gains)
    t_final = seconds("t_final", t_final)
    sampled = _sampled.asks_for_board(model, control_period, sensor_period)
    dt = resolve_dt(params, model, "rk4", t_final, dt, False, sampled)
    t_final, _, save_every, n_seg = plan_steps(t_final, dt, save_every)
    if isinstance(cost, TrackingCost):
        ts = np.arange(n_seg + 1) * save_every * dt
        if not np.any(np.asarray(cost.window_mask(ts))):
            raise ValueError(f"the cost window t in [{cost.t_start:g}, {cost.t_end if cost.t_end is not None else t_final:g}]"
                             f" s holds no saved sample of the run (0 to {ts[-1]:g} s, every {save_every * dt:g} s).")
    board = tuple((k, v) for k, v in (("control_period", control_period), ("sensor_period", sensor_period),
                                      ("delay", delay)) if v is not None and (k != "delay" or v != 0))
    key_data, key_impl = _check_keys(keys)
    if key_impl is not None:
        board = board + (("key_impl", key_impl),)
    n_scen = _n_scenarios(scenarios)
    if scenarios:
        params.replace(**scenarios)  # every scenario at once: the joint checks (a1 a3 > a2^2) too
    f64 = jnp.result_type(float)
    scen_params = [with_fields(params, **{k: jnp.asarray(float(v[i]), dtype=f64) for k, v in scenarios.items()})
                   for i in range(n_scen)]
    one_key = None if key_data is None else jax.random.wrap_key_data(jnp.asarray(key_data[0]), impl=key_impl)
    for q in scen_params:  # each scenario's noise too (a sigma may vary by scenario)
        _sampled.plan(q, model, dt, t_final, control_period, sensor_period, delay, one_key)
    if key_data is not None:
        # every scenario with every key, scenario-major
        n_k = len(key_data)
        scen_params = [q for q in scen_params for _ in range(n_k)]
        scenarios = {k: np.repeat(v, n_k) for k, v in scenarios.items()}
        scenarios["_key"] = np.tile(key_data, (n_scen, 1))
        n_scen *= n_k

    def bounds_at(gvals, idx):
        # the stability bound of scenarios idx at gains gvals: one bisection for all of them
        # (max_stable_dts), on copies without the constructor's checks (the gains are exp of the
        # iterate; one that over- or underflowed goes through replace, which refuses it as before)
        gv = np.asarray(gvals, dtype=float)
        if not np.all(np.isfinite(gv) & (gv > 0)):  # (exp over- or underflowed)
            scen_params[0].replace(**dict(zip(gains, (float(v) for v in gvals))))
        new = {g: jnp.asarray(float(v), dtype=f64) for g, v in zip(gains, gvals)}
        return max_stable_dts([with_fields(scen_params[i], **new) for i in idx], model, "rk4", t_final, sampled)

    def check_stable(gvals, skip=()) -> str | None:
        idx = [i for i in range(len(scen_params)) if i not in skip]
        for i, bound in zip(idx, bounds_at(gvals, idx)):
            if dt > bound:  # the first scenario beyond its bound
                where = f" in scenario {i}" if scenarios else ""
                gs = ", ".join(f"{g}={v:.5g}" for g, v in zip(gains, gvals))
                return f"dt={dt:g} s exceeds the stability bound {bound:.4g} s at {gs}{where}"
        return None

    # Scenarios whose step is already beyond the stability bound at the start cannot be
    # trusted (they diverge, or oscillate without diverging): they are set aside.
    unstable0 = [i for i, bound in enumerate(bounds_at(g0, range(n_scen))) if dt > bound]
    if len(unstable0) == n_scen:
        raise ValueError(f"at the start gains {check_stable(g0)}; give a smaller dt (or dt='auto').")
    if unstable0:
        warnings.warn(f"optimize_gains: scenario(s) {unstable0} set aside: at the start gains dt={dt:g} s is beyond "
                      "their stability bound.", CfcWarning, stacklevel=2)
    if model == "full":
        for q in scen_params:
            check_workspace(q, t_final)
    if checkpoint is not None:
        checkpoint = os.fspath(checkpoint)
        folder = os.path.dirname(os.path.abspath(checkpoint))
        if os.path.isdir(checkpoint):
            raise ValueError(f"checkpoint={checkpoint!r} is a folder; give a file path such as {checkpoint}/ck.npz.")
        if not os.path.isdir(folder):
            raise ValueError(f"checkpoint={checkpoint!r}: the folder {folder} does not exist.")
    if _plan_only:  # every check that needs no compilation passed
        return None
    lo = np.array([math.log(bounds[g][0]) if g in bounds else -np.inf for g in gains])
    hi = np.array([math.log(bounds[g][1]) if g in bounds else np.inf for g in gains])
    global _DEFAULT_OPT
    if optimizer is None:
        if _DEFAULT_OPT is None:
            _DEFAULT_OPT = default_optimizer()
        optimizer = _DEFAULT_OPT  # one object, so that its compiled programs are reused
    opt = optimizer
    scen_j = {k: jnp.asarray(v) for k, v in scenarios.items()}
    # the weights as arrays of the float type: 1 and 1.0 (weak int, weak float) would be
    # two programs
    cost_arg = (jax.tree_util.tree_map(lambda w: jnp.asarray(w, jnp.result_type(float)), cost)
                if isinstance(cost, TrackingCost) else None)
    cost_key = ("tracking", jax.tree_util.tree_structure(cost)) if isinstance(cost, TrackingCost) else cost
    if mode == "auto":
        mode = _auto_mode(model, len(gains))
    remat = _checkpoint_for(mode == "forward", sampled, model, n_scen, n_seg * save_every)
    key = (gains, model, t_final, dt, save_every, aggregate, float(cvar_alpha), mode, opt, cost_key, params.profile,
           tuple(scen_j), n_scen, str(jnp.result_type(float)), board, remat)
    try:
        loss, probe, value_and_grad, step = _programs(key, gains, model, t_final, dt, save_every, aggregate,
                                                      cvar_alpha, mode, opt, cost, board, remat)
    except TypeError as e:  # the compiled programs are cached by structure: the key must hash
        raise ValueError(f"optimizer and cost must be hashable (optax transformations and functions are): {e}") from None
    args = (params, scen_j, cost_arg)
    try:
        out = jax.eval_shape(lambda x: loss(x, jnp.zeros((n_scen,), bool), *args), jnp.zeros(len(gains)))
    except TypeError as e:
        raise ValueError(f"cost must map a Rollout to a scalar: {e}") from None
    if out[1][1].shape != (n_scen,):
        raise ValueError(f"cost must return a scalar, got shape {out[1][1].shape[1:]} per scenario.")
    lo_j, hi_j = jnp.asarray(lo), jnp.asarray(hi)

    x = jnp.clip(jnp.log(jnp.asarray(g0)), lo_j, hi_j)
    state = _strongly_typed(opt.init(x))
    exclude = jnp.zeros((n_scen,), bool).at[jnp.asarray(unstable0, int)].set(True)
    # Before any optimizer work: the scenarios that diverge at the start are set aside
    # for good (forward runs only, one compiled program).
    div0 = np.asarray(probe(x, exclude, *args))
    if div0.all() or (exclude | div0).all():
        raise ValueError(
            f"every scenario diverges (or is beyond the stability bound) at the start gains "
            f"{dict(zip(gains, g0.tolist()))} with dt={dt:g} s: nothing to optimize. Start from stabilizing gains "
            "or give a smaller dt."
        )
    newly = div0 & ~np.asarray(exclude)
    if newly.any():
        warnings.warn(f"optimize_gains: scenario(s) {np.flatnonzero(newly).tolist()} set aside: they diverge at the "
                      "start gains.", CfcWarning, stacklevel=2)
    exclude = exclude | jnp.asarray(div0)
    leaves, treedef = jax.tree_util.tree_flatten(state)
    ident = _identity(params, cost, gains, model, scenarios, t_final, dt, save_every, aggregate, cvar_alpha, mode,
                      bounds, opt, str(treedef), board)
    losses, hist = [], []  # the aggregate over healthy scenarios at each step's start, and its gains
    done = 0
    if checkpoint is not None and os.path.exists(checkpoint):
        saved = _load_checkpoint(checkpoint, ident, treedef, len(leaves))
        x, state, exclude = jnp.asarray(saved["x"]), saved["state"], jnp.asarray(saved["exclude"])
        done, losses, hist = saved["step"], saved["losses"], saved["hist"]
        if done > steps:
            raise ValueError(f"checkpoint file {checkpoint} holds {done} steps, more than steps={steps}.")
    def evaluate(x):
        # the objective (+inf once a scenario left healthy diverges), its gradient, and the
        # aggregate over the healthy scenarios
        (val, aux), g = value_and_grad(x, exclude, *args)
        return val, g, float(aux[0])

    if done:
        val, g, healthy = jnp.asarray(saved["value"]), jnp.asarray(saved["grad"]), float(saved["healthy"])
    else:
        val, g, healthy = evaluate(x)
    bar = Progress(steps, progress, "optimize", "steps")
    bar.update(done, skipped=True)
    stopped = None
    t0 = time.perf_counter()
    for k in range(done, int(steps)):
        x_prev = x
        x, state, clipped = step(x, state, val, g, exclude, *args, lo_j, hi_j)
        gd_prev = np.exp(np.asarray(x_prev))
        gd_new = np.exp(np.asarray(x))
        if not np.all(np.isfinite(gd_new)):
            stopped = f"the optimizer produced a non-finite update at step {k + 1}"
        else:
            stopped = check_stable(gd_new, skip=np.flatnonzero(np.asarray(exclude)).tolist())
        if stopped:
            x = x_prev
            warnings.warn(f"optimize_gains stopped after {k} steps: {stopped}; the gains of step {k} are kept.",
                          CfcWarning, stacklevel=2)
            break
        losses.append(healthy)
        hist.append(gd_prev)
        reused = _from_line_search(state, clipped)
        if reused is not None:  # finite: no scenario left healthy diverged, objective == aggregate
            (val, g), healthy = reused, float(reused[0])
        else:
            val, g, healthy = evaluate(x)
        if checkpoint is not None:
            # with the objective and gradient at x, so that a resumed run takes the same steps
            flat = jax.tree_util.tree_leaves(state)
            write_npz(checkpoint, identity_sha256=np.array(ident), step=np.array(k + 1), x=np.asarray(x),
                      exclude=np.asarray(exclude), losses=np.asarray(losses, dtype=float),
                      gain_history=np.asarray(hist, dtype=float).reshape(len(hist), len(gains)),
                      value=np.asarray(val), grad=np.asarray(g), healthy=np.array(healthy),
                      **{f"state_{i}": np.asarray(v) for i, v in enumerate(flat)})
        bar.update(k + 1, extra=f"loss {losses[-1]:.6g}  " + " ".join(f"{n}={v:.5g}" for n, v in zip(gains, gd_new)))
        if callback is not None:
            callback(k, losses[-1], dict(zip(gains, gd_new.tolist())))
    bar.close()
    # the final point: its aggregate, scenario losses and gradient
    (_, (val, sc_losses, div)), g = value_and_grad(x, exclude, *args)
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
                  reverse_checkpoint=remat if mode == "reverse" else None,
                  aggregate=aggregate, gains=gains, jax=jax.__version__, resumed_from_step=done,
                  steps_done=len(losses), stopped=stopped, excluded_at_start=np.asarray(exclude).tolist(),
                  code=code_version()),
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
        return simulate(q, model=model, t_final=t_final, dt=dt, save_every=save_every, check_stability=False,
                        checkpoint=remat)

    def loss(log_g, ratio, params):
        r = run_one(log_g, params)
        return jnp.where(r.diverged, jnp.inf, tracking_cost(1.0, ratio, t_start=t_start, t_end=t_end)(r))

    def loss_aux(log_g, ratio, params):
        return loss(log_g, ratio, params), None

    def step(x, state, ratio, params):
        if forward:
            (val, _), g = _forward_value_and_grad(loss_aux, x, ratio, params)
            value_fn = lambda y: _forward_value(loss_aux, y, ratio, params)  # noqa: E731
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
    gains = tuple(gains)
    _check_names(gains, "gains")
    check_choice("model", model, MODELS)
    check_unbatched(params, "pareto_front")
    dt = resolve_dt(params, model, "rk4", t_final, dt, True)
    t_final, _, save_every, n_seg = plan_steps(t_final, dt, save_every)
    r_np = np.asarray(ratios, dtype=float)
    if r_np.ndim != 1 or r_np.size == 0 or not np.all(np.isfinite(r_np)) or np.any(r_np <= 0):
        raise ValueError(f"ratios must be a non-empty 1-D array of positive weights w_xi / w_F, got {ratios!r}.")
    window = tracking_cost(1.0, 1.0, t_start=t_start, t_end=t_end)
    if not np.any(np.asarray(window.window_mask(np.arange(n_seg + 1) * save_every * dt))):
        raise ValueError(f"the cost window t in [{t_start:g}, {t_end if t_end is not None else t_final:g}] s holds no "
                         f"saved sample of the run (0 to {n_seg * save_every * dt:g} s).")
    ratios = jnp.asarray(r_np)
    # what simulate checks on concrete parameters, here, where they still are (inside the
    # programs they are arguments): noise is refused, the reduced model's limits are warned of
    _sampled.plan(params, model, dt, t_final)
    warn_reduced_limits(params, model)
    g0 = jnp.log(jnp.asarray([float(getattr(params, g)) for g in gains]))
    forward = _auto_mode(model, len(gains)) == "forward"  # as optimize_gains' mode="auto"
    remat = _checkpoint_for(forward, False, model, ratios.shape[0], n_seg * save_every)
    opt, batched, errors = _pareto_programs((gains, model, t_final, dt, save_every, t_start, t_end, remat, forward))
    x = jnp.broadcast_to(g0, (ratios.shape[0], g0.shape[0]))
    state = _strongly_typed(jax.vmap(opt.init)(x))
    t0 = time.perf_counter()
    hist = []
    for _ in range(int(steps)):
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
