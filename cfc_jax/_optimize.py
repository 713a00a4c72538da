r"""Gain design by gradient descent through simulated rollouts (optax).

The paper picks ``k_k`` and ``k_c`` by hand from steady-state formulas (section 5.2).
Here a cost of the simulated response (``cfc_jax._costs``) is minimized over the gains, with
the gradient taken through the ``lax.scan`` of ``simulate`` (forward mode for a few gains,
reverse mode beyond, storing one state per step where that fits, else per saved sample), for
either model, over many scenarios at once.

The driver is plan, run, collect: ``plan_optimize`` validates every argument and checks the
start (stability bound, workspace, checkpoint path) without compiling anything (the command
line calls it before it writes anything); ``optimize_gains`` then builds or reuses the
compiled programs, sets aside the scenarios that diverge at the start, takes the steps
(resuming from a checkpoint file) and collects an ``OptimizeResult``.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import math
import os
import re
import time
import types
import warnings
import zipfile
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax

from . import _board, _compile
from ._board import Board
from ._checks import InputError, check_choice, flag, is_concrete, real_array, real_number, seconds, whole_number
from ._closed_loop import MODELS
from ._costs import AGGREGATES, TrackingCost, check_names, make_loss, start_gains
from ._io import CfcWarning, Progress, code_version, write_npz
from ._params import ARRAY_FIELDS, Params, with_fields
from ._planning import (
    REDUCED_LEAVES_OUT,
    check_scale,
    check_unbatched,
    plan_steps,
    resolve_dt,
    reverse_checkpoint,
    warn_reduced_limits,
)
from ._rollout import Rollout
from ._stability import max_stable_dts
from ._store import why_unreadable
from ._workspace import check_workspace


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
    steps (``tests/test_optimize.py``; see ``adam_optimizer`` for the alternative). In log
    space the gains' different scales do not matter.
    """
    return optax.lbfgs()


def adam_optimizer(steps: int, learning_rate: float = 0.1) -> optax.GradientTransformationExtraArgs:
    """Adam on the log-gains with a cosine-decayed step and NaN updates zeroed: for losses
    too rough for a line search (exact contact switches, many scenarios switching)."""
    steps = whole_number("steps", steps, 1)
    if not (real_number("learning_rate", learning_rate) > 0 and math.isfinite(learning_rate)):
        raise InputError(f"learning_rate must be a finite number > 0, got {learning_rate!r}.")
    schedule = optax.cosine_decay_schedule(learning_rate, max(1, steps), alpha=0.01)
    return optax.chain(optax.zero_nans(), optax.adam(schedule))


_DEFAULT_OPT = None
# ``mode="auto"``: forward mode up to this many gains, reverse mode beyond. Measured
# (``benchmarks/gradients.py --shared-gains``: B 256 scenarios, 2000 steps, f64, one core;
# each over a forward evaluation): full model, forward
# mode 2.83x / 3.21x / 5.21x for 2 / 3 / 4 gains against reverse 4.66x / 4.07x / 4.46x storing
# steps and 5.92x / 3.72x / 5.57x storing segments; reduced model, forward 1.70x / 1.91x /
# 2.69x / 3.05x for 2 / 4 / 5 / 6 gains against 2.69x / 2.81x / 3.12x / 3.37x storing steps.
FORWARD_MAX_GAINS = {"full": 3, "reduced": 6}
# (one number per model, not per checkpoint: the choice must not depend on free memory, which
# would make the same call another optimization, refused on resume; for 4 gains on the full
# model where reverse mode stores segments, forward mode would be 1.07x faster)


def auto_mode(model: str, n_gains: int) -> str:
    """``mode="auto"``: the faster mode for ``n_gains`` gains (``FORWARD_MAX_GAINS``)."""
    return "forward" if n_gains <= FORWARD_MAX_GAINS[model] else "reverse"


def checkpoint_for(forward: bool, sampled: bool, model: str, n_rollouts: int, n_steps: int) -> str:
    """``simulate``'s ``checkpoint`` for an optimization's gradients: in reverse mode one state
    per step where that fits (faster; the continuous models only, since the board's state holds
    its buffers too), else one per saved sample; in forward mode the default, since
    ``"steps"`` is reverse mode only (``rk4_adjoint``) and forward mode stores nothing anyway
    (one program key for forward mode)."""
    if forward or sampled:
        return "segments"
    return reverse_checkpoint(model, n_rollouts, n_steps)


_PROGRAMS: dict = {}


def forward_value_and_grad(loss, x, *args):
    """``((value, aux), grad)`` of ``loss(x, *args)`` by forward mode (``jax.jacfwd``)."""
    def f(y):
        v, aux = loss(y, *args)
        return v, (v, aux)

    grad, (v, aux) = jax.jacfwd(f, has_aux=True)(x)
    return (v, aux), grad


def forward_value(loss, x, *args):
    """``loss(x, *args)[0]`` whose reverse-mode rule is the forward-mode gradient.

    optax's zoom line search differentiates the ``value_fn`` it is given with
    ``jax.value_and_grad``; through this function that derivative is computed by
    ``jax.jacfwd`` instead, so that an optimization in forward mode stays in forward mode
    inside the line search too (tested: no reverse scan in the program)."""
    @jax.custom_vjp
    def f(z):
        return loss(z, *args)[0]

    def f_fwd(z):
        (v, _), g = forward_value_and_grad(loss, z, *args)
        return v, g

    f.defvjp(f_fwd, lambda g, ct: (ct * g,))
    return f(x)


def strongly_typed(state):
    """``state`` with its weakly typed leaves made strong. optax's init states hold weakly
    typed scalars that its updates return strongly typed: a jitted step would compile twice,
    once for the first step and once for the rest."""
    return jax.tree_util.tree_map(lambda v: jnp.asarray(v, dtype=jnp.result_type(v)), state)


def _programs(key, gains, model, t_final, dt, save_every, aggregate, cvar_alpha, mode, opt, cost, board=None,
              key_impl=None, checkpoint=True):
    """``(loss, probe, value_and_grad, step)``, compiled once per structure ``key`` and reused
    by later calls: an optimization rerun with other parameter values, scenario values or
    tracking weights (or resumed from its checkpoint) compiles nothing."""
    if key in _PROGRAMS:
        return _PROGRAMS[key]
    loss = make_loss(gains, model, t_final, dt, save_every, aggregate, cvar_alpha,
                     cost=None if isinstance(cost, TrackingCost) else cost, board=board, key_impl=key_impl,
                     checkpoint=checkpoint)
    if mode == "reverse":
        vg = jax.value_and_grad(loss, has_aux=True)

        def value_fn(y, *args):
            return loss(y, *args)[0]

    else:
        vg = functools.partial(forward_value_and_grad, loss)

        def value_fn(y, *args):
            return forward_value(loss, y, *args)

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
    if isinstance(keys, (list, tuple)) and keys and all(_board.is_key(k) and hasattr(k, "dtype") and
                                                       jax.dtypes.issubdtype(k.dtype, jax.dtypes.prng_key) for k in keys):
        keys = jnp.stack(keys)  # a list of typed keys, as one array of them
    try:
        impl, a = _board.key_parts(keys) if hasattr(keys, "dtype") else ("threefry2x32", np.asarray(keys))
    except (TypeError, ValueError):
        raise InputError("keys must be (K,) jax.random keys, e.g. jax.random.split(jax.random.key(0), 8), "
                         f"got {type(keys).__name__}.") from None
    if a.dtype != np.uint32 or a.ndim != 2 or a.shape[0] < 1 or (impl == "threefry2x32" and a.shape[1] != 2):
        raise InputError(f"keys must be (K,) jax.random keys, e.g. jax.random.split(jax.random.key(0), 8), "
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
        raise InputError(f"scenarios must be a dict {{field: (S,) values}}, got {type(scenarios).__name__}.")
    check_names(scenarios.keys(), "scenarios")
    out, sizes = {}, set()
    for k, v in scenarios.items():
        if k in gains:
            raise InputError(f"scenarios[{k!r}]: {k} is one of the gains being optimized; it cannot also vary by scenario.")
        a = real_array(f"scenarios[{k!r}]", v)
        if a.ndim != 1 or a.size == 0:
            raise InputError(f"scenarios[{k!r}] must be a non-empty 1-D array, got shape {a.shape}.")
        params.replace(**{k: a})  # validates every value, naming the field
        out[k] = a
        sizes.add(a.size)
    if len(sizes) > 1:
        raise InputError(f"scenarios must all have one length, got lengths {sorted(sizes)}.")
    return out


def _check_bounds(bounds, gains) -> dict:
    if bounds is not None and not isinstance(bounds, dict):
        raise InputError(f"bounds must be a dict {{gain: (lo, hi)}}, got {bounds!r}.")
    bounds = dict(bounds or {})
    check_names(bounds.keys(), "bounds")
    for g, b in bounds.items():
        if g not in gains:
            raise InputError(f"bounds names {g!r}, which is not among the gains {gains}.")
        try:
            lo, hi = (real_number(f"bounds[{g!r}]", v) for v in b)
        except (TypeError, ValueError):
            raise InputError(f"bounds[{g!r}] must be a pair (lo, hi) of real numbers, got {b!r}.") from None
        if not (0 < lo <= hi and math.isfinite(hi)):
            raise InputError(f"bounds[{g!r}] = ({lo:g}, {hi:g}) must satisfy 0 < lo <= hi < inf "
                             "(gains are optimized as logarithms).")
        bounds[g] = (lo, hi)
    return bounds


def _value_text(v, depth: int = 0) -> str:
    """``v`` as text that changes with every one of its values and with nothing else: an array
    by its dtype, shape and a hash of its bytes (``repr`` elides arrays of more than 1000
    elements); a function or code object by its code and what it is bound to (``_fingerprint``),
    never by its address, which differs from process to process (an optax optimizer's update
    closes over the functions of its chain)."""
    if isinstance(v, (np.ndarray, np.generic, jax.Array)):
        try:
            a = np.ascontiguousarray(np.asarray(v))
        except Exception:  # (a traced value has no bytes)
            return repr(v)
        return f"array({a.dtype}, {a.shape}, {hashlib.sha256(a.tobytes()).hexdigest()[:16]})"
    if isinstance(v, (list, tuple)):
        return f"{type(v).__name__}({', '.join(_value_text(x, depth) for x in v)})"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{k!r}: {_value_text(x, depth)}"
                               for k, x in sorted(v.items(), key=lambda kv: repr(kv[0]))) + "}"
    if isinstance(v, types.CodeType):
        return (f"code({v.co_name}, {hashlib.sha256(v.co_code).hexdigest()[:16]}, "
                f"{_value_text((v.co_consts, v.co_names), depth)})")
    if callable(v) and not isinstance(v, type) and depth < _MAX_DEPTH:
        return _fingerprint(v, depth + 1)
    return _ADDRESS.sub("", repr(v))


# how deep functions closing over functions are followed (a recursive closure ends there)
_MAX_DEPTH = 8
_ADDRESS = re.compile(r" at 0x[0-9a-fA-F]+")


def _is_data(v) -> bool:
    return isinstance(v, (int, float, complex, np.ndarray, np.generic, jax.Array)) or (
        isinstance(v, (list, tuple)) and all(_is_data(x) for x in v))


def _fingerprint(fn, depth: int = 0) -> str:
    """Stable across processes: module, name and compiled code of a function (not its address),
    with what it is bound to (a ``functools.partial``'s function and arguments, a callable
    object's attributes, the values it closes over, its defaults and the numbers and arrays
    it reads from its module's globals)."""
    if isinstance(fn, functools.partial):
        bound = _value_text((fn.args, sorted((fn.keywords or {}).items())), depth)
        return f"partial({_fingerprint(fn.func, depth)}):{hashlib.sha256(bound.encode()).hexdigest()[:16]}"
    code = getattr(fn, "__code__", None)
    if code is None:
        state = _value_text(sorted(vars(fn).items()), depth) if hasattr(fn, "__dict__") else ""
        call = getattr(type(fn), "__call__", None)
        inner = _fingerprint(call, depth) if getattr(call, "__code__", None) is not None else ""
        h = hashlib.sha256((state + inner).encode()).hexdigest()[:16]
        return f"{type(fn).__module__}.{type(fn).__qualname__}:{h}"
    # the values it closes over, its defaults and the data globals it reads: the same lambda
    # with another weight is another cost
    bound = [getattr(c, "cell_contents", None) for c in (getattr(fn, "__closure__", None) or ())]
    env = getattr(fn, "__globals__", {})
    read = sorted((n, env[n]) for n in code.co_names if n in env and _is_data(env[n]))
    extra = _value_text((code.co_consts, code.co_names, bound, getattr(fn, "__defaults__", None), read), depth)
    h = hashlib.sha256(code.co_code + extra.encode()).hexdigest()[:16]
    return f"{getattr(fn, '__module__', '?')}.{getattr(fn, '__qualname__', '?')}:{h}"


def _identity(params, cost, gains, model, scenarios, t_final, dt, save_every, aggregate, cvar_alpha, mode, bounds,
              opt, state_def, board=()) -> str:
    """The hash a checkpoint file is keyed on: everything that decides the optimization's steps."""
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
    """A checkpoint file's iterate, optimizer state and histories, if it belongs to ``ident``."""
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
        why = f"it cannot be read ({why_unreadable(e)})"
    if why:
        raise InputError(f"checkpoint file {path} cannot be resumed: {why}. Delete it, or use another path "
                         "(the CLI: --force) to start over.")
    saved["state"] = jax.tree_util.tree_unflatten(treedef, [jnp.asarray(v) for v in leaves])
    return saved


@dataclasses.dataclass(frozen=True)
class OptimizePlan:
    """An optimization, validated and planned: what ``plan_optimize`` returns and
    ``optimize_gains`` runs. ``scenarios``: ``{field: (S,) values}`` with every key already
    crossed in (column ``"_key"``, scenario-major); ``scenario_params``: one ``Params`` per
    scenario; ``unstable``: scenarios beyond the stability bound at the start (set aside);
    ``mode``: ``"forward"`` or ``"reverse"``; ``remat``: ``simulate``'s ``checkpoint``."""

    params: Params
    cost: Any
    gains: tuple
    model: str
    scenarios: dict
    scenario_params: tuple
    steps: int
    t_final: float
    dt: float
    save_every: int
    n_seg: int
    aggregate: str
    cvar_alpha: float
    mode: str
    remat: str
    bounds: dict
    board: Board
    key_impl: str | None
    unstable: tuple
    checkpoint: str | None

    @property
    def n_scenarios(self) -> int:
        return len(self.scenario_params)

    @property
    def sampled(self) -> bool:
        return _board.asks_for_board(self.model, self.board)

    @property
    def start_gains(self) -> np.ndarray:
        return np.array([float(getattr(self.params, g)) for g in self.gains])

    def log_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """``(lo, hi)``: the log-gains' bounds (``-inf``, ``inf`` where none)."""
        lo = np.array([math.log(self.bounds[g][0]) if g in self.bounds else -np.inf for g in self.gains])
        hi = np.array([math.log(self.bounds[g][1]) if g in self.bounds else np.inf for g in self.gains])
        return lo, hi

    def board_items(self) -> tuple:
        """The board's settings and the key implementation, as plain ``(name, value)`` pairs."""
        items = tuple(self.board.as_dict().items())
        return items + ((("key_impl", self.key_impl),) if self.key_impl is not None else ())

    def stability_bounds(self, gvals, idx) -> np.ndarray:
        """The stability bound of scenarios ``idx`` at gains ``gvals``: one bisection for all of
        them (``max_stable_dts``), on copies without the constructor's checks (the gains are exp
        of the iterate; one that over- or underflowed goes through ``replace``, which refuses it)."""
        gv = np.asarray(gvals, dtype=float)
        if not np.all(np.isfinite(gv) & (gv > 0)):  # (exp over- or underflowed)
            self.scenario_params[0].replace(**dict(zip(self.gains, (float(v) for v in gvals))))
        new = {g: jnp.asarray(float(v), dtype=jnp.result_type(float)) for g, v in zip(self.gains, gvals)}
        ps = [with_fields(self.scenario_params[i], **new) for i in idx]
        return max_stable_dts(ps, self.model, "rk4", self.t_final, self.sampled)

    def instability(self, gvals, skip=()) -> str | None:
        """Why ``dt`` is beyond the stability bound at gains ``gvals`` (the first scenario not in
        ``skip`` where it is), or ``None``."""
        idx = [i for i in range(self.n_scenarios) if i not in skip]
        for i, bound in zip(idx, self.stability_bounds(gvals, idx)):
            if self.dt > bound:
                where = f" in scenario {i}" if len(self.scenarios) else ""
                gs = ", ".join(f"{g}={v:.5g}" for g, v in zip(self.gains, gvals))
                return f"dt={self.dt:g} s exceeds the stability bound {bound:.4g} s at {gs}{where}"
        return None


# a bound on an optimization's steps far above any use (the command line takes 15 by default,
# optimize_gains 30): a mistyped count is refused rather than run for days
MAX_OPTIMIZE_STEPS = 100_000


def _check_settings(gains: tuple, model, mode, aggregate, steps, cvar_alpha) -> int:
    check_names(gains, "gains")
    if not gains or len(set(gains)) != len(gains):
        raise InputError(f"gains must name distinct fields, got {gains}.")
    check_choice("model", model, MODELS)
    check_choice("mode", mode, ("auto", "reverse", "forward"))
    check_choice("aggregate", aggregate, AGGREGATES)
    steps = whole_number("steps", steps, 0)
    if steps > MAX_OPTIMIZE_STEPS:
        raise InputError(f"steps={steps:,} is more than {MAX_OPTIMIZE_STEPS:,} (each step is a run of every scenario "
                         "and its gradient); resume from a checkpoint to go on.")
    if not (0 < real_number("cvar_alpha", cvar_alpha) <= 1):
        raise InputError(f"cvar_alpha must be in (0, 1] (the share of worst scenarios averaged), got {cvar_alpha!r}.")
    return steps


def _check_window(cost, t_final: float, dt: float, save_every: int, n_seg: int) -> None:
    if isinstance(cost, TrackingCost):
        ts = np.arange(n_seg + 1) * save_every * dt
        if not np.any(np.asarray(cost.window_mask(ts))):
            raise InputError(f"the cost window t in [{cost.t_start:g}, {cost.t_end if cost.t_end is not None else t_final:g}]"
                             f" s holds no saved sample of the run (0 to {ts[-1]:g} s, every {save_every * dt:g} s).")


def _scenario_table(params: Params, scenarios: dict, keys, model, dt, t_final, board: Board):
    """``(scenarios, scenario params, key implementation)``: every scenario with every key,
    scenario-major, each scenario's noise checked against the board (a sigma may vary by
    scenario)."""
    key_data, key_impl = _check_keys(keys)
    n_scen = _n_scenarios(scenarios)
    if scenarios:
        params.replace(**scenarios)  # every scenario at once: the joint checks (a1 a3 > a2^2) too
    f64 = jnp.result_type(float)
    scen_params = [with_fields(params, **{k: jnp.asarray(float(v[i]), dtype=f64) for k, v in scenarios.items()})
                   for i in range(n_scen)]
    one_key = None if key_data is None else jax.random.wrap_key_data(jnp.asarray(key_data[0]), impl=key_impl)
    for q in scen_params:
        _board.plan(q, model, dt, t_final, board, one_key)
    if key_data is not None:
        n_k = len(key_data)
        scen_params = [q for q in scen_params for _ in range(n_k)]
        scenarios = {k: np.repeat(v, n_k) for k, v in scenarios.items()}
        scenarios["_key"] = np.tile(key_data, (n_scen, 1))
    return scenarios, tuple(scen_params), key_impl


def _check_checkpoint_path(checkpoint) -> str | None:
    if checkpoint is None:
        return None
    if not isinstance(checkpoint, (str, os.PathLike)) or not os.fspath(checkpoint):
        raise InputError(f"checkpoint must be a file path (a str or os.PathLike) or None, got {checkpoint!r}.")
    checkpoint = os.fspath(checkpoint)
    if os.path.lexists(checkpoint) and not os.path.exists(checkpoint):
        raise InputError(f"checkpoint={checkpoint!r} is a symbolic link to nothing (dangling, or a loop of links).")
    folder = os.path.dirname(os.path.abspath(checkpoint))
    if os.path.isdir(checkpoint):
        raise InputError(f"checkpoint={checkpoint!r} is a folder; give a file path such as {checkpoint}/ck.npz.")
    if not os.path.isdir(folder):
        raise InputError(f"checkpoint={checkpoint!r}: the folder {folder} does not exist.")
    return checkpoint


def plan_optimize(params: Params, cost, gains=("k_k", "k_c"), model: str = "reduced", scenarios: dict | None = None,
                  steps: int = 30, bounds: dict | None = None, t_final: float = 10.0, dt: float | str | None = None,
                  save_every: int = 10, aggregate: str = "mean", cvar_alpha: float = 0.25, mode: str = "auto",
                  checkpoint: str | None = None, board: Board | None = None, keys=None) -> OptimizePlan:
    """Validate an optimization's arguments (those of ``optimize_gains``) and check its start,
    compiling nothing: every refusal ``optimize_gains`` would make before its first step, as an
    ``InputError``. Scenarios beyond the stability bound at the start gains are set aside
    (with a warning); if all are, it is refused."""
    gains = (gains,) if isinstance(gains, str) else tuple(gains)  # one name, not its letters
    steps = _check_settings(gains, model, mode, aggregate, steps, cvar_alpha)
    check_unbatched(params, "optimize_gains")
    scenarios = _check_scenarios(params, scenarios, gains)
    warn_reduced_limits(with_fields(params, **{k: v for k, v in scenarios.items() if k in REDUCED_LEAVES_OUT}), model)
    g0 = start_gains(params, gains)
    bounds = _check_bounds(bounds, gains)
    board = _board.as_board(board)
    t_final = seconds("t_final", t_final)
    if model == "reduced" and isinstance(cost, TrackingCost) and is_concrete(cost.w_u) and float(cost.w_u) > 0:
        warnings.warn("tracking_cost's w_u weighs U_F, which is 0 in the reduced model (U_n = U_v, exact "
                      "cancellation): it changes nothing there (model='full' has it).", CfcWarning, stacklevel=3)
    dt = resolve_dt(params, model, "rk4", t_final, dt, False, _board.asks_for_board(model, board))
    t_final, _, save_every, n_seg = plan_steps(t_final, dt, save_every)
    _check_window(cost, t_final, dt, save_every, n_seg)
    scenarios, scen_params, key_impl = _scenario_table(params, scenarios, keys, model, dt, t_final, board)
    mode = auto_mode(model, len(gains)) if mode == "auto" else mode
    remat = checkpoint_for(mode == "forward", _board.asks_for_board(model, board), model, len(scen_params),
                           n_seg * save_every)
    plan = OptimizePlan(params, cost, gains, model, scenarios, scen_params, steps, t_final, dt, save_every, n_seg,
                        aggregate, float(cvar_alpha), mode, remat, bounds, board, key_impl, (),
                        _check_checkpoint_path(checkpoint))
    # Scenarios whose step is already beyond the stability bound at the start cannot be
    # trusted (they diverge, or oscillate without diverging): they are set aside.
    unstable = tuple(i for i, bound in enumerate(plan.stability_bounds(g0, range(plan.n_scenarios))) if dt > bound)
    if len(unstable) == plan.n_scenarios:
        raise InputError(f"at the start gains {plan.instability(g0)}; give a smaller dt (or dt='auto').")
    if unstable:
        warnings.warn(f"optimize_gains: scenario(s) {list(unstable)} set aside: at the start gains dt={dt:g} s is "
                      "beyond their stability bound.", CfcWarning, stacklevel=3)
    for q in scen_params:
        check_scale(q, model)
        if model == "full":
            check_workspace(q, t_final)
    return dataclasses.replace(plan, unstable=unstable)


class _Programs:
    """The compiled programs of one optimization and the arguments they take."""

    def __init__(self, plan: OptimizePlan, optimizer):
        global _DEFAULT_OPT
        if optimizer is None:
            if _DEFAULT_OPT is None:
                _DEFAULT_OPT = default_optimizer()
            optimizer = _DEFAULT_OPT  # one object, so that its compiled programs are reused
        self.opt = optimizer
        cost = plan.cost
        scen_j = {k: jnp.asarray(v) for k, v in plan.scenarios.items()}
        # the weights as arrays of the float type: 1 and 1.0 (weak int, weak float) would be
        # two programs
        cost_arg = (jax.tree_util.tree_map(lambda w: jnp.asarray(w, jnp.result_type(float)), cost)
                    if isinstance(cost, TrackingCost) else None)
        # (a cost function with other closed-over or global values traces to another program)
        cost_key = (("tracking", jax.tree_util.tree_structure(cost)) if isinstance(cost, TrackingCost)
                    else (cost, _fingerprint(cost)))
        key = (plan.gains, plan.model, plan.t_final, plan.dt, plan.save_every, plan.aggregate, plan.cvar_alpha,
               plan.mode, optimizer, cost_key, plan.params.profile, tuple(scen_j), plan.n_scenarios,
               str(jnp.result_type(float)), plan.board, plan.key_impl, plan.remat)
        try:
            self.loss, self.probe, self.value_and_grad, self.step = _programs(
                key, plan.gains, plan.model, plan.t_final, plan.dt, plan.save_every, plan.aggregate, plan.cvar_alpha,
                plan.mode, optimizer, cost, plan.board, plan.key_impl, plan.remat)
        except TypeError as e:  # the compiled programs are cached by structure: the key must hash
            raise InputError("optimizer and cost must be hashable (optax transformations and functions are): "
                             f"{str(e).splitlines()[0]}") from None
        self.args = (plan.params, scen_j, cost_arg)
        n = plan.n_scenarios
        try:
            out = jax.eval_shape(lambda x: self.loss(x, jnp.zeros((n,), bool), *self.args), jnp.zeros(len(plan.gains)))
        except TypeError as e:
            raise InputError(f"cost must map a Rollout to a scalar: {str(e).strip().splitlines()[0]}") from None
        except InputError as e:  # (raised while tracing: JAX appends a note on its frames)
            raise InputError(str(e).strip().splitlines()[0]) from None
        if out[1][1].shape != (n,):
            raise InputError(f"cost must return a scalar, got shape {out[1][1].shape[1:]} per scenario.")

    def evaluate(self, x, exclude):
        """``(objective, gradient, aggregate over the healthy scenarios)`` at ``x``: the objective
        is ``+inf`` once a scenario left healthy diverges."""
        (val, aux), g = self.value_and_grad(x, exclude, *self.args)
        return val, g, float(aux[0])


def _set_aside(plan: OptimizePlan, programs: _Programs, x) -> jax.Array:
    """The scenarios left out for good: those beyond the stability bound and those that diverge
    at the start gains (forward runs only, one compiled program)."""
    exclude = jnp.zeros((plan.n_scenarios,), bool).at[jnp.asarray(plan.unstable, int)].set(True)
    div0 = np.asarray(programs.probe(x, exclude, *programs.args))
    if div0.all() or (exclude | div0).all():
        raise InputError(
            f"every scenario diverges (or is beyond the stability bound) at the start gains "
            f"{dict(zip(plan.gains, plan.start_gains.tolist()))} with dt={plan.dt:g} s: nothing to optimize. Start "
            "from stabilizing gains or give a smaller dt."
        )
    newly = div0 & ~np.asarray(exclude)
    if newly.any():
        warnings.warn(f"optimize_gains: scenario(s) {np.flatnonzero(newly).tolist()} set aside: they diverge at the "
                      "start gains.", CfcWarning, stacklevel=4)
    return exclude | jnp.asarray(div0)


@dataclasses.dataclass
class _Progress:
    """Where an optimization stands: the iterate, the optimizer's state, the objective and
    gradient there, and the histories (the aggregate at each step's start, and its gains)."""

    x: Any
    state: Any
    exclude: Any
    value: Any = None
    grad: Any = None
    healthy: float = float("nan")
    done: int = 0
    losses: list = dataclasses.field(default_factory=list)
    history: list = dataclasses.field(default_factory=list)

    def save(self, path: str, ident: str, n_gains: int) -> None:
        """Everything a resumed run needs to take the same steps, written atomically."""
        flat = jax.tree_util.tree_leaves(self.state)
        write_npz(path, identity_sha256=np.array(ident), step=np.array(self.done), x=np.asarray(self.x),
                  exclude=np.asarray(self.exclude), losses=np.asarray(self.losses, dtype=float),
                  gain_history=np.asarray(self.history, dtype=float).reshape(len(self.history), n_gains),
                  value=np.asarray(self.value), grad=np.asarray(self.grad), healthy=np.array(self.healthy),
                  **{f"state_{i}": np.asarray(v) for i, v in enumerate(flat)})


def _first_iterate(plan: OptimizePlan):
    lo, hi = plan.log_bounds()
    return jnp.clip(jnp.log(jnp.asarray(plan.start_gains)), jnp.asarray(lo), jnp.asarray(hi))


def check_start(plan: OptimizePlan, optimizer=None) -> None:
    """Refuse (``InputError``) an optimization whose every scenario diverges at the start
    gains, or whose checkpoint file cannot be resumed, as ``optimize_gains`` would, before
    anything is written: the command line's precheck. Its forward program is the one
    ``optimize_gains`` then reuses."""
    programs = _Programs(plan, optimizer)
    x = _first_iterate(plan)
    _saved_run(plan, programs, x, strongly_typed(programs.opt.init(x)))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", CfcWarning)  # optimize_gains warns of the set-aside ones itself
        _set_aside(plan, programs, x)


def _saved_run(plan: OptimizePlan, programs: _Programs, x, state) -> tuple[dict | None, str]:
    """The checkpoint file's progress if there is one (refused if it belongs to another
    optimization or holds more steps than ``plan.steps``), and the identity it is keyed on."""
    leaves, treedef = jax.tree_util.tree_flatten(state)
    ident = _identity(plan.params, plan.cost, plan.gains, plan.model, plan.scenarios, plan.t_final, plan.dt,
                      plan.save_every, plan.aggregate, plan.cvar_alpha, plan.mode, plan.bounds, programs.opt,
                      str(treedef), plan.board_items())
    if plan.checkpoint is None or not os.path.exists(plan.checkpoint):
        return None, ident
    saved = _load_checkpoint(plan.checkpoint, ident, treedef, len(leaves))
    if saved["step"] > plan.steps:
        raise InputError(f"checkpoint file {plan.checkpoint} holds {saved['step']} steps, more than "
                         f"steps={plan.steps}.")
    return saved, ident


def _start(plan: OptimizePlan, programs: _Programs) -> tuple[_Progress, str]:
    """The first iterate (or the checkpoint's), and the identity a checkpoint is keyed on."""
    x = _first_iterate(plan)
    state = strongly_typed(programs.opt.init(x))
    saved, ident = _saved_run(plan, programs, x, state)
    run = _Progress(x, state, _set_aside(plan, programs, x))
    if saved is not None:
        run = _Progress(jnp.asarray(saved["x"]), saved["state"], jnp.asarray(saved["exclude"]),
                        jnp.asarray(saved["value"]), jnp.asarray(saved["grad"]), float(saved["healthy"]),
                        saved["step"], saved["losses"], saved["hist"])
    if not run.done:
        run.value, run.grad, run.healthy = programs.evaluate(run.x, run.exclude)
    return run, ident


def _take_step(plan: OptimizePlan, programs: _Programs, run: _Progress, k: int) -> str | None:
    """Step ``k``: the update, the bound checks, the objective and gradient at the new iterate.
    Returns why the optimization stops there (the iterate is then kept), or ``None``."""
    if run.value is not None and not np.isfinite(float(run.value)):
        stopped = (f"the cost is {float(run.value)} at the gains of step {k} on runs that did not diverge (the cost "
                   "function returned a non-finite value)")
        warnings.warn(f"optimize_gains stopped after {k} steps: {stopped}.", CfcWarning, stacklevel=3)
        return stopped
    lo, hi = plan.log_bounds()
    x_prev = run.x
    x, state, clipped = programs.step(run.x, run.state, run.value, run.grad, run.exclude, *programs.args,
                                      jnp.asarray(lo), jnp.asarray(hi))
    gd_prev, gd_new = np.exp(np.asarray(x_prev)), np.exp(np.asarray(x))
    if not np.all(np.isfinite(gd_new)):
        stopped = f"the optimizer produced a non-finite update at step {k + 1}"
    else:
        stopped = plan.instability(gd_new, skip=np.flatnonzero(np.asarray(run.exclude)).tolist())
    if stopped:
        warnings.warn(f"optimize_gains stopped after {k} steps: {stopped}; the gains of step {k} are kept.",
                      CfcWarning, stacklevel=3)
        return stopped
    run.x, run.state, run.done = x, state, k + 1
    run.losses.append(run.healthy)
    run.history.append(gd_prev)
    reused = _from_line_search(state, clipped)
    if reused is not None:  # finite: no scenario left healthy diverged, objective == aggregate
        (run.value, run.grad), run.healthy = reused, float(reused[0])
    else:
        run.value, run.grad, run.healthy = programs.evaluate(x, run.exclude)
    return None


def _result(plan: OptimizePlan, programs: _Programs, run: _Progress, resumed: int, stopped, wall: float):
    # the final point: its aggregate, scenario losses and gradient
    (_, (val, sc_losses, div)), g = programs.value_and_grad(run.x, run.exclude, *programs.args)
    final = dict(zip(plan.gains, np.exp(np.asarray(run.x)).tolist()))
    return OptimizeResult(
        params=plan.params.replace(**final),
        gains=final,
        loss=float(val),
        loss_history=np.array(run.losses),
        gain_history={n: np.array([h[i] for h in run.history]) for i, n in enumerate(plan.gains)},
        grad_norm=float(jnp.linalg.norm(g)),
        scenario_losses=np.asarray(sc_losses),
        diverged=np.asarray(div),
        wall_s=wall,
        info=dict(model=plan.model, dt=plan.dt, t_final=plan.t_final, save_every=plan.save_every, steps=plan.steps,
                  mode=plan.mode, reverse_checkpoint=plan.remat if plan.mode == "reverse" else None,
                  aggregate=plan.aggregate, gains=plan.gains, jax=jax.__version__, resumed_from_step=resumed,
                  steps_done=len(run.losses), stopped=stopped, excluded_at_start=np.asarray(run.exclude).tolist(),
                  code=code_version()),
    )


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
    board: Board | None = None,
    keys=None,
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
        f64; ``benchmarks/gradients.py --shared-gains``): full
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
      board: the controller on a board (``cfc_jax.Board``), as in ``simulate`` (full model).
      keys: ``(K,)`` ``jax.random`` keys (or raw key data ``(K, 2)``) for the measurement
        noise (``sigma_F``, ``sigma_q``): every scenario runs with each key, and the loss
        aggregates the ``S x K`` runs (``"mean"``: the expected cost over the noise, estimated
        on fixed keys, so that the gradient is that of one deterministic function).
        ``scenario_losses`` and ``diverged`` are then ``(S x K,)``, scenario-major.
    """
    progress = flag("progress", progress, none_ok=True)
    if callback is not None and not callable(callback):
        raise InputError(f"callback must be a function callback(step, loss, gains) or None, got {callback!r}.")
    if optimizer is not None and not (callable(getattr(optimizer, "init", None))
                                      and callable(getattr(optimizer, "update", None))):
        raise InputError(f"optimizer must be an optax GradientTransformation (e.g. cfc_jax.default_optimizer(), "
                         f"optax.adam(0.1)) or None, got {optimizer!r}.")
    plan = plan_optimize(params, cost, gains, model, scenarios, steps, bounds, t_final, dt, save_every, aggregate,
                         cvar_alpha, mode, checkpoint, board, keys)
    programs = _Programs(plan, optimizer)
    run, ident = _start(plan, programs)
    resumed = run.done
    bar = Progress(plan.steps, progress, "optimize", "steps")
    bar.update(resumed, skipped=True)
    stopped = None
    t0 = time.perf_counter()
    for k in range(resumed, plan.steps):
        stopped = _take_step(plan, programs, run, k)
        if stopped:
            break
        if plan.checkpoint is not None:
            # with the objective and gradient at x, so that a resumed run takes the same steps
            run.save(plan.checkpoint, ident, len(plan.gains))
        gd_new = np.exp(np.asarray(run.x))
        bar.update(k + 1, extra=f"loss {run.losses[-1]:.6g}  " + " ".join(
            f"{n}={v:.5g}" for n, v in zip(plan.gains, gd_new)))
        if callback is not None:
            callback(k, run.losses[-1], dict(zip(plan.gains, gd_new.tolist())))
    bar.close()
    return _result(plan, programs, run, resumed, stopped, time.perf_counter() - t0)
