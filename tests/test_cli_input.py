"""Bad input through the real command line: exit code 2, one readable message, no traceback."""

import signal
import subprocess
import sys
import time

import pytest
from helpers import kill_after_chunks


def cli(*args, cwd=None, timeout=300):
    return subprocess.run([sys.executable, "-m", "cfc_jax", *args], capture_output=True, text=True, cwd=cwd,
                          timeout=timeout)


def _refused(proc, *needles):
    assert proc.returncode == 2, (proc.returncode, proc.stdout, proc.stderr)
    assert "Traceback" not in proc.stderr
    lines = [ln for ln in proc.stderr.strip().splitlines() if ln.strip()]
    assert len(lines) == 1, proc.stderr
    for n in needles:
        assert n in proc.stderr, proc.stderr
    return proc.stderr


@pytest.mark.parametrize(
    "args,needles",
    [
        (["simulate", "--set", "kk=100"], ["unknown name 'kk'", "'k_k'"]),
        (["simulate", "--set", "k_k=stiff"], ["k_k [N/m] must be a number"]),
        (["simulate", "--set", "k_c=0"], ["k_c [kg/s] must be > 0"]),
        (["simulate", "--set", "k_e=nan"], ["k_e must be finite"]),
        (["simulate", "--set", "t_final=-1"], ["t_final must be a positive"]),
        (["simulate", "--set", "model=fulll"], ["model must be 'reduced' or 'full'"]),
        (["simulate", "--set", "profile=stepp"], ["profile must be one of", "'step'"]),
        (["simulate", "--set", "dt=0.01", "--set", "model=full"], ["stability bound dt_max="]),
        (["sweep", "--grid", "k_k=0:100:0"], ["is empty"]),
        (["sweep", "--grid", "k_k="], ["is empty"]),
        (["sweep", "--grid", "kk=1,2"], ["unknown parameter 'kk'", "'k_k'"]),
        (["sweep", "--grid", "k_c=10,-1"], ["k_c"]),
        (["sweep"], ["sweep needs a grid"]),
        (["optimize", "--set", "optimize.gains=['kk']"], ["unknown parameter 'kk'"]),
        (["optimize", "--set", "optimize.stepz=3"], ["unknown optimize setting 'stepz'", "'steps'"]),
        (["simulate", "--config", "does_not_exist.toml"], ["does not exist"]),
    ],
)
def test_bad_input_is_refused_before_computing(tmp_path, args, needles):
    out = tmp_path / "out"
    _refused(cli(*args, "--out", str(out)), *needles)
    assert not (out / "summary.json").exists()


def test_malformed_and_misspelled_toml(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("model = 'reduced'\n[params\nk_k = 1\n")
    _refused(cli("simulate", "--config", str(bad), "--out", str(tmp_path / "o")), "is not valid TOML")
    typo = tmp_path / "typo.toml"
    typo.write_text("t_final = 1.0\n[param]\nk_k = 1.0\n")
    _refused(cli("simulate", "--config", str(typo), "--out", str(tmp_path / "o")), "unknown key 'param'", "'params'")
    wrong = tmp_path / "wrong.toml"
    wrong.write_text("[params]\nk_k = '24000'\n")
    _refused(cli("simulate", "--config", str(wrong), "--out", str(tmp_path / "o")), "k_k [N/m] must be a number")


def test_config_set_print_config_and_no_overwrite(tmp_path):
    cfg = tmp_path / "s.toml"
    cfg.write_text("t_final = 1.0\nmodel = 'reduced'\n[params]\nk_k = 5000.0\nh = -0.01\n")
    proc = cli("simulate", "--config", str(cfg), "--set", "k_c=80", "--print-config")
    assert proc.returncode == 0
    assert "k_k = 5000.0" in proc.stdout and "k_c = 80.0" in proc.stdout and "t_final = 1.0" in proc.stdout
    out = tmp_path / "run"
    proc = cli("simulate", "--config", str(cfg), "--set", "k_c=80", "--out", str(out), "--quiet")
    assert proc.returncode == 0, proc.stderr
    # the folder records the resolved scenario; rerunning it exactly gives the same result
    assert (out / "scenario.toml").read_text() == cli("simulate", "--config", str(cfg), "--set", "k_c=80",
                                                      "--print-config").stdout
    assert (out / "VERSION").read_text().startswith("cfc_jax ")
    again = cli("simulate", "--config", str(out / "scenario.toml"), "--out", str(tmp_path / "rerun"), "--json")
    assert again.returncode == 0
    # never overwritten without --force; another scenario's folder is refused
    _refused(cli("simulate", "--config", str(cfg), "--set", "k_c=80", "--out", str(out)), "--force")
    _refused(cli("simulate", "--config", str(cfg), "--set", "k_c=90", "--out", str(out)), "another scenario")
    assert cli("simulate", "--config", str(cfg), "--set", "k_c=80", "--out", str(out), "--force").returncode == 0


def test_info():
    proc = cli("info")
    assert proc.returncode == 0 and "jax:" in proc.stdout and "devices:" in proc.stdout


SWEEP = ["sweep", "--grid", "k_k=0:5000:16", "--grid", "k_e=500:4000:16", "--set", "t_final=3.0",
         "--set", "dt=0.0002", "--set", "base='case_study'", "--chunk-size", "16", "--quiet"]


def test_sweep_killed_and_rerun_equals_uninterrupted(tmp_path):
    import numpy as np

    out = tmp_path / "killed"
    n_done = kill_after_chunks([sys.executable, "-m", "cfc_jax", *SWEEP, "--out", str(out)], out / "sweep" / "chunks")
    assert 2 <= n_done < 16
    rerun = cli(*SWEEP, "--out", str(out), "--json")
    assert rerun.returncode == 0, rerun.stderr
    assert f'"computed": {16 * (16 - n_done)}' in rerun.stdout
    fresh = cli(*SWEEP, "--out", str(tmp_path / "fresh"))
    assert fresh.returncode == 0
    with np.load(out / "sweep" / "result.npz") as a, np.load(tmp_path / "fresh" / "sweep" / "result.npz") as b:
        for k in a.files:
            if k.startswith("metric:"):
                np.testing.assert_array_equal(a[k], b[k])
    # a different grid for the same folder is refused before computing
    other = [a if a != "k_k=0:5000:16" else "k_k=0:6000:16" for a in SWEEP]
    _refused(cli(*other, "--out", str(out)), "another scenario")


def test_optimize_killed_and_rerun_continues(tmp_path):
    import json

    out = tmp_path / "opt"
    cmd = ["optimize", "--set", "base='case_study'", "--set", "profile='uniform'", "--set", "t_final=1.0",
           "--set", "dt=0.001", "--set", "optimize.gains=['k_k']", "--set", "optimize.t_start=0.5",
           "--set", "optimize.w_xi=1e6", "--set", "optimize.steps=8", "--quiet", "--out", str(out)]
    proc = subprocess.Popen([sys.executable, "-m", "cfc_jax", *cmd])
    progress = out / "optimize_progress.json"
    deadline = time.time() + 180
    while time.time() < deadline and proc.poll() is None:
        if progress.exists() and json.loads(progress.read_text())["step"] >= 2:
            break
        time.sleep(0.005)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    saved = json.loads(progress.read_text())["step"]  # never corrupt: written atomically
    assert 2 <= saved < 8
    rerun = cli(*cmd, "--json")
    assert rerun.returncode == 0, rerun.stderr
    s = json.loads(rerun.stdout)
    assert s["resumed_from_step"] == saved and len(s["history"]) == 8
    assert s["gains"]["k_k"] == pytest.approx(1e6 / 1000.0, rel=0.05)  # k_k* = (w_xi / w_F) k_FP / k_e
