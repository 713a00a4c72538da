"""The fixed-step integrators: convergence order from a log-log slope, rk4's paired stage scan,
and its written-out adjoint (rk4_adjoint) against JAX's derivative."""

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


def test_stage_pairs_round_trip_bit_for_bit():
    # rk4's stage scan carries the state's leaves two by two as complex numbers (one fusion
    # per pair); packing and unpacking must give back every bit, non-finite values included
    import jax.numpy as jnp

    from cfc_jax._closed_loop import FullState
    from cfc_jax._integrators import pair_leaves as _pairs

    v = np.array([1.5, -0.0, np.inf, -np.inf, np.nan, 5e-324, -1e308, 0.1])
    x = FullState(*[jnp.asarray(np.roll(v, i)) for i in range(6)])
    pack, unpack = _pairs(x)
    packed = pack(x)
    assert len(packed) == 3 and all(jnp.iscomplexobj(z) for z in packed)
    for a, b in zip(unpack(packed), x):
        assert np.asarray(a).tobytes() == np.asarray(b).tobytes()
    # an odd number of leaves, or mixed dtypes, is carried as it is
    for odd in ((jnp.ones(3),) * 3, (jnp.ones(3), jnp.ones(3, jnp.int32)), (jnp.ones(3, jnp.float16),) * 2,
                (jnp.ones(3), jnp.ones(3, jnp.float32))):
        pack, unpack = _pairs(odd)
        assert pack(odd) is odd and unpack(odd) is odd


def test_staged_rk4_equals_the_unrolled_one():
    # the stage scan (pairs in complex numbers, the right-hand side compiled once) and the
    # four stages written out compute the same step, to round-off, on a nonlinear system
    import jax
    import jax.numpy as jnp

    from cfc_jax._integrators import rk4

    def f(t, x):
        a, b, c, d = x
        return (b * jnp.cos(t), -jnp.sin(a) - 0.1 * b * c, a * d - c, jnp.tanh(b) + t * d)

    x = tuple(jnp.linspace(-1.0, 1.0, 5) * s for s in (1.0, 0.5, -2.0, 0.3))

    def run(staged):
        def step(x, i):
            return rk4(f, i * 0.01, x, 0.01, scan_stages=staged, pair_stages=staged), None
        return jax.jit(lambda x: jax.lax.scan(step, x, jnp.arange(200.0))[0])(x)

    for a, b in zip(run(True), run(False)):
        np.testing.assert_allclose(a, b, rtol=1e-13, atol=1e-13)
    # and a derivative through the packed carry agrees with the unrolled one
    g = [jax.grad(lambda s, st=st: sum(jnp.sum(v**2) for v in _run_scaled(s, st)))(1.0) for st in (True, False)]
    assert abs(g[1]) > 1e-3
    np.testing.assert_allclose(g[0], g[1], rtol=1e-12)


def test_stage_input_cotangent_is_passed_on_unchanged():
    # the paired stage scan divides its input's tangent by a run-time one (so that XLA
    # computes that cotangent once): forward and reverse mode must see the same numbers
    import jax
    import jax.numpy as jnp

    from cfc_jax._integrators import cotangent_once as _cotangent_once

    rng = np.random.default_rng(0)
    parts = rng.standard_normal((4, 7)) * np.array([1e-300, 1e-10, 1.0, 1e10, 1e300, -0.0, 3.0])
    zs = (jnp.asarray(parts[0] + 1j * parts[1]), jnp.asarray(parts[2] + 1j * parts[3]))
    ts = (zs[1], zs[0])
    out, t_out = jax.jvp(lambda z: _cotangent_once(z, 0.37), (zs,), (ts,))
    _, vjp = jax.vjp(lambda z: _cotangent_once(z, 0.37), zs)
    for a, b in zip(out + t_out + vjp(ts)[0], zs + ts + ts):
        assert np.asarray(a).tobytes() == np.asarray(b).tobytes()
    # and forward mode through the paired steps agrees with reverse mode
    fwd = jax.jacfwd(lambda s: sum(jnp.sum(v**2) for v in _run_scaled(s, True)))(1.0)
    rev = jax.grad(lambda s: sum(jnp.sum(v**2) for v in _run_scaled(s, True)))(1.0)
    np.testing.assert_allclose(fwd, rev, rtol=1e-12)


def _run_scaled(s, staged):
    import jax
    import jax.numpy as jnp

    from cfc_jax._integrators import rk4

    def f(t, x):
        a, b = x
        return (s * b, -jnp.sin(a) - 0.1 * b)

    def step(x, i):
        return rk4(f, i * 0.01, x, 0.01, scan_stages=staged, pair_stages=staged), None

    return jax.lax.scan(step, (jnp.linspace(-1.0, 1.0, 4), jnp.zeros(4)), jnp.arange(100.0))[0]


def test_paired_stages_refuse_a_derivative_unlike_the_state():
    # pairing leaves by position must not silently drop or reorder a derivative: a
    # right-hand side whose output differs from the state in structure or dtype is refused
    import jax.numpy as jnp
    import pytest

    from cfc_jax._integrators import rk4

    v = jnp.linspace(-1.0, 1.0, 5)
    bad = [
        lambda t, x: (x[1], x[2], x[3], -x[0], 100 * x[0]),  # one leaf too many
        lambda t, x: {"b": x[0], "a": -x[1], "c": x[2], "d": x[3]},  # another structure
        lambda t, x: (x[1], x[0], x[3], x[2].astype(jnp.float32)),  # another dtype
    ]
    for f in bad:
        with pytest.raises(TypeError, match="structure, shapes and dtypes of x"):
            rk4(f, 0.0, (v, 2 * v, 3 * v, 4 * v), 0.01, scan_stages=True, pair_stages=True)


@pytest.mark.parametrize("n_leaves", [4, 3])  # paired in complex numbers, and not (an odd count)
def test_written_out_adjoint_equals_jaxs_derivative_of_rk4(n_leaves):
    # rk4_adjoint's backward pass (three recomputed stages, each stage transposed by jax.vjp,
    # cotangents of t and dt only where asked for, of the parameters only for the leaves that
    # carry a derivative) against JAX's own derivative of the same steps, under vmap with
    # a batched and an unbatched parameter; the forward values are rk4's, bit for bit
    import jax
    import jax.numpy as jnp

    from cfc_jax._adjoint import rk4_adjoint
    from cfc_jax._integrators import rk4

    def f(p, t, x):
        out = [x[1] * p["w"] + jnp.cos(t * p["c"]), -jnp.sin(x[0]) - p["d"] * x[1] * x[-1]]
        out += [x[0] * x[-1] - p["c"] * x[2] + jnp.tanh(x[1]) * t for _ in range(n_leaves - 2)]
        out[-1] = out[-1] - 0.3 * x[-1] ** 3
        return tuple(out)

    def run(own, p, x0, t0, dt):
        def step(x, i):
            t = t0 + i * dt
            y = rk4_adjoint(f, None, p, t, x, dt) if own else rk4(lambda tt, z: f(p, tt, z), t, x, dt, scan_stages=True,
                                                                  pair_stages=True)
            return y, y[0]
        x, ys = jax.lax.scan(step, x0, jnp.arange(40.0))
        return sum(jnp.sum(v**2) for v in x) + jnp.sum(jnp.sin(ys))

    def loss(own, w, d, x0, t0, dt):
        # w batched, d and c shared; c carries no derivative
        return jnp.sum(jax.vmap(lambda wi, xi: run(own, {"w": wi, "c": jnp.asarray(0.7), "d": d}, xi, t0, dt))(w, x0))

    w = jnp.linspace(0.5, 1.5, 3)
    x0 = tuple(jnp.stack([jnp.linspace(-1.0, 1.0, 5) * (k + 1) * (b + 1) / 4 for b in range(3)]) for k in range(n_leaves))
    args = (w, jnp.asarray(0.2), x0, jnp.asarray(0.1), jnp.asarray(0.02))
    v_own, v_jax = (jax.jit(lambda *a, o=o: loss(o, *a))(*args) for o in (True, False))
    assert np.asarray(v_own).tobytes() == np.asarray(v_jax).tobytes()
    for argnums in [(0, 1, 2, 3, 4), (0, 2)]:
        g_own, g_jax = (jax.jit(jax.grad(lambda *a, o=o: loss(o, *a), argnums=argnums))(*args) for o in (True, False))
        for a, b in zip(jax.tree_util.tree_leaves(g_own), jax.tree_util.tree_leaves(g_jax)):
            assert np.all(np.asarray(b) != 0)
            np.testing.assert_allclose(a, b, rtol=1e-12, atol=0)


def test_written_out_adjoint_refuses_forward_mode():
    # a custom_vjp: JAX refuses forward mode through it (documented at simulate's checkpoint)
    import jax
    import jax.numpy as jnp

    p = cfc_jax.paper_params()

    def cost(k_c, checkpoint):
        return jnp.sum(cfc_jax.simulate(p.replace(k_c=k_c), "full", t_final=2e-3, checkpoint=checkpoint,
                                        check_stability=False).F_err)

    with pytest.raises(TypeError, match="forward-mode"):
        jax.jacfwd(lambda k: cost(k, "steps"))(100.0)
    assert np.isfinite(jax.jacfwd(lambda k: cost(k, True))(100.0))
