"""The subcommands of ``cfc-jax``: each takes the parsed options and the resolved scenario and
returns its summary (``text``: the lines printed; the rest goes to ``summary.json``)."""

from __future__ import annotations

import math
import os
import shutil
import sys
import time

import jax
import jaxlib
import numpy as np

from .._board import Board, asks_for_board
from .._board import plan as plan_board
from .._checks import InputError, check_memory
from .._closed_form import twin
from .._closed_loop import MODELS
from .._compile import compiler_options, loop_kernels, use_host_devices
from .._costs import tracking_cost
from .._environment import in_defect, surface
from .._io import atomic_write, check_folder, code_version, package_version, version_text
from .._metrics import settled
from .._optimize import check_start, optimize_gains, plan_optimize
from .._planning import check_scale, plan_steps, resolve_dt, rollout_bytes
from .._processes import coordinator_address, start_processes
from .._rollout import simulate
from .._sweep import plan_everywhere, sweep
from .._trajectory import desired_tangential
from .._workspace import check_workspace
from .._xarray import INSTALL
from ._parser import UsageError
from ._scenario import apply_set, board_settings, build_params, load_toml, resolve


def scenario_from_args(args):
    """``(raw, resolved)`` scenario from ``--config``, ``--set`` and ``--grid``."""
    raw = load_toml(args.config) if getattr(args, "config", None) else {}
    names = [a.split("=", 1)[0].strip() for a in getattr(args, "set", [])]
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise UsageError(f"--set {twice[0]} is given twice; give each name once (a --set overrides --config).")
    for a in getattr(args, "set", []):
        apply_set(raw, a)
    given = set()
    for g in getattr(args, "grid", []):
        if "=" not in g:
            raise UsageError(f"--grid {g!r}: expected NAME=AXIS.")
        k, v = (s.strip() for s in g.split("=", 1))
        if k in given:
            raise UsageError(f"--grid {k} is given twice; give each axis once (NAME=a,b,c or NAME=start:stop:count).")
        given.add(k)
        raw.setdefault("grid", {})[k] = v
    if getattr(args, "chunk_size", None) is not None:  # recorded: the sweep's store is keyed on it
        raw["chunk_size"] = args.chunk_size
    if getattr(args, "float32", False):  # recorded, so that --config out/scenario.toml reruns in it
        raw["dtype"] = "float32"
    set_precision(args, raw)  # the values are checked in the precision they will run in
    return raw, resolve(raw)


def prepare_out(out: str, scenario_toml: str, force: bool) -> None:
    """Refuse a folder that holds another scenario's results or (without ``--force``) finished
    results of this one; an interrupted run's folder (no ``summary.json`` yet) is taken up again."""
    check_folder(out, "--out" if not out.strip() else f"--out {out}")
    path = os.path.join(out, "scenario.toml")
    finished = os.path.exists(os.path.join(out, "summary.json"))
    if os.path.exists(path):
        try:
            with open(path, encoding="utf-8") as f:
                old = f.read()
        except (OSError, UnicodeDecodeError) as e:
            raise UsageError(f"{path} cannot be read ({e}); use another --out, or --force.") from None
        if old != scenario_toml and not force:
            raise UsageError(f"{out} holds the results of another scenario (see {path}); use another --out, "
                             "or --force to replace them.")
        if old == scenario_toml and finished and not force:
            raise UsageError(f"{out} already holds these results (summary.json); use --force to compute and "
                             "overwrite them.")
    elif os.path.isdir(out) and os.listdir(out):
        # not a cfc_jax folder: never written into, --force or not (nothing of the user's is touched)
        raise UsageError(f"{out} exists, is not empty and holds no scenario.toml (not a cfc_jax output folder); "
                         "use another --out.")
    ours = os.path.exists(path)  # a folder cfc_jax wrote: only then does --force remove anything
    os.makedirs(out, exist_ok=True)
    if force and ours:
        for name in ("sweep", "summary.json", "optimize_checkpoint.npz", "optimize_progress.json"):
            target = os.path.join(out, name)
            if os.path.isdir(target):
                shutil.rmtree(target)
            elif os.path.exists(target):
                os.unlink(target)
    atomic_write(path, scenario_toml)
    atomic_write(os.path.join(out, "VERSION"), version_text())


def simulate_models(args, raw, scenario) -> tuple:
    """``--model``, else the scenario's model if it names one, else both (section 5.2's comparison)."""
    name = args.model if args.model is not None else (scenario["model"] if "model" in raw else "both")
    return tuple(MODELS) if name == "both" else (name,)


def board_for(p, scenario, model):
    """``(params, board settings)`` of one model's run. With ``model = "both"`` the board and
    the noise go to the full model; the reduced one, the continuous exact-cancellation limit,
    runs without them as the reference."""
    if scenario["model"] == "both" and model != "full":
        return p.replace(sigma_F=0.0, sigma_q=0.0), {}
    return p, board_settings(scenario)


def precheck(args, raw, scenario) -> None:
    """Everything that can be refused, refused before the output folder is touched."""
    p = build_params(scenario)
    if args.command == "sweep" and not scenario["grid"]:
        raise UsageError("sweep needs a grid: --grid NAME=start:stop:count (or a [grid] table in --config).")
    if args.command == "sweep" and getattr(args, "format", "npz") == "netcdf":
        try:
            import scipy  # noqa: F401
            import xarray  # noqa: F401
        except ImportError:
            raise UsageError(f"--format netcdf needs xarray and scipy: {INSTALL}.") from None
    if args.command != "simulate" and scenario["model"] == "both":
        raise UsageError(f"model = 'both' is for simulate; {args.command} runs one model ('reduced' or 'full').")
    if args.command == "simulate":
        for m in simulate_models(args, raw, scenario):
            _precheck_simulate(p, scenario, m)
    if args.command == "sweep":  # the sweep's own checks, nothing computed or written
        plan_everywhere(p, _grid(scenario), out=os.path.join(args.out, "sweep"), force=args.force,
                        **_sweep_settings(args, scenario))
    if args.command == "optimize":  # with the forward run at the start gains: all diverging is refused here
        # and a checkpoint of this folder that cannot be resumed (--force deletes it)
        ck = os.path.join(args.out, "optimize_checkpoint.npz")
        ck = ck if os.path.lexists(ck) and not args.force else None
        check_start(plan_optimize(**_optimize_settings(scenario), checkpoint=ck))


def _precheck_simulate(p, scenario, model: str) -> None:
    q, settings = board_for(p, scenario, model)
    board = settings.get("board", Board())
    dt = resolve_dt(q, model, scenario["integrator"], scenario["t_final"], scenario.get("dt", "auto"), True,
                    asks_for_board(model, board))  # refuses a step beyond the stability bound
    t_final, n_steps, _, _ = plan_steps(scenario["t_final"], dt, 1)
    plan_board(q, model, dt, t_final, board, settings.get("key"))
    check_memory(rollout_bytes("full", n_steps + 1), "the saved samples", "use a larger dt or a shorter t_final")
    check_scale(q, model)
    if model == "full":
        check_workspace(p, scenario["t_final"])


def set_precision(args, scenario=None):
    """float64 unless ``--float32`` or the scenario's ``dtype = "float32"``; JAX's persistent
    compilation cache for reruns."""
    if not (getattr(args, "float32", False) or (scenario or {}).get("dtype") == "float32"):
        jax.config.update("jax_enable_x64", True)
    # Reruns of a command compile the same programs: keep them in JAX's persistent
    # cache (CFC_JAX_CACHE_DIR; empty to switch it off).
    cache = os.environ.get("CFC_JAX_CACHE_DIR", os.path.join(os.path.expanduser("~"), ".cache", "cfc_jax", "xla"))
    if cache and not jax.config.jax_compilation_cache_dir:
        jax.config.update("jax_compilation_cache_dir", cache)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)


# [s] the window of the article's flat steady state (section 5.2: pressing before the defect)
FLAT_WINDOW = (2.5, 3.5)


def _over_nominal_surface(p, t0, t1) -> bool:
    """Whether the tool's desired path stays over the nominal surface from ``t0`` to ``t1`` [s]:
    the surface under it within 1e-9 of the defect's depth of ``s = 0`` (ten edge widths off
    a smooth edge)."""
    x = desired_tangential(p, np.linspace(t0, t1, 101))[0]
    return bool(np.all(np.abs(np.asarray(surface(p, x))) <= 1e-9 * abs(float(p.h))))


def _window_mean(r, t0, t1):
    t = np.asarray(r.t)
    tol = 1e-9 * max(abs(t1), 1.0)
    m = (t >= t0 - tol) & (t <= t1 + tol)
    return {k: float(np.mean(np.asarray(getattr(r, k))[m])) for k in ("xi", "F_err", "F_en")}


def simulate_cmd(args, raw, scenario) -> dict:
    """Run the scenario's model(s), plot Fig 14, and summarize the end against the closed form."""
    p = build_params(scenario)
    models = simulate_models(args, raw, scenario)
    runs, summary = {}, {"scenario": scenario, "dtype": scenario["dtype"],
                         "jax": jax.__version__, "version": package_version(), "code": code_version()}
    t_end = scenario["t_final"]
    for m in models:
        t0 = time.perf_counter()
        q, board = board_for(p, scenario, m)
        r = simulate(q, model=m, t_final=t_end, dt=scenario.get("dt", "auto"), integrator=scenario["integrator"],
                     save_every=None, **board)
        jax.block_until_ready(r)
        runs[m] = r
        bad_t = float(r.t_diverged)
        st = settled(r, p)
        summary[m] = {
            "dt": float(r.t[1] - r.t[0]),
            "wall_s_incl_compile": round(time.perf_counter() - t0, 3),
            "diverged": bool(r.diverged),
            "t_diverged": bad_t,
            "settled": st["settled"],
            "not_settled_because": st["reason"],
            "end_steady": _window_mean(r, max(0.0, t_end - 0.1 * t_end), t_end),
            "contact_at_end": bool(r.in_contact[-1]),
        }
        if t_end > FLAT_WINDOW[1] and _over_nominal_surface(p, *FLAT_WINDOW):
            summary[m]["flat_steady"] = _window_mean(r, *FLAT_WINDOW)
    twins = {m: _twin_summary(board_for(p, scenario, m)[0], m, t_end, scenario) for m in models}
    # the whole last 10 % of the run (the window of end_steady) over the defect
    ends_in_defect = bool(np.all(np.asarray(in_defect(p, desired_tangential(p, np.linspace(0.9 * t_end, t_end, 33))[0]))))
    for m in models:
        if ends_in_defect and twins[m]["at_rest"]:  # the last 10 % over the defect, the surface still
            summary[m]["defect_steady"] = summary[m]["end_steady"]
    summary["closed_form"] = twins
    plot = os.path.join(args.out, "fig14.png")
    from .._plots import fig14  # matplotlib where a plot is drawn (see _xi_plot)

    fig14(runs.get("full", runs.get("reduced")), runs.get("reduced") if "full" in runs else None, path=plot)
    summary["plot"] = plot
    any_unsettled = not all(summary[m]["settled"] for m in models)
    lines = [f"cfc_jax simulate: {', '.join(models)} model(s), t_final = {t_end:g} s, h = {float(p.h):g} m, "
             f"k_k = {float(p.k_k):g}, k_c = {float(p.k_c):g}, k_e = {float(p.k_e):g}",
             ("values at the end (mean over the last 10 % of the run; NOT a steady state where marked):"
              if any_unsettled else "steady state at the end (mean over the last 10 % of the run):"),
             f"  {'':20s}{'xi [m]':>14s}{'F_err [N]':>12s}{'F_en [N]':>12s}"]
    if base_is_paper(raw) and ends_in_defect:  # section 5.2's values are those of the cavity
        lines.append(f"  {'paper (5.2)':20s}{-0.0002:>14.6f}{-4.8:>12.4f}{-5.2:>12.4f}")
    for m in models:
        tw = twins[m]
        label = "closed form" if len(models) == 1 else f"closed form, {m}"
        if tw["xi"] is None:
            lines.append(f"  {label:20s}{'none':>14s}   ({tw['note']})")
        else:
            note = f"   ({tw['note']})" if tw["note"] else ""
            lines.append(f"  {label:20s}{tw['xi']:>14.6f}{tw['F_err']:>12.4f}{tw['F_en']:>12.4f}{note}")
    for m in models:
        s = summary[m]["end_steady"]
        mark = "" if summary[m]["settled"] else "   (not settled)"
        lines.append(f"  {m + ' model':20s}{s['xi']:>14.6f}{s['F_err']:>12.4f}{s['F_en']:>12.4f}{mark}")
    for m in models:
        s = summary[m]
        if s["diverged"]:
            state = f"DIVERGED at t = {s['t_diverged']:.4g} s"
        elif not s["settled"]:
            state = f"bounded but NOT settled ({s['not_settled_because']})"
        else:
            state = "no divergence, settled"
        lines.append(f"{m}: dt = {s['dt']:g} s, {s['wall_s_incl_compile']:.2f} s wall (incl. compile), {state}")
    lines.append(f"wrote {plot}, summary.json and scenario.toml to {args.out}")
    summary["text"] = lines
    return summary


def _twin_summary(p, model: str, t_final: float, scenario: dict) -> dict:
    """The closed form of what ``model``'s run ends in (``twin``), with a note of what it leaves
    out: ``xi`` etc. ``None`` where the run cannot end at rest."""
    tw = twin(p, model, t_final)
    ss = tw.steady
    out = {"h_end": float(tw.h_end), "F_bias": float(tw.F_bias), "at_rest": bool(tw.at_rest),
           "exact": bool(tw.exact), "note": ""}
    if not bool(tw.holds):
        if not bool(tw.exact):
            note = f"smooth contact (eps_contact = {float(p.eps_contact):g} m): the closed forms are of exact contact"
        elif not np.isfinite(float(ss.xi)):
            note = "no steady state: the loop has no finite rest point (k_k = 0 off the surface)"
        elif not bool(tw.stable):
            note = "no steady state: the linearized loop is unstable along the path (see cfc_jax.modes)"
        else:
            note = f"no steady state: the {p.profile} surface still moves under the tool at t = {t_final:g} s"
        out.update(xi=None, F_err=None, F_en=None, tau=None, in_contact=None, note=note)
        return out
    out.update(xi=float(ss.xi), F_err=float(ss.F_err), F_en=float(ss.F_en), tau=float(ss.tau),
               in_contact=bool(ss.in_contact))
    noisy = model == "full" and (float(p.sigma_F) > 0 or float(p.sigma_q) > 0)
    if noisy and any(k in scenario for k in ("sensor_period", "control_period")):
        out["note"] = "of the noise-free loop; the run is noisy"
    return out


def base_is_paper(raw) -> bool:
    return not raw.get("params") and raw.get("base", "paper") == "paper"


def _xi_plot(path, grid, names, sim, cf):
    # matplotlib where a plot is drawn: importing it costs every command ~0.7 s of start-up
    # (python -X importtime), ``--help`` and ``info`` included
    from matplotlib.figure import Figure

    fig = Figure(figsize=(11, 4), layout="constrained")
    axs = fig.subplots(1, 2)
    for ax, data, title in ((axs[0], sim, "simulated"), (axs[1], cf, "closed form")):
        if len(names) == 1:
            ax.plot(grid[names[0]], data, "o-")
            ax.set_xlabel(names[0])
            ax.set_ylabel("xi_ss [m]")
        else:
            m = ax.pcolormesh(grid[names[1]], grid[names[0]], data, shading="auto")
            fig.colorbar(m, ax=ax, label="xi_ss [m]")
            ax.set_xlabel(names[1])
            ax.set_ylabel(names[0])
        ax.set_title(f"steady xi in the defect, {title}")
    atomic_write(path, lambda f: fig.savefig(f, format="png", dpi=100))


def check_process_args(args) -> None:
    explicit = [args.coordinator, args.num_processes, args.process_id]
    if args.devices is not None and args.devices < 1:
        raise UsageError(f"--devices must be >= 1, got {args.devices}.")
    if args.cluster and any(v is not None for v in explicit):
        raise UsageError("--cluster takes the processes from the launcher's environment; give it without "
                         "--coordinator/--num-processes/--process-id.")
    if any(v is not None for v in explicit) and any(v is None for v in explicit):
        raise UsageError("a multi-process sweep needs --coordinator HOST:PORT, --num-processes N and "
                         "--process-id I together (or --cluster).")
    if args.num_processes is not None and args.num_processes < 1:
        raise UsageError(f"--num-processes must be >= 1, got {args.num_processes}.")
    if args.num_processes is not None and not 0 <= args.process_id < args.num_processes:
        raise UsageError(f"--process-id must be in 0 .. {args.num_processes - 1}, got {args.process_id}.")
    if args.join_timeout is not None and not (math.isfinite(args.join_timeout) and args.join_timeout >= 1):
        raise UsageError(f"--join-timeout must be a finite number >= 1 s, got {args.join_timeout}.")
    if args.coordinator is not None:
        try:
            coordinator_address(args.coordinator)
        except InputError as e:
            raise UsageError(f"--coordinator {args.coordinator!r}: expected HOST:PORT with a port in 1 .. 65535.") from e


def join_processes(args) -> None:
    """Host devices and the processes of a multi-process sweep, before any JAX work."""
    if args.cluster or args.coordinator is not None:
        timeout = 300 if args.join_timeout is None else args.join_timeout
        if not args.quiet:
            who = "the cluster's processes" if args.cluster else (
                f"process {args.process_id} of {args.num_processes}, coordinator {args.coordinator}")
            print(f"cfc-jax sweep: joining {who} (JAX waits up to {timeout:g} s for all of them, then aborts)",
                  file=sys.stderr, flush=True)
        start_processes(args.coordinator, args.num_processes, args.process_id, host_devices=args.devices,
                        timeout=timeout)
    elif args.devices is not None:
        use_host_devices(args.devices)


def is_lead() -> bool:
    """Whether this process writes the output (always, unless it is a multi-process sweep's
    process 1 or later)."""
    return jax.process_index() == 0


def _grid(scenario) -> dict:
    return {k: np.asarray(v) for k, v in scenario["grid"].items()}


def _sweep_settings(args, scenario) -> dict:
    """``sweep``'s (and ``plan_sweep``'s) settings from the scenario and the options."""
    # (dt = "auto", which simulate and optimize take, is the sweep's None: a step inside the grid's bound)
    dt = scenario.get("dt")
    return dict(model=scenario["model"], t_final=scenario["t_final"], dt=None if dt == "auto" else dt,
                chunk_size=scenario.get("chunk_size"),
                integrator=scenario["integrator"], **board_settings(scenario))


def sweep_cmd(args, raw, scenario) -> dict:
    """Run the grid (resumable in ``--out/sweep``), plot ``xi_ss`` against its closed form, summarize."""
    p = build_params(scenario)
    grid = _grid(scenario)
    res = sweep(p, grid, out=os.path.join(args.out, "sweep"), progress=None if not args.quiet else False,
                **_sweep_settings(args, scenario))
    if not is_lead():
        mine = {"process": jax.process_index(), "processes": jax.process_count(),
                "n_combinations": res.info["n_combinations"], "computed": res.info["computed"],
                "wall_s": res.info["wall_s"], "results_written_by": 0}
        mine["text"] = [f"cfc-jax sweep: process {mine['process']} of {mine['processes']} done "
                        f"({mine['computed']} combinations computed by all); process 0 writes the results "
                        "to its --out"]
        return mine
    names = list(grid)
    idx = tuple(slice(None) if i < 2 else 0 for i in range(len(names)))
    plot = os.path.join(args.out, "xi_ss.png")
    _xi_plot(plot, grid, names, res.xi_ss[idx], res.closed_form["xi_ss"][idx])
    dev = np.abs(res.xi_ss - res.closed_form["xi_ss"])
    usable = np.isfinite(dev) & res.settled
    diverged = np.argwhere(res.diverged)
    largest = None
    if usable.any():
        i = np.unravel_index(np.argmax(np.where(usable, dev, -np.inf)), dev.shape)
        largest = {"value": float(dev[i]), "at": {k: float(grid[k][j]) for k, j in zip(names, i)}}
    summary = {
        "scenario": scenario, "n_combinations": res.info["n_combinations"], "computed": res.info["computed"],
        "wall_s": res.info["wall_s"], "dt": res.info["dt"], "n_diverged": int(res.diverged.sum()),
        "n_not_settled": int((~res.settled & ~res.diverged).sum()),
        "diverged": [{k: float(grid[k][j]) for k, j in zip(names, d)} | {"t": float(res.t_diverged[tuple(d)])}
                     for d in diverged[:20]],
        "largest_xi_deviation_settled": largest,
        "result": os.path.join(args.out, "sweep", "result.npz"), "plot": plot, "code": code_version(),
    }
    if args.format == "netcdf":
        nc = os.path.join(args.out, "sweep", "result.nc")
        tmp = nc + ".tmp"
        res.to_xarray().to_netcdf(tmp, engine="scipy")
        os.replace(tmp, nc)  # atomically, as every other file
        summary["netcdf"] = nc
    no_twin = int((~(res.closed_form["at_rest"] & res.closed_form["exact"])).sum())
    summary["n_without_steady_twin"] = no_twin
    if largest is None:
        dev_line = ("  largest |xi_ss - closed form|: none to report (no combination settled without diverging"
                    + (f"; {no_twin} without a steady twin: the surface still moves under the tool at the end, no "
                       "finite rest point, an unstable loop, or smooth contact" if no_twin else "") + ")")
    else:
        at = ", ".join(f"{k}={v:.4g}" for k, v in largest["at"].items())
        dev_line = f"  largest |xi_ss - closed form| over the settled runs = {largest['value']:.3g} m at {at}"
        if no_twin:
            dev_line += (f" ({no_twin} combination(s) without a steady twin, left out: the surface still moves under "
                         "the tool at the end, no finite rest point, an unstable loop, or smooth contact)")
    lines = [f"cfc_jax sweep: {summary['n_combinations']} combinations ({' x '.join(str(len(v)) for v in grid.values())}"
             f" over {', '.join(names)}), {summary['computed']} computed now, {summary['wall_s']:.2f} s, "
             f"dt = {summary['dt']:g} s",
             dev_line,
             f"  diverged: {summary['n_diverged']}" + (" (first: " + ", ".join(
                 f"{k}={v:.4g}" for k, v in summary["diverged"][0].items()) + ")" if summary["diverged"] else ""),
             f"  bounded but not settled by t_final: {summary['n_not_settled']}",
             f"wrote {summary['result']}" + (f", {summary['netcdf']}" if "netcdf" in summary else "")
             + f", {plot} and summary.json to {args.out}"]
    summary["text"] = lines
    return summary


# noise keys of an optimization: each multiplies the scenarios run at every step
MAX_KEYS = 4096


def _optimize_settings(scenario) -> dict:
    """``optimize_gains``' (and ``plan_optimize``'s) arguments from the scenario: the tracking
    cost of ``[optimize]``, its gains, scenarios and steps, and with noise the expected cost
    over ``n_keys`` keys drawn from the seed."""
    o = scenario["optimize"]
    cost = tracking_cost(o.get("w_F", 1.0), o.get("w_xi", 2.4e7), o.get("w_u", 0.0),
                         t_start=o.get("t_start", 3.5 if scenario["t_final"] > 4 else 0.0))
    scenarios = {k: np.asarray(v) for k, v in o.get("scenarios", {}).items()} or None
    settings = board_settings(scenario)
    key = settings.pop("key", None)
    if key is not None:
        n_keys = int(o.get("n_keys", 4))
        if not 1 <= n_keys <= MAX_KEYS:
            raise InputError(f"optimize.n_keys must be in 1 .. {MAX_KEYS} (every scenario runs once per key), got {n_keys}.")
        settings["keys"] = jax.random.split(key, n_keys)
    elif "n_keys" in o:
        raise InputError(f"optimize.n_keys = {o['n_keys']} averages the cost over noise keys, and this scenario draws "
                         "no noise: give model = 'full', sensor_period and sigma_F or sigma_q > 0, or leave n_keys out.")
    return dict(params=build_params(scenario), cost=cost, gains=tuple(o.get("gains", ["k_k", "k_c"])), model=scenario["model"],
                scenarios=scenarios, steps=int(o.get("steps", 15)), t_final=scenario["t_final"], dt=scenario.get("dt", "auto"),
                aggregate=o.get("aggregate", "mean"), **settings)


def optimize_cmd(args, raw, scenario) -> dict:
    """Optimize the gains (resumable from ``--out/optimize_checkpoint.npz``) and summarize."""
    settings = _optimize_settings(scenario)
    gains, steps = settings["gains"], settings["steps"]
    history = []

    def record(k, loss, g):
        history.append({"step": k + 1, "loss": loss, **g})

    res = optimize_gains(**settings, progress=None if not args.quiet else False, callback=record,
                         checkpoint=os.path.join(args.out, "optimize_checkpoint.npz"))
    done = res.info["resumed_from_step"]
    hist = [{"step": i + 1, "loss": float(v), **{g: float(res.gain_history[g][i]) for g in gains}}
            for i, v in enumerate(res.loss_history)]
    summary = {"scenario": scenario, "gains": res.gains, "loss": res.loss, "grad_norm": res.grad_norm, "steps": steps,
               "steps_done": res.info["steps_done"], "stopped": res.info["stopped"], "resumed_from_step": done,
               "diverged_scenarios": res.diverged.tolist(), "excluded_at_start": res.info["excluded_at_start"],
               "history": hist, "code": res.info["code"]}
    gs = ", ".join(f"{k} = {v:.6g}" for k, v in res.gains.items())
    lines = [f"cfc_jax optimize: {gs}; loss {res.loss:.6g}, |grad| {res.grad_norm:.2g} after "
             f"{res.info['steps_done']} of {steps} steps" + (f" (resumed at step {done})" if done else "")]
    if res.info["stopped"]:
        lines.append(f"  stopped early: {res.info['stopped']}")
    if any(res.info["excluded_at_start"]):
        lines.append(f"  scenarios set aside at the start (diverged or beyond the stability bound): "
                     f"{[i for i, e in enumerate(res.info['excluded_at_start']) if e]}")
    lines.append(f"wrote summary.json and scenario.toml to {args.out}")
    summary["text"] = lines
    return summary


def info_cmd(args) -> dict:
    """Versions, devices, the dtype the command line computes in, and XLA's settings."""
    d = {"cfc_jax": package_version(), "jax": jax.__version__, "jaxlib": jaxlib.__version__,
         "numpy": np.__version__, "python": sys.version.split()[0], "devices": [str(x) for x in jax.devices()],
         "default_float": "float64 (the CLI's default; --float32 to change)",
         "library_dtype": str(jax.numpy.result_type(float)),
         "xla_loop_kernels": loop_kernels(), "xla_compile_options": compiler_options()}
    d["text"] = [f"{k}: {v}" for k, v in d.items()]
    return d
