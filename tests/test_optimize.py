"""Gain optimization and the Pareto front: known optima, grid search, robust scenarios,
scenarios that diverge, checkpoints and resuming, validation, forward and reverse mode."""

import jax
import jax.extend
import jax.numpy as jnp
import numpy as np
import pytest

import cfc_jax


def _steady_case(k_e, h, k_FP=1.3):
    # tool on a uniform defect from the start: by t = 1.5 s the reduced loop is steady
    return cfc_jax.case_study_params(profile="uniform", k_e=k_e, h=h, k_k=1000.0, k_FP=k_FP)


@pytest.mark.parametrize("k_e,h,w_F,w_xi", [(500.0, -0.005, 2.0, 8e6), (4000.0, -0.001, 1.0, 2e7)])
def test_optimize_gains_recovers_closed_form_optimum(k_e, h, w_F, w_xi):
    # d/dk_k [w_F F_err_ss^2 + w_xi xi_ss^2] = 0  =>  k_k* = (w_xi / w_F) k_FP / k_e
    p = _steady_case(k_e, h)
    res = cfc_jax.optimize_gains(p, cfc_jax.tracking_cost(w_F, w_xi, t_start=1.5), gains=("k_k",),
                                 t_final=2.5, dt=1e-3, steps=15, progress=False)
    assert res.gains["k_k"] == pytest.approx(w_xi / w_F * 1.3 / k_e, rel=1e-2)
    assert res.loss_history[-1] <= res.loss_history[0]
    assert res.params.k_k == pytest.approx(res.gains["k_k"])
    assert not res.diverged.any()


def test_an_optimization_compiles_its_step_once():
    # optax's init state is weakly typed, and weights may be given as ints: either would
    # compile the step again (for the second step, for the other call)
    from cfc_jax import _optimize

    p = _steady_case(500.0, -0.005)
    kw = dict(gains=("k_k",), t_final=2.5, dt=1e-3, steps=2, progress=False)  # the program of the test above
    a = cfc_jax.optimize_gains(p, cfc_jax.tracking_cost(2, 8000000, t_start=1.5), **kw)
    b = cfc_jax.optimize_gains(p, cfc_jax.tracking_cost(2.0, 8e6, t_start=1.5), **kw)
    assert a.info["steps_done"] == 2 and a.loss == b.loss
    programs = [f for _, _, value_and_grad, step in _optimize._PROGRAMS.values() for f in (value_and_grad, step)]
    sizes = [f.cache_size() for f in programs]  # 0: a program built and refused before its first step
    assert max(sizes) == 1 and all(n <= 1 for n in sizes), sizes


def test_steps_start_from_the_line_search_evaluation(monkeypatch):
    # L-BFGS: the objective and gradient at each accepted point come from the line search
    # (optax's state), not from a second evaluation; the steps are those of evaluating afresh
    from cfc_jax import _optimize

    p = _steady_case(500.0, -0.005)
    cost = cfc_jax.tracking_cost(2.0, 8e6, t_start=1.5)
    kw = dict(gains=("k_k",), t_final=2.5, dt=1e-3, steps=4, progress=False)  # the closed-form test's program
    found = []
    real = _optimize._from_line_search
    monkeypatch.setattr(_optimize, "_from_line_search", lambda state, clipped: found.append(real(state, clipped)) or
                        found[-1])
    reused = cfc_jax.optimize_gains(p, cost, **kw)
    assert len(found) == 4 and all(f is not None for f in found)
    monkeypatch.setattr(_optimize, "_from_line_search", lambda state, clipped: None)  # evaluate every point afresh
    fresh = cfc_jax.optimize_gains(p, cost, **kw)
    assert reused.gains["k_k"] == pytest.approx(fresh.gains["k_k"], rel=1e-10)
    np.testing.assert_allclose(reused.loss_history, fresh.loss_history, rtol=1e-10)
    assert reused.loss == pytest.approx(fresh.loss, rel=1e-10) and reused.loss < reused.loss_history[0]


@pytest.mark.parametrize("name", ["lbfgs", "lbfgs then scale", "lbfgs then backtracking", "adam", "if finite"])
def test_line_search_values_are_reused_only_at_the_new_iterate(name):
    # what _from_line_search hands the next step must be f and grad f at x + update; where a
    # transformation after the line search moves the iterate (or none is there), nothing
    import optax

    from cfc_jax._optimize import _from_line_search

    def f(x):
        return jnp.sum(jnp.array([1.0, 10.0]) * (x - jnp.array([1.0, 2.0])) ** 2) + jnp.sum(x**4)

    opt = {"lbfgs": optax.lbfgs(), "lbfgs then scale": optax.chain(optax.lbfgs(), optax.scale(0.5)),
           "lbfgs then backtracking": optax.chain(optax.lbfgs(),
                                                  optax.scale_by_backtracking_linesearch(5, store_grad=True)),
           "adam": optax.adam(0.1), "if finite": optax.apply_if_finite(optax.lbfgs(), 3)}[name]
    x = jnp.array([0.3, -0.4])
    state = opt.init(x)
    with jax.numpy_dtype_promotion("standard"):
        for _ in range(3):
            v, g = jax.value_and_grad(f)(x)
            updates, state = opt.update(g, state, x, value=v, grad=g, value_fn=f)
            x = optax.apply_updates(x, updates)
            got = _from_line_search(state, jnp.array(False))
            if name in ("lbfgs", "lbfgs then backtracking"):
                assert got is not None
            if got is not None:
                v_new, g_new = jax.value_and_grad(f)(x)
                assert float(got[0]) == pytest.approx(float(v_new), rel=1e-12)
                np.testing.assert_allclose(np.asarray(got[1]), np.asarray(g_new), rtol=1e-12, atol=1e-15)
            assert _from_line_search(state, jnp.array(True)) is None  # clipped: off the point
    if name in ("lbfgs then scale", "adam"):
        assert got is None


def test_a_pareto_front_for_other_values_compiles_nothing():
    """The parameters and ratios are arguments of the front's programs: a second front with
    other parameter values and ratios (as many) reuses both programs, and computes for them."""
    from cfc_jax import _pareto

    kw = dict(gains=("k_k",), t_start=0.05, t_final=0.1, dt=1e-3, steps=1)
    a = cfc_jax.pareto_front(_steady_case(1000.0, -0.005), [1e5, 1e6], **kw)
    b = cfc_jax.pareto_front(_steady_case(2000.0, -0.004), [1e5, 1e6], **kw)
    c = cfc_jax.pareto_front(_steady_case(1000.0, -0.005), [2e5, 3e6], **kw)
    (key,) = [k for k in _pareto._PARETO if k[:3] == (("k_k",), "reduced", 0.1) and k[5] == 0.05]
    _, step, errors = _pareto._PARETO[key]
    assert step.cache_size() == 1 and errors.cache_size() == 1
    # each call computed for its own parameters and its own ratios
    assert np.all(np.isfinite(b.F_err)) and not np.array_equal(a.F_err, b.F_err)
    assert not np.array_equal(a.gains["k_k"], c.gains["k_k"])


@pytest.mark.slow
def test_pareto_front_recovers_closed_form_optima():
    k_e, h = 1000.0, -0.005
    ratios = np.array([2e5, 1e6, 5e6])
    p = _steady_case(k_e, h)
    front = cfc_jax.pareto_front(p, ratios, gains=("k_k",), t_start=1.5, t_final=2.5, dt=1e-3, steps=15)
    np.testing.assert_allclose(front.gains["k_k"], ratios * 1.3 / k_e, rtol=1e-2)
    # the optimized pairs lie on Fig 7's line F_err = k_e (h - xi) (both negative here)
    np.testing.assert_allclose(front.F_err, k_e * (np.abs(h) - front.xi), rtol=1e-3)
    assert np.all(np.diff(front.xi) < 0)  # more weight on xi, smaller xi


@pytest.mark.slow
def test_gradient_optimum_agrees_with_grid_search():
    # full-trajectory cost over the cavity passage, two gains, against a dense vmapped grid;
    # a user cost: tracking plus a penalty on the transient speed xi' (the paper's velocity
    # limit), which gives k_c an interior optimum
    p = cfc_jax.case_study_params(h=-0.01, x_defect=0.235, t_c1=0.0, t_c2=5.0, k_k=600.0, k_c=15.0)
    base = cfc_jax.tracking_cost(1.0, 3e5, t_start=0.25)

    def cost(r):
        return base(r) + 1e4 * jnp.mean(jnp.where(r.t >= 0.25, r.xi_dot**2, 0.0))

    kw = dict(t_final=1.0, dt=1e-3, save_every=2)
    kk = np.geomspace(100.0, 3000.0, 24)
    kc = np.geomspace(5.0, 400.0, 24)
    KK, KC = np.meshgrid(kk, kc, indexing="ij")
    grid_cost = jax.jit(jax.vmap(lambda a, b: cost(cfc_jax.simulate(p.replace(k_k=a, k_c=b), **kw))))
    J = np.asarray(grid_cost(jnp.asarray(KK.ravel()), jnp.asarray(KC.ravel()))).reshape(KK.shape)
    i, j = np.unravel_index(np.argmin(J), J.shape)
    assert 0 < i < len(kk) - 1 and 0 < j < len(kc) - 1, "the grid must bracket the optimum"
    res = cfc_jax.optimize_gains(p, cost, gains=("k_k", "k_c"), steps=25, progress=False, **kw)
    # within one grid cell (log spacing) of the grid's best point, and no worse than it
    assert abs(np.log(res.gains["k_k"] / kk[i])) <= np.log(kk[1] / kk[0])
    assert abs(np.log(res.gains["k_c"] / kc[j])) <= np.log(kc[1] / kc[0])
    assert res.loss <= J[i, j] * (1 + 1e-9)


def test_robust_scenarios_mean_and_worst_case():
    p = cfc_jax.case_study_params(profile="uniform", k_k=800.0)
    scenarios = dict(h=np.array([-0.002, -0.005, -0.01, -0.005]), w_f=np.array([2000.0, 2000.0, 2000.0, 2000.0]))
    cost = cfc_jax.tracking_cost(1.0, 1e6, t_start=1.0)
    kw = dict(gains=("k_k",), t_final=1.5, dt=1e-3, steps=4, progress=False, optimizer=cfc_jax.adam_optimizer(4, 0.2))
    mean = cfc_jax.optimize_gains(p, cost, scenarios=scenarios, **kw)
    worst = cfc_jax.optimize_gains(p, cost, scenarios=scenarios, aggregate="worst", **kw)
    assert mean.scenario_losses.shape == (4,) and not mean.diverged.any()
    assert worst.loss == pytest.approx(worst.scenario_losses.max())
    # worst case weighs the deep cavity, where more k_k pays off (k_k* is h-independent
    # in the steady state, so they agree here; the test is that both run and agree)
    assert worst.gains["k_k"] == pytest.approx(mean.gains["k_k"], rel=0.05)


# ---------------------------------------------------------------- scenarios that diverge, unstable steps
# A scenario that diverges or is beyond its stability bound at the start is set aside, not
# averaged in; an optimization left with none is refused; one stops before its gains put the
# step beyond the stability bound.


@pytest.mark.slow
def test_optimize_gains_with_a_diverging_scenario_and_a_control_effort_cost():
    # L-BFGS, w_u > 0, one scenario beyond the stability bound, on the reduced model:
    # k_FP = 1e4 puts the in-contact mode at -3.2e4 1/s, beyond dt = 1e-3 s. The gains must
    # stay finite (the diverged scenario's NaN must not reach k_k).
    # (w_u weighs U_F, which is 0 in the reduced model: warned of, and harmless here)
    with pytest.warns(RuntimeWarning) as record:
        res = cfc_jax.optimize_gains(cfc_jax.paper_params(k_k=5000.0, k_c=300.0, profile="uniform", h=-0.003),
                                     cfc_jax.tracking_cost(1, 1e6, w_u=1e-3), scenarios=dict(k_FP=[1.0, 1e4]),
                                     t_final=0.5, dt=1e-3, steps=3, progress=False)
    said = [str(w.message) for w in record]
    assert any("set aside" in m for m in said) and any("changes nothing" in m for m in said), said
    assert all(np.isfinite(v) and v > 0 for v in res.gains.values())
    assert np.isfinite(res.loss) and np.isfinite(res.grad_norm)
    # the stiff scenario does not diverge: it bounces on and off the surface, bounded,
    # with a cost that means nothing; it is set aside, not averaged in
    assert res.info["excluded_at_start"] == [False, True]
    assert res.loss == pytest.approx(res.scenario_losses[0]) and res.loss < res.loss_history[0]


def test_optimization_whose_every_scenario_diverges_at_the_start_is_refused():
    # k_k = 1e6 with k_c = 1: the in-contact loop is physically unstable (no step size
    # helps, so the step-size check passes) and the run diverges at t = 13 ms. Refused, not
    # reported as a success with loss 0 and |grad| 0 (no scenario left to average).
    p = cfc_jax.paper_params(profile="uniform", h=0.0, k_k=1e6, k_c=1.0)
    with pytest.raises(ValueError, match="every scenario diverges"):
        cfc_jax.optimize_gains(p, cfc_jax.tracking_cost(1.0, 1e6), model="full", t_final=0.05, dt=1e-4, steps=1,
                               progress=False)


def test_optimize_gains_stops_before_gains_that_make_the_step_unstable():
    # k_k* = (w_xi / w_F) k_FP / k_e = 1e6 N/m, where the in-contact mode
    # -(k_FP k_e + k_k) / (k_FV k_e + k_c) is beyond RK4's bound at dt = 1e-3 s
    p = cfc_jax.case_study_params(profile="uniform", k_k=500.0)
    with pytest.warns(RuntimeWarning, match="stability bound"):
        res = cfc_jax.optimize_gains(p, cfc_jax.tracking_cost(1.0, 1e9, t_start=0.3), gains=("k_k",), t_final=0.5,
                                     dt=1e-3, steps=12, progress=False, optimizer=cfc_jax.adam_optimizer(12, 2.0))
    assert res.info["stopped"] and "stability bound" in res.info["stopped"]
    assert res.info["steps_done"] < 12
    assert cfc_jax.max_stable_dt(res.params, "reduced")[0] >= 1e-3


# ---------------------------------------------------------------- arguments refused before any work

OPT = dict(gains=("k_k",), t_final=0.5, dt=1e-3, steps=1, progress=False)


@pytest.mark.parametrize(
    "kw,match",
    [
        (dict(scenarios=dict(k_e=[1000.0, -5.0])), r"k_e \[N/m\] must be > 0"),
        (dict(bounds=dict(k_k=(10.0, 1.0))), "0 < lo <= hi"),
        (dict(bounds=dict(k_k=(0.0, 1.0))), "0 < lo <= hi"),
        (dict(steps=-1), "steps must be a whole number >= 0"),
        (dict(model="Reduced"), r"model must be one of .*Did you mean 'reduced'"),
        (dict(cost=lambda r: r.xi), "cost must return a scalar"),
        (dict(cost=cfc_jax.tracking_cost(t_start=2.0)), "holds no saved sample"),
        (dict(scenarios=dict(k_k=[1.0])), "scenarios"),
    ],
)
def test_optimize_gains_validates_like_the_cli(kw, match):
    args = dict(OPT, **kw)
    cost = args.pop("cost", cfc_jax.tracking_cost(1.0, 1e6))
    if "scenarios" in kw and "k_k" in kw["scenarios"]:
        match = "k_k"  # a gain cannot also be a scenario field: it names the field
    with pytest.raises(ValueError, match=match):
        cfc_jax.optimize_gains(cfc_jax.case_study_params(), cost, **args)


# ---------------------------------------------------------------- checkpoints


def test_optimization_resumed_from_its_checkpoint_equals_an_uninterrupted_one(tmp_path):
    p = cfc_jax.case_study_params(profile="uniform", h=-0.004, k_k=800.0, k_c=60.0)
    kw = dict(gains=("k_k", "k_c"), t_final=0.6, dt=1e-3, progress=False)
    cost = cfc_jax.tracking_cost(1.0, 1e6, t_start=0.2)
    whole = cfc_jax.optimize_gains(p, cost, steps=5, **kw)
    ck = str(tmp_path / "ck.npz")
    first = cfc_jax.optimize_gains(p, cost, steps=2, checkpoint=ck, **kw)  # "killed" after 2 steps
    assert first.info["steps_done"] == 2
    resumed = cfc_jax.optimize_gains(p, cost, steps=5, checkpoint=ck, **kw)
    assert resumed.info["resumed_from_step"] == 2
    assert resumed.gains == whole.gains  # bit for bit: the L-BFGS memory came back too
    np.testing.assert_array_equal(resumed.loss_history, whole.loss_history)
    # a checkpoint of another optimization is refused, naming the file
    with pytest.raises(ValueError, match="ck.npz cannot be resumed: it belongs to another"):
        cfc_jax.optimize_gains(p.replace(h=-0.005), cost, steps=5, checkpoint=ck, **kw)
    (tmp_path / "bad.npz").write_bytes(b"")
    with pytest.raises(ValueError, match="bad.npz cannot be resumed: it cannot be read"):
        cfc_jax.optimize_gains(p, cost, steps=5, checkpoint=str(tmp_path / "bad.npz"), **kw)


@pytest.mark.slow
def test_checkpoint_of_other_bounds_or_cost_code_is_refused(tmp_path):
    p = cfc_jax.case_study_params(profile="uniform", h=-0.004)
    kw = dict(gains=("k_k",), t_final=0.5, dt=1e-3, progress=False, checkpoint=str(tmp_path / "ck.npz"))
    cfc_jax.optimize_gains(p, cfc_jax.tracking_cost(1, 1e6), steps=1, **kw)
    # the same weights written as floats resume; other bounds or another cost do not
    assert cfc_jax.optimize_gains(p, cfc_jax.tracking_cost(1.0, 1e6), steps=1, **kw).info["resumed_from_step"] == 1
    with pytest.raises(ValueError, match="belongs to another optimization"):
        cfc_jax.optimize_gains(p, cfc_jax.tracking_cost(1, 1e6), steps=2, bounds={"k_k": (1.0, 2000.0)}, **kw)
    with pytest.raises(ValueError, match="belongs to another optimization"):
        cfc_jax.optimize_gains(p, lambda r: jnp.mean(r.xi**2), steps=2, **kw)
    with pytest.raises(ValueError, match="is a folder"):
        cfc_jax.optimize_gains(p, cfc_jax.tracking_cost(1, 1e6), steps=1, **dict(kw, checkpoint=str(tmp_path)))


# ---------------------------------------------------------------- forward and reverse mode


def test_forward_mode_gradient_equals_reverse():
    p = cfc_jax.case_study_params(profile="uniform", h=-0.004, eps_contact=1e-4)
    cost = cfc_jax.tracking_cost(1.0, 1e6)
    kw = dict(gains=("k_k", "k_c"), t_final=0.5, dt=1e-3, steps=1, progress=False, optimizer=cfc_jax.adam_optimizer(1))
    a = cfc_jax.optimize_gains(p, cost, mode="reverse", **kw)
    b = cfc_jax.optimize_gains(p, cost, mode="forward", **kw)
    assert a.grad_norm == pytest.approx(b.grad_norm, rel=1e-9)
    # reverse mode stored one state per step (500 of one scenario fit in memory)
    assert (a.info["mode"], a.info["reverse_checkpoint"], b.info["mode"]) == ("reverse", "steps", "forward")


def test_reverse_mode_stores_steps_only_where_they_fit():
    from cfc_jax._optimize import auto_mode as _auto_mode

    assert cfc_jax.reverse_checkpoint("full", 256, 2000) == "steps"  # ~33 MB in f64
    assert cfc_jax.reverse_checkpoint("full", 4096, 10**5) == "segments"  # ~26 GB
    budget = cfc_jax._planning.STEPS_BUDGET
    per_step = (6 + 2) * 8  # the full model's state, flags and time, f64 (conftest)
    assert cfc_jax.reverse_checkpoint("full", 1, budget // per_step + 1) == "segments"
    # forward mode for few gains, whatever the memory (so that a resumed run is the same run)
    assert _auto_mode("full", 3) == "forward" and _auto_mode("full", 4) == "reverse"
    assert _auto_mode("reduced", 6) == "forward" and _auto_mode("reduced", 7) == "reverse"
    # anything but a bool or one of the names is refused, and so are bad sizes
    for bad in (None, 0.5, "step", b"steps"):
        with pytest.raises((TypeError, ValueError)):
            cfc_jax._planning.checkpoint_mode(bad)
    assert [cfc_jax._planning.checkpoint_mode(v) for v in (True, np.bool_(False), "steps")] == ["segments", "none", "steps"]
    with pytest.raises(ValueError, match="model"):
        cfc_jax.reverse_checkpoint("Full", 1, 10)
    with pytest.raises(ValueError, match="n_rollouts"):
        cfc_jax.reverse_checkpoint("full", 0, 10)
    with pytest.raises(ValueError, match="n_steps"):
        cfc_jax.reverse_checkpoint("full", 1, 2.5)


def _scans(jaxpr):
    # every scan equation in a jaxpr and the jaxprs nested in it
    for eqn in jaxpr.eqns:
        if eqn.primitive.name == "scan":
            yield eqn
        for sub in _sub_jaxprs(eqn.params):
            yield from _scans(sub)


def _sub_jaxprs(params):
    # jax.extend.core.jaxprs_in_params (jax >= 0.7), or the same walk over the parameters
    if hasattr(jax.extend.core, "jaxprs_in_params"):
        return list(jax.extend.core.jaxprs_in_params(params))
    found = []
    for v in params.values():
        for item in v if isinstance(v, (tuple, list)) else (v,):
            if hasattr(item, "eqns"):
                found.append(item)
            elif hasattr(item, "jaxpr") and hasattr(item.jaxpr, "eqns"):
                found.append(item.jaxpr)
    return found


@pytest.mark.slow
def test_forward_mode_line_search_stays_in_forward_mode():
    # optax's zoom line search takes jax.value_and_grad of its value_fn: in forward mode the
    # value_fn handed to it must give the same gradient without any reverse (transposed) scan
    from cfc_jax._costs import make_loss
    from cfc_jax._optimize import forward_value as _forward_value

    p = cfc_jax.case_study_params(profile="uniform", h=-0.004, eps_contact=1e-4)
    cost = cfc_jax.tracking_cost(1.0, 1e6)
    loss = make_loss(("k_k", "k_c"), "reduced", 0.2, 1e-3, 10, "mean", 0.9, cost=cost)
    args = (jnp.zeros((1,), bool), p, {}, None)
    x = jnp.log(jnp.array([float(p.k_k), float(p.k_c)]))
    fwd = jax.value_and_grad(lambda y: _forward_value(loss, y, *args))
    rev = jax.value_and_grad(lambda y: loss(y, *args)[0])
    (v1, g1), (v2, g2) = jax.jit(fwd)(x), jax.jit(rev)(x)  # one program each
    assert float(v1) == pytest.approx(float(v2), rel=1e-12)
    np.testing.assert_allclose(np.asarray(g1), np.asarray(g2), rtol=1e-8)
    rev_scans = [e for e in _scans(jax.make_jaxpr(rev)(x).jaxpr) if e.params["reverse"]]
    fwd_scans = [e for e in _scans(jax.make_jaxpr(fwd)(x).jaxpr) if e.params["reverse"]]
    assert rev_scans and not fwd_scans


@pytest.mark.slow
def test_pareto_front_of_the_full_model_runs_in_forward_mode():
    # one gain: forward mode (FORWARD_MAX_GAINS), which must not go through checkpoint="steps"
    # (rk4_adjoint, reverse mode only) even where one state per step would fit in memory
    p = cfc_jax.paper_params(profile="uniform", k_k=3000.0, k_c=50.0)
    assert cfc_jax.reverse_checkpoint("full", 2, 20) == "steps"
    front = cfc_jax.pareto_front(p, [1e5, 1e7], gains=("k_k",), model="full", t_final=2e-3, dt=1e-4,
                                 save_every=5, steps=1)
    assert np.all(np.isfinite(front.F_err)) and np.all(np.isfinite(front.gains["k_k"]))


@pytest.mark.parametrize(
    "kw,match",
    [(dict(t_start=5.0, t_final=0.5), "holds no"), (dict(ratios=[-1.0, 1e6]), "positive"), (dict(ratios=[]), "non-empty")],
)
def test_pareto_front_refuses_impossible_requests(kw, match):
    args = dict(ratios=[1e6, 1e7], t_final=0.5, dt=1e-3, steps=1)
    args.update(kw)
    with pytest.raises(ValueError, match=match):
        cfc_jax.pareto_front(cfc_jax.case_study_params(), args.pop("ratios"), **args)


def test_pareto_front_checks_its_parameters_as_simulate_does():
    # its programs take the parameters as arguments (traced there): the checks that need
    # their values run before, as simulate's would (noise refused, the reduced model's limits warned of)
    p = cfc_jax.case_study_params()
    with pytest.raises(ValueError, match="draw noise per sensor sample"):
        cfc_jax.pareto_front(p.replace(sigma_F=1.0), [1e6], t_final=0.05, dt=1e-3, steps=0)
    with pytest.warns(cfc_jax.CfcWarning, match="underestimated stiffness"):
        cfc_jax.pareto_front(p.replace(k_e_error=-0.1), [1e6], t_final=0.05, dt=1e-3, steps=0)
