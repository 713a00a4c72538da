"""The controller as it runs on a robot: sampled control, the discrete force filter, delay,
noise, and a controller whose model of the plant is wrong."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import cfc_jax
from cfc_jax import _board

# the tool pressed at rest on a flat surface 5 mm below the nominal one until t_c1
REST = dict(profile="uniform", h=-0.005)
RUN = dict(model="full", t_final=0.5, dt=1e-4, save_every=10)


def _rest(**kw):
    return cfc_jax.paper_params(**{**REST, **kw})


def test_estimator_is_the_filter_with_its_input_held():
    # Phi, Gamma against the filter ODE integrated finely over one period with the input held
    p = cfc_jax.paper_params(w_f=1500.0, zeta_f=0.7)
    T = 1e-3
    Phi, Gam = (np.asarray(v) for v in _board.estimator_matrices(p, T))
    w, z = 1500.0, 0.7

    def f(y, u):
        return np.array([y[1], w * w * (u - y[0]) - 2 * z * w * y[1]])

    for y0, u in (([1.0, 0.0], 0.0), ([0.0, 1.0], 0.0), ([0.0, 0.0], 1.0)):
        y = np.array(y0)
        n = 20000
        h = T / n
        for _ in range(n):
            k1 = f(y, u)
            k2 = f(y + h / 2 * k1, u)
            k3 = f(y + h / 2 * k2, u)
            k4 = f(y + h * k3, u)
            y = y + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        np.testing.assert_allclose(Phi @ np.array(y0) + Gam * u, y, rtol=1e-9, atol=1e-12)


def _on_board(kw: dict) -> dict:
    """``kw`` with its board settings (``control_period``, ``sensor_period``, ``delay``) as a ``Board``."""
    named = {k: kw[k] for k in ("control_period", "sensor_period", "delay") if k in kw}
    rest = {k: v for k, v in kw.items() if k not in named}
    return {**rest, "board": cfc_jax.Board(**named)} if named else rest


def test_sampled_run_converges_to_the_continuous_one_at_first_order():
    # periods n dt -> dt with a fine dt: the deviation from the continuous controller
    # shrinks like the period (zero-order hold: a lag of half a period)
    p = cfc_jax.paper_params(t_c1=0.0)
    kw = dict(model="full", t_final=0.04, dt=1e-5, save_every=10)
    ref = np.asarray(cfc_jax.simulate(p, **kw).F_en)
    devs = []
    for n in (1, 2, 4):
        r = cfc_jax.simulate(p, board=cfc_jax.Board(n * 1e-5, n * 1e-5), **kw)
        assert not bool(r.diverged)
        devs.append(float(np.max(np.abs(np.asarray(r.F_en) - ref))))
    rates = np.log2(np.array(devs[1:]) / np.array(devs[:-1]))
    assert np.all((rates > 0.8) & (rates < 1.3)), (devs, rates)
    assert devs[0] < 0.05 * float(np.max(np.abs(ref)))


def test_control_is_held_and_delayed_by_whole_periods():
    # k_FV = 0: U_n = k_FP (F_end - F_measured). Saved every control period (RUN: 10 steps), sample j holds
    # the control computed at t_{j-1} from the force measured `delay` periods before that.
    p = _rest(k_FV=0.0, k_FP=0.7, w_f=500.0)
    for delay in (0, 3):
        r = cfc_jax.simulate(p, **RUN, board=cfc_jax.Board(1e-3, 1e-3, delay))
        F, U_n = np.asarray(r.F_en), np.asarray(r.U_n)
        j = np.arange(delay + 1, len(F))
        j = j[np.isfinite(U_n[j]) & np.isfinite(F[j - 1 - delay])]  # (the delayed loop may diverge: up to then)
        assert len(j) > 100
        np.testing.assert_allclose(U_n[j], 0.7 * (-10.0 - F[j - 1 - delay]), rtol=1e-12, atol=1e-9)


BOARD = dict(RUN, board=cfc_jax.Board(1e-3, 1e-4))


def _monte_carlo(sigma_F, keys):
    """Runs over (sigma_F, key) pairs, batch 8: one compiled program serves every noise test."""
    p = _rest(w_f=500.0, sigma_q=1e-5)
    return jax.vmap(lambda s, k: cfc_jax.simulate(p.replace(sigma_F=s, sigma_q=jnp.where(s > 0, 1e-5, 0.0)),
                                                  key=k, **BOARD))(jnp.asarray(sigma_F), keys)


@pytest.mark.slow
def test_noise_is_repeatable_per_key_and_vmaps_into_a_monte_carlo_batch():
    keys = jax.random.split(jax.random.key(7), 8)
    batch = _monte_carlo(np.full(8, 0.05), keys)
    p = _rest(w_f=500.0, sigma_q=1e-5, sigma_F=0.05)
    a = cfc_jax.simulate(p, key=keys[3], **BOARD)
    b = cfc_jax.simulate(p, key=keys[3], **BOARD)
    np.testing.assert_array_equal(np.asarray(a.F_en), np.asarray(b.F_en))  # the same key, the same bits
    np.testing.assert_allclose(np.asarray(batch.F_en[3]), np.asarray(a.F_en), rtol=1e-9, atol=1e-9)
    assert float(np.max(np.abs(np.asarray(batch.F_en[1] - batch.F_en[0])))) > 1e-3  # other keys, other noise
    c = cfc_jax.simulate(p, key=jax.random.key_data(keys[3]), **BOARD)  # raw key data works too
    np.testing.assert_array_equal(np.asarray(c.F_en), np.asarray(a.F_en))


def test_noisy_steady_force_error_has_the_noiseless_mean():
    # linear loop in contact: zero-mean measurement noise leaves the mean force where it is
    keys = jax.random.split(jax.random.key(7), 8)
    quiet, noisy = _monte_carlo(np.zeros(8), keys), _monte_carlo(np.full(8, 0.05), keys)
    win = np.asarray(quiet.t[0]) >= 0.25
    ref = float(np.mean(np.asarray(quiet.F_err[0])[win]))
    means = np.asarray(noisy.F_err)[:, win].mean(axis=1)  # time mean per key
    se = means.std(ddof=1) / np.sqrt(len(means))
    assert np.asarray(noisy.F_err)[:, win].std() > 10 * np.asarray(quiet.F_err[0])[win].std()  # the noise is there
    assert abs(means.mean() - ref) < 4 * se + 1e-9, (means.mean(), ref, se)


def test_noisy_run_converges_to_the_noiseless_one_as_the_noise_vanishes():
    # the same key, the noise scaled down: the deviation shrinks in proportion (a loop that
    # stays in contact is linear in the measurement noise); sigma 0 is the noiseless run
    key = jax.random.key(5)
    sig = np.array([0.0, 0.04, 0.02, 0.01, 0.005, 0.0, 0.0, 0.0])
    r = _monte_carlo(sig, jnp.stack([key] * 8))
    assert not bool(np.any(np.asarray(r.diverged)))
    quiet = cfc_jax.simulate(_rest(w_f=500.0), **BOARD)
    np.testing.assert_allclose(np.asarray(r.F_en[0]), np.asarray(quiet.F_en), rtol=0, atol=1e-9)
    dev = np.max(np.abs(np.asarray(r.F_en[1:5]) - np.asarray(quiet.F_en)), axis=1)
    rates = np.log2(dev[:-1] / dev[1:])
    assert dev[0] > 1e-3 and np.all(np.abs(rates - 1.0) < 0.05), (dev, rates)


@pytest.mark.parametrize("model,err", [("reduced", 0.3), ("full", 0.3), ("full", -0.1)])
def test_stiffness_mismatch_steady_state_matches_the_closed_form(model, err):
    p = _rest(k_e_error=err, k_FP=1.5)
    r = cfc_jax.simulate(p, model=model, t_final=1.5, save_every=100 if model == "full" else 10)
    ss = cfc_jax.steady_state(p)
    assert bool(ss.in_contact)
    np.testing.assert_allclose(float(r.F_err[-1]), float(ss.F_err), rtol=1e-6)
    np.testing.assert_allclose(float(r.xi[-1]), float(ss.xi), rtol=1e-6)
    # and it is not the matched controller's answer
    matched = cfc_jax.steady_state(p.replace(k_e_error=0.0))
    assert abs(float(ss.F_err) - float(matched.F_err)) > 0.1


def test_arm_mismatch_steady_state_matches_the_closed_form():
    # a payload the controller does not know and a 20 % error in its arm parameters: at rest
    # the gravity residual settles the normal loop at U_F = -F_bias
    # (k_V = 15 settles the tangential loop, which k_V = 1 leaves ringing for seconds)
    # (and t_c1 far away: eq 77 creeps at 2 mm/s already at t = 1.5 s)
    p = _rest(payload=0.3, arm_error=0.2, k_e_error=0.1, k_V=15.0, t_c1=50.0, t_c2=60.0)
    r = cfc_jax.simulate(p, model="full", t_final=1.5, save_every=100)
    c_n = float(cfc_jax.steady_state(p).c_n)
    bias = cfc_jax.rest_bias(p, p.c0, c_n)
    ss = cfc_jax.steady_state(p, F_bias=bias)
    assert abs(float(bias)) > 0.1
    np.testing.assert_allclose(float(r.F_err[-1]), float(ss.F_err), rtol=1e-5)
    np.testing.assert_allclose(float(r.U_F[-1]), -float(bias), rtol=1e-5)
    # without the mismatch the arm parameters cancel: a4..a7 do not move the trajectory
    a = cfc_jax.simulate(_rest(), **RUN)
    b = cfc_jax.simulate(_rest(a4=5.4, a6=0.5, a7=0.25), **RUN)
    np.testing.assert_allclose(np.asarray(a.xi), np.asarray(b.xi), rtol=0, atol=1e-12)
    c = cfc_jax.simulate(_rest(a4=5.4, a6=0.5, a7=0.25, arm_error=0.1), **RUN)
    assert float(np.max(np.abs(np.asarray(c.xi - a.xi)))) > 1e-7


def _max_real(p):
    return max(m[0].real for m in cfc_jax.modes(p, "full", t_final=1.0) if "normal, in contact" in m[1])


def test_underestimated_stiffness_destabilizes_where_the_linear_analysis_says():
    # the boundary in k_e_error from the linearization (bisection on the in-contact modes),
    # then the simulation on either side of it; and a narrower filter tolerates more
    for w_f, margin in ((2000.0, None), (500.0, None)):
        p = _rest(w_f=w_f)
        lo, hi = -0.95, 0.0  # unstable at lo, stable at hi
        assert _max_real(p.replace(k_e_error=lo)) > 0 > _max_real(p)
        for _ in range(40):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if _max_real(p.replace(k_e_error=mid)) > 0 else (lo, mid)
        if w_f == 2000.0:
            edge_wide = hi
            ok = cfc_jax.simulate(p.replace(k_e_error=0.8 * hi), **RUN, check_stability=False)
            bad = cfc_jax.simulate(p.replace(k_e_error=min(1.25 * hi, 0.5 * (hi - 1))), **RUN, check_stability=False)
            assert not bool(ok.diverged) and bool(bad.diverged)
        else:
            assert hi < edge_wide  # the narrower filter survives a larger underestimate
    # the reduced model is the exact-F_en'' limit: any underestimate has an unstable mode
    with pytest.warns(cfc_jax.CfcWarning, match="underestimated stiffness"):
        cfc_jax.simulate(_rest(k_e_error=-0.05), t_final=0.1)
    assert any(m[0].real > 0 for m in cfc_jax.modes(_rest(k_e_error=-0.05), "reduced", t_final=1.0))


@pytest.mark.parametrize("kw,match", [
    (dict(control_period=1.5e-4), "not a whole multiple of dt"),
    (dict(sensor_period=2.5e-5), "not a whole multiple of dt"),
    (dict(control_period=-1e-3), "positive finite number of seconds"),
    (dict(sensor_period=1e-4, delay=5000), "not shorter than the run"),
    (dict(sensor_period=1e-4, delay=1.5), "whole number"),
    (dict(delay=2), "give sensor_period"),
    (dict(sensor_period=1e-4, key="seed"), "jax.random key"),
])
def test_board_settings_are_refused_with_one_line(kw, match):
    with pytest.raises(ValueError, match=match) as e:
        cfc_jax.simulate(_rest(), **RUN, **_on_board(kw))
    assert "\n" not in str(e.value)


def test_noise_and_models_are_refused_with_one_line():
    for p, kw, match in [
        (_rest(sigma_F=0.05), dict(sensor_period=1e-4), "needs a key"),
        (_rest(sigma_q=1e-5), dict(), "board=Board\\(sensor_period"),
        (_rest(), dict(model="reduced", control_period=1e-3), "model='full'"),
    ]:
        with pytest.raises(ValueError, match=match) as e:
            cfc_jax.simulate(p, **_on_board({**RUN, **kw}))
        assert "\n" not in str(e.value)
    with pytest.raises(ValueError, match="sigma_F.*>= 0"):
        _rest(sigma_F=-0.1)
    with pytest.raises(ValueError, match="k_e_error.*> -1"):
        _rest(k_e_error=-1.0)
    # traced noise without a key cannot be refused beforehand: it comes back flagged
    r = jax.vmap(lambda s: cfc_jax.simulate(_rest(w_f=500.0).replace(sigma_F=s), **RUN,
                                             board=cfc_jax.Board(sensor_period=1e-4)))(
        jnp.array([0.0, 0.05]))
    assert not bool(r.diverged[0]) and bool(r.diverged[1]) and float(r.t_diverged[1]) == 0.0


def test_sweep_runs_the_board_and_agrees_with_simulate():
    p = _rest()
    board = dict(board=cfc_jax.Board(1e-3, 1e-4))
    w = np.array([300.0, 600.0])
    res = cfc_jax.sweep(p, {"w_f": w}, model="full", t_final=0.5, dt=1e-4, n_save=50, progress=False, **board)
    for i, wf in enumerate(w):
        r = cfc_jax.simulate(p.replace(w_f=float(wf)), **RUN, **board)
        np.testing.assert_allclose(res.F_err_ss[i], float(r.F_err[-1]), rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(res.xi_ss[i], float(r.xi[-1]), rtol=1e-9, atol=1e-15)
    assert res.info["board"]["control_steps"] == 10 and res.info["board"]["sensor_steps"] == 1
    with pytest.raises(ValueError, match="needs a key"):
        cfc_jax.sweep(p, {"sigma_F": np.array([0.0, 0.05])}, model="full", t_final=0.5, dt=1e-4, **board)


def test_cli_runs_the_board_from_set(tmp_path):
    from cfc_jax.cli import main

    out = tmp_path / "run"
    rc = main(["simulate", "--out", str(out), "--quiet", "--set", "model=full", "--set", "t_final=0.5",
               "--set", "control_period=1e-3", "--set", "sensor_period=1e-4", "--set", "w_f=500",
               "--set", "sigma_F=0.05", "--set", "seed=3", "--set", "profile=uniform"])
    assert rc == 0
    import json

    s = json.loads((out / "summary.json").read_text())
    assert s["scenario"]["control_period"] == 1e-3 and s["scenario"]["seed"] == 3
    r = cfc_jax.simulate(_rest(w_f=500.0, sigma_F=0.05), model="full", t_final=0.5, dt=1e-4,
                         board=cfc_jax.Board(1e-3, 1e-4), key=jax.random.key(3))
    np.testing.assert_allclose(s["full"]["end_steady"]["F_en"],
                               float(np.mean(np.asarray(r.F_en)[np.asarray(r.t) >= 0.45 - 1e-9])), rtol=1e-9)


@pytest.mark.slow
def test_gain_design_under_noise_and_mismatch_beats_its_start_on_held_out_keys():
    p = cfc_jax.paper_params(w_f=500.0, sigma_F=0.05, t_c1=0.0, x_defect=0.225)
    cost = cfc_jax.tracking_cost(w_F=1.0, w_xi=1e4)
    scen = {"k_e_error": np.array([-0.2, 0.2])}
    board = dict(board=cfc_jax.Board(1e-3, 1e-4))
    kw = dict(model="full", t_final=0.2, save_every=10)
    # (Adam: no line search to compile, half the time of L-BFGS here)
    res = cfc_jax.optimize_gains(p, cost, gains=("k_k", "k_c", "w_f"), scenarios=scen, steps=2,
                                 optimizer=cfc_jax.adam_optimizer(2), keys=jax.random.split(jax.random.key(0), 2),
                                 progress=False, **kw, **board)
    assert res.scenario_losses.shape == (4,) and res.loss_history[-1] < res.loss_history[0]
    held = jax.random.split(jax.random.key(99), 4)

    def expected(q):
        c = [jax.vmap(lambda k: cost(cfc_jax.simulate(q.replace(k_e_error=e), key=k, **kw, **board)))(held)
             for e in scen["k_e_error"]]
        return float(np.mean(np.asarray(c)))

    assert expected(res.params) < expected(p)


@pytest.mark.parametrize("mismatch", [{}, dict(arm_error=0.2, payload=0.3, k_e_error=-0.1)])
def test_continuous_acceleration_is_the_plant_under_the_torques(mismatch):
    # the continuous model's one-expression acceleration against eq (1) driven by control_law
    from cfc_jax import _arm
    from cfc_jax import _closed_loop as cl

    p = cfc_jax.paper_params(eps_friction=1e-3, **mismatch)
    x = cl.FullState(*(jnp.array(v) for v in (1.0, -1.1, 0.05, -0.03, -9.0, 3.0)))
    dx, _ = cl.full(p, jnp.array(3.0), x)
    tr = _arm.trig(x.q1, x.q2)
    phys = cl.contact_at(p, tr, x.w1, x.w2)
    m = cl.Measurement(x.q1, x.q2, x.w1, x.w2, phys[5], x.F_f_dot, cl.force_filter_ddot(p, phys[5], x.F_f, x.F_f_dot))
    u = cl.control_law(p, jnp.array(3.0), m, tr)
    acc = cl.arm_acceleration(p, tr, x.w1, x.w2, u.u1, u.u2, phys[6], phys[7])
    np.testing.assert_allclose([float(dx.w1), float(dx.w2)], [float(a) for a in acc], rtol=1e-12)


def test_valid_settings_are_taken_and_unusable_or_ignored_ones_are_named():
    # an overestimated stiffness adds no step limit to the reduced model (its fast mode is
    # stable and not in the reduced equations), and explicit Euler runs the board
    p = _rest(k_e_error=0.05)
    assert cfc_jax.max_stable_dt(p, "reduced", t_final=0.5)[0] > 1e-3
    assert cfc_jax.max_stable_dt(_rest(w_f=500.0), "full", "euler", t_final=0.5, sampled=True)[0] > 1e-3
    # noise that varies by scenario needs keys, as noise in the base parameters does
    with pytest.raises(ValueError, match="needs a key"):
        cfc_jax.plan_optimize(_rest(), cfc_jax.tracking_cost(1.0, 1e4), scenarios={"sigma_F": np.array([0.0, 0.05])},
                              model="full", t_final=0.5, board=cfc_jax.Board(1e-3, 1e-4))
    # the reduced model says that it ignores the arm
    with pytest.warns(cfc_jax.CfcWarning, match="no arm"):
        cfc_jax.simulate(_rest(payload=0.2), t_final=0.1)


def test_cli_both_models_with_noise_runs_the_reduced_one_noise_free(tmp_path):
    from cfc_jax.cli import main

    rc = main(["simulate", "--out", str(tmp_path / "both"), "--quiet", "--set", "model=both", "--set", "t_final=0.5",
               "--set", "sensor_period=1e-4", "--set", "control_period=1e-3", "--set", "sigma_F=0.05",
               "--set", "w_f=500", "--set", "profile=uniform"])
    assert rc == 0
