"""Convergence order of the fixed-step integrators, from a log-log slope."""

import numpy as np
import pytest

import cfc_jax


def _smooth_case():
    # Smooth right-hand side: contact smoothed, the tool pressed on a wavy surface.
    return cfc_jax.case_study_params(profile="sine", h=-0.003, x_defect=0.2201, L_defect=0.004, eps_contact=1e-3)


def _final_state(p, model, dt, integrator, t_final):
    r = cfc_jax.simulate(p, model, t_final=t_final, dt=dt, save_every=int(round(t_final / dt)), integrator=integrator)
    return np.array([r.c_n[-1], r.xi_dot[-1]])


@pytest.mark.parametrize(
    "model,integrator,order,dts",
    [
        ("reduced", "rk4", 4, [8e-3, 4e-3, 2e-3, 1e-3]),
        ("reduced", "euler", 1, [2e-3, 1e-3, 5e-4, 2.5e-4]),
        ("full", "rk4", 4, [4e-4, 2e-4, 1e-4]),
    ],
)
@pytest.mark.slow
def test_convergence_order(model, integrator, order, dts):
    p = _smooth_case()
    t_final = 0.4
    ref = _final_state(p, model, dts[-1] / 8, "rk4", t_final)
    errs = [np.max(np.abs(_final_state(p, model, dt, integrator, t_final) - ref)) for dt in dts]
    slope = np.polyfit(np.log(dts), np.log(errs), 1)[0]
    assert order - 0.4 < slope < order + 0.6, (errs, slope)
