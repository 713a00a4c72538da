"""The command line: the README's main job end to end; bad input refused with exit code 2 and
one readable line, no traceback, before anything is written; output folders recorded, never
overwritten by accident, resumed after a kill to the same result."""

import json
import os

import pytest
from helpers import CLI, kill_after_chunks, kill_when, run_cli


class Run:
    """What one in-process ``cfc-jax`` call returned and printed."""

    def __init__(self, returncode, stdout, stderr):
        self.returncode, self.stdout, self.stderr = returncode, stdout, stderr


@pytest.fixture
def run(capsys):
    """The real command line, in this process (no JAX import per call): ``run(*argv)``."""
    from cfc_jax.cli import main

    def call(*argv):
        capsys.readouterr()
        rc = main(list(argv))
        out = capsys.readouterr()
        return Run(rc, out.out, out.err)

    return call


def _refused(proc, *needles):
    assert proc.returncode == 2, (proc.returncode, proc.stdout, proc.stderr)
    assert "Traceback" not in proc.stderr
    lines = [ln for ln in proc.stderr.strip().splitlines() if ln.strip()]
    assert len(lines) == 1, proc.stderr
    for n in needles:
        assert n in proc.stderr, proc.stderr
    return proc.stderr


@pytest.mark.slow
def test_main_job_runs_and_writes_outputs(tmp_path):
    out = tmp_path / "res"
    proc = run_cli("simulate", "--out", str(out), "--set", "t_final=6", "--json", timeout=300)
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout)
    assert os.path.getsize(out / "fig14.png") > 10_000
    assert json.loads((out / "summary.json").read_text()) == summary
    for model in ("reduced", "full"):
        s = summary[model]
        assert not s["diverged"]
        # mean over t in [5, 6] s, 1 s into the cavity (from t = 4 s): the steady state of 5.2
        assert abs(s["defect_steady"]["F_err"] - (-4.8)) < 0.01
        assert abs(s["flat_steady"]["F_en"] - (-10.0)) < 1e-3


def test_help_and_bad_argument():
    proc = run_cli("simulate", "--help")
    assert proc.returncode == 0 and "example:" in proc.stdout
    proc = run_cli("simulate", "--model", "nope")
    assert proc.returncode == 2 and "invalid choice" in proc.stderr


@pytest.mark.parametrize(
    "args,needles",
    [
        (["simulate", "--set", "kk=100"], ["unknown name 'kk'", "'k_k'"]),
        (["simulate", "--set", "k_k=stiff"], ["k_k [N/m] must be a number"]),
        (["simulate", "--set", "k_c=0"], ["k_c [kg/s] must be > 0"]),
        (["simulate", "--set", "k_e=nan"], ["k_e must be finite"]),
        (["simulate", "--set", "t_final=-1"], ["t_final must be a positive"]),
        (["simulate", "--set", "model=fulll"], ["model must be one of", "Did you mean 'full'"]),
        (["simulate", "--set", "profile=stepp"], ["profile must be one of", "'step'"]),
        (["simulate", "--set", "dt=0.01", "--set", "model=full"], ["stability bound dt_max="]),
        (["simulate", "--set", "t_final=0.0005"], ["shorter than one step"]),
        (["simulate", "--set", "c0=0.5", "--set", "model=full"], ["leaves the arm's workspace"]),
        (["sweep", "--grid", "k_k=0:100:0"], ["is empty"]),
        (["sweep", "--grid", "k_k="], ["is empty"]),
        (["sweep", "--grid", "kk=1,2"], ["unknown parameter 'kk'", "'k_k'"]),
        (["sweep", "--grid", "k_c=10,-1"], ["k_c"]),
        (["sweep", "--grid", "k_c=1e-6,1"], ["sample-steps"]),
        (["sweep", "--grid", "k_k=0,1", "--set", "dt=0.01", "--set", "model=full"], ["stability bound"]),
        (["sweep"], ["sweep needs a grid"]),
        (["sweep", "--grid", "k_k=0,1", "--set", "model=both"], ["model = 'both' is for simulate"]),
        (["optimize", "--set", "optimize.gains=['kk']"], ["unknown parameter 'kk'"]),
        (["optimize", "--set", "optimize.stepz=3"], ["unknown optimize setting 'stepz'", "'steps'"]),
        (["optimize", "--set", "optimize.w_xi=-1"], ["optimize.w_xi must be >= 0"]),
        (["optimize", "--set", "optimize.t_start=20"], ["holds no saved sample"]),
        (["simulate", "--config", "does_not_exist.toml"], ["does not exist"]),
        (["simulate", "--set", "seed=9223372036854775808"], ["seed must be below 2**63"]),
    ],
)
def test_bad_input_is_refused_before_computing(run, tmp_path, args, needles):
    out = tmp_path / "out"
    _refused(run(*args, "--out", str(out)), *needles)
    assert not (out / "summary.json").exists()


@pytest.mark.parametrize(
    "make,needles",
    [
        (lambda d: (d / "f").write_text("x") and str(d / "f"), ["is a file, not a folder"]),
        (lambda d: (d / "f").write_text("x") and str(d / "f" / "sub"), ["is a file, so no folder can be made"]),
        (lambda d: "", ["--out is empty"]),
    ],
)
def test_bad_output_folders_get_one_line(run, tmp_path, make, needles):
    _refused(run("simulate", "--set", "t_final=0.01", "--out", make(tmp_path)), *needles)


@pytest.mark.parametrize(
    "text,needles",
    [
        (b"grid = 5\n", ["[grid] must be a table"]),
        (b"params = 5\n", ["[params] must be a table"]),
        (b'optimize = "x"\n', ["[optimize] must be a table"]),
        (b"t_final = 1.0\n# caf\xe9\n", ["not UTF-8"]),
    ],
)
def test_bad_config_files_get_one_line_naming_the_file(run, tmp_path, text, needles):
    cfg = tmp_path / "s.toml"
    cfg.write_bytes(text)
    _refused(run("sweep", "--config", str(cfg), "--out", str(tmp_path / "o")), *needles)
    _refused(run("simulate", "--config", str(tmp_path), "--out", str(tmp_path / "o")), "is a directory")


def test_malformed_and_misspelled_toml(run, tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("model = 'reduced'\n[params\nk_k = 1\n")
    _refused(run("simulate", "--config", str(bad), "--out", str(tmp_path / "o")), "is not valid TOML")
    typo = tmp_path / "typo.toml"
    typo.write_text("t_final = 1.0\n[param]\nk_k = 1.0\n")
    _refused(run("simulate", "--config", str(typo), "--out", str(tmp_path / "o")), "unknown key 'param'", "'params'")
    wrong = tmp_path / "wrong.toml"
    wrong.write_text("[params]\nk_k = '24000'\n")
    _refused(run("simulate", "--config", str(wrong), "--out", str(tmp_path / "o")), "k_k [N/m] must be a number")


def test_config_set_print_config_and_no_overwrite(run, tmp_path):
    cfg = tmp_path / "s.toml"
    cfg.write_text("t_final = 1.0\nmodel = 'reduced'\n[params]\nk_k = 5000.0\nh = -0.01\n")
    proc = run("simulate", "--config", str(cfg), "--set", "k_c=80", "--print-config")
    assert proc.returncode == 0
    assert "k_k = 5000.0" in proc.stdout and "k_c = 80.0" in proc.stdout and "t_final = 1.0" in proc.stdout
    out = tmp_path / "run"
    proc = run("simulate", "--config", str(cfg), "--set", "k_c=80", "--out", str(out), "--quiet")
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr == ""  # a normal run prints no warnings
    # the folder records the resolved scenario; rerunning it exactly gives the same result
    assert (out / "scenario.toml").read_text() == run("simulate", "--config", str(cfg), "--set", "k_c=80",
                                                      "--print-config").stdout
    version = (out / "VERSION").read_text()
    assert version.startswith("cfc_jax ") and "\ncommit " in version and "\nsource_sha256 " in version
    again = run("simulate", "--config", str(out / "scenario.toml"), "--out", str(tmp_path / "rerun"), "--json")
    assert again.returncode == 0
    # never overwritten without --force; another scenario's folder is refused
    _refused(run("simulate", "--config", str(cfg), "--set", "k_c=80", "--out", str(out)), "--force")
    _refused(run("simulate", "--config", str(cfg), "--set", "k_c=90", "--out", str(out)), "another scenario")
    assert run("simulate", "--config", str(cfg), "--set", "k_c=80", "--out", str(out), "--force").returncode == 0
    # an interrupted run (scenario.toml and VERSION, no summary.json) is taken up again
    os.unlink(out / "summary.json")
    assert run("simulate", "--config", str(cfg), "--set", "k_c=80", "--out", str(out)).returncode == 0


def test_the_recorded_model_is_the_one_that_ran(run, tmp_path):
    text = run("simulate", "--set", "model=full", "--model", "reduced", "--print-config").stdout
    assert 'model = "reduced"' in text
    out = tmp_path / "both"
    assert run("simulate", "--set", "t_final=0.05", "--out", str(out), "--quiet").returncode == 0
    assert 'model = "both"' in (out / "scenario.toml").read_text()
    rerun = run("simulate", "--config", str(out / "scenario.toml"), "--out", str(tmp_path / "again"), "--json")
    s = json.loads(rerun.stdout)
    assert "reduced" in s and "full" in s


def _strict(text):
    def no(c):
        raise AssertionError(f"{c} in JSON output")

    return json.loads(text, parse_constant=no)


def test_a_bouncing_loop_is_reported_as_not_settled(run, tmp_path):
    # k_e = 1e6: the in-contact loop is linearly unstable (mode +711 1/s) but the tool
    # bounces on and off the surface and stays bounded; dt = 1e-4 is inside the bound
    args = ["simulate", "--set", "model=full", "--set", "profile='uniform'", "--set", "h=0", "--set", "k_e=1e6",
            "--set", "t_final=0.2", "--set", "dt=1e-4"]
    proc = run(*args, "--out", str(tmp_path / "b"), "--json")
    s = _strict(proc.stdout)
    assert s["full"]["diverged"] is False and s["full"]["settled"] is False
    assert "contact made and lost" in s["full"]["not_settled_because"]
    text = run(*args, "--out", str(tmp_path / "b2")).stdout
    assert "NOT settled" in text and "no divergence, settled" not in text


def test_diverged_runs_give_valid_json_and_no_fake_deviation(run, tmp_path):
    unstable = ["--set", "model=full", "--set", "profile='uniform'", "--set", "h=0", "--set", "k_k=1e6",
                "--set", "k_c=1", "--set", "t_final=0.05"]
    s = _strict(run("simulate", *unstable, "--out", str(tmp_path / "s"), "--json").stdout)
    assert s["full"]["diverged"] is True and s["full"]["end_steady"]["xi"] is None
    assert _strict((tmp_path / "s" / "summary.json").read_text()) == s
    proc = run("sweep", *unstable, "--grid", "k_e=1000,2000", "--out", str(tmp_path / "w"), "--quiet")
    assert proc.returncode == 0, proc.stderr
    assert "none to report" in proc.stdout and "-1 m" not in proc.stdout
    summary = _strict((tmp_path / "w" / "summary.json").read_text())
    assert summary["n_diverged"] == 2 and summary["largest_xi_deviation_settled"] is None


def test_info(run):
    proc = run("info")
    assert proc.returncode == 0 and "jax:" in proc.stdout and "devices:" in proc.stdout


SWEEP = ["sweep", "--grid", "k_k=0:5000:16", "--grid", "k_e=500:4000:16", "--set", "t_final=3.0",
         "--set", "dt=0.0002", "--set", "base='case_study'", "--chunk-size", "16", "--quiet"]


@pytest.mark.slow
def test_sweep_killed_and_rerun_equals_uninterrupted(run, tmp_path):
    import numpy as np

    out = tmp_path / "killed"
    n_done = kill_after_chunks([*CLI, *SWEEP, "--out", str(out)], out / "sweep" / "chunks")
    assert 2 <= n_done < 16
    rerun = run(*SWEEP, "--out", str(out), "--json")
    assert rerun.returncode == 0, rerun.stderr
    assert f'"computed": {16 * (16 - n_done)}' in rerun.stdout
    fresh = run(*SWEEP, "--out", str(tmp_path / "fresh"))
    assert fresh.returncode == 0
    with np.load(out / "sweep" / "result.npz") as a, np.load(tmp_path / "fresh" / "sweep" / "result.npz") as b:
        for k in a.files:
            if k.startswith("metric:"):
                np.testing.assert_array_equal(a[k], b[k])
    # a different grid for the same folder is refused before computing (by its store, which names the axis)
    other = [a if a != "k_k=0:5000:16" else "k_k=0:6000:16" for a in SWEEP]
    _refused(run(*other, "--out", str(out)), "holds a different sweep: it differs in grid (k_k)")
    # a damaged chunk names the file; --force recomputes
    chunk = out / "sweep" / "chunks" / "000003.npz"
    chunk.write_bytes(chunk.read_bytes()[:100])
    os.unlink(out / "summary.json")
    _refused(run(*SWEEP, "--out", str(out)), "000003.npz is damaged or foreign")
    forced = run(*SWEEP, "--out", str(out), "--force", "--json")
    assert forced.returncode == 0 and '"computed": 256' in forced.stdout


OPTIMIZE = ["optimize", "--set", "base='case_study'", "--set", "profile='uniform'", "--set", "t_final=1.0",
            "--set", "dt=0.001", "--set", "optimize.gains=['k_k', 'k_c']", "--set", "optimize.t_start=0.5",
            "--set", "optimize.w_xi=1e6", "--set", "optimize.steps=8", "--quiet"]


@pytest.mark.slow
def test_optimize_killed_and_rerun_equals_uninterrupted(run, tmp_path):
    import numpy as np

    out = tmp_path / "opt"
    ck = out / "optimize_checkpoint.npz"

    def steps_saved():
        try:
            with np.load(ck) as z:
                return int(z["step"])
        except (OSError, ValueError, KeyError):
            return 0

    kill_when([*CLI, *OPTIMIZE, "--out", str(out)], lambda: steps_saved() >= 2, timeout=180, poll=0.005)
    saved = steps_saved()  # never corrupt: written atomically
    assert 2 <= saved < 8
    rerun = run(*OPTIMIZE, "--out", str(out), "--json")
    assert rerun.returncode == 0, rerun.stderr
    s = json.loads(rerun.stdout)
    assert s["resumed_from_step"] == saved and len(s["history"]) == 8 and s["steps_done"] == 8
    whole = json.loads(run(*OPTIMIZE, "--out", str(tmp_path / "whole"), "--json").stdout)
    assert s["gains"] == whole["gains"] and s["history"] == whole["history"]  # exact: L-BFGS state restored
    # a finished optimization is not overwritten without --force
    before = (out / "summary.json").read_text()
    _refused(run(*OPTIMIZE, "--out", str(out)), "already holds these results")
    assert (out / "summary.json").read_text() == before
    # an interrupted folder whose checkpoint cannot be resumed: refused before VERSION or
    # scenario.toml is rewritten
    (out / "optimize_checkpoint.npz").write_bytes(b"")
    os.unlink(out / "summary.json")
    (out / "VERSION").write_text("the version that wrote the checkpoint\n")
    before = {f: (out / f).read_bytes() for f in ("VERSION", "scenario.toml")}
    _refused(run(*OPTIMIZE, "--out", str(out)), "optimize_checkpoint.npz cannot be resumed")
    assert {f: (out / f).read_bytes() for f in before} == before


def test_reproduce_reports_a_failing_script_in_one_line(run, tmp_path, monkeypatch):
    from cfc_jax.cli import _reproduce

    scripts = tmp_path / "scripts"
    scripts.mkdir()
    (scripts / "fig14_full_model.py").write_text("import sys\nprint('Traceback: deep inside', file=sys.stderr)\n"
                                                 "sys.exit('fig14: the figure could not be drawn')\n")
    monkeypatch.setattr(_reproduce, "scripts_dir", lambda: str(scripts))
    monkeypatch.setattr(_reproduce, "FIGURE_SCRIPTS", [("fig14_full_model.py", "fig14", "Fig 14")])
    proc = run("reproduce", "--out", str(tmp_path / "figs"), "--quiet")
    assert proc.returncode == 1
    lines = [ln for ln in proc.stderr.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and "fig14_full_model.py failed with exit code 1" in lines[0]
    assert "the figure could not be drawn" in lines[0]


@pytest.mark.parametrize("fault", [ZeroDivisionError("a fault of the code"), ValueError("shapes (3,) and (4,)")])
def test_an_internal_error_is_exit_1_with_its_traceback_not_bad_input(run, tmp_path, monkeypatch, fault):
    # a fault inside a subcommand (even a ValueError, which the library's own checks are not)
    # is not the user's input: exit 1, the traceback, and a line that says so
    from cfc_jax.cli import _main

    def broken(*args):
        raise fault

    monkeypatch.setitem(_main.COMMANDS, "simulate", broken)
    proc = run("simulate", "--set", "t_final=0.01", "--out", str(tmp_path / "o"))
    assert proc.returncode == 1, proc.stderr
    assert "Traceback" in proc.stderr and f"internal error ({type(fault).__name__}: {fault})" in proc.stderr
    assert proc.stderr.strip().splitlines()[-1].startswith("cfc-jax simulate: internal error")
    assert not (tmp_path / "o" / "summary.json").exists()


def test_force_never_touches_a_folder_cfc_jax_did_not_write(run, tmp_path):
    mine = tmp_path / "mine"
    (mine / "sweep").mkdir(parents=True)
    (mine / "sweep" / "data.csv").write_text("precious")
    (mine / "summary.json").write_text("{}")
    _refused(run("simulate", "--model", "reduced", "--set", "t_final=0.05", "--out", str(mine), "--force"),
             "not a cfc_jax output folder")
    assert (mine / "sweep" / "data.csv").read_text() == "precious" and (mine / "summary.json").read_text() == "{}"


def test_refusals_come_before_the_output_folder_is_written(run, tmp_path):
    out = tmp_path / "s"
    _refused(run("sweep", "--grid", "k_k=1000:30000:4", "--set", "dt=0.5", "--set", "t_final=0.5", "--out", str(out)),
             "stability bound")
    _refused(run("optimize", "--set", "optimize.t_start=20", "--set", "t_final=0.5", "--out", str(out)), "no saved sample")
    _refused(run("sweep", "--grid", "k_k=1,2", "--chunk-size", "0", "--out", str(out)), "chunk_size")
    assert not out.exists()


def test_argument_errors_are_one_line_with_a_suggestion(capsys):
    from cfc_jax.cli import main

    with pytest.raises(SystemExit) as e:
        main(["simulate", "--model", "Full"])
    err = capsys.readouterr().err
    assert e.value.code == 2 and len(err.strip().splitlines()) == 1 and "Did you mean 'full'" in err
