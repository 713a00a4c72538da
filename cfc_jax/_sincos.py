r"""A vectorizable ``sincos``: both values from one argument reduction, in plain arithmetic.

Why: XLA's CPU ``sin`` and ``cos`` are separate calls of about 5-6 ns per f64 element each
(docs/perf_notes.md), and the full model needs ``sin`` and ``cos`` of both joint angles at every
evaluation: 65-80 % of its step. Written as a reduction and two short polynomials, the pair
costs some 40 multiply-adds, which XLA vectorizes and fuses with the rest of the step.

Method (the one of fdlibm's ``__ieee754_rem_pio2`` medium case and ``__kernel_sin/cos``):

1. Cody-Waite reduction by pi/2: ``n = round(x 2/pi)``, ``r = x - n C1 - n C2 - n C3`` where
   ``C1 + C2 + C3 = pi/2`` to ~3x the working precision and ``C1``, ``C2`` have so few significant
   bits that ``n C1`` and ``n C2`` are exact; the rounding error of the last subtraction is kept
   as a tail ``r_lo`` (float64), so ``r + r_lo`` is ``x - n pi/2`` to far below one ulp of ``r``.
2. On ``|r| <= pi/4``: ``sin r`` and ``cos r`` by the minimax polynomials of fdlibm
   (float64, < 1 ulp) or of Cephes ``sinf``/``cosf`` (float32, evaluated in float32).
3. The quadrant ``n mod 4`` swaps and negates the two values.

Accuracy (tested against NumPy, ``tests/test_sincos.py``): at most 2 ulp from NumPy, and under
1 ulp from the true value, for ``|x| <= 1e3`` in float32 and float64; the reduction stays
exact while ``n C1`` is, which holds to ``|x| < 2^11 pi`` (~6.4e3) in float32 and
``|x| < 2^19 pi`` (~1.6e6) in float64. Beyond those bounds the values stay finite and in
``[-1, 1]``, with an absolute error below ``|x| eps`` (the spacing of the argument itself, so
within the uncertainty the argument already carries); ``inf`` and ``nan`` give ``nan``. The
joint angles of a run that has not diverged are a few radians.

Derivatives are exact by construction (``custom_jvp``: ``d sin = cos dx``, ``d cos = -sin dx``),
so gradients do not differentiate through the reduction's rounding.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from ._checks import InputError, real_dtype

# float64: fdlibm's pi/2 split into 33 + 33 + 53 bits (s_sin.c / e_rem_pio2.c).
_PIO2_1 = 1.57079632673412561417e00  # 0x3FF921FB 54400000
_PIO2_2 = 6.07710050630396597660e-11  # 0x3DD0B461 1A600000
_PIO2_2T = 2.02226624879595063154e-21  # 0x3BA3198A 2E037073
_INVPIO2 = 6.36619772367581382433e-01
# fdlibm k_sin.c / k_cos.c (FreeBSD msun), |error| < 2^-58 on [-pi/4, pi/4]
_S = (-1.66666666666666324348e-01, 8.33333333332248946124e-03, -1.98412698298579493134e-04,
      2.75573137070700676789e-06, -2.50507602534068634195e-08, 1.58969099521155010221e-10)
_C = (4.16666666666666019037e-02, -1.38888888888741095749e-03, 2.48015872894767294178e-05,
      -2.75573143513906633035e-07, 2.08757232129817482790e-09, -1.13596475577881948265e-11)


# pi to 60 digits, for splitting pi/2 into float32 parts exactly (Fraction arithmetic)
_PI_DIGITS = "3.14159265358979323846264338327950288419716939937510582097494459"


def _split_f32():
    # pi/2 = C1 + C2 + C3 + C4 in float32 with C1..C3 of 12 significant bits: n Ci is exact for
    # n < 2^12 (24-bit significand), i.e. |x| < 2^11 pi. Four parts hold pi/2 to ~2^-60: a
    # float32 within 1e3 can lie 2^-36 |x| from a multiple of pi/2, and r must still be right
    # to its last bit there.
    from fractions import Fraction

    rest = Fraction(_PI_DIGITS) / 2
    parts = []
    for _ in range(3):
        m, e = np.frexp(float(rest))
        part = Fraction(int(round(m * 2**12))) * Fraction(2) ** (int(e) - 12)
        parts.append(float(part))
        rest -= part
    parts.append(float(np.float32(float(rest))))
    return tuple(parts)


_F32_C1, _F32_C2, _F32_C3, _F32_C4 = _split_f32()
# Cephes sinf.c / cosf.c coefficients on [-pi/4, pi/4] (relative error ~3e-8)
_S32 = (-1.6666654611e-1, 8.3321608736e-3, -1.9515295891e-4)
_C32 = (4.166664568298827e-2, -1.388731625493765e-3, 2.443315711809948e-5)


def _reduce_f64(x):
    n = jnp.round(x * _INVPIO2)
    y = x - n * _PIO2_1  # exact for |n| < 2^20
    w = n * _PIO2_2  # exact
    r = y - w
    r_lo = ((y - r) - w) - n * _PIO2_2T  # what the subtraction rounded off, and the last part of pi/2
    # keep the pair finite and on the kernels' interval whatever x is (huge or non-finite x)
    return n, jnp.clip(r, -0.8, 0.8), jnp.clip(r_lo, -1e-12, 1e-12)


def _kernels_f64(r, r_lo):
    z = r * r
    w = z * z
    # k_sin with a tail: r + r^3 (S1 + z P(z)), the tail entering to first order
    p = _S[1] + z * (_S[2] + z * _S[3]) + z * w * (_S[4] + z * _S[5])
    v = z * r
    s = r - ((z * (0.5 * r_lo - v * p) - r_lo) - v * _S[0])
    # k_cos: 1 - z/2 + z^2 Q(z) - r r_lo, with 1 - z/2 split so that it is exact
    q = z * (_C[0] + z * (_C[1] + z * _C[2])) + w * w * (_C[3] + z * (_C[4] + z * _C[5]))
    hz = 0.5 * z
    one_m = 1.0 - hz
    c = one_m + (((1.0 - one_m) - hz) + (z * q - r * r_lo))
    return s, c


def _reduce_f32(x):
    dt = x.dtype

    def c(v):
        return jnp.asarray(v, dt)

    n = jnp.round(x * c(2.0 / np.pi))
    y = x - n * c(_F32_C1)  # exact for |n| < 2^12
    w2, w3 = n * c(_F32_C2), n * c(_F32_C3)  # exact
    r1 = y - w2
    e1 = (y - r1) - w2  # the rounding of each subtraction (Fast2Sum), kept
    r2 = r1 - w3
    e2 = (r1 - r2) - w3
    t = (e1 + e2) - n * c(_F32_C4)
    r = r2 + t
    r_lo = t - (r - r2)  # r + r_lo = x - n pi/2 to ~2^-48 |r|
    return n, jnp.clip(r, -0.8, 0.8), jnp.clip(r_lo, -1e-6, 1e-6)


def _kernels_f32(r, r_lo):
    dt = r.dtype
    c = [jnp.asarray(v, dt) for v in _S32]
    d = [jnp.asarray(v, dt) for v in _C32]
    z = r * r
    # sin(r + r_lo) = sin r + r_lo cos r to first order; the tail matters, since rounding r
    # alone costs up to 1 ulp of sin r where |sin r| falls below a power of two that |r| is above
    s = r + (r_lo * (1.0 - 0.5 * z) + r * z * (c[0] + z * (c[1] + z * c[2])))
    hz = 0.5 * z
    one_m = 1.0 - hz
    co = one_m + (((1.0 - one_m) - hz) + (z * z * (d[0] + z * (d[1] + z * d[2])) - r * r_lo))
    return s, co


def reduced_kernels(x):
    """``(n, sin r, cos r)`` with ``x = n pi/2 + r``, ``|r| <= pi/4``: the part of ``sincos``
    before the quadrant is applied (``quadrant(n, s, c)`` finishes it). Split out so that a
    caller can keep XLA's fusion from computing it once per consumer (``cfc_jax._arm``)."""
    x = jnp.asarray(x)
    if x.dtype == jnp.float64:
        n, r, r_lo = _reduce_f64(x)
        s, c = _kernels_f64(r, r_lo)
    else:
        n, r, r_lo = _reduce_f32(x)
        s, c = _kernels_f32(r, r_lo)
    # non-finite x: n is nan, and so is every value the quadrant selects from
    bad = ~jnp.isfinite(x)
    return jnp.where(bad, jnp.nan, n), s, c


def quadrant(n, s, c):
    """``(sin x, cos x)`` from ``reduced_kernels``: rotate ``(sin r, cos r)`` by ``n`` quarter turns."""
    q = n - 4.0 * jnp.floor(0.25 * n)  # n mod 4 in {0, 1, 2, 3}, exact in floating point; nan stays nan
    swap = (q == 1.0) | (q == 3.0)
    sin_x = jnp.where(swap, c, s)
    cos_x = jnp.where(swap, s, c)
    sin_x = jnp.where(q >= 2.0, -sin_x, sin_x)
    cos_x = jnp.where((q == 1.0) | (q == 2.0), -cos_x, cos_x)
    nan = jnp.isnan(q)
    return jnp.where(nan, jnp.nan, sin_x), jnp.where(nan, jnp.nan, cos_x)


def _sincos_impl(x):
    x = jnp.asarray(x)
    if jnp.issubdtype(x.dtype, jnp.complexfloating):
        raise TypeError(f"sincos takes real arguments, got {x.dtype}; use jnp.sin and jnp.cos for complex ones.")
    if not jnp.issubdtype(x.dtype, jnp.floating):
        x = x.astype(jnp.result_type(float))
    if x.dtype not in (jnp.float32, jnp.float64):  # float16 / bfloat16: compute in float32
        s, c = _sincos_impl(x.astype(jnp.float32))
        return s.astype(x.dtype), c.astype(x.dtype)
    return quadrant(*reduced_kernels(x))


def sincos(x):
    """``(sin x, cos x)`` elementwise, from one argument reduction (float32 or float64).

    Same dtype and shape as ``x``. At most 2 ulp from NumPy for ``|x| <= 1e3`` (see the
    module docstring for the range beyond). Derivatives exact: ``d sin = cos dx``,
    ``d cos = -sin dx``. Complex, boolean and string values are refused (``InputError``).
    """
    real_dtype("x", x)
    if type(x) is int and not -2**63 <= x < 2**63:  # (JAX takes no integer beyond 64 bits)
        x = float(x)
    if not isinstance(x, (jax.Array, jax.core.Tracer)):  # JAX would cast a float beyond its float to inf
        top = float(jnp.finfo(jnp.result_type(float)).max)
        with np.errstate(invalid="ignore"):
            if np.any(np.isfinite(np.asarray(x, dtype=float)) & (np.abs(np.asarray(x, dtype=float)) > top)):
                raise InputError(f"x overflows {jnp.result_type(float)}, JAX's float (jax_enable_x64 is off).")
    return _sincos(x)


@jax.custom_jvp
def _sincos(x):
    return _sincos_impl(x)


@_sincos.defjvp
def _sincos_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    s, c = _sincos(x)
    return (s, c), (c * dx, -s * dx)
