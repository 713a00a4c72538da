"""cfc_jax.sincos: accuracy against NumPy, exact derivatives, and whole rollouts equal to
the ones computed with jnp.sin / jnp.cos."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import cfc_jax
from cfc_jax import _arm, _closed_loop, _integrators

_sincos = jax.jit(cfc_jax.sincos)


def _points(dtype, lim, n=200_000, seed=0):
    rng = np.random.default_rng(seed)
    k = np.arange(-int(lim / (np.pi / 2)), int(lim / (np.pi / 2)) + 1)
    x = np.concatenate([
        rng.uniform(-lim, lim, n),
        rng.uniform(-1.0, 1.0, n // 4) * 10.0 ** rng.uniform(-12, 0, n // 4),  # small arguments
        k * (np.pi / 2),  # the hardest: next to the multiples of pi/2, where the results vanish
        np.nextafter(k * (np.pi / 2), np.inf), np.nextafter(k * (np.pi / 2), -np.inf),
        np.pi / 4 * np.arange(-8, 9),  # the kernels' interval edges
    ])
    return x.astype(dtype)


def _ulp_err(got, ref, dtype):
    spacing = np.spacing(np.abs(ref).astype(dtype)).astype(np.float64)
    return np.abs(got.astype(np.float64) - ref.astype(np.float64)) / spacing


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_within_two_ulp_of_numpy_up_to_1e3(dtype):
    x = _points(dtype, 1e3)
    s, c = (np.asarray(v) for v in _sincos(jnp.asarray(x)))
    assert s.dtype == dtype and c.dtype == dtype
    assert _ulp_err(s, np.sin(x), dtype).max() <= 2.0
    assert _ulp_err(c, np.cos(x), dtype).max() <= 2.0
    # and within one ulp of the true values (float64 arguments evaluated in long double)
    if dtype == np.float32:
        xs = x.astype(np.float64)
        assert _ulp_err(s, np.sin(xs), dtype).max() <= 1.0
        assert _ulp_err(c, np.cos(xs), dtype).max() <= 1.0


@pytest.mark.parametrize("dtype,lo,hi", [(np.float32, 7e3, 1e9), (np.float64, 2e6, 1e18), (np.float64, 1e18, 1e300)])
def test_beyond_the_exact_range_finite_and_within_the_arguments_spacing(dtype, lo, hi):
    rng = np.random.default_rng(1)
    x = (np.exp(rng.uniform(np.log(lo), np.log(hi), 100_000)) * rng.choice([-1.0, 1.0], 100_000)).astype(dtype)
    s, c = (np.asarray(v).astype(np.float64) for v in _sincos(jnp.asarray(x)))
    assert np.all(np.isfinite(s)) and np.all(np.isfinite(c))
    assert np.abs(s).max() <= 1.0 and np.abs(c).max() <= 1.0
    xs = x.astype(np.float64)
    # the error stays below the spacing of the argument itself, as documented
    bound = np.abs(xs) * np.finfo(dtype).eps
    if hi < 1e20:
        assert np.all(np.abs(s - np.sin(xs)) <= bound) and np.all(np.abs(c - np.cos(xs)) <= bound)


def test_special_values():
    x = jnp.array([np.inf, -np.inf, np.nan, 0.0, -0.0, np.pi / 2, -np.pi, 2 * np.pi])
    s, c = (np.asarray(v) for v in _sincos(x))
    assert np.all(np.isnan(s[:3])) and np.all(np.isnan(c[:3]))
    np.testing.assert_allclose(s[3:], np.sin(np.asarray(x[3:])), rtol=0, atol=1e-16)
    np.testing.assert_allclose(c[3:], np.cos(np.asarray(x[3:])), rtol=0, atol=1e-16)
    s32, c32 = cfc_jax.sincos(jnp.array([np.inf, 1.0], jnp.float32))
    assert s32.dtype == jnp.float32 and np.isnan(s32[0]) and np.isnan(c32[0])
    # integers are taken as floats; complex arguments are refused rather than truncated
    si, ci = cfc_jax.sincos(jnp.arange(3))
    np.testing.assert_allclose(np.asarray(si), np.sin(np.arange(3.0)), rtol=1e-15)
    with pytest.raises(cfc_jax.InputError, match="x must be a real number"):
        cfc_jax.sincos(jnp.array([1.0 + 1.0j]))


def test_derivatives_are_exact():
    x = jnp.linspace(-20.0, 20.0, 101)
    s, c = cfc_jax.sincos(x)
    ds = jax.vmap(jax.grad(lambda v: cfc_jax.sincos(v)[0]))(x)
    dc = jax.vmap(jax.grad(lambda v: cfc_jax.sincos(v)[1]))(x)
    np.testing.assert_array_equal(np.asarray(ds), np.asarray(c))
    np.testing.assert_array_equal(np.asarray(dc), np.asarray(-s))
    # second order (the jvp rule is itself differentiable)
    d2s = jax.vmap(jax.grad(jax.grad(lambda v: cfc_jax.sincos(v)[0])))(x)
    np.testing.assert_array_equal(np.asarray(d2s), np.asarray(-s))
    # forward mode and a vector-Jacobian product agree with the closed form
    _, t = jax.jvp(cfc_jax.sincos, (x,), (jnp.ones_like(x),))
    np.testing.assert_array_equal(np.asarray(t[0]), np.asarray(c))
    # against finite differences of the function itself
    h = 1e-6
    fd = (cfc_jax.sincos(x + h)[0] - cfc_jax.sincos(x - h)[0]) / (2 * h)
    np.testing.assert_allclose(np.asarray(fd), np.asarray(c), atol=1e-9)


def _trig_libm(q1, q2, t):
    s1, c1, s2, c2 = jnp.sin(q1), jnp.cos(q1), jnp.sin(q2), jnp.cos(q2)
    return _arm.Trig(s1, c1, s2, c2, s2 * c1 - c2 * s1, c2 * c1 + s2 * s1)


@functools.partial(jax.jit, static_argnames=("n", "libm"))
def _states(p, n, libm):
    rhs = functools.partial(_closed_loop.full, trig=_trig_libm) if libm else _closed_loop.full
    dt = 1e-4

    def body(x, i):
        x = _integrators.rk4(lambda t, y: rhs(p, t, y)[0], i * dt, x, dt)
        return x, x

    return jax.lax.scan(body, _closed_loop.initial_state(p, "full"), jnp.arange(n, dtype=float))[1]


@pytest.mark.slow
def test_full_model_rollout_equals_the_libm_one_to_round_off(paper):
    # the paper's case moved earlier: over the defect edge and into the cavity within 2 s
    p = paper.replace(t_c1=0.5, x_defect=0.235)
    a = _states(p, 20_000, False)
    b = _states(p, 20_000, True)
    for name, u, v in zip(_closed_loop.FullState._fields, a, b):
        u, v = np.asarray(u), np.asarray(v)
        scale = np.abs(v).max()
        assert np.abs(u - v).max() <= 1e-10 * scale, name
    # the run did cross the edge: c_tau past it at the end
    x_end = float(p.l1) * np.cos(float(b.q1[-1])) + float(p.l2) * np.cos(float(b.q2[-1]))
    assert x_end > float(p.x_defect) + 5 * float(p.w_edge)
    # and the library's own path agrees with its scan
    r = cfc_jax.simulate(p, "full", t_final=2.0, dt=1e-4, save_every=20_000)
    np.testing.assert_allclose(np.asarray(r.q[-1]), [float(a.q1[-1]), float(a.q2[-1])], rtol=1e-13)


def test_trig_terms_match_libm_in_both_dtypes():
    rng = np.random.default_rng(3)
    q = rng.uniform(-4, 4, (2, 1000))
    for dtype, tol in ((jnp.float64, 4e-16), (jnp.float32, 2.4e-7)):
        q1, q2 = jnp.asarray(q[0], dtype), jnp.asarray(q[1], dtype)
        got = jax.jit(jax.vmap(_arm.trig_isolated, in_axes=(0, 0, None)))(q1, q2, jnp.asarray(0.0, dtype))
        ref = _trig_libm(q1, q2, 0.0)
        for u, v in zip(got, ref):
            assert u.dtype == dtype
            np.testing.assert_allclose(np.asarray(u), np.asarray(v), rtol=0, atol=4 * tol)


def test_trig_of_the_full_model_has_exact_derivatives():
    # The full model's trigonometry (behind its conditionals) differentiates as sincos does:
    # d sin q = cos q dq exactly, and the q2 - q1 terms by the chain rule, in both modes and
    # both dtypes, not as the derivative of the kernel polynomials (3.0e-7 off in f32, 8.9e-16 in f64).
    def values_and_derivatives(q1, q2, tok):
        def one(a, b):
            tr = _arm.trig_isolated(a, b, tok)
            d1 = jax.jacfwd(lambda u: _arm.trig_isolated(u, b, tok))(a)  # forward mode in q1
            d2 = jax.grad(lambda v: _arm.trig_isolated(a, v, tok).s21)(b)  # reverse mode in q2
            return tr, d1, d2
        return jax.vmap(one)(q1, q2)

    q = np.random.default_rng(4).uniform(-30, 30, (2, 2000))
    for dtype in (jnp.float64, jnp.float32):
        tr, d1, d2 = jax.jit(values_and_derivatives)(jnp.asarray(q[0], dtype), jnp.asarray(q[1], dtype),
                                                     jnp.asarray(0.0, dtype))
        np.testing.assert_array_equal(d1.s1, tr.c1)
        np.testing.assert_array_equal(d1.c1, -tr.s1)
        np.testing.assert_array_equal(d1.s2, 0.0)
        np.testing.assert_array_equal(d1.s21, -tr.c21)
        np.testing.assert_array_equal(d1.c21, tr.s21)
        np.testing.assert_array_equal(d2, tr.c21)
