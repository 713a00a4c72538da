"""The rules that leave no silent wrong answer, each walked over every public function, container
and command it names; the cases are data in tests/hostile_cases.py.

1. A choice is checked where it is taken.   2. A number is a real number.
3. A closed-form twin is the closed form of what was simulated, or it is not shown.
4. A rerun reruns.   5. Legal input gives a finite computation.
6. Checks work under tracing.   7. One line for every failure a user causes.
8. Refusals before any write.
"""

import inspect
import json
import os
import re
import warnings

import hostile_cases as cases
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import cfc_jax
from cfc_jax import InputError


@pytest.fixture(scope="module")
def ns(tmp_path_factory):
    """The namespace every case is evaluated in (see tests/hostile_cases.py)."""
    folder = tmp_path_factory.mktemp("hostile")
    os.symlink(folder / "nowhere", folder / "dangling")
    os.symlink(folder / "loop", folder / "loop")
    names = {n: getattr(cfc_jax, n) for n in cfc_jax.__all__}
    P, Q = cfc_jax.paper_params(), cfc_jax.case_study_params()
    names.update(np=np, jnp=jnp, jax=jax, P=P, Q=Q, C=cfc_jax.tracking_cost(), T=str(folder),
                 B=cfc_jax.Board(control_period=1e-3, sensor_period=1e-4),
                 R=cfc_jax.simulate(Q, t_final=0.05), PB=P.replace(k_k=np.array([1e3, 2e3])))
    return names


def refused(ns, expr, *needles):
    """The InputError ``expr`` raises: one line holding every needle; no warning on the way
    (NumPy's ComplexWarning is an error here)."""
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(InputError) as e:
            eval(expr, dict(ns))
    msg = str(e.value)
    assert "\n" not in msg, msg
    for n in needles:
        assert n in msg, (expr, msg)
    return msg


def _public_callables():
    out = {}
    for n in cfc_jax.__all__:
        o = getattr(cfc_jax, n)
        if callable(o) and not isinstance(o, dict):
            out[n] = o
    for cls in (cfc_jax.Params, cfc_jax.Rollout, cfc_jax.SweepResult):
        for m, f in vars(cls).items():
            if not m.startswith("_") and callable(f):
                out[f"{cls.__name__}.{m}"] = f
    return out


def _called(expr):
    head = expr.split("(")[0]
    return {"P.replace": "Params.replace", "R.to_xarray": "Rollout.to_xarray"}.get(head, head)


# ------------------------------------------------------------------ rule 1

CHOICE_CASES = [(call.format(v=bad), name, valid) for call, name, valid in cases.CHOICES for bad in cases.BAD_CHOICES
                if not (bad == "None" and _called(call) in cases.NONE_IS_DEFAULT.get(name, ()))]


def test_every_argument_that_takes_a_choice_is_in_the_table():
    covered = {(_called(call), name) for call, name, _ in cases.CHOICES} | cases.NOT_CHOICES
    missing = []
    for fname, f in _public_callables().items():
        if fname in cases.BUILT_BY_THE_PACKAGE:
            continue
        try:
            params = inspect.signature(f).parameters
        except (TypeError, ValueError):
            continue
        for arg in params:
            if arg in cases.CHOICE_ARGUMENTS and (fname, arg) not in covered:
                missing.append((fname, arg))
    assert not missing


@pytest.mark.parametrize("expr,name,valid", CHOICE_CASES, ids=[c[0] for c in CHOICE_CASES])
def test_rule1_an_unknown_choice_is_refused_with_the_valid_names(ns, expr, name, valid):
    refused(ns, expr, name, valid)


# ------------------------------------------------------------------ rule 2

NUMBER_CASES = [(call.format(v=bad), name) for call, name, legal in cases.NUMBERS for bad in cases.BAD_NUMBERS
                if bad not in legal]


def test_every_function_that_takes_a_number_is_in_the_table():
    covered = {_called(call) for call, _, _ in cases.NUMBERS}
    public = {n for n in _public_callables() if "." not in n or n == "Params.replace"}
    assert public - covered - cases.NO_NUMBERS - cases.BUILT_BY_THE_PACKAGE == set()
    assert len(NUMBER_CASES) >= 12 * len(cases.NUMBERS) - 30


@pytest.mark.parametrize("expr,name", NUMBER_CASES, ids=[c[0] for c in NUMBER_CASES])
def test_rule2_a_number_that_is_not_real_is_refused_naming_it(ns, expr, name):
    refused(ns, expr, name)


@pytest.fixture
def cli(capsys, tmp_path):
    """``cli(*argv)``: the command line in this process; returns (exit code, stderr)."""
    from cfc_jax.cli import main

    def call(*argv):
        capsys.readouterr()
        try:
            rc = main(list(argv))
        except SystemExit as e:  # argparse
            rc = e.code
        return rc, capsys.readouterr().err

    return call


def one_line_refusal(rc, err, needles):
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    assert rc == 2 and len(lines) == 1 and "Traceback" not in err, (rc, err)
    for n in needles:
        assert n in err, err


@pytest.mark.parametrize("argv,needles", cases.CLI_REFUSALS, ids=[" ".join(a) for a, _ in cases.CLI_REFUSALS])
def test_rules_2_7_8_the_command_line_refuses_in_one_line_before_writing(cli, tmp_path, argv, needles):
    out = tmp_path / "out"
    one_line_refusal(*cli(*argv, "--out", str(out)), needles)
    assert not out.exists()


@pytest.mark.parametrize("text,command,needles", cases.TOML_REFUSALS, ids=[t for t, _, _ in cases.TOML_REFUSALS])
def test_rule2_scenario_files_refuse_values_that_are_not_real_numbers(cli, tmp_path, text, command, needles):
    cfg, out = tmp_path / "s.toml", tmp_path / "out"
    cfg.write_text(text)
    extra = ["--grid", "k_c=400,500"] if command == "sweep" and "[grid]" not in text else []
    one_line_refusal(*cli(command, "--config", str(cfg), *extra, "--out", str(out)), needles)
    assert not out.exists()


def test_rule2_the_command_line_checks_values_in_the_precision_they_run_in():
    """In a fresh interpreter (JAX in float32 until the command line asks for float64): a value
    that only float64 holds is taken by a float64 command and refused by a --float32 one."""
    from helpers import run_cli

    for argv, rc, said in ((["--set", "k_k=1e39", "--set", "k_c=1e-40"], 0, "k_k = 1e+39"),
                           (["--float32", "--set", "k_k=1e39"], 2, "overflows float32"),
                           (["--float32", "--set", "k_c=1e-40"], 2, "below the smallest normal float32")):
        proc = run_cli("simulate", "--print-config", *argv)
        assert proc.returncode == rc and said in proc.stdout + proc.stderr, (argv, proc.stdout, proc.stderr)


@pytest.mark.parametrize("expr, warned", [
    ("plan_sweep(P, {'k_e_error': [-0.3, 0.0]}, t_final=0.05)", "underestimated stiffness"),
    ("plan_sweep(P.replace(k_e_error=-0.1), {'k_c': [400.0]}, t_final=0.05)", "underestimated stiffness"),
    ("plan_sweep(P, {'arm_error': [0.0, 0.1]}, t_final=0.05)", "has no arm"),
    ("plan_sweep(P.replace(payload=0.5), {'k_c': [400.0]}, t_final=0.05)", "has no arm"),
    ("plan_optimize(P, C, scenarios={'k_e_error': [-0.2, 0.1]}, t_final=0.05)", "underestimated stiffness"),
    ("plan_optimize(P.replace(arm_error=0.1), C, t_final=0.05)", "has no arm"),
    ("simulate(P.replace(payload=0.5), t_final=0.05)", "has no arm"),
    ("pareto_front(P.replace(k_e_error=-0.1), [1e6], t_final=0.05, steps=0)", "underestimated stiffness"),
])
def test_rule3_what_the_reduced_model_leaves_out_is_said_by_every_entry_point(ns, expr, warned):
    """The reduced model has no arm (arm_error, payload) and no fast mode (a stiffness
    underestimate's instability): asked for them, in its parameters, a grid or the
    scenarios, every entry point says so; the full model is asked without a word."""
    with pytest.warns(cfc_jax.CfcWarning, match=warned):
        eval(expr, ns)
    full = expr.replace("t_final=0.05", "model='full', t_final=0.05")
    with warnings.catch_warnings():
        warnings.simplefilter("error", cfc_jax.CfcWarning)
        if not full.startswith(("simulate", "pareto")):
            eval(full, ns)


# ------------------------------------------------------------------ rule 7

@pytest.mark.parametrize("expr,needle", cases.API_REFUSALS, ids=[e for e, _ in cases.API_REFUSALS])
def test_rule7_one_line_for_every_failure_a_user_causes(ns, expr, needle):
    refused(ns, expr, needle)


# ------------------------------------------------------------------ rule 6

def test_rule6_a_check_that_cannot_refuse_traced_values_warns_as_the_run_goes():
    """Under a vmap over the path's start the workspace cannot be checked beforehand: the run
    that leaves it comes back diverged, and a warning says why. Where the caller checked the
    concrete values before (optimize_gains), its compiled loss holds no such callback."""
    from cfc_jax._costs import make_loss

    p = cfc_jax.paper_params()
    run = jax.jit(jax.vmap(lambda c0: cfc_jax.simulate(p.replace(c0=c0), "full", t_final=0.05, save_every=50).diverged))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert not run(np.array([0.22, 0.25])).any()  # inside: no warning
    with pytest.warns(cfc_jax.CfcWarning, match="leaves the arm's workspace"):
        assert run(np.array([0.22, 0.9])).tolist() == [False, True]
    loss = make_loss(("k_k", "k_c"), "full", 0.05, 1e-4, 10, "mean", 0.1)
    program = jax.make_jaxpr(loss)(jnp.log(jnp.array([24000.0, 500.0])), jnp.zeros(1, bool), p, {},
                                   cfc_jax.tracking_cost())
    assert "callback" not in str(program)


@pytest.mark.parametrize("expr", cases.TRACED_REFUSALS)
def test_rule6_checks_hold_inside_jit_with_parameters_closed_over(ns, expr):
    eager = refused(ns, expr)
    with pytest.raises(InputError) as e:
        jax.jit(lambda: eval(expr, dict(ns)))()
    assert str(e.value) == eager


@pytest.mark.parametrize("expr,needle", cases.BATCHED_REFUSALS)
def test_rule6_batched_parameters_are_refused_saying_what_takes_a_batch(ns, expr, needle):
    refused(ns, expr, "batched", needle)


def test_the_hostile_pass_holds_at_least_150_cases():
    n = (len(CHOICE_CASES) + len(NUMBER_CASES) + len(cases.CLI_REFUSALS) + len(cases.TOML_REFUSALS)
         + len(cases.API_REFUSALS) + len(cases.TRACED_REFUSALS) + len(cases.BATCHED_REFUSALS))
    assert n >= 150


def test_rule7_a_coordinator_port_in_use_is_refused_before_jax_starts_its_service():
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        with pytest.raises(InputError, match=f"port {port} is in use"):
            cfc_jax.start_processes(f"127.0.0.1:{port}", 2, 0, timeout=5)


@pytest.mark.parametrize("command", [["simulate"], ["sweep", "--grid", "k_k=1,2"], ["optimize"], ["reproduce"]])
@pytest.mark.parametrize("link", ["dangling", "loop"])
def test_rules_7_8_an_output_folder_on_a_broken_link_is_refused_in_one_line(cli, tmp_path, command, link):
    out = tmp_path / link
    os.symlink(tmp_path / ("nowhere" if link == "dangling" else link), out)
    one_line_refusal(*cli(*command, "--out", str(out)), ["symbolic link to nothing"])
    assert os.path.islink(out) and not os.path.exists(out)


def test_rule7_one_batch_dimension_name_is_one_name(ns):
    batch = jax.vmap(lambda k: cfc_jax.simulate(ns["Q"].replace(k_k=k), t_final=0.05))(jnp.array([1e3, 2e3, 3e3]))
    ds = batch.to_xarray(batch_dims="k_k", coords={"k_k": [1e3, 2e3, 3e3]})
    assert ds["xi"].dims == ("k_k", "t") and ds["k_k"].values.tolist() == [1e3, 2e3, 3e3]
    for dims, needle in [(("t",), "'t'"), (("joint",), "'joint'"), ("", "names"), ((1,), "names"),
                         (("a", "b"), "1 batch axes")]:
        with pytest.raises(InputError, match=needle):
            batch.to_xarray(batch_dims=dims)
    with pytest.raises(InputError, match="k_k"):
        batch.to_xarray(batch_dims="k_k", coords={"k_k": [1.0, 2.0]})


def test_rule7_print_config_json_prints_json(cli, capsys):
    from cfc_jax.cli import main

    capsys.readouterr()
    assert main(["simulate", "--set", "k_c=80", "--set", "control_period=1e-3", "--print-config", "--json"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["params"]["k_c"] == 80 and printed["control_period"] == 1e-3 and printed["dtype"] == "float64"


# ------------------------------------------------------------------ rule 3

def test_rule3_the_full_models_twins_hold_every_mismatch_that_was_simulated():
    """A sweep over the payload, the arm model's error and the stiffness estimate's error: each
    run's end state equals its twin (the arm errors' residual force and the mismatch
    included), in the sweep's twins and in ``cfc_jax.twin``. Without the residual force the
    twin of a 0.5 kg payload would be off by 0.2 N (measured here: 0.196 N). A stiffness
    underestimate by half is unstable against the default force filter where the arm starts
    (cfc_jax.modes): those runs diverge, and their twins say they cannot end at rest.
    (An arm error of 0.1 or more makes the tangential loop unstable at rest: see
    test_rule3_a_twin_holds_only_where_the_whole_loop_is_stable_at_rest.)"""
    p = cfc_jax.paper_params()
    grid = {"payload": [0.0, 0.5], "arm_error": [0.0, 0.05], "k_e_error": [-0.5, 0.0, 0.2]}
    res = cfc_jax.sweep(p, grid, model="full", t_final=2.0, n_save=20, progress=False)
    unstable = np.zeros(res.shape, bool)
    unstable[..., 0] = True
    assert (res.diverged == unstable).all() and (res.closed_form["at_rest"] == ~unstable).all()
    for k, tol in (("xi_ss", 1e-7), ("F_err_ss", 1e-4)):
        np.testing.assert_allclose(res.metrics[k][~unstable], res.closed_form[k][~unstable], rtol=0, atol=tol)
    assert np.isnan(res.closed_form["xi_ss"][unstable]).all()
    # the same twins, one by one
    for idx in np.ndindex(*res.shape):
        q = p.replace(**{k: v[i] for (k, v), i in zip(grid.items(), idx)})
        tw = cfc_jax.twin(q, "full", 2.0)
        sweeps = res.closed_form["F_err_ss"][idx]
        assert float(tw.steady.F_err) == pytest.approx(sweeps, rel=1e-12, abs=1e-15) if tw.holds else np.isnan(sweeps)
        assert (float(tw.F_bias) != 0.0) == (q.payload != 0 or q.arm_error != 0)
        assert bool(tw.stable) == (not unstable[idx])
    moved = res.closed_form["F_err_ss"][1, 0, 1] - float(cfc_jax.steady_state(p.replace(payload=0.5)).F_err)
    assert abs(moved) > 0.1


@pytest.mark.parametrize("fields, diverges", [(dict(k_P=10.0, arm_error=0.2), True), (dict(k_P=10.0), False),
                                             (dict(arm_error=0.05), False), (dict(payload=0.5), False)])
def test_rule3_a_twin_holds_only_where_the_whole_loop_is_stable_at_rest(fields, diverges):
    """The normal loop's analysis (loop_stable) leaves out the tangential loop and the arm's
    model errors: with k_P = 10 and arm_error = 0.2 the full loop has a pair of eigenvalues at
    +0.97 +- 3.3j 1/s where the tool rests and the run diverges at 0.87 s, while each change
    alone leaves it stable. The twin says so (rest_stable: the eigenvalues of the whole loop's
    Jacobian), in cfc_jax.twin and in a sweep's twins."""
    p = cfc_jax.paper_params(profile="uniform", **fields)
    r = cfc_jax.simulate(p, "full", t_final=1.0)
    assert bool(r.diverged) == diverges
    tw = cfc_jax.twin(p, "full", 1.0)
    assert bool(tw.stable) is not diverges and bool(tw.at_rest) is not diverges
    assert bool(cfc_jax.twin(p, "reduced", 1.0).stable)  # the reduced model has no arm


@pytest.mark.parametrize("profile", cfc_jax.PROFILES)
@pytest.mark.parametrize("t_final", [5.0, 10.0])
def test_rule3_a_twin_for_every_profile_where_the_run_ends_at_rest_and_none_where_it_cannot(profile, t_final):
    """At 5 s the tool is half way along its path (over the ramp's slope, over the sine's
    waves, in the cavity, past the step), at 10 s it has stopped beyond the defect. Where the
    surface under the tool is still, the run's end equals the twin at the surface under it;
    where it moves, the twin says it is not at rest."""
    q = cfc_jax.case_study_params(profile=profile)
    tw = cfc_jax.twin(q, "reduced", t_final)
    x_end = float(cfc_jax.desired_tangential(q, t_final)[0])
    assert float(tw.h_end) == pytest.approx(float(cfc_jax.surface(q, x_end)), abs=1e-15)
    moving = profile in ("ramp", "sine") and t_final == 5.0
    assert bool(tw.at_rest) is not moving
    if not moving:
        r = cfc_jax.simulate(q, t_final=t_final)
        assert float(r.xi[-1]) == pytest.approx(float(tw.steady.xi), rel=1e-6, abs=1e-12)
        assert float(r.F_err[-1]) == pytest.approx(float(tw.steady.F_err), rel=1e-6, abs=1e-9)


def test_rule3_the_command_line_shows_the_twin_of_what_ran_or_says_there_is_none(cli, capsys, tmp_path):
    from cfc_jax.cli import main

    args = ["--set", "payload=0.5", "--set", "arm_error=0.05", "--set", "t_final=2", "--quiet", "--json"]
    capsys.readouterr()
    assert main(["simulate", "--model", "full", *args, "--out", str(tmp_path / "a")]) == 0
    summary = json.loads(capsys.readouterr().out)
    tw = cfc_jax.twin(cfc_jax.paper_params(payload=0.5, arm_error=0.05), "full", 2.0)
    shown = summary["closed_form"]["full"]
    assert shown["F_err"] == pytest.approx(float(tw.steady.F_err), rel=1e-12)
    assert shown["F_bias"] == pytest.approx(float(tw.F_bias), rel=1e-12) and shown["at_rest"]
    assert abs(summary["full"]["end_steady"]["F_err"] - shown["F_err"]) < 1e-4
    # the ramp's slope under the tool at the end: no steady twin, and the text says so
    assert main(["simulate", "--model", "reduced", "--set", "profile=ramp", "--set", "t_final=5", "--quiet",
                 "--out", str(tmp_path / "b")]) == 0
    text = capsys.readouterr().out
    line = next(ln for ln in text.splitlines() if "closed form" in ln.lower() or "twin" in ln.lower())
    assert "none" in line and "steady" in line, text
    assert json.loads((tmp_path / "b" / "summary.json").read_text())["closed_form"]["reduced"]["at_rest"] is False
    # the article's values of section 5.2 (in the cavity) and the labelled windows only where the
    # run is where they were taken: a 2 s run has not reached the cavity, a uniform defect has no flat
    for extra, where in [([], "paper"), (["--set", "t_final=2"], "before the cavity"),
                         (["--set", "t_final=4.2"], "over the edge"), (["--set", "profile=uniform"], "no flat")]:
        assert main(["simulate", "--model", "reduced", *extra, "--out", str(tmp_path / where)]) == 0
        text = capsys.readouterr().out
        s = json.loads((tmp_path / where / "summary.json").read_text())["reduced"]
        assert ("flat_steady" in s) == (where in ("paper", "over the edge"))
        assert ("defect_steady" in s) == (where in ("paper", "no flat")), (where, s)
        assert ("paper (5.2)" in text) == (where == "paper"), text


# ------------------------------------------------------------------ rule 4

@pytest.mark.parametrize("grid,kw", [
    ({"k_k": [1000, 2000.5], "k_c": (400, 500)}, {}),
    ({"h": np.array([0.0, -1e-3])}, {"model": "full", "t_final": 0.2, "dt": 1e-4}),
    ({"k_c": [450.0, 500.0]}, {"model": "full", "t_final": 0.2, "dt": 1e-4, "key": jax.random.key(7),
                               "board": cfc_jax.Board(control_period=2e-4, sensor_period=1e-4, delay=1)}),
])
def test_rule4_a_sweeps_identity_is_its_own_json_round_trip(grid, kw):
    p = cfc_jax.paper_params(sigma_F=0.05) if "key" in kw else cfc_jax.paper_params()
    plan = cfc_jax.plan_sweep(p, grid, **{"t_final": 0.5, **kw})
    assert json.loads(json.dumps(plan.identity)) == plan.identity
    again = cfc_jax.plan_sweep(p, {k: list(np.asarray(v, dtype=float)) for k, v in grid.items()},
                               **{"t_final": 0.5, **kw})
    assert again.identity_sha256 == plan.identity_sha256


def test_rule4_a_noisy_sweep_on_a_board_resumes_from_its_store(tmp_path):
    p = cfc_jax.paper_params(sigma_F=0.05, w_f=500.0)
    kw = dict(model="full", t_final=0.2, dt=1e-4, n_save=20, progress=False, key=jax.random.key(3),
              board=cfc_jax.Board(control_period=1e-3, sensor_period=1e-4), out=str(tmp_path / "s"))
    first = cfc_jax.sweep(p, {"k_c": [450.0, 500.0]}, **kw)
    again = cfc_jax.sweep(p, {"k_c": (450.0, 500.0)}, **kw)
    assert first.info["computed"] == 2 and again.info["computed"] == 0
    for k in first.metrics:
        np.testing.assert_array_equal(first.metrics[k], again.metrics[k])


@pytest.mark.parametrize("setting", [
    ["--model", "reduced", "--float32", "--set", "k_c=80"],
    ["--model", "full", "--set", "control_period=2e-4", "--set", "sensor_period=1e-4", "--set", "sigma_F=0.05",
     "--set", "seed=5", "--set", "w_f=500"],
])
def test_rule4_a_rerun_from_the_recorded_scenario_reruns(capsys, tmp_path, setting):
    from cfc_jax.cli import main

    first, second = tmp_path / "first", tmp_path / "second"
    assert main(["simulate", *setting, "--set", "t_final=0.3", "--quiet", "--out", str(first)]) == 0
    assert main(["simulate", "--config", str(first / "scenario.toml"), "--quiet", "--out", str(second)]) == 0
    capsys.readouterr()
    assert (second / "scenario.toml").read_text() == (first / "scenario.toml").read_text()
    a, b = (json.loads((d / "summary.json").read_text()) for d in (first, second))
    assert a["dtype"] == b["dtype"] == ("float32" if "--float32" in setting else "float64")
    model = setting[1]
    assert a[model]["end_steady"] == b[model]["end_steady"]


# ------------------------------------------------------------------ rule 5

def _filter_expm(w, z, T):
    from scipy.linalg import expm

    A = np.array([[0.0, 1.0, 0.0], [-w * w, -2 * z * w, w * w], [0.0, 0.0, 0.0]])
    E = expm(A * T)
    return E[:2, :2], E[:2, 2]


def test_rule5_the_force_filter_over_a_period_is_finite_and_exact_for_every_legal_setting():
    """``Phi = e^{A T}``, ``Gamma`` of the board's estimator over w_f T from 1e-8 to 1e4 and
    zeta_f from 1e-3 to 1e4 (critical damping and its neighbours included): finite; a semigroup
    (two periods are one period twice); equal to SciPy's matrix exponential where that is
    accurate (w_f T and zeta_f w_f T up to 20); continuous across the branches at zeta_f = 1;
    derivatives finite and equal to central differences."""
    from cfc_jax._board import estimator_matrices

    w = 2000.0
    zetas = [1e-3, 0.2, 0.999, 1 - 1e-7, 1.0, 1 + 1e-7, 1.001, 3.0, 50.0, 1e4]
    periods = np.logspace(-8, 4, 25) / w
    Z, TT = (a.ravel() for a in np.meshgrid(zetas, periods, indexing="ij"))
    base = cfc_jax.paper_params(w_f=w)
    filt = jax.jit(jax.vmap(lambda z, T: estimator_matrices(base.replace(zeta_f=z), T)))
    one, two = (filt(jnp.asarray(Z), s * jnp.asarray(TT)) for s in (1.0, 2.0))
    for i, (z, T) in enumerate(zip(Z, TT)):
        Phi, Gam, Phi2, Gam2 = (np.asarray(a[i]) for a in (*one, *two))
        assert np.all(np.isfinite(Phi)) and np.all(np.isfinite(Gam)), (z, T)
        scale = np.abs(Phi2).max() + 1e-300
        np.testing.assert_allclose(Phi @ Phi, Phi2, rtol=0, atol=1e-11 * scale + 1e-300)
        np.testing.assert_allclose(Phi @ Gam + Gam, Gam2, rtol=0, atol=1e-11 * (np.abs(Gam2).max() + 1e-300))
        if w * T <= 20 and z * w * T <= 20:
            E, G = _filter_expm(w, z, T)
            np.testing.assert_allclose(Phi, E, rtol=0, atol=1e-11 * (np.abs(E).max() + 1e-300))
            np.testing.assert_allclose(Gam, G, rtol=0, atol=1e-11 * (np.abs(G).max() + 1e-300))
    T = 1e-4
    crit = np.asarray(estimator_matrices(cfc_jax.paper_params(w_f=w, zeta_f=1.0), T)[0])
    for z in (1 - 1e-9, 1 + 1e-9):
        near = np.asarray(estimator_matrices(cfc_jax.paper_params(w_f=w, zeta_f=z), T)[0])
        np.testing.assert_allclose(near, crit, rtol=1e-7, atol=1e-7 * np.abs(crit).max())

    def phi_sum(v):
        Phi, Gam = estimator_matrices(cfc_jax.paper_params(w_f=v[0], zeta_f=v[1]), T)
        return jnp.sum(Phi * jnp.array([[1.0, 1e-3], [1e-7, 1.0]])) + Gam[1] * 1e-4

    for z in (0.5, 1.0, 3.0, 1e3):
        v = np.array([w, z])
        g = np.asarray(jax.grad(phi_sum)(jnp.asarray(v)))
        assert np.all(np.isfinite(g))
        for i in range(2):
            h = 1e-5 * v[i]
            e = np.zeros(2)
            e[i] = h
            fd = (float(phi_sum(jnp.asarray(v + e))) - float(phi_sum(jnp.asarray(v - e)))) / (2 * h)
            assert g[i] == pytest.approx(fd, rel=1e-5, abs=1e-12), (z, i)


def test_rule5_zero_start_gains_are_refused_not_taken_to_the_log(ns):
    for expr in ("optimize_gains(P.replace(k_k=0.0), C, steps=1, t_final=0.05)",
                 "pareto_front(P.replace(k_k=0.0), [1.0], steps=1, t_final=0.05)",
                 "optimize_gains(P.replace(k_FV=0.0), C, gains=('k_FV',), steps=1, t_final=0.05)"):
        refused(ns, expr, "log")


@pytest.mark.parametrize("t", [1e39, [1.0, 1e39], np.array([1e39])])
def test_rule5_a_number_beyond_float32_is_refused_where_jax_computes_in_float32(t):
    from helpers import enable_x64

    with enable_x64(False):
        with pytest.raises(InputError, match="t overflows float32"):
            cfc_jax.closed_form(cfc_jax.paper_params(), t)

@pytest.mark.parametrize("expr", ["sincos(1e39)", "combined_force_control(P, 1e39, 0.0, 0.0, 0.0)",
                                  "rollout_metrics(P, model='reduced', integrator='rk4', dt=1e39, n_seg=2, save_every=1)",
                                  "reduced_normal_rate(P, -1e39, 0.0, 0.0, 1.0, 0.0, 0.0)"])
def test_rule5_a_physics_argument_beyond_float32_is_refused_where_jax_computes_in_float32(expr):
    from helpers import enable_x64

    with enable_x64(False):
        ns = {n: getattr(cfc_jax, n) for n in cfc_jax.__all__}
        ns["P"] = cfc_jax.paper_params()
        with pytest.raises(InputError, match="overflows float32"):
            eval(expr, ns)


def test_rule2_an_integer_beyond_64_bits_is_a_real_number():
    p = cfc_jax.paper_params()
    assert float(p.replace(k_k=10**20).k_k) == 1e20
    s, c = cfc_jax.sincos(2**70)  # (taken as 2.0**70; beyond the range sincos is accurate in)
    assert np.isfinite(float(s)) and float(s) ** 2 + float(c) ** 2 == pytest.approx(1.0, abs=1e-9)


@pytest.mark.parametrize("weights, said", [(dict(w_F=1e39), "w_F = 1e+39 overflows float32"),
                                           (dict(w_xi=1e-46), "w_xi = 1e-46 computes as 0 in float32")])
def test_rule5_a_cost_weight_beyond_float32_is_refused_where_jax_computes_in_float32(weights, said):
    from helpers import enable_x64

    with enable_x64(False):
        with pytest.raises(InputError, match=re.escape(said)):
            cfc_jax.tracking_cost(**weights)


def test_rule2_a_cost_window_given_as_a_0d_array_is_its_time():
    r = cfc_jax.simulate(cfc_jax.paper_params(), t_final=0.1)
    plain = float(cfc_jax.tracking_cost(t_start=0.05, t_end=0.08)(r))
    for a, b in ((np.array(0.05), np.float64(0.08)), (jnp.array(0.05), jnp.array(0.08))):
        assert float(cfc_jax.tracking_cost(t_start=a, t_end=b)(r)) == pytest.approx(plain, rel=1e-6)


def test_rule5_a_traced_nan_gives_nan_closed_forms_not_a_plausible_number():
    p = cfc_jax.paper_params()
    for f in (lambda h: cfc_jax.steady_state(p, h=h).xi, lambda h: cfc_jax.steady_state(p, h=h).F_err,
              lambda h: cfc_jax.edge_jump(p, h=h), lambda h: cfc_jax.peak_rate(p, h=h)):
        assert np.isnan(float(jax.jit(f)(np.nan))) and np.isfinite(float(jax.jit(f)(-0.005)))


@pytest.mark.parametrize("fields", [dict(k_e=1e7), dict(k_k=0.0, k_c=0.1)])
def test_rule5_a_step_that_overshoots_at_contact_warns_and_the_automatic_step_does_not(fields):
    """The reduced loop's rate jumps where the tool meets the surface; a step across the jump
    presses the surface too far: at 1 ms the first force of a 10 N press on k_e = 1e7 was -94 N,
    and with k_c = 0.1 (approaching at 100 m/s) -47 N. That step warns; dt='auto' steps short
    enough that the force never passes the closed form's -10 N by more than round-off."""
    p = cfc_jax.paper_params(profile="uniform", h=0.0, **fields)
    with pytest.warns(cfc_jax.CfcWarning, match="making contact at"):
        r = cfc_jax.simulate(p, t_final=0.1, dt=1e-3, save_every=1)
    assert float(np.min(r.F_en)) < 3 * float(p.F_end)  # the overshoot the warning is about
    r = cfc_jax.simulate(p, t_final=0.1, dt="auto", save_every=1)
    assert float(np.min(r.F_en)) >= float(p.F_end) * (1 + 1e-6)
    with pytest.warns(cfc_jax.CfcWarning, match="making contact at"):
        cfc_jax.plan_sweep(p, {"k_FP": [1.0, 2.0]}, t_final=0.1, dt=1e-3)
    assert cfc_jax.plan_sweep(p, {"k_FP": [1.0, 2.0]}, t_final=0.1).dt < 1e-3


@pytest.mark.parametrize("w_edge, warns", [(1e-6, True), (1e-3, False)])
def test_rule5_a_step_longer_than_the_edge_takes_to_cross_warns_and_the_automatic_step_resolves_it(w_edge, warns):
    """A 1 um edge at 0.03 m/s is crossed in 33 us: at 1 ms xi_dot_max came out 2.4x its
    converged value. That step warns (where the run crosses the edge), dt='auto' resolves the
    edge; the default 1 mm edge (33 ms) changes nothing."""
    p = cfc_jax.paper_params(w_edge=w_edge)
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        plan = cfc_jax.plan_sweep(p, {"k_c": [500.0]}, t_final=6.0, dt=1e-3)
        cfc_jax.plan_sweep(p, {"k_c": [500.0]}, t_final=2.0, dt=1e-3)  # ends before the edge
    assert [("w_edge" in str(w.message)) for w in seen] == ([True] if warns else [])
    auto = cfc_jax.plan_sweep(p, {"k_c": [500.0]}, t_final=6.0).dt
    assert auto <= w_edge / float(p.v_max) and (auto == 1e-3) == (not warns) and plan.dt == 1e-3


@pytest.mark.parametrize("gains", [dict(k_FP=1e200), dict(k_FV=1e200), dict(k_FP=1e290, k_FV=1e290),
                                   dict(k_FP=1e-300), dict(k_FV=1e-300)])
def test_rule5_the_closed_forms_are_finite_for_gains_far_from_their_range(gains):
    """Gains up to where k_FP k_e or k_FV k_e stays 1e-12 below float64's largest number (larger
    ones are refused): every closed form finite, and the steady state the one its limit gives
    (force control alone for a huge k_FP: F_en = F_end)."""
    p = cfc_jax.paper_params(**gains)
    s = cfc_jax.steady_state(p)
    c = cfc_jax.closed_form(p, np.array([0.0, 0.5, 5.0, 1e6]))
    for v in (*s, *c, cfc_jax.peak_rate(p), cfc_jax.edge_jump(p), cfc_jax.contact_margin(p)):
        assert np.all(np.isfinite(np.asarray(v, dtype=float))), (gains, v)
    if gains.get("k_FP", 0) > 1e100:
        assert float(s.F_en) == pytest.approx(float(p.F_end), rel=1e-12)


@pytest.mark.parametrize("field, value", [("k_c", 1e-40), ("k_e", [1.0, 1e-39]), ("w_f", 1e-45)])
def test_rule5_a_field_that_must_be_positive_and_that_float32_computes_as_zero_is_refused_naming_it(field, value):
    """(A field that may be 0, such as h or k_FV, computes as 0 when below the smallest normal
    number: within the value itself of what was asked.)"""
    from helpers import enable_x64

    with enable_x64(False):
        with pytest.raises(InputError, match=f"Params.{field} = .* below the smallest normal float32"):
            cfc_jax.paper_params(**{field: value})
        assert float(np.max(getattr(cfc_jax.paper_params(**{field: np.float64(1e-30)}), field))) > 0


def test_rule5_a_tracking_cost_over_no_finite_sample_is_nan_and_its_derivative_set_aside_is_zero():
    p = cfc_jax.paper_params()
    r = cfc_jax.simulate(p, t_final=0.05)
    assert np.isfinite(float(cfc_jax.tracking_cost()(r)))
    assert np.isnan(float(cfc_jax.tracking_cost(t_start=1.0)(r)))  # the window is past the run
    assert np.isnan(float(cfc_jax.tracking_cost()(r._replace(F_err=r.F_err * np.nan))))  # every sample NaN

    def set_aside(k_k):  # a scenario whose window is empty, left out as optimize_gains leaves out a diverged one
        loss = cfc_jax.tracking_cost(t_start=1.0)(cfc_jax.simulate(p.replace(k_k=k_k), t_final=0.05))
        return jnp.where(jnp.isfinite(loss), loss, 0.0)

    assert float(jax.grad(set_aside)(float(p.k_k))) == 0.0


def test_rule3_no_twin_where_the_closed_forms_do_not_hold():
    """Smooth contact (the closed forms are of exact contact), a loop without a finite rest
    point (k_k = 0 pulled off the surface), and a horizon far past the path's end."""
    p = cfc_jax.paper_params()
    smooth = cfc_jax.twin(p.replace(eps_contact=0.005), "reduced", 10.0)
    assert bool(smooth.at_rest) and not bool(smooth.exact) and not bool(smooth.holds)
    drift = cfc_jax.twin(cfc_jax.case_study_params(k_k=0.0, F_end=10.0), "reduced", 10.0)
    assert not bool(drift.at_rest) and float(drift.F_bias) == 0.0
    far = cfc_jax.twin(p, "full", 1e17)
    assert float(far.h_end) == float(cfc_jax.twin(p, "full", 100.0).h_end) == pytest.approx(float(p.h))
    res = cfc_jax.sweep(p, {"eps_contact": [0.0, 0.005]}, t_final=10.0, progress=False)
    assert res.closed_form["exact"].tolist() == [True, False]
    assert np.isfinite(res.closed_form["F_err_ss"][0]) and np.isnan(res.closed_form["F_err_ss"][1])
    # the paper's 1 mm edge is crossed in ~0.1 s, against a loop time constant of ~0.01 s: the
    # defect window's peak rate is not a sharp step's, so no peak-rate twin beside it
    assert np.isfinite(res.xi_dot_max).all() and np.isnan(res.closed_form["xi_dot_max"]).all()
    # at a trough of a waviness passed at speed the surface's rate is zero for an instant only
    wavy = cfc_jax.case_study_params(profile="sine", L_defect=0.02)
    assert not bool(cfc_jax.twin(wavy, "reduced", 5.667).at_rest) and bool(cfc_jax.twin(wavy, "reduced", 10.0).at_rest)
    # an arm that cannot reach the path has no rest to come to
    assert not bool(cfc_jax.twin(p.replace(c0=0.6), "full").stable)
    # a response before the start does not exist, also where t is traced
    assert np.isnan(float(jax.jit(lambda t: cfc_jax.closed_form(p, t).xi)(-1.0)))
    sharp = cfc_jax.case_study_params(k_FP=0.8, w_edge=2e-6)
    assert bool(cfc_jax.sharp_edge(sharp, 4.5))
    for q, t_final in [(sharp, 1.0),  # the run ends before the path reaches the defect
                       (sharp.replace(c0=0.29), 4.5),  # the path starts past the edge
                       (sharp.replace(t_c1=4.0, t_c2=2.0), 4.5),  # the path moves backward
                       (sharp.replace(w_edge=2e-4), 4.5)]:  # an edge 100 times wider
        assert not bool(cfc_jax.sharp_edge(q, t_final)), q


def test_rule4_a_store_is_resumed_only_by_the_same_grid_in_the_same_order(tmp_path):
    p, out = cfc_jax.paper_params(), str(tmp_path / "s")
    first = cfc_jax.sweep(p, {"k_k": [1e3, 2e3], "k_c": [400.0, 500.0, 600.0]}, t_final=0.05, out=out, progress=False)
    with pytest.raises(InputError, match="axis_order"):
        cfc_jax.sweep(p, {"k_c": [400.0, 500.0, 600.0], "k_k": [1e3, 2e3]}, t_final=0.05, out=out, progress=False)
    again = cfc_jax.sweep(p, {"k_k": (1e3, 2e3), "k_c": np.array([400.0, 500.0, 600.0])}, t_final=0.05, out=out,
                          progress=False)
    assert again.info["computed"] == 0
    np.testing.assert_array_equal(first.xi_ss, again.xi_ss)


@pytest.mark.parametrize("damage, said", [("manifest", "holds a different sweep"), ("chunk", "is damaged or foreign")])
def test_rule8_a_rerun_refused_by_its_store_writes_nothing(capsys, tmp_path, damage, said):
    """An interrupted sweep's folder whose store holds another sweep (here its manifest's
    identity edited, as another code version would leave it) or a damaged chunk: refused
    before VERSION or scenario.toml is rewritten."""
    from cfc_jax.cli import main

    out = tmp_path / "o"
    args = ["sweep", "--grid", "k_k=1000:3000:4", "--set", "t_final=0.05", "--quiet", "--out", str(out)]
    assert main(args) == 0
    os.remove(out / "summary.json")
    if damage == "manifest":
        manifest = out / "sweep" / "manifest.json"
        m = json.loads(manifest.read_text())
        m["identity"]["t_final"] = 0.06
        manifest.write_text(json.dumps(m))
    else:
        next((out / "sweep" / "chunks").iterdir()).write_text("garbage\n")
    (out / "VERSION").write_text("the version that wrote the store\n")
    before = {f: (out / f).read_bytes() for f in ("VERSION", "scenario.toml")}
    capsys.readouterr()
    assert main(args) == 2
    assert said in capsys.readouterr().err
    assert {f: (out / f).read_bytes() for f in before} == before


def test_rule4_a_chunked_sweep_resumes_from_its_own_scenario_file(capsys, tmp_path):
    from cfc_jax.cli import main

    out = tmp_path / "o"
    args = ["--grid", "k_k=1000:3000:40", "--set", "t_final=0.05", "--quiet", "--json"]
    assert main(["sweep", *args, "--chunk-size", "16", "--out", str(out)]) == 0
    for f in ("summary.json", "sweep/result.npz"):
        os.remove(out / f)
    chunks = sorted((out / "sweep" / "chunks").iterdir())
    os.remove(chunks[-1])
    capsys.readouterr()
    assert main(["sweep", "--config", str(out / "scenario.toml"), "--quiet", "--json", "--out", str(out)]) == 0
    assert json.loads(capsys.readouterr().out)["computed"] == 40 - 16 * (len(chunks) - 1)


def test_rule5_a_cost_that_is_not_finite_stops_the_optimization_with_a_warning(ns):
    with pytest.warns(cfc_jax.CfcWarning, match="non-finite"):
        res = cfc_jax.optimize_gains(ns["Q"], lambda r: jnp.nan * jnp.sum(r.xi), steps=2, t_final=0.05)
    assert res.info["stopped"] is not None and "non-finite" in res.info["stopped"]


def test_rule4_a_checkpoint_is_keyed_on_what_the_cost_is_bound_to():
    import functools

    from cfc_jax._optimize import _fingerprint

    def cost(r, w):
        return w * jnp.mean(r.F_err**2)

    w = 1.0
    closing = lambda r: w * jnp.mean(r.F_err**2)  # noqa: E731
    before = _fingerprint(closing)
    w = 1000.0
    assert _fingerprint(closing) != before
    assert _fingerprint(functools.partial(cost, w=1.0)) != _fingerprint(functools.partial(cost, w=2.0))
    assert _fingerprint(cfc_jax.tracking_cost(1.0)) != _fingerprint(cfc_jax.tracking_cost(2.0))
    # arrays of more than 1000 elements, which repr elides, by every value
    make = lambda w: (lambda r: jnp.mean(w * r.F_err**2))  # noqa: E731
    w1 = np.ones(1001)
    w2 = w1.copy()
    w2[500] = 2.0
    assert _fingerprint(make(jnp.asarray(w1))) != _fingerprint(make(jnp.asarray(w2)))
    assert _fingerprint(functools.partial(cost, w=w1)) != _fingerprint(functools.partial(cost, w=w2))
    # a number the cost reads from its module's globals
    global _WEIGHT
    _WEIGHT = 1.0
    before = _fingerprint(_global_cost)
    _WEIGHT = 1e-3
    assert _fingerprint(_global_cost) != before


_WEIGHT = 1.0


def _global_cost(r):
    return _WEIGHT * jnp.mean(r.F_err**2)


def test_rule4_an_optimization_reads_the_cost_globals_of_now_not_of_its_first_call():
    p = cfc_jax.paper_params(k_k=5000.0, k_c=100.0)
    global _WEIGHT
    _WEIGHT = 1.0
    kw = dict(gains=("k_k",), steps=0, t_final=0.5, progress=False)
    a = cfc_jax.optimize_gains(p, _global_cost, **kw).loss
    _WEIGHT = 1e-3
    b = cfc_jax.optimize_gains(p, _global_cost, **kw).loss
    assert b == pytest.approx(1e-3 * a, rel=1e-12)


FINGERPRINTS = """
import optax, cfc_jax
from cfc_jax._optimize import _fingerprint
for opt in (cfc_jax.adam_optimizer(10), optax.adam(1e-2), optax.adam(2e-2), optax.chain(optax.clip(1.0), optax.sgd(0.1))):
    print(_fingerprint(opt.update))
"""


def test_rule4_a_checkpoint_of_any_optax_optimizer_is_keyed_alike_in_every_process():
    """The identity of an optimizer (in a checkpoint's key) is the same in a fresh interpreter,
    where its functions lie at other addresses, and differs with its settings."""
    import contextlib
    import io

    from helpers import run_python

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        exec(FINGERPRINTS, {})
    here, there = buf.getvalue().split(), run_python(FINGERPRINTS).stdout.split()
    assert here == there and len(here) == 4 and len(set(here)) == 4


def test_rule3_the_path_is_where_it_ends_at_any_time():
    p = cfc_jax.paper_params()
    end = float(cfc_jax.desired_tangential(p, 100.0)[0])
    assert end == pytest.approx(float(p.c0) + float(p.v_max) * (float(p.t_c2) - float(p.t_c1)), rel=1e-9)
    traced = jax.jit(cfc_jax.desired_tangential)
    for t in (1e6, 1e15, 1e17, 1e300):
        assert float(cfc_jax.desired_tangential(p, t)[0]) == end
        assert float(traced(p, t)[0]) == end and float(traced(p, t)[1]) < 1e-15  # still, also under jit
    # before the path is still, the clamp leaves t as it is: the same bits eagerly and traced
    ts = np.linspace(0.0, float(p.t_c2) + 1.0, 50)
    np.testing.assert_array_equal(np.asarray(traced(p, ts)[0]), np.asarray(cfc_jax.desired_tangential(p, ts)[0]))
    assert float(jax.jit(lambda: cfc_jax.twin(p, "reduced", 1e17).h_end)()) == float(p.h)
