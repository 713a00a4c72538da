"""Bad input fails at construction with a message naming the field; impossible requests are
refused before any work, in one line; the step is checked against the stability bound, the
same way eagerly and under jit; divergence is flagged."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import cfc_jax


@pytest.mark.parametrize(
    "field,value,match",
    [
        ("k_e", float("nan"), "k_e must be finite"),
        ("h", float("inf"), "h must be finite"),
        ("k_e", 0.0, r"k_e \[N/m\] must be > 0"),
        ("a1", -0.1, r"a1 \[kg m\^2\] must be > 0"),
        ("a3", 0.0, "a3"),
        ("l2", -0.2, "l2"),
        ("k_c", 0.0, r"k_c \[kg/s\] must be > 0 \(eq 53 divides by it\)"),
        ("k_c", -5.0, "k_c"),
        ("k_k", -1.0, r"k_k \[N/m\] must be >= 0"),
        ("mu", -0.1, "mu"),
        ("w_f", 0.0, "w_f"),
        ("k_e", "stiff", "k_e must be a real number"),
        ("k_k", None, "k_k must be a real number"),
    ],
)
def test_invalid_field_raises(field, value, match):
    with pytest.raises(ValueError, match=match):
        cfc_jax.Params(**{field: value})
    with pytest.raises(ValueError, match=match):
        cfc_jax.paper_params().replace(**{field: value})


def test_batched_concrete_values_are_validated():
    with pytest.raises(ValueError, match="k_c"):
        cfc_jax.Params(k_c=np.array([10.0, 0.0, 5.0]))


def test_batched_params_without_vmap_is_refused_with_a_clear_message():
    p = cfc_jax.case_study_params(k_k=np.array([100.0, 200.0]))
    with pytest.raises(ValueError, match=r"params.k_k is batched \(shape \(2,\)\).*jax.vmap"):
        cfc_jax.simulate(p, t_final=0.1)


def test_inertia_matrix_must_be_positive_definite():
    with pytest.raises(ValueError, match="a1 a3 > a2"):
        cfc_jax.Params(a2=0.05)


def test_unknown_field_and_profile_suggest_names():
    with pytest.raises(ValueError, match="no field 'kk'.*'k_k'"):
        cfc_jax.paper_params().replace(kk=1.0)
    with pytest.raises(ValueError, match="'ramp'"):
        cfc_jax.Params(profile="rampp")


def test_simulate_refuses_unstable_step():
    p = cfc_jax.paper_params()
    bound, (lam, _) = cfc_jax.max_stable_dt(p, "full")
    assert 1e-4 < bound < 1e-3
    with pytest.raises(ValueError, match=r"rk4 stability bound dt_max=.* s"):
        cfc_jax.simulate(p, "full", t_final=0.01, dt=2 * bound)
    # the bound is real: just above it a run diverges, just below it does not
    hi = cfc_jax.simulate(p, "full", t_final=600 * 1.3 * bound, dt=1.3 * bound, check_stability=False)
    lo = cfc_jax.simulate(p, "full", t_final=600 * 0.9 * bound, dt=0.9 * bound)
    assert bool(hi.diverged) and not bool(lo.diverged)
    # reduced model: off contact -k_k / k_c (eq 53), in contact -(k_FP k_e + k_k) / (k_FV k_e + k_c)
    for q, lam_expected, label in [
        (cfc_jax.case_study_params(k_k=1e6, k_c=10.0), -1e5, "normal, off contact"),
        (cfc_jax.case_study_params(k_e=1e7, k_FV=0.0, k_k=100.0, k_c=10.0), -(1e7 + 100.0) / 10.0, "normal, in contact"),
    ]:
        b, (lam, lab) = cfc_jax.max_stable_dt(q, "reduced")
        assert lam.real == pytest.approx(lam_expected) and lab.startswith(label)
        assert b == pytest.approx(2.785 / abs(lam.real), rel=1e-3)  # RK4's real-axis limit
        with pytest.raises(ValueError, match=label):
            cfc_jax.simulate(q, "reduced", t_final=0.01, dt=1.5 * b)
        # the default dt is refused where it is beyond the bound; dt="auto" obeys it
        with pytest.raises(ValueError, match="stability bound"):
            cfc_jax.simulate(q, "reduced", t_final=0.01)
        assert float(cfc_jax.simulate(q, "reduced", t_final=0.01, dt="auto").t[1]) < b


def test_default_step_is_the_same_under_jit_and_eagerly():
    # off-contact mode -k_k / k_c = -1e5 1/s: the default 1e-3 s is beyond the bound
    p = cfc_jax.case_study_params(k_k=1e6, k_c=10.0)
    with pytest.raises(ValueError, match="stability bound"):
        cfc_jax.simulate(p, t_final=0.05)  # eager: the default step is refused, not changed
    traced = jax.jit(lambda q: cfc_jax.simulate(q, t_final=0.05))(p)
    assert float(traced.t[1]) == pytest.approx(cfc_jax.DEFAULT_DT["reduced"], rel=1e-12)
    auto = cfc_jax.simulate(p, t_final=0.05, dt="auto")
    assert float(auto.t[1]) < float(cfc_jax.max_stable_dt(p, "reduced")[0]) and not bool(auto.diverged)
    with pytest.raises(ValueError, match="dt='auto'.*traced"):
        jax.jit(lambda q: cfc_jax.simulate(q, t_final=0.05, dt="auto"))(p)
    # same inputs, same numerics: eager, jit and vmap agree
    q = cfc_jax.case_study_params()
    eager = cfc_jax.simulate(q, t_final=0.5)
    jitted = jax.jit(lambda v: cfc_jax.simulate(v, t_final=0.5))(q)
    vmapped = jax.vmap(lambda k: cfc_jax.simulate(q.replace(k_k=k), t_final=0.5))(jnp.array([float(q.k_k)]))
    np.testing.assert_array_equal(eager.t, jitted.t)
    np.testing.assert_allclose(eager.xi, jitted.xi, rtol=1e-13, atol=1e-16)
    np.testing.assert_allclose(eager.xi, vmapped.xi[0], rtol=1e-13, atol=1e-16)


@pytest.mark.parametrize("model, integrator, sampled", [("reduced", "rk4", False), ("full", "rk4", False),
                                                        ("full", "euler", True), ("reduced", "euler", False)])
def test_stability_bounds_found_together_equal_one_by_one(model, integrator, sampled):
    """``max_stable_dts`` (the sweep's step check: one bisection for all its combinations)
    gives every parameter set the bound ``max_stable_dt`` gives it alone, bit for bit,
    whatever the number of modes of each (a stiffness underestimate adds some to the reduced
    model's); and each bound is the largest stable step: every stable mode has ``|R| <= 1``
    at it, the limiting mode ``|R| > 1`` just above it."""
    from cfc_jax._integrators import amplification

    rng = np.random.default_rng(3)
    ps = [cfc_jax.paper_params().replace(
        k_k=rng.uniform(1e3, 5e4), k_c=rng.uniform(50.0, 2000.0), k_e=rng.uniform(1e6, 5e7),
        k_FV=rng.uniform(1e-4, 0.05), k_e_error=rng.uniform(-0.3, 0.3), w_f=rng.uniform(100.0, 5000.0),
        k_FP=rng.uniform(0.2, 3.0)) for _ in range(12)]
    together = cfc_jax.max_stable_dts(ps, model, integrator, t_final=0.5, sampled=sampled)
    assert together.shape == (12,)
    counts = set()
    for p, b in zip(ps, together):
        alone, (lam, _) = cfc_jax.max_stable_dt(p, model, integrator, t_final=0.5, sampled=sampled)
        assert alone == b
        lams = np.array([m[0] for m in cfc_jax.modes(p, model, t_final=0.5, sampled=sampled)])
        counts.add(len(lams))
        stable = lams[lams.real <= 1e-9]
        assert np.all(np.abs(amplification(integrator, stable * b)) <= 1.0 + 1e-12)
        assert abs(amplification(integrator, lam * b * (1 + 1e-9))) > 1.0 + 1e-12
    if model == "reduced" and integrator == "rk4":
        assert len(counts) > 1  # lists of several lengths were padded together


def test_scenarios_valid_one_field_at_a_time_but_not_together_are_refused():
    """Each scenario field is checked alone (naming it), and the scenarios together: a1 and a3
    each acceptable, but a1 a3 <= a2^2 in one scenario, is refused before anything runs; so is
    such a combination of a sweep's axes."""
    p = cfc_jax.paper_params()
    small = 0.9 * float(p.a2)
    p.replace(a1=small), p.replace(a3=small)  # each alone is a valid arm
    with pytest.raises(ValueError, match="a1 a3 > a2"):
        cfc_jax.optimize_gains(p, cfc_jax.tracking_cost(), scenarios={"a1": [float(p.a1), small], "a3": [float(p.a3), small]},
                               steps=1, t_final=0.05)
    with pytest.raises(ValueError, match="Params.k_e must be finite"):
        cfc_jax.optimize_gains(p, cfc_jax.tracking_cost(), scenarios={"k_e": [1e7, np.inf]}, steps=1, t_final=0.05)
    # a sweep's grid: every combination of the arm's axes, not each axis alone
    with pytest.raises(ValueError, match="a1 a3 > a2"):
        cfc_jax.sweep(p, {"a1": [float(p.a1), small], "a3": [float(p.a3), small]}, model="full", t_final=0.05)


def test_bad_call_arguments():
    p = cfc_jax.paper_params()
    with pytest.raises(ValueError, match="model must be one of"):
        cfc_jax.simulate(p, "fulll")
    with pytest.raises(ValueError, match="integrator"):
        cfc_jax.simulate(p, integrator="rk45")
    with pytest.raises(ValueError, match="dt must be"):
        cfc_jax.simulate(p, dt=-1.0)
    with pytest.raises(ValueError, match="t_final"):
        cfc_jax.simulate(p, t_final=float("nan"))


@pytest.mark.parametrize(
    "call,match",
    [
        (lambda: cfc_jax.simulate(cfc_jax.paper_params(), t_final=1e-5), "shorter than one step"),
        (lambda: cfc_jax.simulate(cfc_jax.paper_params(), t_final=1.0, save_every=100000), "save_every=100000"),
        (lambda: cfc_jax.simulate(cfc_jax.paper_params(), t_final=1.0, save_every=300), "does not divide"),
        (lambda: cfc_jax.simulate(cfc_jax.paper_params(), t_final=1e5, dt=1e-4), "GiB of memory"),
        (lambda: cfc_jax.simulate(cfc_jax.paper_params(c0=0.5), "full", t_final=0.1), "leaves the arm's workspace"),
        (lambda: cfc_jax.simulate(cfc_jax.paper_params(c0=0.001), "full", t_final=0.1), "singular configuration"),
        (lambda: cfc_jax.simulate(cfc_jax.paper_params(), model="Full"), r"Did you mean 'full'"),
        (lambda: cfc_jax.sweep(cfc_jax.paper_params(), dict(k_k=[1.0]), dt=0.0), "dt must be a positive"),
        (lambda: cfc_jax.sweep(cfc_jax.paper_params(), dict(k_k=[1.0]), t_final=0.0), "t_final must be a positive"),
        (lambda: cfc_jax.sweep(cfc_jax.paper_params(), dict(k_k=[1.0]), n_save=0), "n_save must be"),
        (lambda: cfc_jax.sweep(cfc_jax.paper_params(), dict(k_k=[1.0]), integrator="rk45"), "integrator must be"),
        (lambda: cfc_jax.sweep(cfc_jax.paper_params(), dict(k_k=[1.0]), model="full", dt=0.01), "stability bound"),
        (lambda: cfc_jax.sweep(cfc_jax.paper_params(), dict(k_c=[1e-6, 1.0])), "sample-steps"),
        (lambda: cfc_jax.Params(k_k=np.array([])), "Params.k_k is an empty array"),
        (lambda: cfc_jax.Params(k_k=np.ones(3), k_c=np.ones(4)), "do not broadcast"),
        (lambda: cfc_jax.tracking_cost(w_xi=-1.0), "w_xi must be a finite number >= 0"),
    ],
)
def test_impossible_requests_are_refused_with_one_line(call, match):
    with pytest.raises(ValueError, match=match) as e:
        call()
    assert "\n" not in str(e.value)


def test_diverging_sample_in_a_batch_is_flagged_and_isolated():
    # One force-filter cutoff far beyond what dt = 1e-4 can integrate: that sample diverges.
    p = cfc_jax.paper_params()
    w_f = jnp.array([2000.0, 3000.0, 1e5, 1000.0])
    run = lambda k: cfc_jax.simulate(p.replace(w_f=k), "full", t_final=0.3, dt=1e-4, save_every=10)  # noqa: E731
    with pytest.warns(cfc_jax.CfcWarning, match="scale"):  # |F_end| w_f = 1e6 N/s, refused where w_f is concrete
        batch = jax.vmap(run)(w_f)
    assert batch.diverged.tolist() == [False, False, True, False]
    t_bad = float(batch.t_diverged[2])
    assert 0 < t_bad < 0.3 and np.isinf(np.asarray(batch.t_diverged)[[0, 1, 3]]).all()
    after = np.asarray(batch.t[2]) >= t_bad
    assert np.isnan(np.asarray(batch.F_en[2])[after]).all()
    before = np.asarray(batch.t[2]) < t_bad - 1e-3
    assert np.isfinite(np.asarray(batch.F_en[2])[before]).all()
    assert np.nanmax(np.abs(np.asarray(batch.F_en[2]))) < 1e12  # NaN, not huge
    for i in (0, 1, 3):  # neighbours unaffected
        single = cfc_jax.simulate(p.replace(w_f=w_f[i]), "full", t_final=0.3, dt=1e-4, save_every=10)
        np.testing.assert_allclose(batch.F_en[i], single.F_en, rtol=1e-12, atol=1e-12)
    # gradients through such a batch: tests/test_gradients.py (reduced model, same mechanism)
