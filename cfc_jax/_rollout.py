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
import math
import os
import warnings
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import _closed_loop, _compile, _sampled
from ._integrators import INTEGRATORS, rk4_adjoint, staged
from ._io import CfcWarning
from ._params import ARRAY_FIELDS, Params, _is_concrete, check_choice
from ._stability import max_stable_dt

# A state component beyond this (SI units: m, m/s, rad, rad/s, N, N/s) counts as diverged.
DIVERGENCE_LIMIT = 1e8
DEFAULT_DT = {"reduced": 1e-3, "full": 1e-4}
# What reverse mode stores of a rollout (``simulate``'s ``checkpoint``): one state per saved
# sample and per step of the segment being transposed, one state per step, or everything.
CHECKPOINTS = ("segments", "steps", "none")
# The step counter is int32 (it indexes the time grid inside the scan).
MAX_STEPS = 2**31 - 1
# ``settled``: the last SETTLED_WINDOW of the run must stay within SETTLED_RTOL of its scale.
SETTLED_WINDOW = 0.1
SETTLED_RTOL = 0.01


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


def _healthy(x) -> jax.Array:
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
    loop (``sampling=None``) or the sampled controller (``cfc_jax._sampled``, with ``counts``).
    ``remat``: checkpoint each right-hand side evaluation with the model's
    ``_closed_loop.PAIRED_REMAT_POLICY`` where RK4's stages are paired, its ``REMAT_POLICY``
    elsewhere (reverse mode only; no effect on values). ``adjoint``: where RK4 scans its stages
    (the full model), steps whose reverse mode is written out (``rk4_adjoint``: one state
    kept per step; reverse mode only, forward mode through it is refused by JAX)."""
    if sampling is not None:
        return (_sampled.initial(p, sampling), _sampled.stepper(p, sampling, counts, dt, integrator, key),
                lambda t, x: _sampled.signals(p, t, x))
    rhs = _closed_loop.MODELS[model]
    step = INTEGRATORS[integrator]
    signals = lambda t, x: rhs(p, t, x)[1]  # noqa: E731
    if adjoint and _own_adjoint(model, integrator, sampling):
        # the step's reverse mode written out (``rk4_adjoint``): one state kept per step, the
        # stage inputs recomputed from three evaluations, each stage transposed once
        def own(i, t, x):
            return rk4_adjoint(_derivative(rhs), _closed_loop.PARTS.get(model), p, t, x, dt)
        return _closed_loop.initial_state(p, model), own, signals
    f = lambda t, x: rhs(p, t, x)[0]  # noqa: E731
    how = staged(_closed_loop.SCAN_STAGES[model])
    policy = (_closed_loop.PAIRED_REMAT_POLICY if how["pair_stages"] else _closed_loop.REMAT_POLICY)[model]
    if remat and policy is not None:
        f = jax.checkpoint(f, prevent_cse=False, policy=policy)

    def advance(i, t, x):
        return step(f, t, x, dt, **how)

    return _closed_loop.initial_state(p, model), advance, signals


def _own_adjoint(model: str, integrator: str, sampling) -> bool:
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

    if checkpoint != "none" and not (checkpoint == "steps" and _own_adjoint(model, integrator, sampling)):
        # Also per step: the backward pass of a segment then keeps one state per step and
        # recomputes each step's intermediates just before transposing it, instead of
        # stacking every intermediate of the segment (full model, B 256, 2000 steps, f64:
        # reverse mode 19x -> 8.2x a forward rollout, BENCHMARKS.md).
        advance = jax.checkpoint(advance, prevent_cse=False)

    def one_step(carry, _):
        x, bad, t_bad, i = carry
        t = i.astype(dtype) * dt
        x_new = advance(i, t, x)
        newly = ~_healthy(x_new) & ~bad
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
        # of 751 (reverse mode 1.1-1.3x faster without, BENCHMARKS.md seventh session)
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
        sig = jax.vmap(lambda t, x: _sampled.signals(p, t, x))(ts, xs)
    else:
        rhs = _closed_loop.MODELS[model]
        sig = jax.vmap(lambda t, x: rhs(p, t, x)[1])(ts, xs)
    if bad_at is None:
        return sig

    def mask(v):
        b = bad_at.reshape(bad_at.shape + (1,) * (v.ndim - 1))
        return jnp.where(b, False if v.dtype == bool else jnp.nan, v)

    return {k: mask(v) for k, v in sig.items()}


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


def _is_all_concrete(p: Params) -> bool:
    return all(_is_concrete(v) for v in jax.tree_util.tree_leaves(p))


def check_unbatched(p: Params, what: str = "simulate") -> None:
    """Refuse a batched ``Params`` outside ``vmap`` with one line naming the field."""
    for k in ARRAY_FIELDS:
        shape = np.shape(getattr(p, k))
        if shape != ():
            raise ValueError(
                f"{what} runs one parameter set, but params.{k} has shape {shape}: batch with jax.vmap "
                f"(e.g. jax.vmap(lambda v: cfc_jax.simulate(p.replace({k}=v)))(values)) or use cfc_jax.sweep."
            )


def seconds(name: str, value, accepted: str = "") -> float:
    """``value`` as a positive finite number of seconds, or a one-line ``ValueError`` naming ``name``."""
    bad = ValueError(f"{name} must be a positive finite number of seconds{accepted}, got {value!r}.")
    if isinstance(value, bool):
        raise bad
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise bad from None
    if not (math.isfinite(v) and v > 0):
        raise bad
    return v


def settle_bands(F_end, k_e, F_abs, xi_abs, rtol=SETTLED_RTOL):
    """The bands of ``settled`` [N], [m]: ``rtol`` of ``max(|F_end|, |F_en|)`` and of
    ``max(|xi|, |F_end| / k_e)``, from the largest magnitudes in the window (numpy or traced)."""
    F_end = jnp.abs(F_end)
    return (rtol * jnp.maximum(jnp.maximum(F_end, F_abs), 1e-12),
            rtol * jnp.maximum(jnp.maximum(xi_abs, F_end / k_e), 1e-15))


def _nice_floor(x: float) -> float:
    """Largest ``{1, 2, 5} x 10^k`` not above ``x``."""
    e = math.floor(math.log10(x))
    for m in (5.0, 2.0, 1.0):
        if m * 10.0**e <= x * (1 + 1e-12):
            return m * 10.0**e
    return 10.0 ** (e - 1) * 5.0


def auto_dt(model: str, bound: float) -> float:
    """The model's default step, or a round step at half the stability bound if smaller."""
    return min(DEFAULT_DT[model], _nice_floor(0.5 * bound))


def resolve_dt(p: Params, model: str, integrator: str, t_final: float, dt, check: bool, sampled: bool = False) -> float:
    """The step size ``simulate`` uses; the same whatever transformation ``p`` went through.

    ``None``: the model's default ``DEFAULT_DT[model]``. ``"auto"``: the default, or a
    round step inside the linear stability bound if that is smaller; needs concrete
    parameters, since a step size decides the number of steps. A number: itself. With
    concrete parameters and ``check``, a step beyond the bound is refused.
    """
    concrete = _is_all_concrete(p)
    if isinstance(dt, str):
        if dt != "auto":
            raise ValueError(f"dt must be a number of seconds, None or 'auto', got {dt!r}.")
        if not concrete:
            raise ValueError(
                "dt='auto' picks the step from the stability bound of concrete parameters, but these are traced "
                "(inside jit, vmap or grad). Give dt as a number (cfc_jax.max_stable_dt(params, model) gives the "
                "bound), so that every run of the batch uses the same step."
            )
        return auto_dt(model, max_stable_dt(p, model, integrator, t_final, sampled)[0])
    if isinstance(dt, jax.core.Tracer):
        raise ValueError("dt must be a concrete number of seconds (it sets the number of steps), not a traced value.")
    dt = seconds("dt", DEFAULT_DT[model] if dt is None else dt, ", None or 'auto'")
    if concrete and check:
        bound, (lam, label) = max_stable_dt(p, model, integrator, t_final, sampled)
        if dt > bound:
            raise ValueError(
                f"dt={dt:g} s exceeds the {integrator} stability bound dt_max={bound:.4g} s for these gains "
                f"(fastest mode {lam.real:.4g}{lam.imag:+.4g}j 1/s: {label}). Use dt <= {bound:.3g}, or dt='auto'."
            )
    return dt


@jax.jit
def _path_and_surface(p: Params, ts):
    from ._environment import surface
    from ._trajectory import desired_tangential

    x = desired_tangential(p, ts)[0]
    return x, surface(p, x)


def check_workspace(p: Params, t_final: float, min_sin: float = 1e-2) -> None:
    """Refuse a desired path the two-link arm cannot follow (concrete parameters only).

    The path of eq (77) over ``[0, t_final]`` at the nominal surface and at the deepest
    point the tool is pressed to must lie inside the reachable annulus, away from the
    singular configurations (stretched or folded arm, ``det J = l1 l2 sin(q2 - q1) = 0``)
    by ``|sin(q2 - q1)| >= min_sin``.
    """
    ts = np.linspace(0.0, t_final, 257)
    x, s_path = (np.asarray(v, dtype=float) for v in _path_and_surface(p, jnp.asarray(ts)))
    deep = float(np.min(s_path)) + min(0.0, float(p.F_end) / float(p.k_e))
    l1, l2 = float(p.l1), float(p.l2)
    for y in (0.0, deep):
        r = np.hypot(x, y)
        # law of cosines: cos(q2 - q1) = (r^2 - l1^2 - l2^2) / (2 l1 l2)
        c = (r**2 - l1**2 - l2**2) / (2 * l1 * l2)
        out = np.abs(c) >= 1.0
        if out.any():
            i = int(np.argmax(out))
            raise ValueError(
                f"the desired path leaves the arm's workspace: at t = {ts[i]:.3g} s it asks for (c_tau, c_n) = "
                f"({x[i]:.4g}, {y:.3g}) m, {r[i]:.4g} m from the base; the arm reaches {abs(l1 - l2):.4g} to "
                f"{l1 + l2:.4g} m (check c0, v_max, t_c1..t_c4, l1, l2)."
            )
        s = np.sqrt(np.maximum(0.0, 1.0 - c**2))
        if s.min() < min_sin:
            i = int(np.argmin(s))
            raise ValueError(
                f"the desired path passes through a singular configuration: at t = {ts[i]:.3g} s, (c_tau, c_n) = "
                f"({x[i]:.4g}, {y:.3g}) m puts the arm {'stretched' if c[i] > 0 else 'folded'} "
                f"(|sin(q2 - q1)| = {s[i]:.2g} < {min_sin:g}), where the Jacobian cannot be inverted."
            )


def _mem_available() -> float:
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return float(line.split()[1]) * 1024.0
    except OSError:
        pass
    try:
        return float(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_AVPHYS_PAGES"))
    except (ValueError, OSError, AttributeError):
        return float("inf")


# ``reverse_checkpoint`` stores one state per step up to this much memory
STEPS_BUDGET = 2**30


def reverse_checkpoint(model: str, n_rollouts: int, n_steps: int) -> str:
    """The faster of ``CHECKPOINTS`` for a reverse-mode gradient through ``n_rollouts``
    continuous rollouts of ``n_steps`` steps: ``"steps"`` where one state per step of every
    rollout fits in ``STEPS_BUDGET`` and in a quarter of the free memory, else ``"segments"``."""
    check_choice("model", model, _closed_loop.MODELS)
    for name, v in (("n_rollouts", n_rollouts), ("n_steps", n_steps)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
            raise ValueError(f"{name} must be a whole number >= 1, got {v!r}.")
    leaves = len({"reduced": _closed_loop.ReducedState, "full": _closed_loop.FullState}[model]._fields)
    # the state, and the step's flags and time (one float each, rounding up)
    n_bytes = float(n_rollouts) * n_steps * (leaves + 2) * jnp.zeros((), float).dtype.itemsize
    return "steps" if n_bytes <= min(STEPS_BUDGET, 0.25 * _mem_available()) else "segments"


def check_memory(n_bytes: float, what: str, hint: str) -> None:
    """Refuse work whose arrays would not fit in the memory this machine has free."""
    avail = _mem_available()
    if n_bytes > 0.8 * avail:
        raise ValueError(f"{what} would need about {n_bytes / 2**30:.3g} GiB of memory and "
                         f"{avail / 2**30:.3g} GiB are free; {hint}.")


def plan_steps(t_final, dt: float, save_every) -> tuple[float, int, int, int]:
    """Validate a horizon and a save interval; ``(t_final, n_steps, save_every, n_seg)``."""
    t_final = seconds("t_final", t_final)
    if t_final < dt * (1 - 1e-9):
        raise ValueError(f"t_final={t_final:g} s is shorter than one step dt={dt:g} s.")
    steps = t_final / dt
    if steps > MAX_STEPS:
        raise ValueError(f"t_final / dt = {steps:.3g} steps exceeds the {MAX_STEPS:,} steps one run can take "
                         f"(and would take hours); use a larger dt or a shorter t_final.")
    n_steps = max(1, int(round(steps)))
    if save_every is None:
        save_every = 1
    try:
        whole = not isinstance(save_every, bool) and float(save_every).is_integer() and int(save_every) >= 1
    except (TypeError, ValueError):
        whole = False
    if not whole:
        raise ValueError(f"save_every must be a whole number >= 1, got {save_every!r}.")
    save_every = int(save_every)
    if save_every > n_steps:
        raise ValueError(f"save_every={save_every} is more than the run's {n_steps} steps "
                         f"(t_final={t_final:g} s, dt={dt:g} s): nothing after t = 0 would be saved.")
    n_seg = math.ceil(n_steps / save_every)
    run = n_seg * save_every
    if run - n_steps > max(1, 0.01 * n_steps):
        raise ValueError(
            f"save_every={save_every} does not divide the run's {n_steps} steps: the horizon would stretch "
            f"from {t_final:g} s to {run * dt:g} s. Use a save_every that divides {n_steps}, or adjust t_final."
        )
    return t_final, n_steps, save_every, n_seg


def simulate(
    params: Params,
    model: str = "reduced",
    t_final: float = 10.0,
    dt: float | str | None = None,
    save_every: int | None = None,
    integrator: str = "rk4",
    check_stability: bool = True,
    checkpoint: bool | str = True,
    control_period: float | None = None,
    sensor_period: float | None = None,
    delay: int = 0,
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
        steps, four runs, BENCHMARKS.md seventh session), memory growing with the steps
        (about 50 B per sample and step in f64 for the full model). ``optimize_gains`` and
        ``pareto_front`` take it where it fits in memory (``reverse_checkpoint``). For the
        full model's continuous RK4 the step's reverse mode is written out
        (``cfc_jax._integrators.rk4_adjoint``: 1.06-1.25x faster again, BENCHMARKS.md eleventh
        session), which makes it reverse mode only: JAX refuses forward mode (``jax.jvp``,
        ``jax.jacfwd``, and so ``jax.hessian``, Hessian-vector products as
        ``jax.jvp(jax.grad(...))`` and calling the function ``jax.linearize`` returns) through
        ``"steps"`` ("can't apply forward-mode autodiff (jvp) to a custom_vjp function"); those
        go through the default, which stores nothing in forward mode anyway. Reverse over
        reverse (``jax.jacrev(jax.jacrev(...))``) works through ``"steps"``.
        ``False`` or ``"none"``: every intermediate of every step (for tests; memory-bound).
      control_period: [s] the full model's controller as it runs on a board
        (``cfc_jax._sampled``): the control is computed every ``control_period`` from the
        latest measurement and held (zero-order hold). ``None`` (and no ``sensor_period``):
        the continuous controller.
      sensor_period: [s] ``q``, ``q'`` and the force are sampled at this period and
        ``F_en'``, ``F_en''`` come from the discrete force filter (bandwidth ``w_f``). ``None``
        with a ``control_period``: sampled every ``dt``. Without a ``control_period`` the
        control is computed at every sample. Both periods are whole multiples of ``dt``.
      delay: the measurements reach the controller this many sensor periods late.
      key: a ``jax.random`` key for the measurement noise (``Params.sigma_F``, ``sigma_q``),
        needed when they are > 0; the same key repeats a run bit for bit, ``vmap`` over keys
        gives a Monte Carlo batch. Under a transformation a noisy run without a key (which
        cannot be refused beforehand) comes back diverged at ``t = 0``.

    With concrete parameters the full model's desired path is also checked against the
    arm's workspace (``check_workspace``), and the saved samples against free memory.

    Returns:
      a ``Rollout`` of ``T = n + 1`` samples at ``t = 0, save_every*dt, ...``.
    """
    check_choice("model", model, _closed_loop.MODELS)
    check_choice("integrator", integrator, INTEGRATORS)
    if not isinstance(params, Params):
        raise TypeError(f"params must be a cfc_jax.Params, got {type(params).__name__}.")
    check_unbatched(params)
    t_final = seconds("t_final", t_final)
    dt = resolve_dt(params, model, integrator, t_final, dt, check_stability,
                    _sampled.asks_for_board(model, control_period, sensor_period))
    t_final, n_steps, save_every, n_seg = plan_steps(t_final, dt, save_every)
    sampling = _sampled.plan(params, model, dt, t_final, control_period, sensor_period, delay, key)
    warn_reduced_limits(params, model)
    n_fields = 14 if model == "reduced" else 26
    check_memory((n_seg + 1) * n_fields * jnp.zeros((), float).dtype.itemsize * 2, "the saved samples",
                 "save fewer samples (save_every)")
    if model == "full" and _is_all_concrete(params):
        check_workspace(params, t_final)
    board = None if sampling is None else sampling.static()
    counts = None if sampling is None else sampling.counts()
    return _run(params, dt, key if sampling is not None and sampling.noisy else None, counts, model=model,
                integrator=integrator, n_seg=n_seg, save_every=save_every, checkpoint=checkpoint_mode(checkpoint),
                sampling=board)


def checkpoint_mode(checkpoint) -> str:
    """``simulate``'s ``checkpoint`` as one of ``CHECKPOINTS``."""
    if isinstance(checkpoint, (bool, np.bool_)):
        return "segments" if checkpoint else "none"
    if not isinstance(checkpoint, str):
        raise TypeError(f"checkpoint must be True, False or one of {CHECKPOINTS}, got {checkpoint!r}.")
    check_choice("checkpoint", checkpoint, CHECKPOINTS)
    return checkpoint


def warn_reduced_limits(p: Params, model: str) -> None:
    """Warn when the reduced model is asked for what it leaves out: an arm model error (it has no
    arm), or an underestimated stiffness (it shows the slow manifold only, while the fast mode
    it leaves out is unstable, ``cfc_jax.modes``)."""
    if model == "reduced" and any(_is_concrete(v) and np.any(np.asarray(v) != 0) for v in (p.arm_error, p.payload)):
        warnings.warn("the reduced model has no arm: arm_error and payload are ignored (model='full' uses them).",
                      CfcWarning, stacklevel=3)
    if model == "reduced" and _is_concrete(p.k_e_error) and np.any(np.asarray(p.k_e_error) < 0):
        warnings.warn(
            f"k_e_error={float(np.min(np.asarray(p.k_e_error))):+.3g} < 0: with an underestimated stiffness the "
            "exact-cancellation loop is unstable (a fast mode that the reduced model leaves out, see "
            "cfc_jax.modes(p, 'reduced')); only model='full' with its force filter can tell whether it holds.",
            CfcWarning, stacklevel=3)


def settled(rollout: Rollout, params: Params, window: float = SETTLED_WINDOW, rtol: float = SETTLED_RTOL) -> dict:
    """Whether an (unbatched) run is at rest at its end: over the last ``window`` of it
    the normal force and ``xi`` each stay within ``rtol`` of their scale
    (``max(|F_end|, |F_en|)`` [N]; ``max(|xi|, |F_end| / k_e)`` [m]) and contact neither
    starts nor ends. A diverged run is not settled. A bounded run that oscillates (the
    tool bouncing on the surface, a slow approach) is not either.

    Returns ``{"settled", "reason", "t_window", "F_en_range", "xi_range"}`` (plain Python).
    """
    t = np.asarray(rollout.t)
    if t.ndim != 1:
        raise ValueError(f"settled takes one run (t of shape (T,)), got t of shape {t.shape}; index the batch first.")
    m = t >= t[-1] - window * (t[-1] - t[0]) * (1 + 1e-9)
    if bool(np.asarray(rollout.diverged)):
        return {"settled": False, "reason": f"diverged at t = {float(rollout.t_diverged):.4g} s",
                "t_window": [float(t[m][0]), float(t[-1])], "F_en_range": None, "xi_range": None}
    if int(m.sum()) < 3:
        return {"settled": False, "reason": f"only {int(m.sum())} saved sample(s) in the last {window:.0%} of the run: "
                "save more often to tell", "t_window": [float(t[m][0]), float(t[-1])], "F_en_range": None,
                "xi_range": None}
    F, xi, c = np.asarray(rollout.F_en)[m], np.asarray(rollout.xi)[m], np.asarray(rollout.in_contact)[m]
    F_end, k_e = abs(float(params.F_end)), float(params.k_e)
    dF, dxi = float(np.ptp(F)), float(np.ptp(xi))
    sF, sxi = (float(b) for b in settle_bands(F_end, k_e, np.max(np.abs(F)), np.max(np.abs(xi)), rtol))
    reasons = []
    if c.any() and not c.all():
        reasons.append(f"contact made and lost {int(np.sum(c[1:] != c[:-1]))} times")
    if dF > sF:
        reasons.append(f"F_en varies by {dF:.3g} N (band {sF:.3g} N)")
    if dxi > sxi:
        reasons.append(f"xi varies by {dxi:.3g} m (band {sxi:.3g} m)")
    return {"settled": not reasons, "reason": "; ".join(reasons) or None, "t_window": [float(t[m][0]), float(t[-1])],
            "F_en_range": dF, "xi_range": dxi}
