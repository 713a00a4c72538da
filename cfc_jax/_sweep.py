"""Parameter surfaces in one pass: ``sweep`` over a grid of any ``Params`` fields.

One batched ``Params`` pytree (only the swept fields batched, as brax's domain
randomization batches only some fields), one ``jit(vmap(metrics))`` per chunk, the
chunk's batch axis sharded over the local devices. Metrics are folded into the scan
step by step (peaks and integrals exact at every step), so memory does not grow with
the horizon. With ``out=`` each chunk is written atomically and a rerun skips the
chunks already written.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import math
import os
import time
import zipfile
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import _closed_loop, _compile, _processes, _sampled
from ._closed_form import peak_rate, steady_state
from ._compile import compiler_options
from ._environment import in_defect
from ._integrators import INTEGRATORS, staged
from ._io import Progress, check_folder, code_version, write_json, write_npz
from ._params import ARRAY_FIELDS, UNITS, Params, _unflatten, check_choice, check_values, suggest
from ._rollout import (
    MAX_STEPS,
    SETTLED_WINDOW,
    _healthy,
    auto_dt,
    check_memory,
    check_workspace,
    plan_steps,
    seconds,
    settle_bands,
    start_flags,
    system,
)
from ._stability import max_stable_dts

FORMAT = "cfc_jax.sweep/2"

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
# Work a sweep may take before it is refused: sample-steps (about a day at the
# reduced model's ~1e8 sample-steps/s on two cores; the full model is ~10x slower).
MAX_SAMPLE_STEPS = 1e13
CLOSED_FORM_UNITS = {
    "xi_ss": "m",
    "F_err_ss": "N",
    "F_en_ss": "N",
    "tau": "s",
    "in_contact": "bool",
    "xi_dot_max": "m/s",
}
SETTLING_BAND = 0.02
LANES = 16
# Combinations per tile: each device runs its share of a chunk as a loop over tiles, each
# tile's whole scan at once, so that the tile's states and accumulators stay in the core's
# cache (BENCHMARKS.md: the reduced sweep at 65536 combinations).
TILE = 2048
# Steps per iteration of the reduced model's step loop where loops are kernels (``use_loop_kernels``):
# two ran 1.0-1.3x faster than one (best of each, 1.77 against 2.05 s), the same bits (four: no
# faster, and +9 s to compile); under XLA's thunk runtime two were 0.92x (BENCHMARKS.md, sixth
# and eighth sessions). The accumulators are updated once per iteration, from both steps
# (``_acc_update``).
UNROLL = 2


class _Acc(NamedTuple):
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


class _Carried(NamedTuple):
    """``_Acc`` as the step loop carries it: the batched accumulators two by two as the real
    and imaginary parts of complex arrays, each pair updated together. XLA's CPU backend
    computes each array of a loop's carry in a fused loop of its own (``_integrators._pairs``
    does the same for RK4's stages); a pair is one loop. Values are only packed: every
    update is the real arithmetic of ``_Acc`` on the parts, bit for bit."""

    n_def: Any
    t_enter: Any
    n_win: Any
    defect_sums: Any  # sum_F2 + i n_free
    defect_peaks: Any  # xi_ext + i xi_dot_max
    window_F: Any  # F_lo + i F_hi
    window_xi: Any  # xi_lo + i xi_hi
    n_win_contact: Any


def _carry(a: _Acc) -> _Carried:
    c = jax.lax.complex
    return _Carried(a.n_def, a.t_enter, a.n_win, c(a.sum_F2, a.n_free), c(a.xi_ext, a.xi_dot_max), c(a.F_lo, a.F_hi),
                    c(a.xi_lo, a.xi_hi), a.n_win_contact)


def _uncarry(c: _Carried) -> _Acc:
    re, im = jnp.real, jnp.imag
    return _Acc(c.n_def, im(c.defect_sums), re(c.defect_sums), re(c.defect_peaks), im(c.defect_peaks), c.t_enter,
                re(c.window_F), im(c.window_F), re(c.window_xi), im(c.window_xi), c.n_win, c.n_win_contact)


def _acc_init(sig) -> _Carried:
    z = jnp.zeros_like(sig["xi"])
    # what depends on c_tau and time only starts (and, for most grids, stays) unbatched
    u = jnp.zeros_like(sig["c_tau"])
    return _carry(_Acc(u, z, z, z, z, u + jnp.inf, z + jnp.inf, z - jnp.inf, z + jnp.inf, z - jnp.inf, u, z))


def _defect_step(t, sig, c: _Carried) -> _Carried:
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


def _window_step(t, sig, c: _Carried) -> _Carried:
    xi, F, contact = sig["xi"], sig["F_en"], sig["in_contact"]
    re, im = jnp.real, jnp.imag
    return c._replace(
        window_F=jax.lax.complex(jnp.minimum(re(c.window_F), F), jnp.maximum(im(c.window_F), F)),
        window_xi=jax.lax.complex(jnp.minimum(re(c.window_xi), xi), jnp.maximum(im(c.window_xi), xi)),
        n_win=c.n_win + 1.0, n_win_contact=c.n_win_contact + contact.astype(c.n_win_contact.dtype),
    )


def _acc_update(p, steps, acc: _Carried, t_window) -> _Carried:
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
    return jax.lax.cond(functools.reduce(jnp.logical_or, ws), fold(_window_step, ws), lambda a: a, acc)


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
            # 3e-13 relative after 10^4 steps (BENCHMARKS.md, ninth session).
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
            t_bad = jnp.where(~_healthy(x_new) & (t_bad == jnp.inf), t + dt, t_bad)
            x = x_new
        return (x, _acc_update(p, done, acc, t_window), t_bad, i + n), None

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
    init = (x0, _acc_init(sig0), t_bad0, jnp.array(0, jnp.int32))
    (x_end, acc, t_bad, _), xi_saved = jax.lax.scan(segment, init, None, length=n_seg)
    bad = t_bad < jnp.inf
    sig_end = sig_fn(horizon, x_end)
    acc = _uncarry(_acc_update(p, [(horizon, sig_end["c_tau"], lambda: sig_end)], acc, t_window))
    xi = jnp.concatenate([xi_saved, sig_end["xi"][None]])
    ts = jnp.arange(n_seg + 1, dtype=dtype) * (save_every * dt)
    return ts, xi, sig_end, acc, bad, t_bad


def rollout_metrics(p: Params, *, model: str, integrator: str, dt: float, n_seg: int, save_every: int,
                    sampling=None, counts=None, key=None) -> dict:
    """Metrics of one run (unbatched; ``sweep`` vmaps it). See ``sweep`` for their meaning."""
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
    is_settled = (~bad & contact_steady & (acc.F_hi - acc.F_lo <= F_scale) & (acc.xi_hi - acc.xi_lo <= xi_scale))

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


@dataclasses.dataclass(frozen=True)
class SweepResult:
    """Metrics over a grid. ``coords``: the grid axes in the order given; every metric is
    an array of shape ``shape = tuple(len(v) for v in coords.values())``.

    Simulated (in the defect, see ``sweep``): ``xi_ss, F_err_ss, F_en_ss, xi_max,
    xi_dot_max, F_err_rms, contact_lost, settling_time, settled, diverged, t_diverged``;
    ``closed_form``: the steady-state twins from ``steady_state`` and ``peak_rate``
    (``xi_ss, F_err_ss, F_en_ss, tau, in_contact, xi_dot_max``). ``units`` maps every
    name to its unit; ``info`` records how the sweep was run.
    """

    coords: dict
    metrics: dict
    closed_form: dict
    units: dict
    info: dict

    @property
    def shape(self) -> tuple:
        return tuple(len(v) for v in self.coords.values())

    def __getattr__(self, name):
        metrics = self.__dict__.get("metrics", {})
        if name in metrics:
            return metrics[name]
        raise AttributeError(name)

    def to_xarray(self):
        """The result as an ``xarray.Dataset`` (optional extra ``cfc_jax[xarray]``): one
        dimension per grid axis, units in ``attrs["units"]``; see ``cfc_jax._xarray``."""
        from ._xarray import sweep_to_xarray

        return sweep_to_xarray(self)

    def save(self, path: str) -> None:
        """One self-describing ``.npz``: coordinates, metrics, closed forms, units, info."""
        arrays = {f"coord:{k}": v for k, v in self.coords.items()}
        arrays.update({f"metric:{k}": v for k, v in self.metrics.items()})
        arrays.update({f"closed_form:{k}": v for k, v in self.closed_form.items()})
        meta = json.dumps({"format": FORMAT, "units": self.units, "info": self.info, "order": list(self.coords)})
        write_npz(path, meta=np.array(meta), **arrays)

    @staticmethod
    def load(path: str) -> SweepResult:
        try:
            with open(path, "rb") as fh, np.load(fh) as z:
                meta = json.loads(str(z["meta"]))
                coords = {k: z[f"coord:{k}"] for k in meta["order"]}
                metrics = {k[7:]: z[k] for k in z.files if k.startswith("metric:")}
                cf = {k[12:]: z[k] for k in z.files if k.startswith("closed_form:")}
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile, json.JSONDecodeError) as e:
            raise ValueError(f"{path} is not a cfc_jax sweep result ({type(e).__name__}: {e}).") from None
        return SweepResult(coords, metrics, cf, meta["units"], meta["info"])


def _grid_axes(params: Params, grid: dict) -> dict:
    if not grid:
        raise ValueError("grid is empty: give at least one field name -> 1-D array of values.")
    axes = {}
    for name, values in grid.items():
        if name not in ARRAY_FIELDS:
            raise ValueError(f"grid names an unknown or non-sweepable field {name!r}." + suggest(name, ARRAY_FIELDS))
        v = np.asarray(values, dtype=float)
        if v.ndim != 1 or v.size == 0:
            raise ValueError(f"grid axis {name!r} must be a non-empty 1-D array, got shape {v.shape}.")
        check_values(params, **{name: v})  # every value, as params.replace would, naming the field
        axes[name] = v
    arm = [n for n in ("a1", "a2", "a3") if n in axes]
    if len(arm) > 1:  # the inertia's joint rule (a1 a3 > a2^2) over every combination of its axes
        check_values(params, **dict(zip(arm, np.meshgrid(*[axes[n] for n in arm], indexing="ij"))))
    return axes


def _fixed(params: Params, axes: dict) -> dict:
    out = {}
    for k in ARRAY_FIELDS:
        if k not in axes:
            v = np.asarray(getattr(params, k))
            if v.ndim != 0:
                raise ValueError(f"params.{k} is batched (shape {v.shape}); sweep over it with grid= instead.")
            out[k] = float(v)
    return out


def _sweep_dt(params, axes, model, integrator, t_final, dt, check, n_check=64, sampled=False):
    """The step: ``None`` picks one stable for every combination (linear bound); a given
    ``dt`` is checked against the same bound unless ``check`` is False.

    The bound is evaluated on up to ``n_check`` combinations: every corner of the grid
    and a spread of interior points (the bound is not monotone in every field). Runs
    that still diverge are reported by ``diverged``. For the full model the same
    combinations are checked against the arm's workspace."""
    names = list(axes)
    corners = np.array(np.meshgrid(*[[0, len(axes[n]) - 1] for n in names], indexing="ij")).reshape(len(names), -1).T
    rng = np.random.default_rng(0)
    shape = [len(axes[n]) for n in names]
    extra = np.stack([rng.integers(0, s, size=max(0, n_check - len(corners))) for s in shape], axis=1)
    base = {k: np.asarray(getattr(params, k)) for k in ARRAY_FIELDS}
    picks = np.concatenate([corners, extra])
    ps = []
    for idx in picks:
        # values already validated by _grid_axes: no Params construction per combination
        vals = dict(base, **{n: np.asarray(axes[n][i]) for n, i in zip(names, idx)})
        ps.append(_unflatten(params.profile, [vals[k] for k in ARRAY_FIELDS]))
        if model == "full":
            check_workspace(ps[-1], t_final)
    bounds = max_stable_dts(ps, model, integrator, t_final, sampled)  # one bisection for all
    at = int(np.argmin(bounds))
    bound, worst = float(bounds[at]), {n: float(axes[n][i]) for n, i in zip(names, picks[at])}
    if dt is None:
        return auto_dt(model, bound), bound
    if check and dt > bound:
        at = ", ".join(f"{k}={v:.4g}" for k, v in worst.items())
        raise ValueError(f"dt={dt:g} s exceeds the {integrator} stability bound dt_max={bound:.4g} s at {at}; "
                         f"use dt <= {bound:.3g}, dt=None to pick one, or check_stability=False to flag "
                         "the unstable combinations as diverged instead.")
    return dt, bound


def sweep(
    params: Params,
    grid: dict,
    model: str = "reduced",
    t_final: float = 10.0,
    dt: float | None = None,
    chunk_size: int | None = None,
    devices=None,
    out: str | None = None,
    integrator: str = "rk4",
    n_save: int = 500,
    progress: bool | None = None,
    check_stability: bool = True,
    force: bool = False,
    control_period: float | None = None,
    sensor_period: float | None = None,
    delay: int = 0,
    key=None,
    _plan_only: bool = False,
) -> SweepResult:
    """Simulate every combination of ``grid`` and reduce each run to design metrics.

    Args:
      params: fixed values of every field not in ``grid`` (unbatched).
      grid: ``{field: 1-D values}`` for any ``Params`` array fields (e.g. ``k_k, k_c,
        h, k_e``); the result has one axis per entry, in this order.
      model, t_final, integrator: as in ``simulate``.
      dt: step [s]; ``None`` picks one inside the linear stability bound of the grid.
        A given ``dt`` beyond that bound is refused unless ``check_stability=False``.
      chunk_size: combinations per compiled batch (default ``min(N, 8192)``), rounded
        up to a multiple of 16; the last chunk is padded, so every chunk runs the same
        compiled program. The chunks of a store do not depend on the device count: a
        sweep started on 2 host devices resumes on 1 and gives the same bits.
      devices: devices to shard each chunk over (default ``jax.local_devices()``). On a
        CPU, ``cfc_jax.use_host_devices(n)`` before any JAX work makes ``n`` of them.
      out: folder for a resumable sweep: ``manifest.json`` (grid, units, fixed
        parameters, the code that computes it), ``chunks/NNNNNN.npz`` written atomically,
        and ``result.npz`` at the end. Rerunning the same call skips finished chunks; a
        different grid, fixed parameters, code version, jax version or dtype for the
        same folder raise ``ValueError``, and so does a damaged or foreign chunk file
        (naming it).
      n_save: states kept per run for the settling time (its resolution is
        ``t_final / n_save``); peaks, RMS and contact fractions use every step.
      progress: progress line on stderr (default: only on a terminal).
      check_stability: see ``dt``.
      force: with ``out``, recompute every chunk (the store is started afresh).
      control_period, sensor_period, delay, key: the sampled controller, as in ``simulate``
        (full model). One ``key`` serves every combination: each sees the same noise
        samples (common random numbers, so that neighbouring gains are compared on the
        same noise); for a Monte Carlo over keys, sweep once per key.

    Over several processes: after ``jax.distributed.initialize(...)`` (or
    ``cfc_jax.start_processes``) make the same call on every process. The missing chunks
    are divided among the processes round by round, each computed on its process's local
    devices; every process returns the whole result, equal bit for bit to a one-process
    sweep; only process 0 touches ``out`` (which a later run, with any number of
    processes, resumes). Processes given different grids, parameters or code are refused;
    if one dies, the others stop with ``ProcessLost`` at the next round and a rerun
    computes what is missing. See ``cfc_jax._processes`` for the design.

    Before any work the size of the job is estimated: a step count beyond what one
    run can take, more than ``MAX_SAMPLE_STEPS`` sample-steps, or a chunk that would
    not fit in free memory is refused with the figure.

    Metrics, in the defect (``cfc_jax._environment.in_defect``) unless named steady:
      ``xi_ss, F_err_ss, F_en_ss``: values at ``t_final`` (pick a horizon where the
      tool rests in the defect, as the default path does from 7 s on); ``xi_max``:
      ``xi`` of largest magnitude; ``xi_dot_max``: largest ``|xi'|`` (what eq 55 bounds);
      ``F_err_rms``; ``contact_lost``: fraction of the defect passage out of contact;
      ``settling_time``: from entering the defect until ``xi`` stays within 2 % of its
      change; ``settled``: the run is at rest at its end, by the rule of
      ``cfc_jax.settled`` checked at every step of the last 10 % (read the steady
      metrics only where it holds); ``diverged`` and ``t_diverged``. Metrics of
      diverged runs are NaN.
    """
    rank, n_proc = _processes.rank()
    # What a process refuses while planning (a value, the memory its machine has free), every
    # process refuses: none is left waiting at the first exchange for one that has stopped.
    try:
        check_choice("model", model, _closed_loop.MODELS)
        check_choice("integrator", integrator, INTEGRATORS)
        if isinstance(n_save, bool) or not isinstance(n_save, (int, np.integer)) or n_save < 1:
            raise ValueError(f"n_save must be a whole number >= 1, got {n_save!r}.")
        dt = None if dt is None else seconds("dt", dt, " or None")
        t_final = seconds("t_final", t_final)
        axes = _grid_axes(params, grid)
        fixed = _fixed(params, axes)
        shape = tuple(len(v) for v in axes.values())
        total = int(np.prod(shape))
        sampled = _sampled.asks_for_board(model, control_period, sensor_period)
        dt, bound = _sweep_dt(params, axes, model, integrator, t_final, dt, check_stability, sampled=sampled)
        if t_final / dt > MAX_STEPS or total * t_final / dt > MAX_SAMPLE_STEPS:
            raise ValueError(
                f"this sweep would take {t_final / dt:.3g} steps (dt={dt:.3g} s) x {total:,} combinations = "
                f"{total * t_final / dt:.3g} sample-steps, more than the {MAX_SAMPLE_STEPS:.0e} allowed (about a day "
                "on two cores); narrow the grid (a stiff corner forces a small dt), or give a larger dt."
            )
        n_steps = max(1, int(round(t_final / dt)))
        save_every = max(1, n_steps // min(int(n_save), n_steps))
        t_final, n_steps, save_every, n_seg = plan_steps(t_final, dt, save_every)
        noisy_grid = any(k in axes and np.any(axes[k] > 0) for k in ("sigma_F", "sigma_q"))
        sampling = _sampled.plan(params.replace(sigma_F=1.0) if noisy_grid else params, model, dt, t_final,
                                 control_period, sensor_period, delay, key)
        board = {} if sampling is None else dict(
            sampling=sampling.static(), counts=(sampling.n_control, sampling.n_sensor),
            key=None if not sampling.noisy else _key_spec(key))
        devices = list(jax.local_devices()) if devices is None else list(devices)
        n_dev = len(devices)
        if chunk_size is not None and (isinstance(chunk_size, bool) or int(chunk_size) < 1):
            raise ValueError(f"chunk_size must be >= 1, got {chunk_size}.")
        chunk = min(total, 8192) if chunk_size is None else int(chunk_size)
        # The stored chunks are multiples of LANES combinations, whatever the device count;
        # each compiled batch is padded further to LANES per device. XLA's CPU code then
        # runs each sample through the same vector instructions whatever the chunk size (a
        # scalar remainder loop rounds differently), so chunked, unchunked and resumed
        # sweeps on any number of devices agree bit for bit.
        chunk = LANES * math.ceil(chunk / LANES)
        batch, tile = _tiling(chunk, n_dev)
        n_chunks = math.ceil(total / chunk)
        dtype = str(jnp.result_type(float))
        itemsize = jnp.zeros((), float).dtype.itemsize
        # the saved xi of the tiles in flight (one per device) and their temporaries; the results
        check_memory(4.0 * n_dev * tile * (n_seg + 1) * itemsize + 24.0 * total * itemsize,
                     f"{n_dev} tile(s) of {tile:,} runs x {n_seg + 1} saved samples", "give a smaller chunk_size or n_save")

        code = code_version()
        identity = dict(
            format=FORMAT, model=model, integrator=integrator, t_final=t_final, dt=dt, n_seg=n_seg,
            save_every=save_every, chunk_size=chunk, dtype=dtype, profile=params.profile,
            board=None if sampling is None else dict(control_steps=sampling.n_control, sensor_steps=sampling.n_sensor,
                                                     delay=sampling.delay, key=board["key"]),
            grid={k: {"values": v.tolist(), "unit": UNITS[k]} for k, v in axes.items()},
            fixed={k: {"value": v, "unit": UNITS[k]} for k, v in fixed.items()},
            code={"version": code["version"], "source_sha256": code["source_sha256"], "jax": code["jax"],
                  "jaxlib": code["jaxlib"]},
            # compiled as loop kernels or not: the full model's results differ at round-off
            # between the two, so a store's chunks all come from one (use_loop_kernels)
            xla_loop_kernels=_compile.loop_kernels(),
        )
        ident_text = json.dumps(identity, sort_keys=True)
        ident_sha = hashlib.sha256(ident_text.encode()).hexdigest()
        if n_proc > 1:
            local = set(jax.local_devices())
            if any(d not in local for d in devices):
                raise ValueError("devices must be this process's own (jax.local_devices()) in a multi-process sweep.")
    except Exception as e:
        if n_proc == 1:
            raise
        failure = e
    else:
        failure = None
    if n_proc > 1:
        def refuse():
            if failure is not None:
                raise failure

        _processes.shared(refuse, "sweep", lead_only=False)
        _processes.agree(ident_text, "sweep")
    lead = rank == 0  # the process that reads and writes the store
    # Process 0 alone touches the store; what it refuses, every process refuses (shared),
    # so none waits at a gather for one that has stopped.
    # (every process makes the same collective calls whatever its own ``out``)
    _processes.shared(lambda: None if out is None else _check_out_folder(out), "sweep")
    if _plan_only:  # every check passed; the CLI asks this before it writes anything
        return None

    results = {k: np.empty(total, dtype=bool if k in BOOL_METRICS else float) for k in METRIC_UNITS}
    names = list(METRIC_UNITS)

    def bounds(c):
        return c * chunk, min(total, (c + 1) * chunk)

    def unpack(block, c):  # one chunk's rows of the packed (rows, metric) table
        lo, hi = bounds(c)
        for j, k in enumerate(names):
            results[k][lo:hi] = block[: hi - lo, j]

    def open_store():  # the folder, and the chunks already in it (read into results)
        if out is None:
            return None, np.zeros(n_chunks, dtype=bool)
        folder = _open_store(out, identity, n_chunks, total, code, force)
        found = np.zeros(n_chunks, dtype=bool)
        for c in range(n_chunks):
            path = os.path.join(folder, f"{c:06d}.npz")
            if os.path.exists(path):
                lo, hi = bounds(c)
                got = _read_chunk(path, ident_sha, hi - lo, c)
                for k in names:
                    results[k][lo:hi] = got[k]
                found[c] = True
        return folder, found

    got = _processes.shared(open_store, "sweep")  # on process 0; None elsewhere
    chunk_dir, stored = got if got is not None else (None, np.zeros(n_chunks, dtype=bool))
    if n_proc > 1:  # what process 0 found in the store, on every process
        stored = _processes.broadcast_bits(stored.astype(np.float64)) > 0
    todo = [c for c in range(n_chunks) if not stored[c]]

    # flat combination table, then one compiled program for all chunks
    mesh_idx = np.indices(shape).reshape(len(shape), -1)
    columns_all = {k: axes[k][mesh_idx[i]] for i, k in enumerate(axes)}
    batched_fn = None if not todo else _compiled_metrics(
        params, tuple(axes), tuple(devices), tile, model=model, integrator=integrator,
        dt=dt, n_seg=n_seg, save_every=save_every, **board)
    sharding = None
    if n_dev > 1:
        mesh = jax.sharding.Mesh(np.array(devices), ("batch",))
        sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("batch"))

    bar = Progress(total, progress if lead else False, "sweep", "combinations")
    done = int(sum(bounds(c)[1] - bounds(c)[0] for c in range(n_chunks) if stored[c]))
    if done:
        bar.update(done, skipped=True)
    t0 = time.perf_counter()
    computed = 0
    # Round r: process i computes the i-th chunk of todo[r * n_proc:]; one gather per round.
    for r in range(0, len(todo), n_proc):
        part = todo[r:r + n_proc]
        block = np.zeros((chunk, len(names)))
        if rank < len(part):
            lo, hi = bounds(part[rank])
            idx = np.arange(lo, lo + batch).clip(max=total - 1)  # pad with the last combination
            cols = {k: jnp.asarray(v[idx], dtype=dtype) for k, v in columns_all.items()}
            if sharding is not None:
                cols = {k: jax.device_put(v, sharding) for k, v in cols.items()}
            m = jax.device_get(jax.block_until_ready(batched_fn(cols)))
            for j, k in enumerate(names):
                block[: hi - lo, j] = np.asarray(m[k])[: hi - lo]
        blocks = _processes.gather_bits(block) if n_proc > 1 else block[None]
        for i, c in enumerate(part):
            unpack(blocks[i], c)
            computed += bounds(c)[1] - bounds(c)[0]

        def write(part=part):
            for c in part if chunk_dir is not None else ():
                lo, hi = bounds(c)
                write_npz(os.path.join(chunk_dir, f"{c:06d}.npz"), identity_sha256=np.array(ident_sha),
                          chunk_index=np.array(c), **{k: results[k][lo:hi] for k in names})

        _processes.shared(write, "sweep")  # a failed write (disk full) stops every process
        done += sum(bounds(c)[1] - bounds(c)[0] for c in part)
        bar.update(done)
    bar.close()
    if n_proc > 1 and stored.any():  # the stored chunks, read by process 0, on every process
        table = _processes.broadcast_bits(np.stack([results[k] for k in names], axis=1).astype(np.float64))
        for c in np.flatnonzero(stored):
            unpack(table[bounds(c)[0]:], c)
    wall = time.perf_counter() - t0

    metrics = {k: v.reshape(shape) for k, v in results.items()}
    cf = _closed_form_grid(params, axes, shape)
    units = {**{k: UNITS[k] for k in axes}, **METRIC_UNITS}
    info = dict(
        identity, n_combinations=total, n_chunks=n_chunks, devices=[str(d) for d in devices], processes=n_proc,
        dt_bound=bound, wall_s=wall, computed=computed, jax=jax.__version__, commit=code["commit"],
    )
    res = SweepResult(dict(axes), metrics, cf, units, info)
    if out is not None and lead:
        res.save(os.path.join(out, "result.npz"))
    return res


def _read_chunk(path: str, ident_sha: str, n: int, index: int) -> dict:
    """A stored chunk, checked: written by this sweep, every metric, the right length."""
    why = None
    try:
        with open(path, "rb") as fh, np.load(fh) as z:
            if "identity_sha256" not in z.files or str(z["identity_sha256"]) != ident_sha:
                why = "it was written by another sweep"
            elif "chunk_index" not in z.files or int(z["chunk_index"]) != index:
                why = f"it holds chunk {int(z['chunk_index']) if 'chunk_index' in z.files else '?'}, not chunk {index}"
            else:
                out = {k: np.asarray(z[k]) for k in METRIC_UNITS if k in z.files}
                if len(out) != len(METRIC_UNITS) or any(v.shape != (n,) for v in out.values()):
                    why = f"it does not hold the {n} results of every metric"
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as e:
        why = f"it cannot be read ({type(e).__name__}: {e})"
    if why:
        raise ValueError(f"chunk file {path} is damaged or foreign: {why}. Delete it (it is recomputed), "
                         "or rerun with force=True (--force) to recompute the sweep.")
    return out


_COMPILED: dict = {}


def _key_spec(key) -> tuple:
    """A key as ``(implementation, data)`` of plain values: hashable (the compiled program's
    cache key) and stored in the sweep's manifest."""
    impl, data = _sampled.key_parts(key)
    return impl, tuple(int(v) for v in data)


def _tiling(chunk: int, n_dev: int, tile: int = TILE) -> tuple[int, int]:
    """``(batch, tile)``: a compiled batch of ``n_dev`` equal shares, each a whole number of
    tiles of a multiple of ``LANES`` combinations."""
    share = LANES * math.ceil(chunk / (n_dev * LANES))
    tile = min(tile, share)
    share = tile * math.ceil(share / tile)
    return n_dev * share, tile


def _compiled_metrics(params: Params, swept: tuple, devices: tuple, tile: int, **static):
    """``jit`` of the metrics of a batch of swept columns, with every fixed field baked in
    as a constant. XLA folds constants through the step (measured here: the reduced
    model's scan runs 2.9x, the full model's 1.7x faster than with the fixed fields as
    runtime scalars), so a sweep compiles once per set of fixed values and reuses it.

    Each device takes an equal share of the batch (``shard_map``, no communication) and
    runs it as ``lax.map`` over tiles of ``tile`` combinations, each a ``vmap`` of
    ``rollout_metrics``."""
    fixed = tuple((k, float(getattr(params, k))) for k in ARRAY_FIELDS if k not in swept)
    key = (params.profile, fixed, swept, devices, tile, str(jnp.result_type(float)), tuple(sorted(static.items())))
    if key not in _COMPILED:
        consts = {k: getattr(params, k) for k in ARRAY_FIELDS if k not in swept}

        kw = dict(static)
        if kw.get("counts") is not None:
            kw["counts"] = jnp.array(kw["counts"], jnp.int32)
        if kw.get("key") is not None:
            impl, data = kw["key"]
            kw["key"] = jax.random.wrap_key_data(jnp.array(data, jnp.uint32), impl=impl)

        def one(cols):
            p = _unflatten(params.profile, [cols[k] if k in cols else consts[k] for k in ARRAY_FIELDS])
            return rollout_metrics(p, **kw)

        def local(cols):
            n = next(iter(cols.values())).shape[0]
            tiles = {k: v.reshape(n // tile, tile) for k, v in cols.items()}
            out = jax.lax.map(jax.vmap(one), tiles)
            return {k: v.reshape(n) for k, v in out.items()}

        if len(devices) > 1:
            mesh = jax.sharding.Mesh(np.array(devices), ("batch",))
            spec = jax.sharding.PartitionSpec("batch")
            # no collectives inside; check_vma=False lets the scan carry mix per-device and
            # replicated values (the tangential loop stays unbatched)
            local = jax.shard_map(local, mesh=mesh, in_specs=spec, out_specs=spec, check_vma=False)
        if len(_COMPILED) >= 8:
            _COMPILED.pop(next(iter(_COMPILED)))
        # compiled once per argument layout with the options chosen for this model, dtype and platform
        chosen = (static["model"], jnp.result_type(float), devices[0].platform)
        _COMPILED[key] = _compile.jit(local, options=lambda: _compiler_options(*chosen))
    return _COMPILED[key]


def _compiler_options(model: str, dtype, platform: str | None = None) -> dict:
    """XLA options for a sweep's program: ``cfc_jax.compiler_options(model, dtype, platform)``
    (512-bit vectors on AVX-512 CPUs; the loop emitters for the reduced model in float64,
    1.3x faster through ``sweep`` on the machine of BENCHMARKS.md, "The sweep's program: XLA's
    emitters")."""
    return compiler_options(model, dtype, platform)


def _closed_form_grid(params: Params, axes: dict, shape: tuple) -> dict:
    mesh = np.meshgrid(*axes.values(), indexing="ij")
    leaves = [jnp.asarray(mesh[list(axes).index(k)]) if k in axes else getattr(params, k) for k in ARRAY_FIELDS]
    p = _unflatten(params.profile, leaves)
    ss = steady_state(p)
    out = dict(
        xi_ss=ss.xi, F_err_ss=ss.F_err, F_en_ss=ss.F_en, tau=ss.tau, in_contact=ss.in_contact,
        xi_dot_max=peak_rate(p),
    )
    return {k: np.broadcast_to(np.asarray(v), shape).copy() for k, v in out.items()}


def _check_out_folder(out) -> None:
    out = os.fspath(out)
    check_folder(out, f"out={out!r}")
    chunks = os.path.join(out, "chunks")
    if os.path.exists(chunks) and not os.path.isdir(chunks):
        raise ValueError(f"{chunks} is a file; out={out!r} is not a cfc_jax sweep folder.")


def _open_store(out: str, identity: dict, n_chunks: int, total: int, code: dict, force: bool) -> str:
    os.makedirs(out, exist_ok=True)
    manifest = os.path.join(out, "manifest.json")
    chunk_dir = os.path.join(out, "chunks")
    if force:
        for name in (os.listdir(chunk_dir) if os.path.isdir(chunk_dir) else []):
            if name.endswith(".npz"):
                os.unlink(os.path.join(chunk_dir, name))
        for name in ("manifest.json", "result.npz"):
            if os.path.exists(os.path.join(out, name)):
                os.unlink(os.path.join(out, name))
    if os.path.exists(manifest):
        try:
            with open(manifest, encoding="utf-8") as f:
                old = json.load(f)
            old_id = old["identity"]
            if not isinstance(old_id, dict):
                raise TypeError("identity is not a table")
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise ValueError(f"{manifest} is damaged or not a cfc_jax sweep manifest ({type(e).__name__}: {e}); "
                             "use another folder, or force=True (--force) to start over.") from None
        if old_id != identity:
            keys = sorted(k for k in set(old_id) | set(identity) if old_id.get(k) != identity.get(k))
            detail = []
            for k in keys:
                if k in ("grid", "fixed", "code"):
                    a, b = old_id.get(k, {}), identity.get(k, {})
                    names = sorted(n for n in set(a) | set(b) if a.get(n) != b.get(n))
                    detail.append(f"{k} ({', '.join(names)})")
                else:
                    detail.append(f"{k} ({old_id.get(k)!r} there, {identity.get(k)!r} now)")
            hint = ""
            if "xla_loop_kernels" in keys:
                how = ("on (cfc_jax.use_loop_kernels() before any JAX work)" if old_id.get("xla_loop_kernels")
                       else "off (CFC_JAX_LOOP_KERNELS=0 in the environment)")
                hint = f" To resume it, compile as it was: loop kernels {how}."
            raise ValueError(
                f"{out} holds a different sweep: it differs in {'; '.join(detail)}.{hint} "
                "Use another folder, or force=True (--force) to start over."
            )
    else:
        write_json(manifest, {"identity": identity, "n_chunks": n_chunks, "n_combinations": total,
                              "metrics": METRIC_UNITS, "closed_form": CLOSED_FORM_UNITS,
                              "provenance": code}, indent=1)
    os.makedirs(chunk_dir, exist_ok=True)
    return chunk_dir


def use_host_devices(n: int) -> None:
    """Split this machine's CPU into ``n`` JAX devices (``jax_num_cpu_devices``), so a
    sweep's batch is sharded over ``n`` cores, and compile loops as single kernels
    (``cfc_jax.use_loop_kernels``). Must run before any JAX computation."""
    from jax._src import xla_bridge

    _compile.use_loop_kernels()

    if xla_bridge.backends_are_initialized():
        if len(jax.devices("cpu")) == n:
            return
        raise RuntimeError(
            f"use_host_devices({n}) must come before any JAX computation; JAX already runs with "
            f"{len(jax.devices('cpu'))} CPU device(s)."
        )
    jax.config.update("jax_num_cpu_devices", int(n))
