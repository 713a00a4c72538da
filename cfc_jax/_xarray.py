"""Results as labelled arrays: ``SweepResult.to_xarray`` and ``Rollout.to_xarray`` (xarray).

xarray is an optional extra (``pip install 'cfc_jax[xarray]'``, which brings scipy for the
netCDF files too); the rest of the package never imports it. Units follow the CF convention,
``attrs["units"]`` on every coordinate and variable; booleans stay booleans (xarray writes them
to netCDF as bytes with a ``dtype: bool`` marker and reads them back as booleans).
"""

from __future__ import annotations

import json

import numpy as np

from ._checks import InputError
from ._closed_form import CLOSED_FORM_UNITS

INSTALL = "pip install 'cfc_jax[xarray]' (xarray, and scipy for netCDF files)"


def _xr():
    try:
        import xarray as xr
    except ImportError:
        raise ImportError(f"to_xarray needs xarray: {INSTALL}.") from None
    return xr


def _attr(v):
    # netCDF attributes are numbers or strings: anything else as JSON text
    if isinstance(v, (str, int, float, np.integer, np.floating)) and not isinstance(v, bool):
        return v
    return json.dumps(v, default=str, sort_keys=True)


def _units(unit: str) -> dict:
    return {} if unit in ("bool", None) else {"units": unit}


def sweep_to_xarray(res):
    """``xarray.Dataset`` of a ``SweepResult``: one dimension per grid axis (in the grid's
    order, its values as coordinates), every metric a variable, every closed-form twin a
    variable named ``<name>_closed_form``, units in ``attrs["units"]``, how the sweep was run
    in the Dataset's ``attrs`` (nested values as JSON text)."""
    xr = _xr()
    dims = list(res.coords)
    coords = {k: (k, np.asarray(v), _units(res.units.get(k))) for k, v in res.coords.items()}
    data = {k: (dims, np.asarray(v), _units(res.units.get(k))) for k, v in res.metrics.items()}
    for k, v in res.closed_form.items():
        data[f"{k}_closed_form"] = (dims, np.asarray(v), {**_units(CLOSED_FORM_UNITS.get(k)),
                                                            "long_name": f"{k}, closed form (steady_state, peak_rate)"})
    attrs = {"title": "cfc_jax sweep", "Conventions": "CF-1.8"}
    attrs.update({k: _attr(v) for k, v in res.info.items()})
    return xr.Dataset(data, coords=coords, attrs=attrs)


# units of the Rollout fields, and the name of their trailing dimension
_ROLLOUT = {
    "t": "s", "c_tau": "m", "c_n": "m", "F_en": "N", "F_err": "N", "xi": "m", "xi_dot": "m/s", "U_n": "N",
    "U_v": "N", "U_F": "N", "in_contact": "bool", "surface": "m", "diverged": "bool", "t_diverged": "s",
    "q": "rad", "q_dot": "rad/s", "u_m": "N", "F_et": "N", "u": "N m",
}
_TRAILING = {"q": "joint", "q_dot": "joint", "u": "joint", "u_m": "axis"}


def rollout_to_xarray(r, batch_dims=None, coords=None):
    """``xarray.Dataset`` of a ``Rollout``: dimension ``t`` (its values the times), ``joint``
    for ``q, q_dot, u`` and ``axis`` (``tau, n``) for ``u_m``. A batch of rollouts (``vmap``
    adds leading axes) gets dimensions ``batch_dims`` (default ``batch0, batch1, ...``), with
    optional ``coords`` ``{dim: values}`` (e.g. the swept gain)."""
    xr = _xr()
    t = np.asarray(r.t)
    nb = t.ndim - 1
    if batch_dims is None:
        batch_dims = tuple(f"batch{i}" for i in range(nb))
    if isinstance(batch_dims, str):  # one name, not its letters
        batch_dims = (batch_dims,)
    batch_dims = tuple(batch_dims)
    # its own dimensions and its variables' names (a dimension named "xi" would turn xi into a coordinate)
    taken = {"t", "joint", "axis", *r._fields}
    if any(not isinstance(d, str) or not d for d in batch_dims):
        raise InputError(f"batch_dims must be names (strings), got {batch_dims!r}.")
    if len(set(batch_dims)) != len(batch_dims) or taken & set(batch_dims):
        raise InputError(f"batch_dims={batch_dims!r} must be distinct names other than {sorted(taken)} "
                         "(the rollout's own dimensions and variables).")
    if len(batch_dims) != nb:
        raise InputError(f"this rollout has {nb} batch axes (t has shape {t.shape}); got batch_dims={batch_dims}.")
    if nb and np.ptp(t.reshape(-1, t.shape[-1]), axis=0).max() > 0:
        raise InputError("the batch's runs have different time grids; convert them one by one.")
    data = {}
    for k, v in r._asdict().items():
        if v is None or k == "t":
            continue
        v = np.asarray(v)
        if k in ("diverged", "t_diverged"):
            dims = batch_dims
        else:
            dims = batch_dims + ("t",) + ((_TRAILING[k],) if k in _TRAILING else ())
        data[k] = (dims, v, _units(_ROLLOUT.get(k)))
    cs = {"t": ("t", t.reshape(-1, t.shape[-1])[0], {"units": "s"})}
    if "q" in data:
        cs["joint"] = ("joint", np.array([1, 2]))
        cs["axis"] = ("axis", np.array(["tau", "n"]))
    if coords is not None and not isinstance(coords, dict):
        raise InputError(f"coords must be a dict {{batch dimension: values}}, got {type(coords).__name__}.")
    for d, vals in (coords or {}).items():
        if d not in batch_dims:
            raise InputError(f"coords names {d!r}, which is not one of the batch dimensions {batch_dims}.")
        vals = np.asarray(vals)
        if vals.dtype.kind in "cbOV":  # labels may be numbers or strings, not complex, boolean or objects
            raise InputError(f"coords[{d!r}] must hold real numbers or strings, got an array of {vals.dtype}.")
        size = t.shape[batch_dims.index(d)]
        if vals.shape != (size,):
            raise InputError(f"coords[{d!r}] must hold {size} values (the length of batch dimension {d!r}), "
                             f"got shape {vals.shape}.")
        cs[d] = (d, vals)
    return xr.Dataset(data, coords=cs, attrs={"title": "cfc_jax rollout", "Conventions": "CF-1.8"})
