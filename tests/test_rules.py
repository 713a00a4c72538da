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


# ------------------------------------------------------------------ rule 7

@pytest.mark.parametrize("expr,needle", cases.API_REFUSALS, ids=[e for e, _ in cases.API_REFUSALS])
def test_rule7_one_line_for_every_failure_a_user_causes(ns, expr, needle):
    refused(ns, expr, needle)


# ------------------------------------------------------------------ rule 6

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
