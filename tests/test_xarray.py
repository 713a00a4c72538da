"""Results as xarray Datasets and netCDF files (the optional xarray extra)."""

import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import cfc_jax

xr = pytest.importorskip("xarray")


@pytest.fixture(scope="module")
def small_sweep():
    p = cfc_jax.case_study_params()
    return cfc_jax.sweep(p, {"k_k": np.array([0.0, 500.0, 2000.0]), "k_e": np.array([500.0, 1000.0])}, t_final=1.0,
                         progress=False)


def test_sweep_dataset_has_the_grid_metrics_and_units_and_survives_netcdf(small_sweep, tmp_path):
    ds = small_sweep.to_xarray()
    assert list(ds.xi_ss.dims) == ["k_k", "k_e"]
    np.testing.assert_array_equal(ds.k_k.values, small_sweep.coords["k_k"])
    assert ds.k_k.attrs["units"] == "N/m" and ds.xi_ss.attrs["units"] == "m" and ds.F_err_rms.attrs["units"] == "N"
    np.testing.assert_array_equal(ds.xi_ss.values, small_sweep.xi_ss)
    np.testing.assert_array_equal(ds.xi_ss_closed_form.values, small_sweep.closed_form["xi_ss"])
    assert ds.attrs["model"] == "reduced" and ds.attrs["n_combinations"] == 6
    path = tmp_path / "r.nc"
    ds.to_netcdf(path, engine="scipy")
    with xr.open_dataset(path) as back:
        for k in ds.data_vars:
            np.testing.assert_array_equal(back[k].values, ds[k].values)
            assert back[k].attrs.get("units") == ds[k].attrs.get("units")
        assert back.settled.dtype == bool and back.k_e.attrs["units"] == "N/m"


def test_rollout_dataset_single_and_batched():
    p = cfc_jax.paper_params()
    r = cfc_jax.simulate(p, "full", t_final=0.05, save_every=10)
    ds = r.to_xarray()
    assert ds.q.dims == ("t", "joint") and ds.u_m.dims == ("t", "axis") and ds.F_en.attrs["units"] == "N"
    np.testing.assert_array_equal(ds.t.values, np.asarray(r.t))
    ks = jnp.array([1000.0, 24000.0])
    b = jax.vmap(lambda k: cfc_jax.simulate(p.replace(k_k=k), t_final=0.1))(ks)
    db = b.to_xarray(batch_dims=("k_k",), coords={"k_k": np.asarray(ks)})
    assert db.xi.dims == ("k_k", "t") and db.diverged.dims == ("k_k",)
    np.testing.assert_array_equal(db.xi.sel(k_k=24000.0).values, np.asarray(b.xi[1]))
    with pytest.raises(ValueError, match="batch axes"):
        b.to_xarray(batch_dims=("a", "b"))


def test_cli_writes_a_netcdf_that_opens_with_coordinates_and_units(tmp_path):
    from cfc_jax.cli import main

    out = tmp_path / "s"
    assert main(["sweep", "--out", str(out), "--quiet", "--format", "netcdf", "--grid", "k_k=0:2000:3",
                 "--grid", "k_e=500,1000", "--set", "t_final=1", "--set", "base=case_study"]) == 0
    with xr.open_dataset(out / "sweep" / "result.nc") as ds:
        np.testing.assert_allclose(ds.k_k.values, [0.0, 1000.0, 2000.0])
        assert ds.k_e.attrs["units"] == "N/m" and ds.xi_ss.attrs["units"] == "m"
        npz = cfc_jax.SweepResult.load(str(out / "sweep" / "result.npz"))
        np.testing.assert_array_equal(ds.F_err_ss.values, npz.F_err_ss)


def test_without_xarray_the_method_says_what_to_install(small_sweep, monkeypatch):
    monkeypatch.setitem(sys.modules, "xarray", None)  # import xarray now raises ImportError
    with pytest.raises(ImportError, match=r"cfc_jax\[xarray\]"):
        small_sweep.to_xarray()
