"""Design metrics of a run, folded into the integration step by step.

``rollout_metrics`` runs one rollout without keeping its states: peaks, integrals and the
settling window are accumulated at every step (exact at every step, memory independent of
the horizon), ``xi`` is kept at the saved samples for the settling time. ``settled`` applies
the same rule of rest to a ``Rollout``.
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import _closed_loop, _compile
from ._checks import InputError, check_choice, is_concrete, real_dtype, real_number, whole_number
from ._closed_form import regimes
from ._environment import in_defect
from ._integrators import INTEGRATORS, staged
from ._params import Params, check_one_set
from ._rollout import Rollout, healthy, start_flags, system
from ._trajectory import desired_tangential

# ``settled``: the last SETTLED_WINDOW of the run must stay within SETTLED_RTOL of its scale.
SETTLED_WINDOW = 0.1
SETTLED_RTOL = 0.01
# fewer samples (saved, or steps in the sweep) in the window tell nothing of rest
MIN_WINDOW_SAMPLES = 3
# [m] the tangential error's band never below a nanometre: with F_end = 0 the band of xi is
# 1e-17 m and the integration's round-off along the path (1e-14 m) exceeded it
TANGENTIAL_FLOOR = 1e-9
SETTLING_BAND = 0.02
METRIC_UNITS = {
    "xi_ss": "m",
    "F_err_ss": "N",
    "F_en_ss": "N",
    "xi_max": "m",
    "xi_dot_max": "m/s",
    "F_err_rms": "N",
    "contact_lost": "-",
    "settling_time": "s",
    "settled": "bool",
    "diverged": "bool",
    "t_diverged": "s",
}
BOOL_METRICS = ("settled", "diverged")
# Steps per iteration of the reduced model's step loop where loops are kernels (``use_loop_kernels``):
# two ran 1.0-1.3x faster than one (best of each, 1.77 against 2.05 s), the same bits (four: no
# faster, and +9 s to compile); under XLA's thunk runtime two were 0.92x (``benchmarks/sweep_speed.py``).
# The accumulators are updated once per iteration, from both steps
# (``_update_accumulators``).
UNROLL = 2



class Accumulators(NamedTuple):
    n_def: Any  # steps in the defect
    n_free: Any  # of which out of contact
    sum_F2: Any  # sum of F_err^2 over them [N^2]
    xi_ext: Any  # xi of largest magnitude in the defect [m]
    xi_dot_max: Any  # largest |xi'| in the defect [m/s]
    t_enter: Any  # first time in the defect [s]
    # over the settling window (the last SETTLED_WINDOW of the run), every step:
    F_lo: Any  # smallest and largest F_en [N]
    F_hi: Any
    xi_lo: Any  # smallest and largest xi [m]
    xi_hi: Any
    n_win: Any  # steps in the window
    n_win_contact: Any  # of which in contact
    e_lo: Any  # smallest and largest tangential error c_tau - c_tau_d [m]
    e_hi: Any


class PackedAccumulators(NamedTuple):
    """``Accumulators`` as the step loop carries it: the batched accumulators two by two as the real
    and imaginary parts of complex arrays, each pair updated together. XLA's CPU backend
    computes each array of a loop's carry in a fused loop of its own (``_integrators._pairs``
    does the same for RK4's stages); a pair is one loop. Values are only packed: every
    update is the real arithmetic of ``Accumulators`` on the parts, bit for bit."""

    n_def: Any
    t_enter: Any
    n_win: Any
    defect_sums: Any  # sum_F2 + i n_free
    defect_peaks: Any  # xi_ext + i xi_dot_max
    window_F: Any  # F_lo + i F_hi
    window_xi: Any  # xi_lo + i xi_hi
    n_win_contact: Any
    window_e: Any  # e_lo + i e_hi


def _pack(a: Accumulators) -> PackedAccumulators:
    c = jax.lax.complex
    return PackedAccumulators(a.n_def, a.t_enter, a.n_win, c(a.sum_F2, a.n_free), c(a.xi_ext, a.xi_dot_max), c(a.F_lo, a.F_hi),
                    c(a.xi_lo, a.xi_hi), a.n_win_contact, c(a.e_lo, a.e_hi))


def _unpack(c: PackedAccumulators) -> Accumulators:
    re, im = jnp.real, jnp.imag
    return Accumulators(c.n_def, im(c.defect_sums), re(c.defect_sums), re(c.defect_peaks), im(c.defect_peaks), c.t_enter,
                re(c.window_F), im(c.window_F), re(c.window_xi), im(c.window_xi), c.n_win, c.n_win_contact,
                re(c.window_e), im(c.window_e))


def _init_accumulators(sig) -> PackedAccumulators:
    z = jnp.zeros_like(sig["xi"])
    # what depends on c_tau and time only starts (and, for most grids, stays) unbatched
    u = jnp.zeros_like(sig["c_tau"])
    return _pack(Accumulators(u, z, z, z, z, u + jnp.inf, z + jnp.inf, z - jnp.inf, z + jnp.inf, z - jnp.inf, u, z,
                              u + jnp.inf, u - jnp.inf))


def _defect_step(t, sig, c: PackedAccumulators) -> PackedAccumulators:
    xi, F_err, xi_dot, contact = sig["xi"], sig["F_err"], sig["xi_dot"], sig["in_contact"]
    re, im = jnp.real, jnp.imag
    sum_F2, n_free, xi_ext, xi_dot_max = re(c.defect_sums), im(c.defect_sums), re(c.defect_peaks), im(c.defect_peaks)
    return c._replace(
        n_def=c.n_def + 1.0,
        defect_sums=jax.lax.complex(sum_F2 + F_err**2, n_free + (~contact).astype(sum_F2.dtype)),
        defect_peaks=jax.lax.complex(jnp.where(jnp.abs(xi) > jnp.abs(xi_ext), xi, xi_ext),
                                     jnp.maximum(xi_dot_max, jnp.abs(xi_dot))),
        t_enter=jnp.where(jnp.isinf(c.t_enter), t, c.t_enter),
    )


def _window_step(p, t, sig, c: PackedAccumulators) -> PackedAccumulators:
    xi, F, contact = sig["xi"], sig["F_en"], sig["in_contact"]
    e = sig["c_tau"] - desired_tangential(p, t)[0]  # (at rest: the tool still along the path)
    re, im = jnp.real, jnp.imag
    return c._replace(
        window_F=jax.lax.complex(jnp.minimum(re(c.window_F), F), jnp.maximum(im(c.window_F), F)),
        window_xi=jax.lax.complex(jnp.minimum(re(c.window_xi), xi), jnp.maximum(im(c.window_xi), xi)),
        n_win=c.n_win + 1.0, n_win_contact=c.n_win_contact + contact.astype(c.n_win_contact.dtype),
        window_e=jax.lax.complex(jnp.minimum(re(c.window_e), e), jnp.maximum(im(c.window_e), e)),
    )


def _update_accumulators(p, steps, acc: PackedAccumulators, t_window) -> PackedAccumulators:
    """The accumulators after the consecutive steps ``[(t, c_tau, signals), ...]``, in order
    (``signals()`` gives the step's signals: called inside the conditionals, so that what it
    computes is fused into the accumulators' loops instead of written out for them).

    Masks that depend on time or on c_tau only stay unbatched under vmap when the grid
    leaves the tangential loop alone (k_e, k_k, h, k_c, ...): one evaluation per step
    for the whole batch, and then a real branch: the defect's accumulators are skipped
    before the defect, the window's before the last 10 % (under a batched mask the
    conditionals become selects, with the same results). Several steps are folded into
    one update (one fused loop per accumulator pair instead of one per step): within the
    branch each step's contribution is selected by its own mask, which keeps exactly what
    skipping it would have kept, so the values are those of updating step by step."""
    ms = [in_defect(p, c_tau) for _, c_tau, _ in steps]
    ws = [t >= t_window for t, _, _ in steps]

    def fold(update, masks):
        def branch(c):
            for (t, _, sig), m in zip(steps, masks):
                new = update(t, sig(), c)
                c = new if len(steps) == 1 else jax.tree_util.tree_map(lambda a, b: jnp.where(m, a, b), new, c)
            return c
        return branch

    acc = jax.lax.cond(functools.reduce(jnp.logical_or, ms), fold(_defect_step, ms), lambda a: a, acc)
    return jax.lax.cond(functools.reduce(jnp.logical_or, ws), fold(functools.partial(_window_step, p), ws),
                        lambda a: a, acc)


def _metrics_scan(p: Params, *, model: str, integrator: str, dt, n_seg: int, save_every: int, sampling=None,
                  counts=None, key=None):
    """One run reduced on the fly: the accumulators of every step's signals, ``xi`` at the
    saved times, the divergence flag and time.

    The signals of step ``i`` are those of RK4's first stage, ``f(t_i, x_i)``, which the
    step evaluates anyway; the last sample (``t_n``) takes one evaluation more. So the
    metrics read every step ``t_0 .. t_n`` at no extra right-hand side. A diverged run is
    not restarted (nothing differentiates a sweep): its metrics are set to NaN at the end,
    and no per-step select keeps the states that need no batching (the tangential loop)
    from staying unbatched. With ``sampling`` (the sampled controller) the signals of each
    step are evaluated from its state before the step.
    """
    dtype = jnp.result_type(float)
    dt = jnp.asarray(dt, dtype)
    horizon = n_seg * save_every * dt
    t_window = (1.0 - SETTLED_WINDOW) * horizon - 0.5 * dt
    if sampling is None:
        rhs = _closed_loop.MODELS[model]
        step = INTEGRATORS[integrator]
        x0 = _closed_loop.initial_state(p, model)
        f = lambda t, x: rhs(p, t, x)[0]  # noqa: E731
        sig_fn = lambda t, x: rhs(p, t, x)[1]  # noqa: E731

        later = _closed_loop.SIGNALS.get(model)

        def advance(i, t, x):
            dx, sig = rhs(p, t, x)
            x_new = step(f, t, x, dt, k1=dx, **staged(_closed_loop.SCAN_STAGES[model]))
            # The signals from the state and its derivative, which the step keeps anyway,
            # computed inside the accumulators' conditionals: values passed into a conditional
            # are written out first, a loop each (eight per two steps), while values computed
            # inside fuse into the accumulators' loops. The reduced sweep ran 1.18x faster;
            # the state's rounding changes (LLVM contracts multiply-adds in other places), by
            # 3e-13 relative after 10^4 steps (``benchmarks/sweep_speed.py``).
            return x_new, sig["c_tau"], (lambda: later(p, t, x, dx)) if later else (lambda: sig)
    else:
        x0, adv, sig_fn = system(p, model=model, integrator=integrator, dt=dt, sampling=sampling, counts=counts,
                                 key=key)

        def advance(i, t, x):
            sig = sig_fn(t, x)
            return adv(i, t, x), sig["c_tau"], lambda: sig

    def steps(carry, n):  # n steps, their accumulators updated once
        x, acc, t_bad, i = carry
        done = []
        for j in range(n):
            t = (i + j).astype(dtype) * dt
            x_new, c_tau, sig = advance(i + j, t, x)
            done.append((t, c_tau, sig))
            # diverged <=> t_bad < inf: one array carried for both (a boolean array of its own
            # costs a fused loop of its own per step)
            t_bad = jnp.where(~healthy(x_new) & (t_bad == jnp.inf), t + dt, t_bad)
            x = x_new
        return (x, _update_accumulators(p, done, acc, t_window), t_bad, i + n), None

    # (measured for the reduced model's continuous loop only; the full model's step is large
    # enough that a second copy would mostly add compile time)
    n = UNROLL if model == "reduced" and sampling is None and _compile.loop_kernels() else 1
    group, unroll = (n, 1) if save_every % n == 0 else (1, n)

    def segment(carry, _):
        # xi at the segment's first step, a saved sample, from its state (not carried through
        # every step: one evaluation per segment instead of a select per step)
        xi_first = sig_fn(carry[3].astype(dtype) * dt, carry[0])["xi"]
        carry, _ = jax.lax.scan(lambda c, _: steps(c, group), carry, None, length=save_every // group, unroll=unroll)
        return carry, xi_first

    sig0 = sig_fn(jnp.zeros((), dtype), x0)
    _, t_bad0 = start_flags(p, sampling, dtype)  # (bad at 0 <=> t_bad0 = 0)
    init = (x0, _init_accumulators(sig0), t_bad0, jnp.array(0, jnp.int32))
    (x_end, acc, t_bad, _), xi_saved = jax.lax.scan(segment, init, None, length=n_seg)
    bad = t_bad < jnp.inf
    sig_end = sig_fn(horizon, x_end)
    acc = _unpack(_update_accumulators(p, [(horizon, sig_end["c_tau"], lambda: sig_end)], acc, t_window))
    xi = jnp.concatenate([xi_saved, sig_end["xi"][None]])
    ts = jnp.arange(n_seg + 1, dtype=dtype) * (save_every * dt)
    return ts, xi, sig_end, acc, bad, t_bad


def rollout_metrics(p: Params, *, model: str, integrator: str, dt: float, n_seg: int, save_every: int,
                    sampling=None, counts=None, key=None) -> dict:
    """Metrics of one run (unbatched; ``sweep`` vmaps it). See ``sweep`` for their meaning."""
    check_choice("model", model, tuple(_closed_loop.MODELS))
    check_choice("integrator", integrator, tuple(INTEGRATORS))
    check_one_set(p, "rollout_metrics", "vmap it over the batch (as sweep does)")
    real_dtype("dt", dt)
    if is_concrete(dt) and not (np.all(np.isfinite(np.asarray(dt))) and np.all(np.asarray(dt) > 0)):
        raise InputError(f"dt must be a finite number of seconds > 0, got {dt!r}.")
    if is_concrete(dt) and np.any(np.abs(np.asarray(dt, dtype=float)) > float(jnp.finfo(jnp.result_type(float)).max)):
        raise InputError(f"dt={dt!r} s overflows {jnp.result_type(float)}, JAX's float (jax_enable_x64 is off).")
    n_seg, save_every = whole_number("n_seg", n_seg, 1), whole_number("save_every", save_every, 1)
    ts, xi, sig, acc, bad, t_bad = _metrics_scan(p, model=model, integrator=integrator, dt=dt, n_seg=n_seg,
                                                 save_every=save_every, sampling=sampling, counts=counts, key=key)
    xi_end = xi[-1]
    # settling: from entering the defect until xi stays within 2 % of its total change
    i_enter = jnp.searchsorted(ts, acc.t_enter)
    xi_enter = xi[jnp.minimum(i_enter, ts.shape[0] - 1)]
    band = SETTLING_BAND * jnp.maximum(jnp.abs(xi_end - xi_enter), 1e-12)
    outside = (jnp.abs(xi - xi_end) > band) & (ts >= acc.t_enter)
    last_out = jnp.max(jnp.where(outside, jnp.arange(ts.shape[0]), -1))
    t_settle = jnp.where(last_out < 0, acc.t_enter, ts[jnp.minimum(last_out + 1, ts.shape[0] - 1)]) - acc.t_enter
    n_def = jnp.maximum(acc.n_def, 1.0)
    nan = jnp.nan
    entered = jnp.isfinite(acc.t_enter)

    def ok(v):
        return jnp.where(bad, nan, v)

    def ok_def(v):
        return jnp.where(bad | ~entered, nan, v)

    # the same rule as cfc_jax.settled, evaluated at every step of the window
    F_scale, xi_scale = settle_bands(p.F_end, p.k_e, jnp.maximum(jnp.abs(acc.F_lo), jnp.abs(acc.F_hi)),
                                     jnp.maximum(jnp.abs(acc.xi_lo), jnp.abs(acc.xi_hi)))
    contact_steady = (acc.n_win_contact == 0) | (acc.n_win_contact == acc.n_win)
    tau = slow_time_constant(p, acc.n_win_contact > 0)
    window = SETTLED_WINDOW * ts[-1]
    dF, dxi = acc.F_hi - acc.F_lo, acc.xi_hi - acc.xi_lo
    is_settled = (~bad & contact_steady & (dF + drift_left(dF, window, tau) <= F_scale)
                  & (dxi + drift_left(dxi, window, tau) <= xi_scale)
                  & (acc.e_hi - acc.e_lo <= jnp.maximum(xi_scale, TANGENTIAL_FLOOR))
                  & (acc.n_win >= MIN_WINDOW_SAMPLES))

    return dict(
        xi_ss=ok(xi_end),
        F_err_ss=ok(sig["F_err"]),
        F_en_ss=ok(sig["F_en"]),
        xi_max=ok_def(acc.xi_ext),
        xi_dot_max=ok_def(acc.xi_dot_max),
        F_err_rms=ok_def(jnp.sqrt(acc.sum_F2 / n_def)),
        contact_lost=ok_def(acc.n_free / n_def),
        settling_time=ok_def(t_settle),
        settled=is_settled,
        diverged=bad,
        t_diverged=t_bad,
    )


def settle_bands(F_end, k_e, F_abs, xi_abs, rtol=SETTLED_RTOL):
    """The bands of ``settled`` [N], [m]: ``rtol`` of ``max(|F_end|, |F_en|)`` and of
    ``max(|xi|, |F_end| / k_e)``, from the largest magnitudes in the window (numpy or traced)."""
    F_end = jnp.abs(F_end)
    return (rtol * jnp.maximum(jnp.maximum(F_end, F_abs), 1e-12),
            rtol * jnp.maximum(jnp.maximum(xi_abs, F_end / k_e), 1e-15))


def slow_time_constant(p: Params, in_contact):
    """[s] The normal loop's time constant (eqs 53, 61: ``c / a`` of ``c xi' + a xi = b``) in
    contact or off it; infinite off contact without a virtual spring (``k_k = 0``: xi drifts)."""
    (a_on, _, c_on), (a_off, _, c_off) = regimes(p, 0.0)
    a, c = jnp.where(in_contact, a_on, a_off), jnp.where(in_contact, c_on, c_off)
    return jnp.where(a > 0, c / jnp.where(a > 0, a, 1.0), jnp.inf)


def drift_left(spread, window, tau):
    """What an exponential approach with time constant ``tau`` [s] has still to go after a
    ``window`` [s] over which it moved by ``spread``: ``spread / (exp(window / tau) - 1)``.
    A band test alone calls a slow approach (``tau`` = 40 s, a 1 s window: 2.5 % of what is
    left moves in the window) at rest; this is what is left."""
    moved = jnp.expm1(window / tau)  # (0 for tau = inf: a drift, never at rest)
    return jnp.where(spread == 0, 0.0, jnp.where(moved > 0, spread / jnp.where(moved > 0, moved, 1.0), jnp.inf))




def settled(rollout: Rollout, params: Params, window: float = SETTLED_WINDOW, rtol: float = SETTLED_RTOL) -> dict:
    """Whether an (unbatched) run is at rest at its end: over the last ``window`` of it
    the normal force and ``xi`` each stay within ``rtol`` of their scale
    (``max(|F_end|, |F_en|)`` [N]; ``max(|xi|, |F_end| / k_e)`` [m]), together with what an
    exponential approach at the normal loop's time constant (``slow_time_constant``) has still
    to go after moving that much in the window, the tangential error ``c_tau - c_tau_d`` stays
    within the band of ``xi``, and contact neither starts nor ends. A
    diverged run is not settled. A bounded run that oscillates (the tool bouncing on the
    surface) or approaches slowly is not either.

    Returns ``{"settled", "reason", "t_window", "F_en_range", "xi_range"}`` (plain Python).
    """
    if not isinstance(rollout, Rollout):
        raise InputError(f"settled takes a cfc_jax.Rollout (what simulate returns), got {type(rollout).__name__}.")
    check_one_set(params, "settled", "give the parameters of the one run")
    if not all(is_concrete(v) for v in jax.tree_util.tree_leaves(rollout)):
        raise InputError("settled reads the run's values with NumPy: call it on a concrete Rollout, outside jit, vmap "
                         "or grad (the sweep's settled metric is computed inside its program).")
    window, rtol = real_number("window", window), real_number("rtol", rtol)
    if not (0 < window <= 1 and rtol > 0 and np.isfinite(rtol)):
        raise InputError(f"settled: window must be in (0, 1] (a share of the run) and rtol a finite number > 0, "
                         f"got window={window!r}, rtol={rtol!r}.")
    t = np.asarray(rollout.t)
    if t.ndim != 1:
        raise InputError(f"settled takes one run (t of shape (T,)), got t of shape {t.shape}; index the batch first.")
    m = t >= t[-1] - window * (t[-1] - t[0]) * (1 + 1e-9)
    if bool(np.asarray(rollout.diverged)):
        return {"settled": False, "reason": f"diverged at t = {float(rollout.t_diverged):.4g} s",
                "t_window": [float(t[m][0]), float(t[-1])], "F_en_range": None, "xi_range": None}
    if int(m.sum()) < MIN_WINDOW_SAMPLES:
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
    with jax.ensure_compile_time_eval():
        e = np.asarray(rollout.c_tau)[m] - np.asarray(desired_tangential(params, jnp.asarray(t[m]))[0])
    if float(np.ptp(e)) > max(sxi, TANGENTIAL_FLOOR):  # the tool swings along the surface about its path
        reasons.append(f"c_tau - c_tau_d varies by {float(np.ptp(e)):.3g} m (band {max(sxi, TANGENTIAL_FLOOR):.3g} m)")
    if not reasons:  # within the bands: and what the loop's slowest approach has still to go
        tau = float(slow_time_constant(params, bool(c.any())))
        W = float(t[m][-1] - t[m][0])
        left_F, left_xi = (float(drift_left(d, W, tau)) for d in (dF, dxi))
        if dF + left_F > sF or dxi + left_xi > sxi:
            reasons.append(f"still approaching (time constant {tau:.3g} s, the window {W:.3g} s): "
                           f"about {left_F:.3g} N and {left_xi:.3g} m to go (bands {sF:.3g} N, {sxi:.3g} m)")
    return {"settled": not reasons, "reason": "; ".join(reasons) or None, "t_window": [float(t[m][0]), float(t[-1])],
            "F_en_range": dF, "xi_range": dxi}
