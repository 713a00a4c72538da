"""The scripts in sweeps/ run end to end at a tiny size and write their files."""

import json
import os
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _run(script, *args):
    """``python sweeps/SCRIPT ARGS`` as a subprocess: what a user runs (used for --help)."""
    proc = subprocess.run([sys.executable, os.path.join(ROOT, "sweeps", script), *args],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return proc.stdout


def _main(script, *args):
    """The script's ``main(args)`` in this process: the same code path as the command line
    after argument parsing, without a JAX import and fresh compiles per script (the tiny runs
    share this worker's compiled programs). Returns what it printed."""
    import contextlib
    import importlib.util
    import io

    sys.path.insert(0, os.path.join(ROOT, "sweeps"))
    try:
        spec = importlib.util.spec_from_file_location(f"_script_{script[:-3]}", os.path.join(ROOT, "sweeps", script))
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
        buf = io.StringIO()
        with contextlib.redirect_stdout(buf):
            rc = mod.main(list(args))
    finally:
        sys.path.remove(os.path.join(ROOT, "sweeps"))
    assert rc in (0, None), buf.getvalue()
    return buf.getvalue()


@pytest.mark.parametrize("script", ["fig5_7_surfaces.py", "fig10_12_case_studies.py", "fig14_full_model.py",
                                    "stability_map.py", "optimize_gains.py", "controller_board.py"])
def test_help(script):
    # one script as a user runs it (a fresh interpreter), the others' main() in this process
    if script == "fig14_full_model.py":
        out = _run(script, "--help")
    else:
        import contextlib
        import importlib.util
        import io

        spec = importlib.util.spec_from_file_location(f"_script_{script[:-3]}", os.path.join(ROOT, "sweeps", script))
        mod = importlib.util.module_from_spec(spec)
        sys.path.insert(0, os.path.join(ROOT, "sweeps"))
        buf = io.StringIO()
        try:
            spec.loader.exec_module(mod)
            with pytest.raises(SystemExit) as e, contextlib.redirect_stdout(buf):
                mod.main(["--help"])
        finally:
            sys.path.remove(os.path.join(ROOT, "sweeps"))
        assert e.value.code == 0
        out = buf.getvalue()
    assert "--out" in out and "example:" in out


def test_fig5_7_tiny(tmp_path):
    out = _main("fig5_7_surfaces.py", "--out", str(tmp_path), "--n-ke", "3", "--n-kk", "3", "--h", "-0.005",
               "--k-c", "500", "--quiet")
    assert "9 combinations" in out
    s = json.loads((tmp_path / "summary.json").read_text())
    assert all(os.path.getsize(f) > 5000 for f in s["figures"]) and len(s["figures"]) == 3
    assert os.path.exists(tmp_path / "sweep" / "result.npz")
    assert s["deviation"]["xi_ss"]["contact kept, settled"]["max_abs"] < 1e-5


@pytest.mark.slow
def test_case_studies_tiny(tmp_path):
    _main("fig10_12_case_studies.py", "--out", str(tmp_path), "--t-final", "5")
    s = json.loads((tmp_path / "case_studies.json").read_text())
    assert set(s["figures"]) == {"fig10", "fig11", "fig12"}
    fig12 = s["figures"]["fig12"]["runs"]
    assert fig12[0]["contact_lost_fraction_in_defect"] < 0.2 < fig12[1]["contact_lost_fraction_in_defect"]


def test_fig14_tiny(tmp_path):
    _main("fig14_full_model.py", "--out", str(tmp_path), "--t-final", "1", "--dt", "2e-4")
    s = json.loads((tmp_path / "fig14.json").read_text())
    assert os.path.getsize(s["png"]) > 10000 and not s["diverged"]


@pytest.mark.slow
def test_stability_map_tiny(tmp_path):
    _main("stability_map.py", "--out", str(tmp_path), "--n", "2", "--k-FV", "0.01", "--t-final", "0.3",
         "--kc-range", "1", "1000", "--quiet")
    s = json.loads((tmp_path / "stability.json").read_text())
    assert s["n_combinations"] == 4 and os.path.getsize(s["png"]) > 5000
    row = s["by_k_FV"][0]
    assert row["diverged"] >= 1 and row["linear_unstable"] >= 1  # k_c = 1 with k_k = 1e6 is unstable


@pytest.mark.slow
def test_optimize_gains_tiny(tmp_path):
    # the front itself (pareto_front) is tested in test_optimize.py; here the script's paths
    out = _main("optimize_gains.py", "--out", str(tmp_path), "--steps", "2", "--t-final", "4.5", "--n-pareto", "0",
               "--quiet")
    assert "paper case: k_k =" in out
    s = json.loads((tmp_path / "optimize.json").read_text())
    assert s["paper_case"]["loss"] < s["paper_case"]["loss_start"]
    assert all(os.path.getsize(f) > 5000 for f in s["figures"])


@pytest.mark.slow
def test_controller_board_tiny(tmp_path):
    out = _main("controller_board.py", "--out", str(tmp_path), "--t-final", "0.8", "--rates", "10000", "1000",
               "--w-fs", "500", "2000", "--noises", "0", "--n-fine", "4", "--n-coarse", "2", "--t-mismatch", "0.2",
               "--opt-steps", "0", "--quiet")
    assert "the article's claim" in out
    s = json.loads((tmp_path / "board.json").read_text())
    assert all(os.path.getsize(f) > 5000 for f in s["figures"]) and len(s["figures"]) == 4
    by = {(r["w_f"], r["run"]): r for r in s["fig14_board"]}
    # the package's default filter does not survive 1 kHz control; the narrower one does
    assert by[(2000.0, "1 kHz / 10 kHz")]["diverged"] and not by[(500.0, "1 kHz / 10 kHz")]["diverged"]
