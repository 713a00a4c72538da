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
import json
import math
import os
import sys
import tempfile
import time
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import _closed_loop
from ._closed_form import peak_rate, steady_state
from ._environment import in_defect
from ._params import ARRAY_FIELDS, UNITS, Params, _unflatten, suggest
from ._rollout import DEFAULT_DT, _nice_floor, integrate, signals
from ._stability import max_stable_dt

FORMAT = "cfc_jax.sweep/1"

METRIC_UNITS = {
    "xi_ss": "m",
    "F_err_ss": "N",
    "F_en_ss": "N",
    "xi_max": "m",
    "xi_dot_max": "m/s",
    "F_err_rms": "N",
    "contact_lost": "-",
    "settling_time": "s",
    "diverged": "bool",
    "t_diverged": "s",
}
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


class _Acc(NamedTuple):
    n_def: Any  # steps in the defect
    n_free: Any  # of which out of contact
    sum_F2: Any  # sum of F_err^2 over them [N^2]
    xi_ext: Any  # xi of largest magnitude in the defect [m]
    xi_dot_max: Any  # largest |xi'| in the defect [m/s]
    t_enter: Any  # first time in the defect [s]


def _acc_init(p, sig):
    z = jnp.zeros_like(sig["xi"])
    return _Acc(z, z, z, z, z, z + jnp.inf)


def _acc_update(p, t, sig, acc: _Acc) -> _Acc:
    m = in_defect(p, sig["c_tau"])
    mf = m.astype(acc.n_def.dtype)
    xi = sig["xi"]
    return _Acc(
        n_def=acc.n_def + mf,
        n_free=acc.n_free + mf * (~sig["in_contact"]).astype(mf.dtype),
        sum_F2=acc.sum_F2 + mf * sig["F_err"] ** 2,
        xi_ext=jnp.where(m & (jnp.abs(xi) > jnp.abs(acc.xi_ext)), xi, acc.xi_ext),
        xi_dot_max=jnp.maximum(acc.xi_dot_max, mf * jnp.abs(sig["xi_dot"])),
        t_enter=jnp.where(m & jnp.isinf(acc.t_enter), t, acc.t_enter),
    )


def rollout_metrics(p: Params, *, model: str, integrator: str, dt: float, n_seg: int, save_every: int) -> dict:
    """Metrics of one run (unbatched; ``sweep`` vmaps it). See ``sweep`` for their meaning."""
    ts, xs, bad, t_bad, acc = integrate(
        p, model=model, integrator=integrator, dt=dt, n_seg=n_seg, save_every=save_every,
        monitor=(_acc_init, _acc_update),
    )
    sig = signals(p, model, ts, xs)
    xi = sig["xi"]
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

    return dict(
        xi_ss=ok(xi_end),
        F_err_ss=ok(sig["F_err"][-1]),
        F_en_ss=ok(sig["F_en"][-1]),
        xi_max=ok_def(acc.xi_ext),
        xi_dot_max=ok_def(acc.xi_dot_max),
        F_err_rms=ok_def(jnp.sqrt(acc.sum_F2 / n_def)),
        contact_lost=ok_def(acc.n_free / n_def),
        settling_time=ok_def(t_settle),
        diverged=bad,
        t_diverged=t_bad,
    )


@dataclasses.dataclass(frozen=True)
class SweepResult:
    """Metrics over a grid. ``coords``: the grid axes in the order given; every metric is
    an array of shape ``shape = tuple(len(v) for v in coords.values())``.

    Simulated (in the defect, see ``sweep``): ``xi_ss, F_err_ss, F_en_ss, xi_max,
    xi_dot_max, F_err_rms, contact_lost, settling_time, diverged, t_diverged``;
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

    def save(self, path: str) -> None:
        """One self-describing ``.npz``: coordinates, metrics, closed forms, units, info."""
        arrays = {f"coord:{k}": v for k, v in self.coords.items()}
        arrays.update({f"metric:{k}": v for k, v in self.metrics.items()})
        arrays.update({f"closed_form:{k}": v for k, v in self.closed_form.items()})
        meta = json.dumps({"format": FORMAT, "units": self.units, "info": self.info, "order": list(self.coords)})
        _atomic_savez(path, meta=np.array(meta), **arrays)

    @staticmethod
    def load(path: str) -> SweepResult:
        with np.load(path) as z:
            meta = json.loads(str(z["meta"]))
            coords = {k: z[f"coord:{k}"] for k in meta["order"]}
            metrics = {k[7:]: z[k] for k in z.files if k.startswith("metric:")}
            cf = {k[12:]: z[k] for k in z.files if k.startswith("closed_form:")}
        return SweepResult(coords, metrics, cf, meta["units"], meta["info"])


def _atomic_savez(path: str, **arrays) -> None:
    # write beside the target, then rename: a reader never sees half a file
    d = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(dir=d, suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            np.savez(f, **arrays)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def _atomic_write_text(path: str, text: str) -> None:
    d = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(dir=d, suffix=".tmp")
    with os.fdopen(fd, "w") as f:
        f.write(text)
    os.replace(tmp, path)


class _Progress:
    """Combinations done, rate and time left on one line of stderr (only on a terminal)."""

    def __init__(self, total: int, enabled: bool | None):
        self.total = total
        self.enabled = sys.stderr.isatty() if enabled is None else enabled
        self.t0 = time.perf_counter()
        self.done0 = None

    def update(self, done: int, skipped: bool = False):
        if self.done0 is None or skipped:
            self.done0, self.t0 = done, time.perf_counter()
        if not self.enabled:
            return
        el = time.perf_counter() - self.t0
        rate = (done - self.done0) / el if el > 0 and done > self.done0 else float("nan")
        left = (self.total - done) / rate if rate == rate and rate > 0 else float("nan")
        eta = "--:--" if left != left else f"{int(left // 60):d}:{int(left % 60):02d}"
        pct = 100.0 * done / self.total
        rs = "" if rate != rate else f"{rate:,.0f} comb/s"
        sys.stderr.write(f"\rsweep {done:,}/{self.total:,} combinations ({pct:5.1f} %)  {rs}  ETA {eta}   ")
        if done >= self.total:
            sys.stderr.write("\n")
        sys.stderr.flush()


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
        params.replace(**{name: v})  # validates every value, naming the field
        axes[name] = v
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


def _sweep_dt(params, axes, model, integrator, t_final, dt, n_check=64):
    """A step stable for every combination (linear bound), unless ``dt`` is given.

    The bound is evaluated on up to ``n_check`` combinations: every corner of the grid
    and a spread of interior points (the bound is not monotone in every field). Runs
    that still diverge are reported by ``diverged``."""
    if dt is not None:
        return float(dt), None
    names = list(axes)
    corners = np.array(np.meshgrid(*[[0, len(axes[n]) - 1] for n in names], indexing="ij")).reshape(len(names), -1).T
    rng = np.random.default_rng(0)
    shape = [len(axes[n]) for n in names]
    extra = np.stack([rng.integers(0, s, size=max(0, n_check - len(corners))) for s in shape], axis=1)
    bound = np.inf
    for idx in np.concatenate([corners, extra]):
        p = params.replace(**{n: float(axes[n][i]) for n, i in zip(names, idx)})
        bound = min(bound, max_stable_dt(p, model, integrator, t_final)[0])
    return min(DEFAULT_DT[model], _nice_floor(0.5 * bound)), bound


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
) -> SweepResult:
    """Simulate every combination of ``grid`` and reduce each run to design metrics.

    Args:
      params: fixed values of every field not in ``grid`` (unbatched).
      grid: ``{field: 1-D values}`` for any ``Params`` array fields (e.g. ``k_k, k_c,
        h, k_e``); the result has one axis per entry, in this order.
      model, t_final, integrator: as in ``simulate``.
      dt: step [s]; ``None`` picks one inside the linear stability bound of the grid.
      chunk_size: combinations per compiled batch (default ``min(N, 8192)``), rounded
        up to a multiple of the device count; the last chunk is padded, so every chunk
        runs the same compiled program.
      devices: devices to shard each chunk over (default ``jax.local_devices()``). On a
        CPU, ``cfc_jax.use_host_devices(n)`` before any JAX work makes ``n`` of them.
      out: folder for a resumable sweep: ``manifest.json`` (grid, units, fixed
        parameters), ``chunks/NNNNNN.npz`` written atomically, and ``result.npz`` at
        the end. Rerunning the same call skips finished chunks; a different grid or
        different fixed parameters for the same folder raise ``ValueError``.
      n_save: states kept per run for the settling time (its resolution is
        ``t_final / n_save``); peaks, RMS and contact fractions use every step.
      progress: progress line on stderr (default: only on a terminal).

    Metrics, in the defect (``cfc_jax._environment.in_defect``) unless named steady:
      ``xi_ss, F_err_ss, F_en_ss``: values at ``t_final`` (pick a horizon where the
      tool rests in the defect, as the default path does from 7 s on); ``xi_max``:
      ``xi`` of largest magnitude; ``xi_dot_max``: largest ``|xi'|`` (what eq 55 bounds);
      ``F_err_rms``; ``contact_lost``: fraction of the defect passage out of contact;
      ``settling_time``: from entering the defect until ``xi`` stays within 2 % of its
      change; ``diverged`` and ``t_diverged``. Metrics of diverged runs are NaN.
    """
    if model not in _closed_loop.MODELS:
        raise ValueError(f"model must be one of {tuple(_closed_loop.MODELS)}, got {model!r}.")
    axes = _grid_axes(params, grid)
    fixed = _fixed(params, axes)
    t_final = float(t_final)
    dt, bound = _sweep_dt(params, axes, model, integrator, t_final, dt)
    n_steps = max(1, int(round(t_final / dt)))
    save_every = max(1, n_steps // int(n_save))
    n_seg = max(1, math.ceil(n_steps / save_every))
    shape = tuple(len(v) for v in axes.values())
    total = int(np.prod(shape))
    devices = list(jax.local_devices()) if devices is None else list(devices)
    n_dev = len(devices)
    chunk = min(total, 8192) if chunk_size is None else int(chunk_size)
    if chunk < 1:
        raise ValueError(f"chunk_size must be >= 1, got {chunk_size}.")
    # Every chunk is padded to a multiple of LANES per device: XLA's CPU code then runs
    # each sample through the same vector instructions whatever the chunk size (a scalar
    # remainder loop rounds differently), so chunked and unchunked sweeps agree bit for bit.
    chunk = n_dev * LANES * math.ceil(chunk / (n_dev * LANES))
    n_chunks = math.ceil(total / chunk)
    dtype = str(jnp.result_type(float))

    identity = dict(
        format=FORMAT, model=model, integrator=integrator, t_final=t_final, dt=dt, n_seg=n_seg,
        save_every=save_every, chunk_size=chunk, dtype=dtype, profile=params.profile,
        grid={k: {"values": v.tolist(), "unit": UNITS[k]} for k, v in axes.items()},
        fixed={k: {"value": v, "unit": UNITS[k]} for k, v in fixed.items()},
    )
    chunk_dir = None
    if out is not None:
        chunk_dir = _open_store(out, identity, n_chunks, total)

    # flat combination table, then one compiled program for all chunks
    mesh_idx = np.indices(shape).reshape(len(shape), -1)
    columns_all = {k: axes[k][mesh_idx[i]] for i, k in enumerate(axes)}
    batched_fn = _compiled_metrics(params, tuple(axes), model=model, integrator=integrator, dt=dt, n_seg=n_seg,
                                   save_every=save_every)
    sharding = None
    if n_dev > 1:
        mesh = jax.sharding.Mesh(np.array(devices), ("batch",))
        sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("batch"))

    results = {k: np.empty(total, dtype=bool if k == "diverged" else float) for k in METRIC_UNITS}
    bar = _Progress(total, progress)
    t0 = time.perf_counter()
    computed = 0
    for c in range(n_chunks):
        lo, hi = c * chunk, min(total, (c + 1) * chunk)
        path = None if chunk_dir is None else os.path.join(chunk_dir, f"{c:06d}.npz")
        if path is not None and os.path.exists(path):
            with np.load(path) as z:
                for k in METRIC_UNITS:
                    results[k][lo:hi] = z[k]
            bar.update(hi, skipped=True)
            continue
        idx = np.arange(lo, lo + chunk).clip(max=total - 1)  # pad with the last combination
        cols = {k: jnp.asarray(v[idx], dtype=dtype) for k, v in columns_all.items()}
        if sharding is not None:
            cols = {k: jax.device_put(v, sharding) for k, v in cols.items()}
        m = jax.device_get(jax.block_until_ready(batched_fn(cols)))
        for k in METRIC_UNITS:
            results[k][lo:hi] = np.asarray(m[k])[: hi - lo]
        if path is not None:
            _atomic_savez(path, **{k: results[k][lo:hi] for k in METRIC_UNITS})
        computed += hi - lo
        bar.update(hi)
    wall = time.perf_counter() - t0

    metrics = {k: v.reshape(shape) for k, v in results.items()}
    cf = _closed_form_grid(params, axes, shape)
    units = {**{k: UNITS[k] for k in axes}, **METRIC_UNITS}
    info = dict(
        identity, n_combinations=total, n_chunks=n_chunks, devices=[str(d) for d in devices],
        dt_bound=bound, wall_s=wall, computed=computed, jax=jax.__version__,
    )
    res = SweepResult(dict(axes), metrics, cf, units, info)
    if out is not None:
        res.save(os.path.join(out, "result.npz"))
    return res


_COMPILED: dict = {}


def _compiled_metrics(params: Params, swept: tuple, **static):
    """``jit(vmap(rollout_metrics))`` over the swept columns, with every fixed field baked
    in as a constant. XLA folds constants through the step (measured here: the reduced
    model's scan runs 2.9x, the full model's 1.7x faster than with the fixed fields as
    runtime scalars), so a sweep compiles once per set of fixed values and reuses it."""
    fixed = tuple((k, float(getattr(params, k))) for k in ARRAY_FIELDS if k not in swept)
    key = (params.profile, fixed, swept, tuple(sorted(static.items())))
    if key not in _COMPILED:
        consts = {k: getattr(params, k) for k in ARRAY_FIELDS if k not in swept}

        def one(cols):
            p = _unflatten(params.profile, [cols[k] if k in cols else consts[k] for k in ARRAY_FIELDS])
            return rollout_metrics(p, **static)

        if len(_COMPILED) >= 8:
            _COMPILED.pop(next(iter(_COMPILED)))
        _COMPILED[key] = jax.jit(jax.vmap(one))
    return _COMPILED[key]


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


def _open_store(out: str, identity: dict, n_chunks: int, total: int) -> str:
    os.makedirs(out, exist_ok=True)
    manifest = os.path.join(out, "manifest.json")
    if os.path.exists(manifest):
        with open(manifest) as f:
            try:
                old = json.load(f)
            except json.JSONDecodeError as e:
                raise ValueError(f"{manifest} is not valid JSON ({e}); not a cfc_jax sweep folder?") from None
        old_id = old.get("identity", {})
        if old_id != identity:
            keys = sorted(k for k in set(old_id) | set(identity) if old_id.get(k) != identity.get(k))
            detail = []
            for k in keys:
                if k in ("grid", "fixed"):
                    a, b = old_id.get(k, {}), identity.get(k, {})
                    names = sorted(n for n in set(a) | set(b) if a.get(n) != b.get(n))
                    detail.append(f"{k} ({', '.join(names)})")
                else:
                    detail.append(f"{k} ({old_id.get(k)!r} there, {identity.get(k)!r} now)")
            raise ValueError(
                f"{out} holds a different sweep: it differs in {'; '.join(detail)}. "
                "Use another folder, or delete this one to start over."
            )
    else:
        _atomic_write_text(
            manifest,
            json.dumps({"identity": identity, "n_chunks": n_chunks, "n_combinations": total,
                        "metrics": METRIC_UNITS, "closed_form": CLOSED_FORM_UNITS}, indent=1),
        )
    chunk_dir = os.path.join(out, "chunks")
    os.makedirs(chunk_dir, exist_ok=True)
    return chunk_dir


def use_host_devices(n: int) -> None:
    """Split this machine's CPU into ``n`` JAX devices (``jax_num_cpu_devices``), so a
    sweep's batch is sharded over ``n`` cores. Must run before any JAX computation."""
    from jax._src import xla_bridge

    if xla_bridge.backends_are_initialized():
        if len(jax.devices("cpu")) == n:
            return
        raise RuntimeError(
            f"use_host_devices({n}) must come before any JAX computation; JAX already runs with "
            f"{len(jax.devices('cpu'))} CPU device(s)."
        )
    jax.config.update("jax_num_cpu_devices", int(n))
