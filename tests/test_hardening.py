"""Issue 9: no silent wrong results. Each test here failed on the code before the fix."""

import json
import os
import stat
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import cfc_jax

# ---------------------------------------------------------------- 1. finite gradients


def test_gradient_through_a_diverged_run_is_finite_for_signals_that_read_the_gains():
    # k_c = 10 with k_k = 1e6: the off-contact mode -k_k / k_c = -1e5 1/s diverges at
    # dt = 1e-3 s. U_F = U_n - k_k xi - k_c xi' reads the gains directly, so NaN states
    # used to give 0 * NaN in d/dk_k and d/dk_c.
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


@pytest.mark.slow
def test_optimize_gains_with_a_diverging_scenario_and_a_control_effort_cost():
    # the case (L-BFGS, w_u > 0, one scenario beyond the stability bound), on the
    # reduced model: k_FP = 1e4 puts the in-contact mode at -3.2e4 1/s, beyond dt = 1e-3 s.
    # It used to drive k_k to NaN.
    with pytest.warns(RuntimeWarning, match="set aside"):
        res = cfc_jax.optimize_gains(cfc_jax.paper_params(k_k=5000.0, k_c=300.0, profile="uniform", h=-0.003),
                                     cfc_jax.tracking_cost(1, 1e6, w_u=1e-3), scenarios=dict(k_FP=[1.0, 1e4]),
                                     t_final=0.5, dt=1e-3, steps=3, progress=False)
    assert all(np.isfinite(v) and v > 0 for v in res.gains.values())
    assert np.isfinite(res.loss) and np.isfinite(res.grad_norm)
    # the stiff scenario does not diverge: it bounces on and off the surface, bounded,
    # with a cost that means nothing; it is set aside, not averaged in
    assert res.info["excluded_at_start"] == [False, True]
    assert res.loss == pytest.approx(res.scenario_losses[0]) and res.loss < res.loss_history[0]


# ---------------------------------------------------------------- 2. dt independent of tracing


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


def test_batched_params_without_vmap_is_refused_with_a_clear_message():
    p = cfc_jax.case_study_params(k_k=np.array([100.0, 200.0]))
    with pytest.raises(ValueError, match=r"params.k_k has shape \(2,\).*jax.vmap"):
        cfc_jax.simulate(p, t_final=0.1)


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


# ---------------------------------------------------------------- 3. resume loses nothing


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


TWO_DEVICE_STORE = textwrap.dedent(
    """
    import sys, jax, cfc_jax
    cfc_jax.use_host_devices(2)
    jax.config.update("jax_enable_x64", True)
    import numpy as np
    assert len(jax.local_devices()) == 2
    p = cfc_jax.case_study_params()
    grid = dict(k_k=np.linspace(0.0, 5000.0, 9), k_e=np.array([500.0, 1000.0, 3000.0]), h=np.array([-0.005, -0.05]))
    res = cfc_jax.sweep(p, grid, t_final=1.0, dt=1e-3, chunk_size=16, out=sys.argv[1])
    assert len(res.info["devices"]) == 2 and res.info["n_chunks"] == 4
    """
)


@pytest.mark.slow
def test_sweep_store_from_two_devices_resumes_on_one_with_the_same_bits(tmp_path):
    store = tmp_path / "store"
    proc = subprocess.run([sys.executable, "-c", TWO_DEVICE_STORE, str(store)], capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stderr
    two = cfc_jax.SweepResult.load(str(store / "result.npz"))
    os.unlink(store / "chunks" / "000002.npz")  # as if killed before this chunk
    p = cfc_jax.case_study_params()
    grid = dict(k_k=np.linspace(0.0, 5000.0, 9), k_e=np.array([500.0, 1000.0, 3000.0]), h=np.array([-0.005, -0.05]))
    one = cfc_jax.sweep(p, grid, t_final=1.0, dt=1e-3, chunk_size=16, out=str(store))
    assert len(one.info["devices"]) == 1 and one.info["computed"] == 16
    for k in one.metrics:
        np.testing.assert_array_equal(one.metrics[k], two.metrics[k])
    # files are created as open() would (0644 under umask 022), not 0600
    for f in (store / "manifest.json", store / "result.npz", store / "chunks" / "000002.npz"):
        assert stat.S_IMODE(os.stat(f).st_mode) == 0o666 & ~_umask()


def _umask():
    m = os.umask(0)
    os.umask(m)
    return m


def test_sweep_store_names_its_code_and_refuses_other_code_or_foreign_chunks(tmp_path):
    p = cfc_jax.case_study_params()
    grid = dict(k_k=np.linspace(0.0, 500.0, 9), k_e=np.array([1000.0, 3000.0]))  # 18: two chunks of 16
    cfc_jax.sweep(p, grid, t_final=0.3, dt=1e-3, chunk_size=2, out=str(tmp_path))
    man = json.loads((tmp_path / "manifest.json").read_text())
    assert man["identity"]["code"]["source_sha256"] == cfc_jax.code_version()["source_sha256"]
    assert man["identity"]["code"]["version"] == cfc_jax.__version__ and "commit" in man["provenance"]
    man["identity"]["code"]["source_sha256"] = "0" * 64  # as written by other code
    (tmp_path / "manifest.json").write_text(json.dumps(man))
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


# ---------------------------------------------------------------- 5. package surface

SURFACE = textwrap.dedent(
    """
    import matplotlib
    matplotlib.use("svg")
    import cfc_jax, cfc_jax._plots, cfc_jax.cli
    assert matplotlib.get_backend() == "svg", matplotlib.get_backend()
    ns = {}
    exec("from cfc_jax import *", ns)
    assert "importlib" not in ns and "simulate" in ns and "settled" in ns
    assert all(hasattr(cfc_jax, n) for n in cfc_jax.__all__)
    print("ok")
    """
)


def test_package_surface():
    proc = subprocess.run([sys.executable, "-c", SURFACE], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0 and proc.stdout.strip() == "ok", proc.stderr
    assert os.path.exists(os.path.join(os.path.dirname(cfc_jax.__file__), "py.typed"))
    assert cfc_jax.reduced_normal_rate.__module__ == "cfc_jax._closed_loop"
    from cfc_jax.cli import _scenario

    assert _scenario.MODEL_CHOICES[:-1] == tuple(cfc_jax.MODELS) and _scenario.AGGREGATES == ("mean", "worst", "cvar")


# ---------------------------------------------------------------- 7. refused before any work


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


def test_optimization_whose_every_scenario_diverges_at_the_start_is_refused():
    # k_k = 1e6 with k_c = 1: the in-contact loop is physically unstable (no step size
    # helps, so the step-size check passes) and the run diverges at t = 13 ms. This used
    # to "succeed" with loss 0 and |grad| 0.
    p = cfc_jax.paper_params(profile="uniform", h=0.0, k_k=1e6, k_c=1.0)
    with pytest.raises(ValueError, match="every scenario diverges"):
        cfc_jax.optimize_gains(p, cfc_jax.tracking_cost(1.0, 1e6), model="full", t_final=0.05, dt=1e-4, steps=1,
                               progress=False)


# ---------------------------------------------------------------- found by a hostile review


def test_settled_needs_samples_in_its_window():
    p = cfc_jax.paper_params(k_k=10.0)
    coarse = cfc_jax.simulate(p, t_final=0.5, save_every=250)  # 3 samples: 1 in the last 10 %
    s = cfc_jax.settled(coarse, p)
    assert s["settled"] is False and "saved sample" in s["reason"]
    assert cfc_jax.settled(cfc_jax.simulate(p, t_final=0.5), p)["settled"] is False  # still moving


def test_a_chunk_in_the_wrong_place_is_refused(tmp_path):
    import shutil

    p = cfc_jax.case_study_params()
    grid = dict(k_k=np.linspace(0.0, 500.0, 9), k_e=np.array([1000.0, 3000.0]))
    cfc_jax.sweep(p, grid, t_final=0.3, dt=1e-3, chunk_size=2, out=str(tmp_path))
    shutil.copy(tmp_path / "chunks" / "000000.npz", tmp_path / "chunks" / "000001.npz")
    with pytest.raises(ValueError, match="000001.npz is damaged or foreign: it holds chunk 0, not chunk 1"):
        cfc_jax.sweep(p, grid, t_final=0.3, dt=1e-3, chunk_size=2, out=str(tmp_path))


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
    with pytest.raises(ValueError, match="noise is drawn per sensor sample"):
        cfc_jax.pareto_front(p.replace(sigma_F=1.0), [1e6], t_final=0.05, dt=1e-3, steps=0)
    with pytest.warns(cfc_jax.CfcWarning, match="underestimated stiffness"):
        cfc_jax.pareto_front(p.replace(k_e_error=-0.1), [1e6], t_final=0.05, dt=1e-3, steps=0)
