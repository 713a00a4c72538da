"""vmap over parameter sets, no recompilation, gradients against finite differences, and
finite gradients through runs that diverge."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import cfc_jax
from cfc_jax._rollout import _run


def _cost(r):
    # time mean of a weighted force and position error (the weights of cfc_jax.tracking_cost(1, 1e6))
    return jnp.mean(r.F_err**2 + 1e6 * r.xi**2)


def test_vmap_equals_single_runs():
    # the tool starts moving at once (t_c1 = 0) and enters a 2 cm cavity at t ~ 0.3 s
    p = cfc_jax.case_study_params(h=-0.02, x_defect=0.235, t_c1=0.0, t_c2=5.0)
    k_k = jnp.array([0.0, 100.0, 500.0, 1000.0, 3000.0, 8000.0, 20000.0, 50000.0])
    k_FP = jnp.linspace(0.5, 2.0, 8)
    run = lambda kk, kf: cfc_jax.simulate(p.replace(k_k=kk, k_FP=kf), t_final=1.0, dt=1e-3)  # noqa: E731
    batch = jax.vmap(run)(k_k, k_FP)
    assert batch.xi.shape == (8, 1001)
    lost = 0
    for i in range(8):
        single = cfc_jax.simulate(p.replace(k_k=k_k[i], k_FP=k_FP[i]), t_final=1.0, dt=1e-3)
        for name in ("xi", "F_en", "U_n", "U_v", "in_contact"):
            np.testing.assert_allclose(getattr(batch, name)[i], getattr(single, name), rtol=1e-12, atol=1e-14)
        lost += int(not bool(single.in_contact[-1]))
    assert 0 < lost < 8  # the batch mixes contact kept and lost


def test_no_recompile_for_new_values():
    p = cfc_jax.case_study_params()
    cfc_jax.simulate(p, t_final=0.2, dt=1e-3)
    n = _run.cache_size()
    for k in (10.0, 700.0, 9000.0):
        r = cfc_jax.simulate(p.replace(k_k=k, k_c=k / 10, h=-k * 1e-6), t_final=0.2, dt=1e-3)
    assert _run.cache_size() == n
    assert np.isfinite(float(r.xi[-1]))


def _fd_check(model, p, t_final, dt, save_every=5):
    def loss(theta):
        q = p.replace(k_k=theta[0], k_c=theta[1])
        return _cost(cfc_jax.simulate(q, model, t_final=t_final, dt=dt, save_every=save_every))

    # jit-compiled, the gradient is one program; taken eagerly, its forward and backward
    # passes and each operation of the cost compile apart (full model: 10.6 -> 6.9 s)
    theta = jnp.array([float(p.k_k), float(p.k_c)])
    g = jax.jit(jax.grad(loss))(theta)
    loss = jax.jit(loss)
    fd = []
    for i in range(2):
        e = jnp.zeros(2).at[i].set(theta[i] * 1e-5)
        fd.append((loss(theta + e) - loss(theta - e)) / (2 * e[i]))
    np.testing.assert_allclose(g, np.array(fd), rtol=1e-5)
    return g


def test_grad_matches_finite_differences_reduced():
    p = cfc_jax.case_study_params(profile="uniform", h=-0.012, k_k=600.0, k_c=60.0, eps_contact=1e-4)
    g = _fd_check("reduced", p, 1.0, 1e-3)
    assert np.all(np.abs(g) > 0)


@pytest.mark.slow
def test_grad_matches_finite_differences_full():
    # a 3 mm step crossed at t ~ 0.3 s, contact kept (the horizon and save interval of the
    # contact-loss test below)
    p = cfc_jax.paper_params(h=-0.003, x_defect=0.235, t_c1=0.0, t_c2=5.0, k_k=3000.0, k_c=300.0, eps_contact=1e-5,
                             eps_friction=1e-3)
    _fd_check("full", p, 0.6, 1e-4, save_every=10)


@pytest.mark.parametrize("model", ["reduced", "full"])
def test_grad_finite_with_exact_model_across_contact_loss(model):
    # Fig 12's 5 cm cavity with k_k = 500: contact is lost inside the defect.
    p = cfc_jax.paper_params(h=-0.05, k_k=500.0, k_c=100.0, x_defect=0.235, t_c1=0.0, t_c2=5.0)
    r = cfc_jax.simulate(p, model, t_final=0.6, save_every=10)
    assert np.asarray(r.in_contact).any() and not np.asarray(r.in_contact)[-1]

    def loss(theta, checkpoint=True):
        # the full model also in its mismatch fields (the controller's arm, the payload)
        mismatch = dict(arm_error=theta[2], payload=theta[3]) if model == "full" else {}
        q = p.replace(k_k=theta[0], k_c=theta[1], **mismatch)
        return _cost(cfc_jax.simulate(q, model, t_final=0.6, dt=cfc_jax.DEFAULT_DT[model], save_every=10,
                                      checkpoint=checkpoint))

    theta = jnp.array([500.0, 100.0, 0.05, 0.2])
    g = jax.jit(jax.grad(loss))(theta)
    assert np.all(np.isfinite(g)) and np.all(g[: 4 if model == "full" else 2] != 0)
    # one state per step stored (no segment recomputed; for the full model the step's own
    # adjoint, rk4_adjoint) gives the same derivative
    g_steps = jax.jit(jax.grad(lambda th: loss(th, checkpoint="steps")))(theta)
    np.testing.assert_allclose(g_steps, g, rtol=1e-10)
    if model == "full":
        # what the checkpoints recompute (segments, steps, each evaluation) is what an
        # unchecked backward pass would have stored
        g_stored = jax.jit(jax.grad(lambda th: loss(th, checkpoint=False)))(theta)
        np.testing.assert_allclose(g, g_stored, rtol=1e-10)


# "step" is differentiated by the contact-loss test above (same smooth edge as "cavity")
@pytest.mark.parametrize("profile", ["cavity", "ramp", "sine"])
def test_profiles_differentiable_in_their_parameters(profile):
    # the tool crosses the defect start at t ~ 0.3 s (t_c1 = 0)
    p = cfc_jax.case_study_params(profile=profile, h=-0.004, x_defect=0.235, L_defect=0.01, w_edge=2e-3,
                                  t_c1=0.0, t_c2=5.0, eps_contact=1e-4)

    def loss(theta):
        q = p.replace(h=theta[0], x_defect=theta[1], w_edge=theta[2])
        return _cost(cfc_jax.simulate(q, t_final=0.8, dt=1e-3, save_every=4))

    theta = jnp.array([-0.004, 0.235, 2e-3])
    # one program for the gradient and the differences (the reduced model's backward pass costs
    # less than compiling a second program)
    value_and_grad = jax.jit(jax.value_and_grad(loss))
    g = value_and_grad(theta)[1]
    for i in range(3):
        e = jnp.zeros(3).at[i].set(abs(theta[i]) * 1e-5)
        fd = (value_and_grad(theta + e)[0] - value_and_grad(theta - e)[0]) / (2 * e[i])
        np.testing.assert_allclose(g[i], fd, rtol=1e-4, atol=1e-9 * abs(float(fd)) + 1e-12)
    assert g[0] != 0


def test_smoothing_tends_to_the_exact_model():
    # contact lost and regained over a finite cavity; errors shrink with eps_contact
    p = cfc_jax.case_study_params(profile="cavity", h=-0.03, L_defect=0.02, x_defect=0.235, t_c1=0.0, t_c2=5.0)
    exact = cfc_jax.simulate(p, t_final=2.0, dt=5e-4)
    errs = []
    for eps in (1e-3, 1e-4, 1e-5):
        r = cfc_jax.simulate(p.replace(eps_contact=eps, eps_friction=eps), t_final=2.0, dt=5e-4)
        errs.append(float(jnp.max(jnp.abs(r.F_en - exact.F_en))))
    assert errs[0] > errs[1] > errs[2]
    assert errs[2] < 1e-2 * abs(float(p.F_end))


@pytest.mark.parametrize("eps", [0.0, 1e-4])
def test_smoothing_branches_agree_whether_eps_is_concrete_traced_or_batched(eps):
    # contact and friction pick their branch while tracing (concrete eps), at run time
    # (traced scalar eps: lax.cond) or per sample (batched eps): the same values and
    # derivatives either way, on both sides of the surface and of v = 0
    from cfc_jax._environment import contact, friction_sign

    p = cfc_jax.paper_params(eps_contact=eps, eps_friction=10 * eps)
    d = jnp.array([-3e-4, -1e-5, 0.0, 2e-5, 1e-3])

    def f(q, d):
        F, chi = contact(q, d)
        return F + 7.0 * chi + friction_sign(q, 1e3 * d)

    concrete = f(p, d)
    traced = jax.jit(f)(p, d)
    batched = jax.vmap(lambda e, x: f(p.replace(eps_contact=e, eps_friction=10 * e), x))(jnp.full(5, eps), d)
    np.testing.assert_allclose(np.asarray(traced), np.asarray(concrete), rtol=1e-15, atol=0)
    np.testing.assert_allclose(np.asarray(batched), np.asarray(concrete), rtol=1e-15, atol=0)
    g_c = jax.grad(lambda x: jnp.sum(f(p, x)))(d)
    g_t = jax.jit(jax.grad(lambda q, x: jnp.sum(f(q, x)), argnums=1))(p, d)
    np.testing.assert_allclose(np.asarray(g_t), np.asarray(g_c), rtol=1e-15, atol=0)
    if eps > 0:  # the smooth pair: F' = k_e chi
        F_prime = jax.vmap(jax.grad(lambda x: contact(p, x)[0]))(d)
        np.testing.assert_allclose(np.asarray(F_prime), float(p.k_e) * np.asarray(contact(p, d)[1]), rtol=1e-12)


def test_gradient_through_a_diverged_run_is_finite_for_signals_that_read_the_gains():
    # k_c = 10 with k_k = 1e6: the off-contact mode -k_k / k_c = -1e5 1/s diverges at
    # dt = 1e-3 s. U_F = U_n - k_k xi - k_c xi' reads the gains directly, so NaN states must
    # not give 0 * NaN in d/dk_k and d/dk_c.
    p = cfc_jax.case_study_params(h=-0.05, x_defect=0.235, t_c1=0.0, k_k=1e6, k_c=10.0)

    def cost(theta):
        r = cfc_jax.simulate(p.replace(k_k=theta[0], k_c=theta[1]), t_final=0.5, dt=1e-3, check_stability=False)
        u = jnp.where(jnp.isnan(r.U_F), 0.0, r.U_F)
        xd = jnp.where(jnp.isnan(r.xi_dot), 0.0, r.xi_dot)
        return jnp.mean(u**2) + jnp.mean(xd**2)

    r = cfc_jax.simulate(p, t_final=0.5, dt=1e-3, check_stability=False)
    assert bool(r.diverged) and np.isnan(np.asarray(r.U_F)[-1])
    # a batch with a diverging member (k_c = 10) and a healthy one (k_c = 1e4): every
    # gradient finite, and the healthy one's what it is alone
    thetas = jnp.array([[1e6, 10.0], [1e6, 1e4]])
    g = jax.jit(jax.vmap(jax.grad(cost)))(thetas)
    assert np.all(np.isfinite(np.asarray(g)))
    assert not bool(cfc_jax.simulate(p.replace(k_c=1e4), t_final=0.5, dt=1e-3).diverged)
    # (to round-off: this gradient is defined to ~1e-9 here, where forward and reverse mode,
    # or the batched and the single program, differ by 1e-9 to 5e-9; a diverged neighbour
    # leaking into it would give NaN or an error of order one)
    np.testing.assert_allclose(g[1], jax.jit(jax.grad(cost))(thetas[1]), rtol=1e-8)
