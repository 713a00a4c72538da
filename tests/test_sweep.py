"""sweep and its metrics: simulated design surfaces against the closed form, settling,
chunks and devices that change nothing, compile options (its store: test_store.py)."""

import numpy as np
import pytest
from helpers import USERS_XLA, sweep_on_two_devices

import cfc_jax
from cfc_jax import _compile

GRID = dict(
    k_k=np.array([0.0, 1000.0, 5000.0, 24000.0]),
    k_c=np.array([20.0, 100.0, 500.0]),
    h=np.array([-0.002, -0.01, -0.05]),
    k_e=np.array([500.0, 2000.0]),
)


@pytest.fixture(scope="module")
def small():
    p = cfc_jax.case_study_params(k_FP=1.5)
    return p, cfc_jax.sweep(p, GRID, t_final=10.0, dt=1e-3)


def test_grid_matches_closed_form(small):
    p, res = small
    assert res.shape == (4, 3, 3, 2) and list(res.coords) == ["k_k", "k_c", "h", "k_e"]
    cf = res.closed_form
    assert not res.diverged.any()
    lost = ~cf["in_contact"]
    assert 0 < lost.sum() < lost.size  # the grid mixes contact kept and lost
    # steady values to 0.5 % of their scale (the deformation |xi_0| or the demand |F_end|)
    xi0 = abs(float(p.F_end)) / res.coords["k_e"]
    np.testing.assert_array_less(np.abs(res.xi_ss - cf["xi_ss"]), 5e-3 * np.maximum(np.abs(cf["xi_ss"]), xi0))
    np.testing.assert_array_less(np.abs(res.F_en_ss - cf["F_en_ss"]), 5e-3 * abs(float(p.F_end)))
    np.testing.assert_array_less(np.abs(res.F_err_ss - cf["F_err_ss"]), 5e-3 * abs(float(p.F_end)))
    # contact is lost during the passage exactly where the closed form says it is lost for good
    assert ((res.contact_lost > 0.5) == lost).all()


def test_peak_rate_matches_closed_form_for_a_sharp_edge():
    # eq 55's transient speed: the closed form assumes a sharp step (with the jump of
    # edge_jump); a 2 um edge, crossed in 0.07 ms, is one. The metric's window opens
    # 5 edge widths past the edge, 0.3 ms later: 0.7 % of the fastest decay here.
    p = cfc_jax.case_study_params(k_FP=0.8, w_edge=2e-6)
    grid = dict(k_c=np.array([50.0, 500.0]), h=np.array([-0.004, -0.05]))
    res = cfc_jax.sweep(p, grid, t_final=4.5, dt=1e-5)
    np.testing.assert_allclose(res.xi_dot_max, res.closed_form["xi_dot_max"], rtol=0.03)


def test_single_run_agrees_with_sweep_entry(small):
    p, res = small
    i = (2, 1, 2, 0)
    q = p.replace(**{k: float(v[j]) for (k, v), j in zip(res.coords.items(), i)})
    r = cfc_jax.simulate(q, t_final=10.0, dt=1e-3)
    assert float(r.xi[-1]) == pytest.approx(float(res.xi_ss[i]), rel=1e-12)
    d = np.asarray(r.c_tau) >= float(q.x_defect + 5 * q.w_edge)
    assert float(res.xi_max[i]) == pytest.approx(float(np.asarray(r.xi)[d][np.argmax(np.abs(np.asarray(r.xi)[d]))]), rel=1e-12)
    assert float(res.F_err_rms[i]) == pytest.approx(float(np.sqrt(np.mean(np.asarray(r.F_err)[d][1:] ** 2))), rel=1e-2)


def test_settled_needs_samples_in_its_window():
    p = cfc_jax.paper_params(k_k=10.0)
    coarse = cfc_jax.simulate(p, t_final=0.5, save_every=250)  # 3 samples: 1 in the last 10 %
    s = cfc_jax.settled(coarse, p)
    assert s["settled"] is False and "saved sample" in s["reason"]
    assert cfc_jax.settled(cfc_jax.simulate(p, t_final=0.5), p)["settled"] is False  # still moving


def test_a_slow_approach_is_not_settled_and_what_is_left_is_said():
    """k_FV = 4000: the contact loop's time constant is (k_FV k_e + k_c) / (k_FP k_e + k_k) =
    160 s. In the last second of a 10 s run F_en moves by 0.06 N, inside the 0.1 N band, while
    9.3 N of the 10 N are still to go: not settled, in settled() and in the sweep; what it says
    is left matches the closed form's steady state. A fast loop (k_FV = 0.01) is settled."""
    p = cfc_jax.paper_params(profile="uniform", h=0.0)
    slow = p.replace(k_FV=4000.0)
    tau = float(cfc_jax.steady_state(slow).tau)
    assert tau == pytest.approx(160.02, rel=1e-9)
    r = cfc_jax.simulate(slow, t_final=10.0)
    s = cfc_jax.settled(r, slow)
    assert s["F_en_range"] < 0.1 and s["settled"] is False and "still approaching" in s["reason"]
    left = float(s["reason"].split("about ")[1].split(" N")[0])
    assert left == pytest.approx(float(cfc_jax.steady_state(slow).F_en - r.F_en[-1]) * -1, rel=0.01)
    res = cfc_jax.sweep(p, {"k_FV": [4000.0, 0.01]}, t_final=10.0, progress=False)
    assert res.settled.tolist() == [False, True]
    assert cfc_jax.settled(cfc_jax.simulate(p, t_final=10.0), p)["settled"] is True


def test_settled_needs_steps_in_its_window_and_a_floor_for_round_off():
    """Two steps of a 2 ms run say nothing of rest (the sweep called them settled with 99 % of
    the approach to go); a run exactly at rest with F_end = 0 is settled (its bands shrink to
    1e-17 m, below the path's round-off)."""
    res = cfc_jax.sweep(cfc_jax.paper_params(k_c=5000.0), {"k_k": [24000.0]}, t_final=0.002, dt=1e-3, progress=False)
    assert res.settled.tolist() == [False]
    p0 = cfc_jax.paper_params(F_end=0.0)
    assert cfc_jax.settled(cfc_jax.simulate(p0, t_final=10.0), p0)["settled"] is True
    assert cfc_jax.sweep(p0, {"k_c": [500.0]}, t_final=10.0, progress=False).settled.tolist() == [True]


def test_a_tool_swinging_along_the_surface_is_not_settled():
    """A lightly damped tangential loop (k_V = 0.2 1/s against k_P = 50 1/s^2: damping ratio
    0.014) rings by 2 mm along the path after it stops, while the normal force stays constant
    to 1e-12 N: not at rest, in settled() and in the sweep; a well damped one (k_V = 20) is."""
    p = cfc_jax.paper_params(profile="uniform", t_c1=0.0, t_c2=0.2, t_c3=0.2, t_c4=0.2)
    ringing = p.replace(k_V=0.2)
    s = cfc_jax.settled(cfc_jax.simulate(ringing, "full", t_final=1.0), ringing)
    assert s["settled"] is False and "c_tau - c_tau_d varies" in s["reason"] and s["F_en_range"] < 1e-6
    res = cfc_jax.sweep(p, {"k_V": [0.2, 20.0]}, model="full", t_final=1.0, progress=False)
    assert res.settled.tolist() == [False, True]
    assert cfc_jax.settled(cfc_jax.simulate(p.replace(k_V=20.0), "full", t_final=1.0), p)["settled"] is True


@pytest.mark.parametrize("compiler", ["tests", "users", "one step per iteration"])
def test_chunked_equals_unchunked_bit_for_bit(compiler, monkeypatch):
    # "users": the sweep's programs compiled as in a user's process (vectorized, FMAs), not
    # with the suite's cheaper settings, under which bit equality would be easier to get;
    # "one step per iteration": the step loop as it runs without loop kernels (UNROLL is
    # used only where they are on, as in this suite)
    from cfc_jax import _metrics, _sweep

    if compiler == "one step per iteration":
        monkeypatch.setattr(_metrics, "UNROLL", 1)
        monkeypatch.setattr(_sweep, "_COMPILED", {})
    if compiler == "users":
        chosen = cfc_jax.compiler_options
        monkeypatch.setattr(_sweep, "compiler_options", lambda m, d, *a: {**USERS_XLA, **chosen(m, d, *a)})
        monkeypatch.setattr(_sweep, "_COMPILED", {})
    p = cfc_jax.case_study_params()
    grid = dict(k_k=np.linspace(0.0, 5000.0, 5), k_e=np.array([500.0, 1000.0, 2000.0, 3000.0]), h=np.array([-0.005, -0.05]))
    a = cfc_jax.sweep(p, grid, t_final=1.5, dt=1e-3)
    b = cfc_jax.sweep(p, grid, t_final=1.5, dt=1e-3, chunk_size=16)
    assert b.info["n_chunks"] == 3 and a.info["n_chunks"] == 1
    for k in a.metrics:
        np.testing.assert_array_equal(a.metrics[k], b.metrics[k])


def test_bad_grid():
    p = cfc_jax.case_study_params()
    with pytest.raises(ValueError, match="'k_k'"):
        cfc_jax.sweep(p, dict(kk=[1.0]))
    with pytest.raises(ValueError, match="non-empty"):
        cfc_jax.sweep(p, dict(k_k=[]))
    with pytest.raises(ValueError, match="k_c"):
        cfc_jax.sweep(p, dict(k_c=[10.0, -1.0]))


def test_two_host_devices_give_the_same_result(tmp_path):
    path = tmp_path / "two.npz"
    grid = dict(k_k=np.linspace(0.0, 5000.0, 9), k_e=np.array([500.0, 1000.0, 3000.0]), h=np.array([-0.005, -0.05]))
    sweep_on_two_devices(grid, path, t_final=1.0, dt=1e-3, chunk_size=32)
    p = cfc_jax.case_study_params()
    one = cfc_jax.sweep(p, grid, t_final=1.0, dt=1e-3, chunk_size=32)
    with np.load(path) as two:
        for k in one.metrics:
            np.testing.assert_array_equal(two[k], one.metrics[k])


@pytest.mark.slow
def test_grid_over_the_tangential_loop_equals_separate_sweeps():
    # Sweeping k_V batches the tangential loop, so the defect and window masks of the sweep's
    # metrics become per combination (their conditionals turn into selects): the same
    # metrics as sweeps that keep it unbatched, one k_V at a time.
    p = cfc_jax.case_study_params()
    kV = np.array([float(p.k_V), 2.0 * float(p.k_V)])
    kw = dict(t_final=10.0, dt=1e-3, n_save=100)
    both = cfc_jax.sweep(p, dict(k_V=kV, k_k=np.array([0.0, 5000.0])), **kw)
    assert np.isfinite(both.xi_max).all() and both.settled.all()  # the defect is entered and left at rest
    for i, v in enumerate(kV):
        one = cfc_jax.sweep(p.replace(k_V=float(v)), dict(k_k=np.array([0.0, 5000.0])), **kw)
        for k in one.metrics:
            a, b = np.asarray(both.metrics[k][i]), np.asarray(one.metrics[k])
            if a.dtype == bool:
                np.testing.assert_array_equal(a, b, err_msg=k)
            else:
                np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-15, err_msg=k)


def test_a_compile_option_this_xla_lacks_falls_back_to_the_default(monkeypatch, fresh_compiler_options):
    # the sweep's programs carry XLA options chosen by measurement; an XLA without one of
    # them must still run the sweep (at default speed), not fail it; other errors still raise
    import jax
    import jax.numpy as jnp

    from cfc_jax import _compile

    def f(c):
        return {"y": jnp.sin(c["x"]) * 2.0}

    cols = {"x": jnp.arange(4.0)}
    monkeypatch.setattr(_compile, "LOOP_EMITTERS", {"xla_cpu_no_such_option_anywhere": True})
    chosen = cfc_jax.compiler_options("reduced", jnp.float64, "cpu")
    assert "xla_cpu_no_such_option_anywhere" not in chosen
    prog = _compile.jit(f, options=lambda: cfc_jax.compiler_options("reduced", jnp.float64, "cpu"))
    np.testing.assert_array_equal(prog(cols)["y"], jax.jit(f)(cols)["y"])
    with pytest.raises(jax.errors.JaxRuntimeError, match="No such compile option"):
        jax.jit(f).lower(cols).compile({"xla_cpu_no_such_option_anywhere": True})
    with pytest.raises(jax.errors.JaxRuntimeError):
        _compile.accepted((("xla_backend_optimization_level", "not a number"),))
    bad_value = _compile.jit(f, options=lambda: {"xla_backend_optimization_level": "not a number"})
    with pytest.raises(jax.errors.JaxRuntimeError):
        bad_value(cols)


@pytest.mark.skipif(not _compile.jaxlib_reads_the_bound(),
                    reason="two steps per iteration run only where XLA compiles loops as kernels (jaxlib 0.7-0.11)")
def test_steps_folded_into_one_update_equal_step_by_step(monkeypatch):
    # Where loops are kernels the reduced model's step loop takes two steps per iteration and
    # updates its accumulators once, from both; each step's contribution is then selected by
    # its own mask. Compared with one step per iteration, bit for bit, where the masks change
    # between the two steps of an iteration: the defect entered at different steps (x_defect
    # swept, so the mask is batched), the settling window opening at an odd step (1010 steps,
    # from step 909 on), contact lost, and runs diverging.
    from cfc_jax import _compile, _metrics, _sweep

    monkeypatch.setattr(_compile, "loop_kernels", lambda: True)
    p = cfc_jax.case_study_params(t_c1=0.0, t_c2=5.0)
    # the defect entered at steps 483, 484 and 487; runs with k_c = 0.5 and 2 kg/s diverge at
    # steps 4 and 7
    grid = dict(x_defect=np.array([0.23, 0.23003, 0.2301]), k_c=np.array([0.5, 2.0, 100.0]),
                k_k=np.array([0.0, 24000.0]), k_e=np.array([500.0, 1e5]), h=np.array([-0.002, -0.05]))
    got = {}
    for n in (2, 1):
        monkeypatch.setattr(_metrics, "UNROLL", n)
        monkeypatch.setattr(_sweep, "_COMPILED", {})
        got[n] = cfc_jax.sweep(p, grid, t_final=1.01, dt=1e-3, n_save=505, check_stability=False)
    a, b = got[2], got[1]
    assert a.info["save_every"] == 2
    steps = np.round(a.t_diverged[np.isfinite(a.t_diverged)] / 1e-3)
    assert {4, 7} <= set(steps) and not a.diverged.all()
    assert np.nanmax(a.contact_lost) > 0 and a.settled.any()
    for k in a.metrics:
        np.testing.assert_array_equal(a.metrics[k], b.metrics[k], err_msg=k)
