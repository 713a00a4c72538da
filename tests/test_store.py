"""The sweep's store (``sweep(..., out=FOLDER)``): a killed sweep resumes to the same bits,
from any number of devices; a store of another sweep, other code or another compile setting
is refused, and so is a damaged, foreign or misplaced chunk; files are written atomically."""

import json
import os
import shutil
import stat
import sys
import textwrap

import numpy as np
import pytest
from helpers import kill_after_chunks, sweep_on_two_devices

import cfc_jax


def _umask():
    m = os.umask(0)
    os.umask(m)
    return m


def test_store_refuses_a_different_sweep(tmp_path):
    p = cfc_jax.case_study_params()
    grid = dict(k_k=np.array([0.0, 500.0]), k_e=np.array([1000.0, 3000.0]))
    cfc_jax.sweep(p, grid, t_final=0.5, dt=1e-3, out=str(tmp_path))
    again = cfc_jax.sweep(p, grid, t_final=0.5, dt=1e-3, out=str(tmp_path))
    assert again.info["computed"] == 0  # everything came from the store
    with pytest.raises(ValueError, match=r"differs in grid \(k_k\)"):
        cfc_jax.sweep(p, dict(grid, k_k=np.array([0.0, 600.0])), t_final=0.5, dt=1e-3, out=str(tmp_path))
    with pytest.raises(ValueError, match=r"fixed \(k_c\)"):
        cfc_jax.sweep(p.replace(k_c=60.0), grid, t_final=0.5, dt=1e-3, out=str(tmp_path))
    loaded = cfc_jax.SweepResult.load(str(tmp_path / "result.npz"))
    np.testing.assert_array_equal(loaded.xi_ss, again.xi_ss)
    assert loaded.units["k_k"] == "N/m" and loaded.units["xi_ss"] == "m"


def test_store_written_with_loop_kernels_is_not_resumed_without(tmp_path, monkeypatch):
    from cfc_jax import _compile, _sweep

    p = cfc_jax.case_study_params()
    grid = dict(k_k=np.array([0.0, 500.0]), k_e=np.array([1000.0, 3000.0]))
    on = _compile.loop_kernels()
    cfc_jax.sweep(p, grid, t_final=0.5, dt=1e-3, out=str(tmp_path))
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    assert manifest["identity"]["xla_loop_kernels"] is on
    monkeypatch.setattr(_compile, "loop_kernels", lambda: not on)  # a process with the other setting
    monkeypatch.setattr(_sweep, "_COMPILED", {})
    with pytest.raises(ValueError, match=r"xla_loop_kernels .*compile as it was: loop kernels " + ("on" if on else "off")):
        cfc_jax.sweep(p, grid, t_final=0.5, dt=1e-3, out=str(tmp_path))


def test_sweep_store_names_its_code_and_refuses_other_code_or_foreign_chunks(tmp_path):
    p = cfc_jax.case_study_params()
    grid = dict(k_k=np.linspace(0.0, 500.0, 9), k_e=np.array([1000.0, 3000.0]))  # 18: two chunks of 16
    cfc_jax.sweep(p, grid, t_final=0.3, dt=1e-3, chunk_size=2, out=str(tmp_path))
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    assert manifest["identity"]["code"]["source_sha256"] == cfc_jax.code_version()["source_sha256"]
    assert manifest["identity"]["code"]["version"] == cfc_jax.__version__ and "commit" in manifest["provenance"]
    manifest["identity"]["code"]["source_sha256"] = "0" * 64  # as written by other code
    (tmp_path / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(ValueError, match=r"differs in code \(source_sha256\)"):
        cfc_jax.sweep(p, grid, t_final=0.3, dt=1e-3, chunk_size=2, out=str(tmp_path))
    fresh = cfc_jax.sweep(p, grid, t_final=0.3, dt=1e-3, chunk_size=2, out=str(tmp_path), force=True)
    assert fresh.info["computed"] == 18 and fresh.info["n_chunks"] == 2
    (tmp_path / "chunks" / "000001.npz").write_bytes(b"PK\x03\x04truncated")
    with pytest.raises(ValueError, match=r"000001.npz is damaged or foreign"):
        cfc_jax.sweep(p, grid, t_final=0.3, dt=1e-3, chunk_size=2, out=str(tmp_path))
    np.savez(tmp_path / "chunks" / "000001.npz", xi_ss=np.zeros(2))
    with pytest.raises(ValueError, match=r"000001.npz is damaged or foreign: it was written by another sweep"):
        cfc_jax.sweep(p, grid, t_final=0.3, dt=1e-3, chunk_size=2, out=str(tmp_path))


def test_a_chunk_in_the_wrong_place_is_refused(tmp_path):
    p = cfc_jax.case_study_params()
    grid = dict(k_k=np.linspace(0.0, 500.0, 9), k_e=np.array([1000.0, 3000.0]))
    cfc_jax.sweep(p, grid, t_final=0.3, dt=1e-3, chunk_size=2, out=str(tmp_path))
    shutil.copy(tmp_path / "chunks" / "000000.npz", tmp_path / "chunks" / "000001.npz")
    with pytest.raises(ValueError, match="000001.npz is damaged or foreign: it holds chunk 0, not chunk 1"):
        cfc_jax.sweep(p, grid, t_final=0.3, dt=1e-3, chunk_size=2, out=str(tmp_path))


SCRIPT = textwrap.dedent(
    """
    import sys, jax
    jax.config.update("jax_enable_x64", True)
    import numpy as np, cfc_jax
    p = cfc_jax.case_study_params()
    grid = dict(k_k=np.linspace(0.0, 5000.0, 16), k_e=np.linspace(500.0, 4000.0, 16))
    cfc_jax.sweep(p, grid, t_final=3.0, dt=2e-4, chunk_size=16, out=sys.argv[1])
    """
)


def test_killed_sweep_resumes_to_identical_result(tmp_path):
    import jax

    out = tmp_path / "store"
    n_done = kill_after_chunks([sys.executable, "-c", SCRIPT, str(out)], out / "chunks")
    assert 2 <= n_done < 16, "the sweep was not interrupted mid-way"
    assert not (out / "result.npz").exists()
    p = cfc_jax.case_study_params()
    grid = dict(k_k=np.linspace(0.0, 5000.0, 16), k_e=np.linspace(500.0, 4000.0, 16))
    assert jax.config.jax_enable_x64
    resumed = cfc_jax.sweep(p, grid, t_final=3.0, dt=2e-4, chunk_size=16, out=str(out))
    assert resumed.info["computed"] == 16 * (16 - n_done)
    fresh = cfc_jax.sweep(p, grid, t_final=3.0, dt=2e-4, chunk_size=16)
    for k in fresh.metrics:
        np.testing.assert_array_equal(resumed.metrics[k], fresh.metrics[k])


@pytest.mark.slow
def test_sweep_store_from_two_devices_resumes_on_one_with_the_same_bits(tmp_path):
    store = tmp_path / "store"
    p = cfc_jax.case_study_params()
    grid = dict(k_k=np.linspace(0.0, 5000.0, 9), k_e=np.array([500.0, 1000.0, 3000.0]), h=np.array([-0.005, -0.05]))
    sweep_on_two_devices(grid, tmp_path / "two.npz", t_final=1.0, dt=1e-3, chunk_size=16, out=str(store))
    with np.load(tmp_path / "two.npz") as written:
        assert int(written["n_chunks"]) == 4
    two = cfc_jax.SweepResult.load(str(store / "result.npz"))
    os.unlink(store / "chunks" / "000002.npz")  # as if killed before this chunk
    one = cfc_jax.sweep(p, grid, t_final=1.0, dt=1e-3, chunk_size=16, out=str(store))
    assert len(one.info["devices"]) == 1 and one.info["computed"] == 16
    for k in one.metrics:
        np.testing.assert_array_equal(one.metrics[k], two.metrics[k])
    # files are created as open() would (0644 under umask 022), not 0600
    for f in (store / "manifest.json", store / "result.npz", store / "chunks" / "000002.npz"):
        assert stat.S_IMODE(os.stat(f).st_mode) == 0o666 & ~_umask()


def test_atomic_write_leaves_nothing_behind_when_the_write_fails(tmp_path):
    from cfc_jax import _io

    target = tmp_path / "x.json"

    def fail(f):
        f.write(b"partial")
        raise OSError(28, "No space left on device")

    with pytest.raises(OSError, match="No space left"):
        _io.atomic_write(str(target), fail)
    assert os.listdir(tmp_path) == []
    _io.write_json(str(target), {"a": float("nan"), "b": [1.0, float("inf")]})
    assert json.loads(target.read_text()) == {"a": None, "b": [1.0, None]}
    assert stat.S_IMODE(os.stat(target).st_mode) == 0o666 & ~_umask()
