"""Reduced model against the closed forms of cases 1-3 (eqs 46-64, corrected for k_FP)."""

import jax.numpy as jnp
import numpy as np
import pytest
from helpers import fit_time_constant, rel

import cfc_jax


def test_paper_section_5_2_numbers(paper):
    # Section 5.2: admissible xi = 0.0002 m gives k_k = 24000 and F_err = -4.8 N (eq 58).
    ss = cfc_jax.steady_state(paper)
    assert bool(ss.in_contact)
    assert float(ss.xi) == pytest.approx(-0.0002, rel=1e-12)
    assert float(ss.F_err) == pytest.approx(-4.8, rel=1e-12)
    assert float(ss.F_en) == pytest.approx(-5.2, rel=1e-12)


def test_closed_form_reduces_to_printed_equations():
    t = jnp.linspace(0.0, 0.5, 201)
    # case 1, eq 49: U_v = 0 (k_k = 0, k_c -> 0), flat surface, start at zero force
    p = cfc_jax.case_study_params(h=0.0, k_k=0.0, k_c=1e-12, k_FP=1.0, k_FV=0.01)
    cf = cfc_jax.closed_form(p, t)
    eq49 = p.F_end * (1 - jnp.exp(-p.k_FP / p.k_FV * t))
    np.testing.assert_allclose(cf.F_en, eq49, atol=1e-8)
    np.testing.assert_allclose(cf.c_n, eq49 / p.k_e, atol=1e-11)  # eq 50
    # case 3, eq 61 (printed for k_FP = 1): in contact from xi(0) = 0
    p = cfc_jax.case_study_params(k_FP=1.0)
    cf = cfc_jax.closed_form(p, t, xi_init=0.0)
    a = (p.k_e + p.k_k) / (p.k_FV * p.k_e + p.k_c)
    np.testing.assert_allclose(cf.xi, p.h * p.k_e / (p.k_e + p.k_k) * (1 - jnp.exp(-a * t)), atol=1e-12)
    # case 2, eqs 54-55 (printed for k_FP = 1): no surface within reach (h far below)
    p = cfc_jax.case_study_params(h=-1.0, k_FP=1.0)
    cf = cfc_jax.closed_form(p, t, xi_init=0.0)
    assert not np.any(np.asarray(cf.in_contact))
    np.testing.assert_allclose(cf.xi, p.F_end / p.k_k * (1 - jnp.exp(-p.k_k / p.k_c * t)), atol=1e-12)
    np.testing.assert_allclose(cf.xi_dot, p.F_end / p.k_c * jnp.exp(-p.k_k / p.k_c * t), atol=1e-10)


def test_steady_state_consistent_with_eq58_and_k_FP():
    # F_err = k_e (h - xi) in contact (eq 58) for any k_FP; xi -> k_FP F_end / k_k off contact.
    for k_FP in (0.5, 1.0, 1.5):
        p = cfc_jax.case_study_params(k_FP=k_FP)
        ss = cfc_jax.steady_state(p)
        assert bool(ss.in_contact)
        assert float(ss.F_err) == pytest.approx(float(p.k_e * (p.h - ss.xi)), rel=1e-12)
        p = cfc_jax.case_study_params(k_FP=k_FP, h=-0.05)
        ss = cfc_jax.steady_state(p)
        assert not bool(ss.in_contact)
        assert float(ss.xi) == pytest.approx(k_FP * -10.0 / 500.0, rel=1e-12)
        assert float(ss.F_en) == 0.0
    # contact is kept iff |F_end| >= k_e |h| k_k / (k_FP k_e + k_k): at k_FP = 2.5, 8.3 N < 10 N
    assert bool(cfc_jax.steady_state(cfc_jax.case_study_params(k_FP=2.5, h=-0.05)).in_contact)


CASES = {
    # name: (overrides, expect contact in the steady state)
    "case1_flat_kFP1": (dict(h=0.0), True),
    "case1_flat_kFP0.6": (dict(h=0.0, k_FP=0.6), True),
    "case3_cavity_kFP2": (dict(h=-0.005, k_FP=2.0), True),
    "case3_bump_kFP0.7": (dict(h=0.004, k_FP=0.7, k_k=2000.0), True),
    "case2_contact_lost_kFP1": (dict(h=-0.05), False),
    "case2_contact_lost_kFP1.5": (dict(h=-0.05, k_FP=1.5, k_k=800.0, k_c=80.0), False),
}


T_CASES = 1.75  # [s]


@pytest.mark.parametrize("name", list(CASES))
def test_reduced_model_matches_closed_form(name):
    overrides, contact = CASES[name]
    p = cfc_jax.case_study_params(profile="uniform", **overrides)
    ss = cfc_jax.steady_state(p)
    assert bool(ss.in_contact) == contact
    # one horizon for every case (one compiled program): at least 12 time constants + 0.5 s
    assert 12 * float(ss.tau) + 0.5 <= T_CASES
    r = cfc_jax.simulate(p, "reduced", t_final=T_CASES, dt=2e-4)
    assert not bool(r.diverged)
    # steady values to 0.5 %
    # (relative to xi_ss, or to the deformation xi_0 where xi_ss = 0 on a flat surface)
    assert abs(float(r.xi[-1] - ss.xi)) <= 5e-3 * (abs(float(ss.xi)) or abs(float(cfc_jax.xi_0(p))))
    assert abs(float(r.F_en[-1] - ss.F_en)) <= 5e-3 * max(abs(float(ss.F_en)), abs(float(p.F_end)))
    assert bool(r.in_contact[-1]) == contact
    # time constant of the final approach to 2 %
    tau = fit_time_constant(r.t, r.xi, float(ss.xi))
    assert rel(tau, ss.tau) < 0.02
    # and the whole response, switch of regime included
    cf = cfc_jax.closed_form(p, r.t)
    scale = float(jnp.max(jnp.abs(cf.xi)))
    assert float(jnp.max(jnp.abs(r.xi - cf.xi))) < 2e-3 * scale


def test_contact_lost_then_regained_on_a_finite_cavity():
    # A 5 cm deep, 3 cm long cavity: contact is lost inside it and regained after it.
    p = cfc_jax.case_study_params(profile="cavity", h=-0.05, L_defect=0.03, k_k=500.0)
    r = cfc_jax.simulate(p, "reduced", t_final=10.0, dt=5e-4)
    c = np.asarray(r.in_contact)
    x = np.asarray(r.c_tau)
    inside = (x > 0.29) & (x < 0.305)
    after = x > 0.34
    assert c[(x > 0.25) & (x < 0.279)].all()
    assert not c[inside].any()
    assert c[after][-100:].all()
    # inside: the free-flight steady state (case 2), reached on the way through the cavity
    ss = cfc_jax.steady_state(p)
    assert not bool(ss.in_contact)
    assert np.min(np.asarray(r.xi)[inside]) < 0.9 * float(ss.xi)
    # back on the nominal surface, the flat steady state: xi -> 0, F_en -> F_end
    assert abs(float(r.F_en[-1]) - float(p.F_end)) < 5e-3 * abs(float(p.F_end))


@pytest.mark.parametrize("model", ["reduced", "full"])
@pytest.mark.parametrize("overrides", [dict(k_FP=1.6, k_k=3000.0), dict(h=-0.05, k_k=500.0, k_c=100.0, k_FP=0.8)])
def test_step_cavity_steady_state(model, overrides):
    p = cfc_jax.paper_params(**overrides)
    ss = cfc_jax.steady_state(p)
    r = cfc_jax.simulate(p, model, t_final=9.0, save_every=10)
    assert not bool(r.diverged)
    assert bool(r.in_contact[-1]) == bool(ss.in_contact)
    assert rel(r.xi[-1], ss.xi) < 5e-3
    assert abs(float(r.F_err[-1] - ss.F_err)) <= 5e-3 * abs(float(ss.F_err))
