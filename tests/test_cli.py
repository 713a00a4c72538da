"""The README's main job runs end to end and writes what it says."""

import json
import os
import subprocess
import sys

import pytest


@pytest.mark.slow
def test_main_job_runs_and_writes_outputs(tmp_path):
    out = tmp_path / "res"
    proc = subprocess.run(
        [sys.executable, "-m", "cfc_jax", "simulate", "--out", str(out), "--set", "t_final=6", "--json"],
        capture_output=True, text=True, timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout)
    assert os.path.getsize(out / "fig14.png") > 10_000
    assert json.loads((out / "summary.json").read_text()) == summary
    for model in ("reduced", "full"):
        s = summary[model]
        assert not s["diverged"]
        # mean over t in [5, 6] s, 1 s into the cavity (from t = 4 s): the steady state of 5.2
        assert abs(s["cavity_steady"]["F_err"] - (-4.8)) < 0.01
        assert abs(s["flat_steady"]["F_en"] - (-10.0)) < 1e-3


def test_help_and_bad_argument():
    proc = subprocess.run([sys.executable, "-m", "cfc_jax", "simulate", "--help"], capture_output=True, text=True)
    assert proc.returncode == 0 and "example:" in proc.stdout
    proc = subprocess.run([sys.executable, "-m", "cfc_jax", "simulate", "--model", "nope"], capture_output=True, text=True)
    assert proc.returncode == 2 and "invalid choice" in proc.stderr
