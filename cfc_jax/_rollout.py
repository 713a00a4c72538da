"""Rollouts: fixed-step integration of a closed-loop model in ``lax.scan``.

``simulate`` is unbatched and pure in ``params``: ``jax.vmap`` over any field and
``jax.grad`` through it both work. The scan is nested (outer: saved samples, inner:
``save_every`` steps). By default the outer body is wrapped in ``jax.checkpoint``, so reverse
mode stores one state per saved sample and recomputes the steps in between;
``checkpoint="steps"`` stores one state per step instead (``CHECKPOINTS``; for the full model
with its own reverse-mode step, ``rk4_adjoint``).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp

from . import _board, _closed_loop, _compile
from ._adjoint import rk4_adjoint
from ._board import Board
from ._checks import check_choice, check_memory, flag, is_concrete, seconds
from ._integrators import INTEGRATORS, staged
from ._params import Params
from ._planning import (
    CHECKPOINTS,
    DIVERGENCE_LIMIT,
    check_scale,
    check_unbatched,
    checkpoint_mode,
    plan_steps,
    resolve_dt,
    rollout_bytes,
    scale_below_limit,
    warn_reduced_limits,
    warn_when_false,
    was_checked_beforehand,
)
from ._workspace import check_workspace, path_in_workspace, workspace_known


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
    ``|x| < DIVERGENCE_LIMIT`` or became non-finite; its samples from then on are NaN
    (``in_contact`` False). Those NaN are constants: no derivative flows through them,
    so any cost that masks them (``jnp.where``) has a finite gradient.
    A bounded run need not be at rest: ``cfc_jax.settled`` says whether it is.
    ``xi`` is the controller's variable, ``c_n - F_end / k_e_hat``. With sampled control the
    plant's signals are the true ones (``F_en`` is the force on the tool, not its noisy
    sample) and ``U_n, U_v, U_F, u_m, F_et, u`` are the values held during the step that
    ends at that time (computed at the last control instant before it; at ``t = 0``, the
    control of the noise-free initial sample).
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

    def to_xarray(self, batch_dims=None, coords=None):
        """The run (or a batch of runs) as an ``xarray.Dataset`` with dimension ``t``; batch
        axes named ``batch_dims`` (optional extra ``cfc_jax[xarray]``; see ``cfc_jax._xarray``)."""
        from ._xarray import rollout_to_xarray

        return rollout_to_xarray(self, batch_dims, coords)


def healthy(x) -> jax.Array:
    # |v| < limit is False for NaN and for +-inf as well: no separate isfinite test (two
    # operations less per state component and step, in every rollout and sweep)
    ok = [jnp.all(jnp.abs(v) < DIVERGENCE_LIMIT) for v in jax.tree_util.tree_leaves(x)]
    return functools.reduce(jnp.logical_and, ok)


def start_flags(p: Params, sampling, dtype):
    """``(bad, t_bad)`` at t = 0: not diverged, unless noise is asked for (``sigma_F`` or
    ``sigma_q`` > 0) and none can be drawn (no key). Traced values cannot be refused
    beforehand, so such a run is flagged diverged at 0."""
    if sampling is not None and sampling.noisy:
        bad = jnp.array(False)
    else:
        bad = (p.sigma_F > 0) | (p.sigma_q > 0)
    return bad, jnp.where(bad, 0.0, jnp.inf).astype(dtype)


def system(p: Params, *, model: str, integrator: str, dt, sampling=None, counts=None, key=None,
           remat: bool = False, adjoint: bool = False):
    """``(x0, advance(i, t, x) -> x, signals(t, x) -> dict)`` of one run: the continuous closed
    loop (``sampling=None``) or the sampled controller (``cfc_jax._board``, with ``counts``).
    ``remat``: checkpoint each right-hand side evaluation with the model's
    ``_closed_loop.PAIRED_REMAT_POLICY`` where RK4's stages are paired, its ``REMAT_POLICY``
    elsewhere (reverse mode only; no effect on values). ``adjoint``: where RK4 scans its stages
    (the full model), steps whose reverse mode is written out (``rk4_adjoint``: one state
    kept per step; reverse mode only, forward mode through it is refused by JAX)."""
    if sampling is not None:
        return (_board.initial(p, sampling), _board.stepper(p, sampling, counts, dt, integrator, key),
                lambda t, x: _board.signals(p, t, x))
    rhs = _closed_loop.MODELS[model]
    step = INTEGRATORS[integrator]
    signals = lambda t, x: rhs(p, t, x)[1]  # noqa: E731
    if adjoint and uses_adjoint(model, integrator, sampling):
        # the step's reverse mode written out (``rk4_adjoint``): one state kept per step, the
        # stage inputs recomputed from three evaluations, each stage transposed once
        def adjoint_step(i, t, x):
            return rk4_adjoint(_derivative(rhs), _closed_loop.PARTS.get(model), p, t, x, dt)
        return _closed_loop.initial_state(p, model), adjoint_step, signals
    f = lambda t, x: rhs(p, t, x)[0]  # noqa: E731
    stages = staged(_closed_loop.SCAN_STAGES[model])
    policy = (_closed_loop.PAIRED_REMAT_POLICY if stages["pair_stages"] else _closed_loop.REMAT_POLICY)[model]
    if remat and policy is not None:
        f = jax.checkpoint(f, prevent_cse=False, policy=policy)

    def advance(i, t, x):
        return step(f, t, x, dt, **stages)

    return _closed_loop.initial_state(p, model), advance, signals


def uses_adjoint(model: str, integrator: str, sampling) -> bool:
    """Whether ``system(..., adjoint=True)`` steps by ``rk4_adjoint``: the continuous models
    whose RK4 scans its stages (the full model)."""
    return sampling is None and integrator == "rk4" and _closed_loop.SCAN_STAGES[model]


@functools.cache
def _derivative(rhs):
    """``(p, t, x) -> x'`` of a model (one function object per model: ``rk4_adjoint`` takes it
    as a static argument)."""
    return lambda p, t, x: rhs(p, t, x)[0]


def integrate(p: Params, *, model: str, integrator: str, dt, n_seg: int, save_every: int,
              checkpoint: str = "segments", sampling=None, counts=None, key=None):
    """The scan of ``simulate`` (unbatched, not jitted; ``sweep`` has its own, which folds
    every step into metrics instead of keeping states).

    Runs ``n_seg * save_every`` steps of size ``dt`` (a number or a traced scalar) and
    keeps the state every ``save_every`` steps. ``checkpoint``: one of ``CHECKPOINTS``
    (what reverse mode stores, see ``simulate``).

    Returns ``(ts, xs, bad_at, diverged, t_diverged)``. ``xs`` holds finite states
    only: from the divergence on, a run restarts from ``x0`` internally, and ``bad_at``
    ``(T,)`` marks those samples; callers mask what they report with it. Keeping the
    states finite is what keeps gradients finite: a NaN state would put ``0 * NaN``
    into the derivative with respect to every parameter that the signals read.
    """
    dtype = jnp.result_type(float)
    dt = jnp.asarray(dt, dtype)
    check_choice("checkpoint", checkpoint, CHECKPOINTS)
    x0, advance, _ = system(p, model=model, integrator=integrator, dt=dt, sampling=sampling, counts=counts,
                            key=key, remat=checkpoint != "none", adjoint=checkpoint == "steps")

    if checkpoint != "none" and not (checkpoint == "steps" and uses_adjoint(model, integrator, sampling)):
        # Also per step: the backward pass of a segment then keeps one state per step and
        # recomputes each step's intermediates just before transposing it, instead of
        # stacking every intermediate of the segment (full model, B 256, 2000 steps, f64:
        # reverse mode 19x -> 8.2x a forward rollout, ``benchmarks/gradients.py``).
        advance = jax.checkpoint(advance, prevent_cse=False)

    def one_step(carry, _):
        x, bad, t_bad, i = carry
        t = i.astype(dtype) * dt
        x_new = advance(i, t, x)
        newly = ~healthy(x_new) & ~bad
        t_bad = jnp.where(newly, t + dt, t_bad)
        bad = bad | newly
        # A diverged sample restarts from x0 internally (its outputs are masked to NaN),
        # so no inf/NaN arithmetic reaches its neighbours' gradients or its own.
        x_new = jax.tree_util.tree_map(lambda a, b: jnp.where(bad, a, b), x0, x_new)
        return (x_new, bad, t_bad, i + 1), None

    def segment(carry, _):
        carry, _ = jax.lax.scan(one_step, carry, None, length=save_every)
        return carry, (carry[0], carry[1])

    if checkpoint == "segments":
        # prevent_cse=False, as for the step: inside a scan there is nothing to protect from
        # XLA's common subexpressions, and with the default XLA compiled the segment's
        # backward pass into other loops, whose transposed stage held 919 operations instead
        # of 751 (reverse mode 1.1-1.3x faster without, ``benchmarks/gradients.py``)
        segment = jax.checkpoint(segment, prevent_cse=False)
    bad0, t_bad0 = start_flags(p, sampling, dtype)
    init = (x0, bad0, t_bad0, jnp.array(0, jnp.int32))
    (_, bad, t_bad, _), (xs, bad_at) = jax.lax.scan(segment, init, None, length=n_seg)
    xs = jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a[None], b]), x0, xs)
    bad_at = jnp.concatenate([bad0[None], bad_at])
    ts = jnp.arange(n_seg + 1, dtype=dtype) * (save_every * dt)
    return ts, xs, bad_at, bad, t_bad


def signals(p: Params, model: str, ts, xs, bad_at=None, sampling=None) -> dict:
    """The signals of ``Rollout`` at saved times ``ts`` and states ``xs``; NaN (``False``
    for ``in_contact``) where ``bad_at`` marks a diverged sample."""
    if sampling is not None:
        sig = jax.vmap(lambda t, x: _board.signals(p, t, x))(ts, xs)
    else:
        rhs = _closed_loop.MODELS[model]
        sig = jax.vmap(lambda t, x: rhs(p, t, x)[1])(ts, xs)
    if bad_at is None:
        return sig

    def mask(v):
        b = bad_at.reshape(bad_at.shape + (1,) * (v.ndim - 1))
        return jnp.where(b, False if v.dtype == bool else jnp.nan, v)

    return {k: mask(v) for k, v in sig.items()}


TRACED_WORKSPACE = ("the desired path leaves the arm's workspace or passes a singular configuration (cfc_jax.check_workspace; "
                    "not refused beforehand, the path's fields being traced): the run is NaN from there and flagged "
                    "diverged, which is not an instability.")
TRACED_SCALE = ("the problem's own scale reaches a hundredth of the divergence check (cfc_jax.check_scale; not refused "
                "beforehand, the fields being traced): a run flagged diverged may not be unstable; scale the problem down.")


@functools.partial(_compile.jit, static_argnames=("model", "integrator", "n_seg", "save_every", "checkpoint", "sampling"))
def _run(p: Params, dt, key=None, counts=None, *, model: str, integrator: str, n_seg: int, save_every: int,
         checkpoint: str = "segments", sampling=None) -> Rollout:
    # dt and the board's periods (counts) are traced: a new step size or control rate reuses
    # the compiled program (only the step count, which sets the scan length, the delay,
    # which sets the buffer, and whether noise is drawn are static).
    ts, xs, bad_at, bad, t_bad = integrate(p, model=model, integrator=integrator, dt=dt, n_seg=n_seg,
                                           save_every=save_every, checkpoint=checkpoint, sampling=sampling,
                                           counts=counts, key=key)
    return Rollout(t=ts, diverged=bad, t_diverged=t_bad, **signals(p, model, ts, xs, bad_at, sampling))




def simulate(
    params: Params,
    model: str = "reduced",
    t_final: float = 10.0,
    dt: float | str | None = None,
    save_every: int | None = None,
    integrator: str = "rk4",
    check_stability: bool = True,
    checkpoint: bool | str = True,
    board: Board | None = None,
    key=None,
) -> Rollout:
    """Simulate the closed loop from the start of section 5 for ``t_final`` seconds.

    Args:
      params: a ``Params`` (unbatched; ``vmap`` at the call site for batches: a batched
        ``Params`` passed directly is refused).
      model: ``"reduced"`` (section 4, exact cancellation) or ``"full"`` (section 5.2,
        nonlinear plant with measured-force controller).
      t_final: horizon [s], at least one step; rounded to whole steps (and to whole
        saved samples, refused if that would stretch it by more than 1 %).
      dt: step [s]. ``None``: ``1e-3`` (reduced) / ``1e-4`` (full), whatever the
        transformation. ``"auto"``: that default or a round step inside the stability
        bound if smaller (concrete parameters only, since it decides the step count).
      save_every: keep every n-th step (``None``: every step).
      integrator: ``"rk4"`` or ``"euler"`` (first order).
      check_stability: with concrete parameters, refuse a ``dt`` beyond the linear
        stability bound (``cfc_jax.max_stable_dt``) with a ``ValueError`` naming it.
        Under ``jit``/``vmap``/``grad`` the bound cannot be evaluated: a run that
        diverges is flagged by ``diverged`` instead.
      checkpoint: what reverse-mode differentiation stores (no effect on the forward run
        or on the values of derivatives):
        ``True`` or ``"segments"`` (default): one state per saved sample; the steps between
        are recomputed (``jax.checkpoint``), and within a segment one state per step, each
        step's intermediates recomputed as it is transposed. Memory grows with the number of
        saved samples (plus one segment), not of steps.
        ``"steps"``: one state per step (6 floats per sample and step for the full model,
        3 for the reduced one, plus the step's flags), nothing recomputed per segment:
        1.05-1.45x faster reverse mode than the default (full model, f64, B 256-1024, 2000
        steps, ``benchmarks/gradients.py``), memory growing with the steps
        (about 50 B per sample and step in f64 for the full model). ``optimize_gains`` and
        ``pareto_front`` take it where it fits in memory (``reverse_checkpoint``). For the
        full model's continuous RK4 the step's reverse mode is written out
        (``cfc_jax._adjoint.rk4_adjoint``: 1.06-1.25x faster again, ``benchmarks/gradients.py``),
        which makes it reverse mode only: JAX refuses forward mode (``jax.jvp``,
        ``jax.jacfwd``, and so ``jax.hessian``, Hessian-vector products as
        ``jax.jvp(jax.grad(...))`` and calling the function ``jax.linearize`` returns) through
        ``"steps"`` ("can't apply forward-mode autodiff (jvp) to a custom_vjp function"); those
        go through the default, which stores nothing in forward mode anyway. Reverse over
        reverse (``jax.jacrev(jax.jacrev(...))``) works through ``"steps"``.
        ``False`` or ``"none"``: every intermediate of every step (for tests; memory-bound).
      board: ``cfc_jax.Board(control_period, sensor_period, delay)``: the full model's
        controller as it runs on a board (``cfc_jax._board``): sensors sampled every
        ``sensor_period``, the control computed every ``control_period`` from the latest
        (delayed) sample and held. ``None``: the continuous controller.
      key: a ``jax.random`` key for the measurement noise (``Params.sigma_F``, ``sigma_q``),
        needed when they are > 0; the same key repeats a run bit for bit, ``vmap`` over keys
        gives a Monte Carlo batch. Under a transformation a noisy run without a key (which
        cannot be refused beforehand) comes back diverged at ``t = 0``.

    With concrete parameters the full model's desired path is also checked against the
    arm's workspace (``check_workspace``), and the saved samples against free memory. Where the
    fields these checks read are traced, a run that fails them comes back diverged and a
    ``CfcWarning`` says why as it runs.

    Returns:
      a ``Rollout`` of ``T = n + 1`` samples at ``t = 0, save_every*dt, ...``.
    """
    check_choice("model", model, _closed_loop.MODELS)
    check_choice("integrator", integrator, INTEGRATORS)
    check_unbatched(params)
    check_stability = flag("check_stability", check_stability)
    t_final = seconds("t_final", t_final)
    board = _board.as_board(board)
    # the checks on concrete parameters computed as values also under a caller's jit (with the
    # parameters closed over as constants), where they would otherwise be traced and skipped
    with jax.ensure_compile_time_eval():
        dt = resolve_dt(params, model, integrator, t_final, dt, check_stability, _board.asks_for_board(model, board))
        t_final, n_steps, save_every, n_seg = plan_steps(t_final, dt, save_every)
        sampling = _board.plan(params, model, dt, t_final, board, key)
        warn_reduced_limits(params, model)
        check_scale(params, model)
        check_memory(rollout_bytes(model, n_seg + 1), "the saved samples", "save fewer samples (save_every)")
        if model == "full" and workspace_known(params):  # (a vmap over gains keeps the path concrete)
            check_workspace(params, t_final)
    # what cannot be refused beforehand, where the fields it reads are traced, is told as the run goes
    if model == "full" and not workspace_known(params) and not was_checked_beforehand():
        warn_when_false(path_in_workspace(params, t_final), TRACED_WORKSPACE)
    scale_fields = (params.F_end, params.k_e, params.k_e_error, params.h, params.eps_contact, params.w_f)
    if not was_checked_beforehand() and not all(is_concrete(v) for v in scale_fields):
        warn_when_false(scale_below_limit(params, model), TRACED_SCALE)
    static = None if sampling is None else sampling.static()
    counts = None if sampling is None else sampling.counts()
    return _run(params, dt, key if sampling is not None and sampling.noisy else None, counts, model=model,
                integrator=integrator, n_seg=n_seg, save_every=save_every, checkpoint=checkpoint_mode(checkpoint),
                sampling=static)


