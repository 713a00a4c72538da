"""Parameter surfaces in one pass: ``sweep`` over a grid of any ``Params`` fields.

One batched ``Params`` pytree (only the swept fields batched, as brax's domain
randomization batches only some fields), one ``jit(vmap(rollout_metrics))`` per chunk, the
chunk's batch axis sharded over the local devices. The driver is plan, run, collect:
``plan_sweep`` validates everything and fixes the step, the chunks and the sweep's identity
(the command line calls it before it writes anything); ``sweep`` then opens the store,
computes the missing chunks round by round (one chunk per process and round) and collects
the metrics and their closed-form twins into a ``SweepResult``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from . import _board, _closed_loop, _compile, _processes, _store
from ._board import Board, Sampling
from ._checks import InputError, check_choice, check_memory, flag, real_array, seconds, whole_number
from ._closed_form import CLOSED_FORM_UNITS, peak_rate, sharp_edge, twin
from ._compile import compiler_options
from ._integrators import INTEGRATORS
from ._io import Progress, code_version
from ._metrics import BOOL_METRICS, METRIC_UNITS, rollout_metrics
from ._params import ARRAY_FIELDS, UNITS, Params, check_values, from_leaves, suggest, with_fields
from ._planning import (
    MAX_STEPS,
    REDUCED_LEAVES_OUT,
    auto_dt,
    check_scale,
    contact_step,
    edge_step,
    plan_steps,
    warn_contact_overshoot,
    warn_reduced_limits,
    warn_unresolved_edge,
)
from ._stability import max_stable_dts
from ._workspace import check_workspace

# Work a sweep may take before it is refused: sample-steps (about a day at the
# reduced model's ~1e8 sample-steps/s on two cores; the full model is ~10x slower).
MAX_SAMPLE_STEPS = 1e13
# Combinations per vector lane group: stored chunks and each device's share are multiples of it.
LANES = 16
# Combinations per tile: each device runs its share of a chunk as a loop over tiles, each
# tile's whole scan at once, so that the tile's states and accumulators stay in the core's
# cache (the reduced sweep at 65536 combinations, ``benchmarks/sweep_speed.py``).
TILE = 2048
# Combinations per chunk when ``chunk_size`` is not given.
DEFAULT_CHUNK = 8192


@dataclasses.dataclass(frozen=True)
class SweepResult:
    """Metrics over a grid. ``coords``: the grid axes in the order given; every metric is
    an array of shape ``shape = tuple(len(v) for v in coords.values())``.

    Simulated (in the defect, see ``sweep``): ``xi_ss, F_err_ss, F_en_ss, xi_max,
    xi_dot_max, F_err_rms, contact_lost, settling_time, settled, diverged, t_diverged``;
    ``closed_form``: the closed-form twins of what each run ends in (``twin``: the surface
    under the tool at the end, the stiffness estimate and, in the full model, the arm model
    error) and ``peak_rate`` (``xi_ss, F_err_ss, F_en_ss, tau, in_contact, xi_dot_max``), with
    ``at_rest`` and ``exact`` (``twin``'s): where either is false (the surface still moves under
    the tool at the end, no finite steady state, a loop unstable along the path, or smooth contact) the
    steady twins are NaN, and
    ``xi_dot_max``'s is NaN but for a ``step`` in exact contact whose edge the path crosses fast
    against the loop (``sharp_edge``: the paper's values are not such a case). ``units`` maps every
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
        _store.save_result(path, self.coords, self.metrics, self.closed_form, self.units, self.info)

    @staticmethod
    def load(path: str) -> SweepResult:
        """The result a ``save`` (or a sweep's ``out``) wrote."""
        return SweepResult(*_store.load_result(path))


def _grid_axes(params: Params, grid: dict) -> dict:
    if not isinstance(grid, dict):
        raise InputError(f"grid must be a dict of field name -> 1-D array of values, got {type(grid).__name__}.")
    if not grid:
        raise InputError("grid is empty: give at least one field name -> 1-D array of values.")
    axes = {}
    for name, values in grid.items():
        if name not in ARRAY_FIELDS:
            raise InputError(f"grid names an unknown or non-sweepable field {name!r}." + suggest(name, ARRAY_FIELDS))
        v = real_array(f"grid axis {name!r}", values)
        if v.ndim != 1 or v.size == 0:
            raise InputError(f"grid axis {name!r} must be a non-empty 1-D array, got shape {v.shape}.")
        check_values(params, **{name: v})  # every value, as params.replace would, naming the field
        axes[name] = v
    arm = [n for n in ("a1", "a2", "a3") if n in axes]
    if len(arm) > 1:  # the inertia's joint rule (a1 a3 > a2^2) over every combination of its axes
        check_values(params, **dict(zip(arm, np.meshgrid(*[axes[n] for n in arm], indexing="ij"))))
    # and what Params checks in the working precision (a value that overflows it, a positive one
    # it flushes to 0, k_FP k_e beyond its range): each axis whole, then its largest values
    # together (w_f = 1e-320 ran as 0, k_FP = 1e306 as NaN)
    for name, v in axes.items():
        params.replace(**{name: v})
    params.replace(**{name: v[np.argmax(np.abs(v))] for name, v in axes.items()})
    return axes


def _fixed(params: Params, axes: dict) -> dict:
    out = {}
    for k in ARRAY_FIELDS:
        if k not in axes:
            v = np.asarray(getattr(params, k))
            if v.ndim != 0:
                raise InputError(f"params.{k} is batched (shape {v.shape}); sweep over it with grid= instead.")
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
        # values validated by _grid_axes already: no Params construction per combination
        vals = dict(base, **{n: np.asarray(axes[n][i]) for n, i in zip(names, idx)})
        ps.append(from_leaves(params.profile, [vals[k] for k in ARRAY_FIELDS]))
        check_scale(ps[-1], model)
        if model == "full":
            check_workspace(ps[-1], t_final)
    bounds = max_stable_dts(ps, model, integrator, t_final, sampled)  # one bisection for all
    at = int(np.argmin(bounds))
    bound, worst = float(bounds[at]), {n: float(axes[n][i]) for n, i in zip(names, picks[at])}
    edge, why = edge_step(ps, t_final)
    onset, onset_why = contact_step(ps, model)
    if dt is None:
        return auto_dt(model, bound, min(edge, onset)), bound
    if check and dt > bound:
        at = ", ".join(f"{k}={v:.4g}" for k, v in worst.items())
        raise InputError(f"dt={dt:g} s exceeds the {integrator} stability bound dt_max={bound:.4g} s at {at}; "
                         f"use dt <= {bound:.3g}, dt=None to pick one, or check_stability=False to flag "
                         "the unstable combinations as diverged instead.")
    if check:  # (check_stability=False: the user knows the step is coarse for some combinations)
        warn_unresolved_edge(dt, edge, why, stacklevel=4)
        warn_contact_overshoot(dt, onset, onset_why, stacklevel=4)
    return dt, bound


@dataclasses.dataclass(frozen=True)
class SweepPlan:
    """A sweep, validated and planned: what ``plan_sweep`` returns and ``sweep`` runs.

    ``axes``: the grid ``{field: (n,) values}``; ``shape``, ``total``: the grid's shape and
    size; ``dt`` [s] (``bound``: the linear stability bound over the grid), ``n_seg`` saved
    samples of ``save_every`` steps; ``sampling``: the board's plan (``None``: continuous);
    ``devices``; ``chunk`` combinations per stored chunk, ``batch`` per compiled call (padded
    to ``LANES`` per device), ``tile`` per vectorized scan; ``identity``: what a store is
    keyed on (``identity_sha256`` its hash)."""

    params: Params
    axes: dict
    model: str
    integrator: str
    t_final: float
    dt: float
    bound: float
    n_seg: int
    save_every: int
    sampling: Sampling | None
    key: Any
    devices: tuple
    chunk: int
    batch: int
    tile: int
    identity: dict
    code: dict

    @property
    def shape(self) -> tuple:
        return tuple(len(v) for v in self.axes.values())

    @property
    def total(self) -> int:
        return int(np.prod(self.shape))

    @property
    def n_chunks(self) -> int:
        return math.ceil(self.total / self.chunk)

    @property
    def identity_text(self) -> str:
        return json.dumps(self.identity, sort_keys=True)

    @property
    def identity_sha256(self) -> str:
        return hashlib.sha256(self.identity_text.encode()).hexdigest()

    def chunk_range(self, c: int) -> tuple[int, int]:
        """``(lo, hi)``: the combinations of chunk ``c`` in the flattened grid."""
        return c * self.chunk, min(self.total, (c + 1) * self.chunk)

    def program_settings(self) -> dict:
        """The board's settings for the compiled program (plain, hashable values)."""
        s = self.sampling
        if s is None:
            return {}
        return dict(sampling=s.static(), counts=(s.n_control, s.n_sensor),
                    key=_key_spec(self.key) if s.noisy else None)


def _check_work(t_final: float, dt: float, total: int) -> None:
    if t_final / dt > MAX_STEPS or total * t_final / dt > MAX_SAMPLE_STEPS:
        raise InputError(
            f"this sweep would take {t_final / dt:.3g} steps (dt={dt:.3g} s) x {total:,} combinations = "
            f"{total * t_final / dt:.3g} sample-steps, more than the {MAX_SAMPLE_STEPS:.0e} allowed (about a day "
            "on two cores); narrow the grid (a stiff corner forces a small dt), or give a larger dt."
        )


def _chunking(chunk_size, total: int, n_dev: int) -> tuple[int, int, int]:
    """``(chunk, batch, tile)``. The stored chunks are multiples of ``LANES`` combinations,
    whatever the device count; each compiled batch is padded further to ``LANES`` per device.
    XLA's CPU code then runs each sample through the same vector instructions whatever the
    chunk size (a scalar remainder loop rounds differently), so chunked, unchunked and
    resumed sweeps on any number of devices agree bit for bit."""
    chunk = min(total, DEFAULT_CHUNK if chunk_size is None else
                whole_number("chunk_size", chunk_size, 1, integral_floats=True))  # (no chunk beyond the grid)
    chunk = LANES * math.ceil(chunk / LANES)
    batch, tile = _tiling(chunk, n_dev)
    return chunk, batch, tile


def _identity(params: Params, axes: dict, fixed: dict, model, integrator, t_final, dt, n_seg, save_every, chunk,
              sampling, key, code) -> dict:
    """What a store is keyed on: a rerun with the same identity resumes it. Returned as its own
    JSON round trip (tuples as lists, keys as strings), so that it equals what a manifest reads back."""
    ident = dict(
        format=_store.FORMAT, model=model, integrator=integrator, t_final=t_final, dt=dt, n_seg=n_seg,
        save_every=save_every, chunk_size=chunk, dtype=str(jnp.result_type(float)), profile=params.profile,
        board=None if sampling is None else dict(control_steps=sampling.n_control, sensor_steps=sampling.n_sensor,
                                                 delay=sampling.delay,
                                                 key=_key_spec(key) if sampling.noisy else None),
        grid={k: {"values": v.tolist(), "unit": UNITS[k]} for k, v in axes.items()},
        # (the text a store is keyed on sorts the keys: the axes' order is kept here)
        axis_order=list(axes),
        fixed={k: {"value": v, "unit": UNITS[k]} for k, v in fixed.items()},
        code={"version": code["version"], "source_sha256": code["source_sha256"], "jax": code["jax"],
              "jaxlib": code["jaxlib"]},
        # compiled as loop kernels or not: the full model's results differ at round-off
        # between the two, so a store's chunks all come from one (use_loop_kernels)
        xla_loop_kernels=_compile.loop_kernels(),
    )
    return json.loads(json.dumps(ident))


def _check_devices(devices) -> tuple:
    if devices is None:
        return tuple(jax.local_devices())
    if isinstance(devices, (str, bytes, jax.Device)) or not hasattr(devices, "__iter__"):
        raise InputError(f"devices must be a sequence of jax devices (e.g. jax.local_devices()) or None, got {devices!r}.")
    devices = tuple(devices)
    if not devices or not all(isinstance(d, jax.Device) for d in devices) or len(set(devices)) != len(devices):
        raise InputError(f"devices must be a non-empty sequence of distinct jax devices (e.g. jax.local_devices()), "
                         f"got {devices!r}.")
    return devices


def plan_sweep(params: Params, grid: dict, model: str = "reduced", t_final: float = 10.0, dt: float | None = None,
               chunk_size: int | None = None, devices=None, integrator: str = "rk4", n_save: int = 500,
               check_stability: bool = True, board: Board | None = None, key=None) -> SweepPlan:
    """Validate a sweep's arguments (those of ``sweep``) and plan it, computing nothing: every
    refusal ``sweep`` would make before its first chunk, as an ``InputError``."""
    check_choice("model", model, _closed_loop.MODELS)
    check_choice("integrator", integrator, INTEGRATORS)
    check_stability = flag("check_stability", check_stability)
    n_save = whole_number("n_save", n_save, 1, integral_floats=True)
    board = _board.as_board(board)
    dt = None if dt is None else seconds("dt", dt, " or None")
    t_final = seconds("t_final", t_final)
    axes = _grid_axes(params, grid)
    fixed = _fixed(params, axes)
    warn_reduced_limits(with_fields(params, **{k: v for k, v in axes.items() if k in REDUCED_LEAVES_OUT}), model)
    total = int(np.prod([len(v) for v in axes.values()]))
    dt, bound = _sweep_dt(params, axes, model, integrator, t_final, dt, check_stability,
                          sampled=_board.asks_for_board(model, board))
    _check_work(t_final, dt, total)
    n_steps = max(1, int(round(t_final / dt)))
    # the largest interval that divides the run and saves at least n_save samples after t = 0
    save_every = max(1, n_steps // min(n_save, n_steps))
    while n_steps % save_every:
        save_every -= 1
    t_final, n_steps, save_every, n_seg = plan_steps(t_final, dt, save_every)
    # a noisy grid needs a key as a noisy Params does
    noisy_grid = any(k in axes and np.any(axes[k] > 0) for k in ("sigma_F", "sigma_q"))
    sampling = _board.plan(params.replace(sigma_F=1.0) if noisy_grid else params, model, dt, t_final, board, key)
    devices = _check_devices(devices)
    chunk, batch, tile = _chunking(chunk_size, total, len(devices))
    itemsize = jnp.zeros((), float).dtype.itemsize
    # the saved xi of the tiles in flight (one per device) and their temporaries; the results
    check_memory(4.0 * len(devices) * tile * (n_seg + 1) * itemsize + 24.0 * total * itemsize,
                 f"{len(devices)} tile(s) of {tile:,} runs x {n_seg + 1} saved samples",
                 "give a smaller chunk_size or n_save")
    code = code_version()
    identity = _identity(params, axes, fixed, model, integrator, t_final, dt, n_seg, save_every, chunk, sampling,
                         key, code)
    if _processes.rank()[1] > 1 and any(d not in set(jax.local_devices()) for d in devices):
        raise InputError("devices must be this process's own (jax.local_devices()) in a multi-process sweep.")
    return SweepPlan(params, axes, model, integrator, t_final, dt, bound, n_seg, save_every, sampling, key, devices,
                     chunk, batch, tile, identity, code)


def plan_everywhere(params: Params, grid: dict, out: str | None = None, force: bool = False, **settings) -> SweepPlan:
    """``plan_sweep`` on every process of a multi-process run, refused on every process alike
    if any refuses (so none waits at a gather for one that has stopped), the plans compared
    (one identity), and ``out`` checked by process 0, which alone touches the store: a store of
    another sweep is refused here (unless ``force``), before anything is written."""
    if _processes.rank()[1] > 1:
        _processes.agree_devices()
    plan = _processes.shared(lambda: plan_sweep(params, grid, **settings), "sweep", lead_only=False)
    if _processes.rank()[1] > 1:
        _processes.agree(plan.identity_text, "sweep")
    def check_out():
        if out is not None:
            _store.check_store_folder(out)
            if not force and _store.check_manifest(out, plan.identity):
                # and its chunks, which the run reads back: a damaged one is refused now,
                # before the command line rewrites anything of the interrupted run's folder
                for c in range(plan.n_chunks):
                    path = _store.chunk_path(os.path.join(out, "chunks"), c)
                    if os.path.exists(path):
                        lo, hi = plan.chunk_range(c)
                        _store.read_chunk(path, plan.identity_sha256, hi - lo, c, tuple(METRIC_UNITS))

    _processes.shared(check_out, "sweep")
    return plan


def _store_units() -> dict:
    return {"metrics": METRIC_UNITS, "closed_form": CLOSED_FORM_UNITS}


def _read_store(plan: SweepPlan, out: str | None, force: bool, results: dict):
    """``(chunks folder or None, (n_chunks,) bool stored)``, the stored chunks read into
    ``results`` (process 0; the others learn which are stored)."""
    def read():
        if out is None:
            return None, np.zeros(plan.n_chunks, dtype=bool)
        folder = _store.open_store(out, plan.identity, plan.n_chunks, plan.total, plan.code, force, _store_units())
        found = np.zeros(plan.n_chunks, dtype=bool)
        for c in range(plan.n_chunks):
            path = _store.chunk_path(folder, c)
            if os.path.exists(path):
                lo, hi = plan.chunk_range(c)
                got = _store.read_chunk(path, plan.identity_sha256, hi - lo, c, tuple(METRIC_UNITS))
                for k in METRIC_UNITS:
                    results[k][lo:hi] = got[k]
                found[c] = True
        return folder, found

    got = _processes.shared(read, "sweep")  # on process 0; None elsewhere
    folder, stored = got if got is not None else (None, np.zeros(plan.n_chunks, dtype=bool))
    if _processes.rank()[1] > 1:  # what process 0 found in the store, on every process
        stored = _processes.broadcast_bits(stored.astype(np.float64)) > 0
    return folder, stored


def _chunk_metrics(plan: SweepPlan, program, columns: dict, c: int) -> np.ndarray:
    """``(chunk, metric)``: the metrics of chunk ``c`` (padded with its last combination)."""
    lo, hi = plan.chunk_range(c)
    idx = np.arange(lo, lo + plan.batch).clip(max=plan.total - 1)
    cols = {k: jnp.asarray(v[idx], dtype=jnp.result_type(float)) for k, v in columns.items()}
    if len(plan.devices) > 1:
        mesh = jax.sharding.Mesh(np.array(plan.devices), ("batch",))
        sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("batch"))
        cols = {k: jax.device_put(v, sharding) for k, v in cols.items()}
    m = jax.device_get(jax.block_until_ready(program(cols)))
    block = np.zeros((plan.chunk, len(METRIC_UNITS)))
    for j, k in enumerate(METRIC_UNITS):
        block[: hi - lo, j] = np.asarray(m[k])[: hi - lo]
    return block


def _compute(plan: SweepPlan, todo: list, results: dict, folder: str | None, bar: Progress, done: int) -> int:
    """Compute the chunks ``todo`` into ``results`` and the store. Round ``r``: process ``i``
    computes the ``i``-th chunk of ``todo[r * n_proc:]``; one gather per round. Returns the
    combinations computed."""
    rank, n_proc = _processes.rank()
    names = list(METRIC_UNITS)
    mesh_idx = np.indices(plan.shape).reshape(len(plan.shape), -1)
    columns = {k: plan.axes[k][mesh_idx[i]] for i, k in enumerate(plan.axes)}
    program = None if not todo else _compiled_metrics(
        plan.params, tuple(plan.axes), plan.devices, plan.tile, model=plan.model, integrator=plan.integrator,
        dt=plan.dt, n_seg=plan.n_seg, save_every=plan.save_every, **plan.program_settings())
    computed = 0
    for r in range(0, len(todo), n_proc):
        part = todo[r:r + n_proc]
        block = _chunk_metrics(plan, program, columns, part[rank]) if rank < len(part) else np.zeros(
            (plan.chunk, len(names)))
        blocks = _processes.gather_bits(block) if n_proc > 1 else block[None]
        for i, c in enumerate(part):
            lo, hi = plan.chunk_range(c)
            for j, k in enumerate(names):
                results[k][lo:hi] = blocks[i][: hi - lo, j]
            computed += hi - lo

        def write(part=part):
            for c in part if folder is not None else ():
                lo, hi = plan.chunk_range(c)
                _store.write_chunk(folder, c, plan.identity_sha256, {k: results[k][lo:hi] for k in names})

        _processes.shared(write, "sweep")  # a failed write (disk full) stops every process
        done += sum(plan.chunk_range(c)[1] - plan.chunk_range(c)[0] for c in part)
        bar.update(done)
    return computed


def _share_stored(plan: SweepPlan, stored: np.ndarray, results: dict) -> None:
    """The stored chunks, read by process 0, on every process."""
    if _processes.rank()[1] == 1 or not stored.any():
        return
    names = list(METRIC_UNITS)
    table = _processes.broadcast_bits(np.stack([results[k] for k in names], axis=1).astype(np.float64))
    for c in np.flatnonzero(stored):
        lo, hi = plan.chunk_range(c)
        for j, k in enumerate(names):
            results[k][lo:hi] = table[lo:hi, j]


def _collect(plan: SweepPlan, results: dict, computed: int, wall: float) -> SweepResult:
    metrics = {k: v.reshape(plan.shape) for k, v in results.items()}
    cf = _closed_form_grid(plan)
    units = {**{k: UNITS[k] for k in plan.axes}, **METRIC_UNITS}
    info = dict(
        plan.identity, n_combinations=plan.total, n_chunks=plan.n_chunks, devices=[str(d) for d in plan.devices],
        processes=_processes.rank()[1], dt_bound=plan.bound, wall_s=wall, computed=computed, jax=jax.__version__,
        commit=plan.code["commit"],
    )
    return SweepResult(dict(plan.axes), metrics, cf, units, info)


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
    board: Board | None = None,
    key=None,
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
      n_save: states kept per run for the settling time, at least this many (at the largest
        spacing that divides the run's steps; its resolution is about ``t_final / n_save``);
        peaks, RMS and contact fractions use every step.
      progress: progress line on stderr (default: only on a terminal).
      check_stability: see ``dt``.
      force: with ``out``, recompute every chunk (the store is started afresh).
      board, key: the controller on a board (``cfc_jax.Board``) and its noise key, as in
        ``simulate`` (full model). One ``key`` serves every combination: each sees the same noise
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
    # all on the host, with values: also under a caller's jit (the parameters closed over as
    # constants), the checks and the closed forms compute as they do outside it
    with jax.ensure_compile_time_eval():
        return _sweep(params, grid, model, t_final, dt, chunk_size, devices, out, integrator, n_save, progress,
                      check_stability, force, board, key)


def _sweep(params, grid, model, t_final, dt, chunk_size, devices, out, integrator, n_save, progress, check_stability,
           force, board, key) -> SweepResult:
    progress, force = flag("progress", progress, none_ok=True), flag("force", force)
    if out is not None and not (isinstance(out, (str, os.PathLike)) and os.fspath(out)):
        raise InputError(f"out must be a folder path (a str or os.PathLike) or None, got {out!r}.")
    plan = plan_everywhere(params, grid, out, force, model=model, t_final=t_final, dt=dt, chunk_size=chunk_size,
                           devices=devices, integrator=integrator, n_save=n_save, check_stability=check_stability,
                           board=board, key=key)
    lead = _processes.rank()[0] == 0  # the process that reads and writes the store
    results = {k: np.empty(plan.total, dtype=bool if k in BOOL_METRICS else float) for k in METRIC_UNITS}
    folder, stored = _read_store(plan, out, force, results)
    todo = [c for c in range(plan.n_chunks) if not stored[c]]
    bar = Progress(plan.total, progress if lead else False, "sweep", "combinations")
    done = int(sum(plan.chunk_range(c)[1] - plan.chunk_range(c)[0] for c in range(plan.n_chunks) if stored[c]))
    if done:
        bar.update(done, skipped=True)
    t0 = time.perf_counter()
    computed = _compute(plan, todo, results, folder, bar, done)
    bar.close()
    _share_stored(plan, stored, results)
    res = _collect(plan, results, computed, time.perf_counter() - t0)
    if out is not None and lead:
        res.save(os.path.join(out, "result.npz"))
    return res


# compiled sweep programs, by fixed values, grid axes, devices, tile and settings (8 kept)
_COMPILED: dict = {}


def _key_spec(key) -> tuple:
    """A key as ``(implementation, data)`` of plain values: hashable (the compiled program's
    cache key) and stored in the sweep's manifest."""
    impl, data = _board.key_parts(key)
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
            p = from_leaves(params.profile, [cols[k] if k in cols else consts[k] for k in ARRAY_FIELDS])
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
        # the options chosen for this model, dtype and platform (the loop emitters for the reduced
        # model in float64: 1.3x faster, ``benchmarks/sweep_speed.py``)
        chosen = (static["model"], jnp.result_type(float), devices[0].platform)
        _COMPILED[key] = _compile.jit(local, options=lambda: compiler_options(*chosen))
    return _COMPILED[key]


def _closed_form_grid(plan: SweepPlan) -> dict:
    axes, params = plan.axes, plan.params
    mesh = np.meshgrid(*axes.values(), indexing="ij")
    leaves = [jnp.asarray(mesh[list(axes).index(k)]) if k in axes else getattr(params, k) for k in ARRAY_FIELDS]
    p = from_leaves(params.profile, leaves)
    tw = twin(p, plan.model, plan.t_final)
    ss = tw.steady

    def steady(v):  # no steady twin where the run cannot end at rest, or not in this contact law
        return jnp.where(tw.holds, v, jnp.nan)

    out = dict(
        xi_ss=steady(ss.xi), F_err_ss=steady(ss.F_err), F_en_ss=steady(ss.F_en), tau=steady(ss.tau),
        # peak_rate is the rate past a step's sharp edge in exact contact: no twin otherwise
        in_contact=ss.in_contact,
        xi_dot_max=jnp.where(tw.exact & (params.profile == "step") & sharp_edge(p, plan.t_final), peak_rate(p), jnp.nan),
        at_rest=tw.at_rest, exact=tw.exact,
    )
    return {k: np.broadcast_to(np.asarray(v), plan.shape).copy() for k, v in out.items()}
