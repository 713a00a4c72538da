"""Full nonlinear model: section 5.2, agreement with the reduced model, and the plant equations."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import cfc_jax
from cfc_jax import _arm, _closed_loop


@pytest.fixture(scope="module")
def runs(paper):
    full = cfc_jax.simulate(paper, "full", t_final=10.0, save_every=10)
    red = cfc_jax.simulate(paper, "reduced", t_final=10.0, dt=1e-4, save_every=10)
    return full, red


def test_section_5_2_cavity_steady_state(runs):
    # Paper, section 5.2: |xi| = 0.0002 m and |F_err| = 4.8 N in the cavity.
    full, red = runs
    for r in (full, red):
        assert not bool(r.diverged)
        assert abs(float(r.xi[-1])) == pytest.approx(0.0002, rel=5e-3)
        assert abs(float(r.F_err[-1])) == pytest.approx(4.8, rel=5e-3)
        assert bool(r.in_contact[-1])


def test_full_matches_reduced_on_the_flat_part(runs):
    full, red = runs
    t = np.asarray(full.t)
    flat = (t > 0.5) & (np.asarray(full.c_tau) < 0.275)
    assert flat.sum() > 100
    np.testing.assert_allclose(np.asarray(full.F_en)[flat], np.asarray(red.F_en)[flat], atol=1e-3)
    np.testing.assert_allclose(np.asarray(full.xi)[flat], np.asarray(red.xi)[flat], atol=1e-6)
    # The reduced model tracks the path exactly (eq 39 from a zero error). In the full model
    # the press at t = 0 couples into the tangential row through A_12 (eq 34): an error
    # that eq 39's lightly damped poles (k_V = 1, k_P = 50 violate eq 38) then remove.
    pos_d = np.asarray(cfc_jax.desired_tangential(cfc_jax.paper_params(), jnp.asarray(t))[0])
    np.testing.assert_allclose(np.asarray(red.c_tau), pos_d, atol=1e-12)
    err = np.abs(np.asarray(full.c_tau) - pos_d)
    assert err[t < 1].max() < 1e-3
    # decays at the rate of eq 39's poles, Re = -k_V / 2: exp(-0.5 * 2.2) = 0.33 by t = 3.2
    assert err[(t > 3.2) & (t < 3.9)].max() < 0.45 * err[t < 1].max()


def test_start_configuration(paper):
    # docs/model_notes.md section 2: the start (0.22, 0) is reached by q = (pi/3, -pi/3).
    x0 = _closed_loop.initial_state(paper, "full")
    np.testing.assert_allclose([x0.q1, x0.q2], [np.pi / 3, -np.pi / 3], atol=1e-5)


def _dense(p, q1, q2):
    # eqs (65), (73) as plain matrices, independent of the closed-form 2x2 code
    M = np.array([[p.a1, p.a2 * np.cos(q2 - q1)], [p.a2 * np.cos(q2 - q1), p.a3]], dtype=float)
    J = np.array([[-p.l1 * np.sin(q1), -p.l2 * np.sin(q2)], [p.l1 * np.cos(q1), p.l2 * np.cos(q2)]], dtype=float)
    return M, J


def test_cartesian_inertia_and_jacobian(paper):
    q1, q2 = 0.9, -0.7
    tr = _arm.trig(q1, q2)
    M, J = _dense(paper, q1, q2)
    A = np.linalg.inv(J).T @ M @ np.linalg.inv(J)  # eq (10)
    np.testing.assert_allclose(_arm.cartesian_inertia(paper, tr), [A[0, 0], A[0, 1], A[1, 1]], rtol=1e-12)
    assert float(_arm.normal_effective_mass(paper, tr)) == pytest.approx(1 / (J @ np.linalg.inv(M) @ J.T)[1, 1])
    # the Jacobian is the derivative of the kinematics (eq 4)
    Jad = jax.jacfwd(lambda q: jnp.stack(_arm.forward_kinematics(paper, _arm.trig(q[0], q[1]))))(jnp.array([q1, q2]))
    np.testing.assert_allclose(Jad, J, rtol=1e-12)


def test_plant_equation_residual(paper):
    """The joint torques u reported (built from the Cartesian terms A, H, B of eq 22) drive
    the plant of eq (1) to the same acceleration the closed loop integrates."""
    p = paper.replace(profile="sine", h=-0.004, x_defect=0.2, L_defect=0.03)
    x = cfc_jax.FullState(
        q1=jnp.array(1.0), q2=jnp.array(-1.05), w1=jnp.array(0.3), w2=jnp.array(-0.2),
        F_f=jnp.array(-3.0), F_f_dot=jnp.array(20.0),
    )
    dx, sig = _closed_loop.full(p, jnp.array(3.0), x)
    q1, q2, w = 1.0, -1.05, np.array([0.3, -0.2])
    M, J = _dense(p, q1, q2)
    C = float(p.a2) * np.sin(q2 - q1) * np.array([[0.0, -w[1]], [w[0], 0.0]])
    F = np.array([p.a4 * w[0], p.a5 * w[1]], dtype=float)
    G = np.array([p.a6 * np.cos(q1), p.a7 * np.cos(q2)], dtype=float)
    F_en = float(sig["F_en"])
    assert F_en < 0  # this configuration presses into the surface
    v = J @ w
    lam = np.array([-p.mu * abs(F_en) * np.sign(v[0]), -F_en], dtype=float)  # eq (74), friction opposing motion
    qdd = np.linalg.solve(M, np.asarray(sig["u"]) - C @ w - F - G + J.T @ lam)
    np.testing.assert_allclose([dx.w1, dx.w2], qdd, rtol=1e-9, atol=1e-9)
