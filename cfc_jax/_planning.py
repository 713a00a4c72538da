"""Planning a run before anything is compiled: the step, the horizon, the saved samples,
the workspace, the memory, and what reverse mode stores.

Everything here takes concrete values and raises ``InputError`` with one line; ``simulate``,
``sweep`` and ``optimize_gains`` (and the command line, before it writes anything) call it.
"""

from __future__ import annotations

import contextlib
import contextvars
import math
import warnings

import jax
import jax.numpy as jnp
import numpy as np

from . import _closed_loop
from ._checks import InputError, check_choice, is_concrete, mem_available, seconds, whole_number
from ._closed_form import contact_margin, regimes
from ._io import CfcWarning
from ._params import ARRAY_FIELDS, Params, check_one_set, check_params, xi_0
from ._stability import max_stable_dt
from ._trajectory import desired_tangential

DEFAULT_DT = {"reduced": 1e-3, "full": 1e-4}
# What reverse mode stores of a rollout (``simulate``'s ``checkpoint``): one state per saved
# sample and per step of the segment being transposed, one state per step, or everything.
CHECKPOINTS = ("segments", "steps", "none")
# The step counter is int32 (it indexes the time grid inside the scan).
MAX_STEPS = 2**31 - 1
# Floats a saved sample of a ``Rollout`` holds (its time series and flags), per model.
SAMPLE_FLOATS = {"reduced": 14, "full": 26}


def all_concrete(p: Params) -> bool:
    """Whether every field of ``p`` is a value (no tracer)."""
    return all(is_concrete(v) for v in jax.tree_util.tree_leaves(p))


def rollout_bytes(model: str, n_samples: int) -> float:
    """Bytes of the saved samples of one run, and of the copy that reaches the host."""
    return float(n_samples) * SAMPLE_FLOATS[model] * jnp.zeros((), float).dtype.itemsize * 2


def check_unbatched(p: Params, what: str = "simulate") -> None:
    """Refuse a batched ``Params`` outside ``vmap`` with one line naming the field."""
    check_params(p, what)
    batched = [k for k in ARRAY_FIELDS if np.shape(getattr(p, k)) != ()]
    k = batched[0] if batched else "k_k"
    check_one_set(p, what, f"batch with jax.vmap (e.g. jax.vmap(lambda v: cfc_jax.simulate(p.replace({k}=v)))(values)) "
                           "or use cfc_jax.sweep")


def _nice_floor(x: float) -> float:
    """Largest ``{1, 2, 5} x 10^k`` not above ``x``."""
    e = math.floor(math.log10(x))
    for m in (5.0, 2.0, 1.0):
        if m * 10.0**e <= x * (1 + 1e-12):
            return m * 10.0**e
    return 10.0 ** (e - 1) * 5.0


# [s] the shortest step ``dt='auto'`` picks: a stability bound below it comes from a mode too
# fast to integrate (a gain or stiffness near 0 or the float range's end), refused
MIN_AUTO_DT = 1e-12


def auto_dt(model: str, bound: float, edge: float = math.inf) -> float:
    """The model's default step, or a round step at half the stability bound if smaller, or
    one that resolves the defect's edge (``edge_step``) if smaller still."""
    if not bound >= 2 * MIN_AUTO_DT:
        raise InputError(f"the linear stability bound of these gains is dt_max={bound:.3g} s: no step of at least "
                         f"{MIN_AUTO_DT:g} s integrates them (cfc_jax.modes names the fastest mode).")
    dt = min(DEFAULT_DT[model], _nice_floor(0.5 * bound))
    return min(dt, _nice_floor(edge)) if MIN_AUTO_DT <= edge < math.inf else dt


def edge_step(ps, t_final: float) -> tuple[float, str]:
    """The largest step [s] that resolves the finest feature of the surface the path crosses by
    ``t_final``, over the concrete, unbatched ``Params`` ``ps``: the time the tool takes to cross
    an edge's width ``w_edge`` at ``v_max`` (a tenth of the wavelength ``L_defect`` for ``"sine"``);
    ``inf`` where no edge is crossed. With a larger step an edge is crossed within a step or
    two, and the transient it starts is not resolved: for a 1 um edge at 0.03 m/s (33 us) the
    peak rate ``xi_dot_max`` came out 2.4x its converged value at dt = 1 ms, 1.6x at 0.3 ms,
    11 % high at 0.1 ms and 2 % at 30 us. Returns the step and what set it (for messages)."""
    best, why = math.inf, ""
    for p in ps:
        if p.profile == "uniform":
            continue
        w, L, v, x_d = (float(getattr(p, k)) for k in ("w_edge", "L_defect", "v_max", "x_defect"))
        with jax.ensure_compile_time_eval():
            x_end = float(desired_tangential(p, t_final)[0])
        lo, hi = min(float(p.c0), x_end), max(float(p.c0), x_end)
        edges = (x_d,) if p.profile in ("step", "sine") else (x_d, x_d + L)
        if not any(lo - 5 * w <= e <= hi + 5 * w for e in edges) or not v > 0:
            continue
        size, what = (L / 10, f"a tenth of the wavelength L_defect = {L:g} m") if p.profile == "sine" and L / 10 < w \
            else (w, f"the edge's width w_edge = {w:g} m")
        if size / v < best:
            best, why = size / v, f"{what} at v_max = {v:g} m/s"
    return best, why


def contact_step(ps, model: str) -> tuple[float, str]:
    """The largest step [s] of the reduced model at which making contact overshoots by at most
    the desired force (by this bound; measured, about 40 % of it). At the surface
    (``xi_b = h - xi_0``) the loop's rate jumps from its off-contact value
    ``(k_FP F_end - k_k xi_b) / k_c`` (eq 54) to its in-contact one (eq 61, with
    ``k_FP k_e + k_k`` and ``k_FV k_e + k_c``); a step that makes contact (the run's first one
    does: the tool starts touching the surface) integrates part of it at the first rate and
    presses the surface by up to ``dv dt`` more than the loop does, a force of up to
    ``k_e dv dt`` that then decays at the contact loop's rate. With ``k_e = 1e7`` at 1 ms the
    first force was -94 N for F_end = -10 N (this estimate: 200 N; at 0.1 ms: none). The full
    model approaches with its mass (its rate is continuous) and smooth contact
    (``eps_contact > 0``) has no switch: ``inf`` for them."""
    if model != "reduced":
        return math.inf, ""
    best, why = math.inf, ""
    for p in ps:
        k_e, F_end = float(p.k_e), float(p.F_end)
        if float(p.eps_contact) > 0 or F_end == 0:
            continue
        xi0 = float(xi_0(p))
        # the start, and the bottom of a defect below it where the tool comes to rest in contact
        # (contact_margin <= 0; elsewhere the first-order loop does not reach the bottom)
        hs = {0.0}
        if float(p.h) < 0 and float(contact_margin(p, p.h)) <= 0:
            hs.add(float(p.h))
        for h in hs:
            xi_b = h - xi0
            v_on, v_off = (float((b - a * xi_b) / c) for a, b, c in regimes(p, h))
            jump = v_on - v_off  # (> 0: the surface slows a tool that was moving into it)
            if v_off >= 0 or jump <= 0:
                continue
            step = abs(F_end) / (k_e * jump)
            if step < best:
                best, why = step, (f"making contact at {-v_off:.3g} m/s, where the loop in contact moves at "
                                   f"{-v_on:.3g} m/s, presses k_e = {k_e:g} N/m by up to k_e dv dt")
    return best, why


def warn_unresolved_edge(dt: float, edge: float, why: str, stacklevel: int = 3) -> None:
    """Warn when a step ``dt`` [s] is longer than ``edge_step``'s."""
    if dt > edge * (1 + 1e-9):
        warnings.warn(f"dt = {dt:g} s is longer than the tool takes to cross {why} ({edge:.3g} s): the transient at "
                      f"the edge (xi_dot_max, the peak force) is not resolved; give dt <= {edge:.2g} s or dt='auto'.",
                      CfcWarning, stacklevel=stacklevel)


def warn_contact_overshoot(dt: float, limit: float, why: str, stacklevel: int = 3) -> None:
    """Warn when a step ``dt`` [s] is longer than ``contact_step``'s."""
    if dt > limit * (1 + 1e-9):
        warnings.warn(f"dt = {dt:g} s: {why}, more than the desired force (the force just after contact is an "
                      f"artefact of the step); give dt <= {limit:.2g} s or dt='auto'.", CfcWarning, stacklevel=stacklevel)


def resolve_dt(p: Params, model: str, integrator: str, t_final: float, dt, check: bool, sampled: bool = False) -> float:
    """The step size ``simulate`` uses; the same whatever transformation ``p`` went through.

    ``None``: the model's default ``DEFAULT_DT[model]``. ``"auto"``: the default, or a
    round step inside the linear stability bound if that is smaller; needs concrete
    parameters, since a step size decides the number of steps. A number: itself. With
    concrete parameters and ``check``, a step beyond the bound is refused.
    """
    concrete = all_concrete(p)
    t_final = seconds("t_final", t_final)
    if isinstance(dt, str):
        if dt != "auto":
            raise InputError(f"dt must be a number of seconds, None or 'auto', got {dt!r}.")
        if not concrete:
            raise InputError(
                "dt='auto' picks the step from the stability bound of concrete parameters, but these are traced "
                "(inside jit, vmap or grad). Give dt as a number (cfc_jax.max_stable_dt(params, model) gives the "
                "bound), so that every run of the batch uses the same step."
            )
        one = all(np.ndim(getattr(p, k)) == 0 for k in ARRAY_FIELDS)
        edge = min(edge_step([p], t_final)[0], contact_step([p], model)[0]) if one else math.inf
        return auto_dt(model, max_stable_dt(p, model, integrator, t_final, sampled)[0], edge)
    if isinstance(dt, jax.core.Tracer):
        raise InputError("dt must be a concrete number of seconds (it sets the number of steps), not a traced value.")
    dt = seconds("dt", DEFAULT_DT[model] if dt is None else dt, ", None or 'auto'")
    if concrete and check:
        bound, (lam, label) = max_stable_dt(p, model, integrator, t_final, sampled)
        if dt > bound:
            raise InputError(
                f"dt={dt:g} s exceeds the {integrator} stability bound dt_max={bound:.4g} s for these gains "
                f"(fastest mode {lam.real:.4g}{lam.imag:+.4g}j 1/s: {label})."
                + (f" Use dt <= {bound:.3g}, or dt='auto'." if bound >= 2 * MIN_AUTO_DT else " No step integrates it.")
            )
    if concrete and check and all(np.ndim(getattr(p, k)) == 0 for k in ARRAY_FIELDS):
        warn_unresolved_edge(dt, *edge_step([p], t_final), stacklevel=4)
        warn_contact_overshoot(dt, *contact_step([p], model), stacklevel=4)
    return dt


# ``reverse_checkpoint`` stores one state per step up to this much memory
STEPS_BUDGET = 2**30


def reverse_checkpoint(model: str, n_rollouts: int, n_steps: int) -> str:
    """The faster of ``CHECKPOINTS`` for a reverse-mode gradient through ``n_rollouts``
    continuous rollouts of ``n_steps`` steps: ``"steps"`` where one state per step of every
    rollout fits in ``STEPS_BUDGET`` and in a quarter of the free memory, else ``"segments"``."""
    check_choice("model", model, _closed_loop.MODELS)
    n_rollouts, n_steps = whole_number("n_rollouts", n_rollouts, 1), whole_number("n_steps", n_steps, 1)
    leaves = len({"reduced": _closed_loop.ReducedState, "full": _closed_loop.FullState}[model]._fields)
    # the state, and the step's flags and time (one float each, rounding up)
    n_bytes = float(n_rollouts) * n_steps * (leaves + 2) * jnp.zeros((), float).dtype.itemsize
    return "steps" if n_bytes <= min(STEPS_BUDGET, 0.25 * mem_available()) else "segments"


def plan_steps(t_final, dt: float, save_every) -> tuple[float, int, int, int]:
    """Validate a horizon and a save interval; ``(t_final, n_steps, save_every, n_seg)``."""
    t_final = seconds("t_final", t_final)
    if t_final < dt * (1 - 1e-9):
        raise InputError(f"t_final={t_final:g} s is shorter than one step dt={dt:g} s.")
    steps = t_final / dt
    if steps > MAX_STEPS:
        raise InputError(f"t_final / dt = {steps:.3g} steps exceeds the {MAX_STEPS:,} steps one run can take "
                         f"(and would take hours); use a larger dt or a shorter t_final.")
    n_steps = max(1, int(round(steps)))
    # a whole number of steps, to round-off: a horizon cut or stretched by a step would end the
    # run elsewhere than its twin, the defect's edge between them (a 1 % tolerance ran 3.98 s
    # as 4.018 s, into the cavity)
    if abs(n_steps - steps) > 1e-6 * steps:
        raise InputError(f"t_final={t_final:g} s is {steps:.7g} steps of dt={dt:g} s: a whole number of steps would "
                         f"cut or stretch it (to {n_steps * dt:g} s); give a t_final that dt divides.")
    save_every = whole_number("save_every", 1 if save_every is None else save_every, 1, integral_floats=True)
    if save_every > n_steps:
        raise InputError(f"save_every={save_every} is more than the run's {n_steps} steps "
                         f"(t_final={t_final:g} s, dt={dt:g} s): nothing after t = 0 would be saved.")
    n_seg = math.ceil(n_steps / save_every)
    run = n_seg * save_every
    if run != n_steps:
        raise InputError(
            f"save_every={save_every} does not divide the run's {n_steps} steps: the horizon would stretch "
            f"from {t_final:g} s to {run * dt:g} s. Use a save_every that divides {n_steps}, or adjust t_final."
        )
    return t_final, n_steps, save_every, n_seg


def checkpoint_mode(checkpoint) -> str:
    """``simulate``'s ``checkpoint`` as one of ``CHECKPOINTS``."""
    if isinstance(checkpoint, (bool, np.bool_)):
        return "segments" if checkpoint else "none"
    if not isinstance(checkpoint, str):
        raise InputError(f"checkpoint must be True, False or one of {CHECKPOINTS}, got {checkpoint!r}.")
    check_choice("checkpoint", checkpoint, CHECKPOINTS)
    return checkpoint


# A state component beyond this (SI units: m, m/s, rad, rad/s, N, N/s) counts as diverged.
DIVERGENCE_LIMIT = 1e8


def check_scale(p: Params, model: str) -> None:
    """Refuse (concrete values) a problem whose own scale reaches the divergence check: a run
    whose states pass ``DIVERGENCE_LIMIT`` is flagged diverged and NaN'd, so a press depth,
    a defect, a smoothed contact force or (full model) a force rate within a hundredth of it
    would be reported as a divergence that is not one."""
    def value(v):
        return float(np.max(np.abs(np.asarray(v)))) if is_concrete(v) else 0.0

    with np.errstate(all="ignore"):
        known = all(is_concrete(v) for v in (p.F_end, p.k_e, p.k_e_error))
        depth = value(np.asarray(p.F_end) / (np.asarray(p.k_e) * (1.0 + np.asarray(p.k_e_error)))) if known else 0.0
        scales = [("the press depth |F_end| / k_e_hat", depth, "m"), ("|h|", value(p.h), "m"),
                  ("the smoothed contact force eps_contact k_e", value(p.eps_contact) * value(p.k_e), "N")]
        if model == "full":
            scales.append(("the force rate |F_end| w_f", value(p.F_end) * value(p.w_f), "N/s"))
    for what, v, unit in scales:
        if not v < 0.01 * DIVERGENCE_LIMIT:
            raise InputError(f"{what} = {v:.3g} {unit} reaches a hundredth of the divergence check ({DIVERGENCE_LIMIT:g} "
                             "in SI units), which would report the run diverged: scale the problem down.")


def scale_below_limit(p: Params, model: str):
    """``check_scale``'s test as a value, traceable: the press depth, ``|h|``, the smoothed
    contact force and (full model) the force rate below a hundredth of ``DIVERGENCE_LIMIT``."""
    limit = 0.01 * DIVERGENCE_LIMIT
    ok = (jnp.abs(p.F_end / (p.k_e * (1.0 + p.k_e_error))) < limit) & (jnp.abs(p.h) < limit) & (
        p.eps_contact * p.k_e < limit)
    return ok & (jnp.abs(p.F_end) * p.w_f < limit) if model == "full" else ok


_CHECKED_BEFOREHAND = contextvars.ContextVar("cfc_jax_checked_beforehand", default=False)


@contextlib.contextmanager
def checked_beforehand():
    """Within: ``simulate`` adds no run-time warnings (``warn_when_false``) for the checks its
    caller made on concrete values before tracing it with those values as arguments
    (``optimize_gains``, ``pareto_front``): the compiled program stays free of host callbacks."""
    token = _CHECKED_BEFOREHAND.set(True)
    try:
        yield
    finally:
        _CHECKED_BEFOREHAND.reset(token)


def was_checked_beforehand() -> bool:
    return _CHECKED_BEFOREHAND.get()


def warn_when_false(ok, message: str) -> None:
    """Warn (``CfcWarning``) with ``message`` when the traced ``ok`` turns out false as the
    program runs: for a check that cannot refuse beforehand because the values it reads are
    traced (a caller's ``jit``, ``vmap`` or ``grad``). Under ``vmap`` it is asked once per
    element; Python's warning filter shows it once per place."""
    def warn(ok):
        if not np.all(ok):
            warnings.warn(message, CfcWarning, stacklevel=1)

    jax.debug.callback(warn, ok)


# the fields whose effect the reduced model leaves out, or shows only in part
REDUCED_LEAVES_OUT = ("arm_error", "payload", "k_e_error")


def warn_reduced_limits(p: Params, model: str) -> None:
    """Warn when the reduced model is asked for what it leaves out: an arm model error (it has no
    arm), or an underestimated stiffness (it shows the slow manifold only, while the fast mode
    it leaves out is unstable, ``cfc_jax.modes``)."""
    if model == "reduced" and any(is_concrete(v) and np.any(np.asarray(v) != 0) for v in (p.arm_error, p.payload)):
        warnings.warn("the reduced model has no arm: arm_error and payload are ignored (model='full' uses them).",
                      CfcWarning, stacklevel=3)
    if model == "reduced" and is_concrete(p.k_e_error) and np.any(np.asarray(p.k_e_error) < 0):
        warnings.warn(
            f"k_e_error={float(np.min(np.asarray(p.k_e_error))):+.3g} < 0: with an underestimated stiffness the "
            "exact-cancellation loop is unstable (a fast mode that the reduced model leaves out, see "
            "cfc_jax.modes(p, 'reduced')); only model='full' with its force filter can tell whether it holds.",
            CfcWarning, stacklevel=3)
