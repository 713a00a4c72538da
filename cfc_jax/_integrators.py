"""Fixed-step integrators for ``x' = f(t, x)`` over a pytree state.

Kept apart from the physics (as trajax's ``integrators.py``): each returns the
state after one step of size ``dt``.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
from jax.custom_derivatives import SymbolicZero

_tm = jax.tree_util.tree_map


def _axpy(a, x, y):
    return _tm(lambda xi, yi: yi + a * xi, x, y)


def rk4(f, t, x, dt, k1=None, scan_stages=False, pair_stages=False):
    """Classical 4th-order Runge-Kutta; stable for ``|lambda dt| < ~2.8`` on the real axis.

    ``k1``: ``f(t, x)`` if the caller has it already (the sweep evaluates it for its metrics).
    ``scan_stages``: run the stages as a ``lax.scan`` over the nodes, so that ``f`` is traced
    and compiled once instead of four times. For the full model this compiles in 2.2 s instead
    of 3.6 s (its reverse-mode gradient in 9 s instead of 19 s) and runs faster too; the
    reduced model's small step runs faster unrolled (BENCHMARKS.md). Same arithmetic either way.
    ``pair_stages`` (with ``scan_stages``): carry the stages' derivatives, and the state, two
    leaves at a time as complex numbers (``_pairs``), so that XLA's CPU backend computes both
    of a pair in one fusion. The full model's two joint accelerations then share their control
    law: 1.09-1.11x faster forward and 1.06-1.37x faster reverse mode (BENCHMARKS.md, sixth
    session); the cotangent of each stage's input is computed once (``_cotangent_once``).
    Same values to round-off. Worth it where every leaf is batched alike (under
    ``vmap`` a pair is batched if either half is) and only on a CPU (pick it with
    ``pairs_pay()``); ``f`` must return the structure and dtypes of ``x``.
    """
    if not scan_stages:
        k1 = f(t, x) if k1 is None else k1
        k2 = f(t + 0.5 * dt, _axpy(0.5 * dt, k1, x))
        k3 = f(t + 0.5 * dt, _axpy(0.5 * dt, k2, x))
        k4 = f(t + dt, _axpy(dt, k3, x))
        return _tm(lambda xi, a, b, c, d: xi + dt / 6.0 * (a + 2.0 * (b + c) + d), x, k1, k2, k3, k4)
    dtype = jax.numpy.result_type(dt)
    pack, unpack = _pairs(x) if pair_stages else (_same, _same)
    # x enters the stages packed as well: the backward pass then sums its cotangent two
    # leaves per fusion too (reverse mode 1.02-1.08x faster; the forward pass bit for bit the same)
    xp = pack(x)

    def stage(kp, node):
        h = node * dt
        y = _axpy(h, unpack(kp), unpack(xp))
        if pack is not _same:
            y = unpack(_cotangent_once(pack(y), h))
        k = pack(f(t + h, y))
        return k, k

    if k1 is None:
        # the first node is 0: x + 0 * k = x and t + 0 = t exactly (k starts at zero), but
        # for a state of -0.0, which the first stage sees as +0.0
        _, ks = jax.lax.scan(stage, pack(_tm(jax.numpy.zeros_like, x)), jax.numpy.array([0.0, 0.5, 0.5, 1.0], dtype))
        ks = unpack(ks)
        return _tm(lambda xi, a: xi + dt / 6.0 * (a[0] + 2.0 * (a[1] + a[2]) + a[3]), x, ks)
    _, ks = jax.lax.scan(stage, pack(k1), jax.numpy.array([0.5, 0.5, 1.0], dtype))
    ks = unpack(ks)
    return _tm(lambda xi, a0, a: xi + dt / 6.0 * (a0 + 2.0 * (a[0] + a[1]) + a[2]), x, k1, ks)


def _same(v):
    return v


@jax.custom_jvp
def _cotangent_once(zs, h):
    """``zs`` (a tuple of complex arrays), whose derivative XLA computes once.

    Why: the transpose of a stage's input ``y = x + h k`` sends the cotangent of ``y`` to
    both ``k`` and ``x``, two arrays of the transposed scan's carry, and XLA's CPU fusion
    recomputed that whole cotangent (the transposed right-hand side, ~390 operations for the
    full model's joint rates) once for each. The tangent here is divided by a run-time one,
    ``1 + 0 h``: XLA does not duplicate a division into several consumers, so the cotangent
    is computed once and read twice (the transposed stage: 1344 -> 752 operations; reverse
    mode 1.1-1.5x faster, BENCHMARKS.md, seventh session). Identity in value; the tangent
    and cotangent are the same numbers (a division by exactly one, finite ``h``) except
    that XLA's CPU division flushes subnormal parts to zero and turns -0.0 into +0.0, and
    that a non-finite part turns its partner NaN, as complex division does."""
    return zs


@_cotangent_once.defjvp
def _cotangent_once_jvp(primals, tangents):
    (zs, h), (ts, _) = primals, tangents
    # (the output does not depend on h: its tangent is not needed)
    return zs, tuple(_by_one(z, h) for z in ts)


def _by_one(z, h):
    """``z`` divided by a run-time one made from ``h`` (complex for a complex ``z``): XLA's CPU
    fusion does not duplicate a division into its consumers, so ``z`` is computed once."""
    one = 1.0 + 0.0 * h
    return z / (jax.lax.complex(one, 0.0 * h) if jax.numpy.iscomplexobj(z) else one)


def pairs_pay() -> bool:
    """Whether ``rk4(..., pair_stages=True)`` pays here: on a CPU (where XLA has no
    multi-output fusion), and not elsewhere (a TPU has no complex128, and other backends
    fuse by themselves). Reads the default backend."""
    return jax.default_backend() == "cpu"


def staged(scan: bool) -> dict:
    """``rk4``'s keywords for a model that runs its stages as a scan (``scan``): paired where
    that pays (``pairs_pay``)."""
    return dict(scan_stages=scan, pair_stages=scan and pairs_pay())


def _pairs(x):
    """``(pack, unpack)``: a state's leaves two by two as the real and imaginary parts of
    complex arrays, and back, bit for bit (no complex arithmetic is done).

    Why: XLA's CPU fusion computes each array of the stage scan's carry in a fusion of its
    own, and recomputes in each the values they share: the two joint accelerations of the
    full model each recomputed the whole control law. A complex array is one output, so
    its two parts come from one fusion that computes what they share once. Identity for a
    state of an odd number of leaves or of leaves that are not float32 or float64 arrays of
    one shape and dtype."""
    leaves, treedef = jax.tree_util.tree_flatten(x)
    want = [(jax.numpy.shape(v), jax.numpy.result_type(v)) for v in leaves]
    # (complex numbers exist for float32 and float64 parts only)
    if len(leaves) % 2 or len(set(want)) != 1 or want[0][1] not in (jax.numpy.float32, jax.numpy.float64):
        return _same, _same

    def pack(k):
        v, tree = jax.tree_util.tree_flatten(k)
        got = [(jax.numpy.shape(a), jax.numpy.result_type(a)) for a in v]
        if tree != treedef or got != want:
            raise TypeError(f"rk4: f(t, x) must return the structure, shapes and dtypes of x: got {tree} "
                            f"with {got}, expected {treedef} with {want}.")
        return tuple(jax.lax.complex(a, b) for a, b in zip(v[::2], v[1::2]))

    def unpack(kp):
        v = [part for z in kp for part in (jax.numpy.real(z), jax.numpy.imag(z))]
        return jax.tree_util.tree_unflatten(treedef, v)

    return pack, unpack


@jax.tree_util.register_static
@dataclasses.dataclass(frozen=True)
class _Perturbed:
    """Which inputs of ``rk4_adjoint`` carry a derivative (static, kept with its residuals):
    one flag per leaf of ``p``, and ``t``, ``dt``."""

    params: tuple
    t: bool
    dt: bool


@functools.partial(jax.custom_vjp, nondiff_argnums=(0, 1))
def rk4_adjoint(f, parts, p, t, x, dt):
    r"""``rk4`` of ``x' = f(p, t, x)`` (stages scanned, paired where ``pairs_pay``), whose
    reverse-mode derivative is written out here instead of derived by JAX.

    The backward pass of one step recomputes the stage inputs ``y_1 = x``,
    ``y_{i+1} = x + a_{i+1} dt k_i`` from three evaluations of ``f`` (JAX's transpose of the
    checkpointed stage scan re-runs all four stages: ``k_4`` is needed by no stage input), then
    transposes the stages last to first, each by ``jax.vjp`` of ``f`` at its input:

    .. math::
        \bar k_i = b_i\,dt\,\bar x' + a_{i+1}\,dt\,\bar y_{i+1},\qquad
        (\bar p, \bar t, \bar y_i) \mathrel{+}= f'(y_i)^T \bar k_i,\qquad \bar x = \bar x' + \sum_i \bar y_i

    with ``a = (0, 1/2, 1/2, 1)`` and ``b = (1, 2, 2, 1) / 6``. The cotangents of ``t`` and
    ``dt`` are computed only where they are needed (``symbolic_zeros``), those of ``p`` only
    for the fields that carry a derivative. Full model, B 256, 2000 steps, f64, raced in one
    process against JAX's derivative of the same checkpointed step: 1.06-1.25x faster (reverse
    mode 4.1-4.9x -> 3.9-4.2x a forward rollout; BENCHMARKS.md, eleventh session). The same
    values as JAX's derivative of ``rk4`` to round-off (``tests/test_integrators.py``).

    ``parts``: ``None``, or ``(pre(p, t, y) -> aux, post(p, t, y, aux) -> y')`` with
    ``post(p, t, y, pre(p, t, y)) == f(p, t, y)``: each stage's transpose then takes ``aux``
    from the stage's recomputation instead of evaluating it again. The transpose holds ``aux``
    constant, so ``post`` must carry the derivative through ``aux`` itself, as
    ``cfc_jax._manipulator.trig_given`` does for the full model's trigonometry; a ``post`` that
    does not gives the right values and a wrong gradient.

    Reverse mode only: forward mode (``jax.jvp``, ``jax.jacfwd``, ``jax.hessian``) is refused
    by JAX for a ``custom_vjp``; use ``rk4`` there (``simulate``'s default ``checkpoint``).
    Reverse over reverse works.
    """
    return rk4(lambda tt, y: f(p, tt, y), t, x, dt, **staged(True))


def _adjoint_fwd(f, parts, p, t, x, dt):
    value = lambda tree: jax.tree_util.tree_map(lambda v: v.value, tree)  # noqa: E731
    pert = _Perturbed(tuple(bool(v.perturbed) for v in jax.tree_util.tree_leaves(p)), bool(t.perturbed),
                      bool(dt.perturbed))
    p, t, x, dt = value(p), t.value, value(x), dt.value
    return rk4_adjoint(f, parts, p, t, x, dt), (p, t, x, dt, pert)


def _adjoint_bwd(f, parts, res, g):
    p, t, x, dt, pert = res
    dtype = jax.numpy.result_type(dt)
    g = _tm(lambda gi, xi: jax.numpy.zeros_like(xi) if isinstance(gi, SymbolicZero) else gi, g, x,
            is_leaf=lambda v: isinstance(v, SymbolicZero))
    pack, unpack = _pairs(x) if pairs_pay() else (_same, _same)
    paired = pack is not _same
    # A cotangent is paired with a tangent as Re(c v): the real pair (a, b) of a packed tangent
    # a + i b has the cotangent a - i b, so cotangents are packed conjugated.
    conj = (lambda zs: tuple(jax.numpy.conj(z) for z in zs)) if paired else _same

    def scale(s, z):  # s z for a real s, as the real arithmetic of the unpacked leaves
        return jax.lax.complex(s * jax.numpy.real(z), s * jax.numpy.imag(z)) if paired else s * z

    pre, post = parts if parts is not None else (lambda p, t, y: (), lambda p, t, y, aux: f(p, t, y))

    def recompute(kp, node):
        h = node * dt
        y = _axpy(h, unpack(kp), x)
        aux = pre(p, t + h, y)
        return pack(post(p, t + h, y, aux)), (pack(y), kp, aux)

    # the stage inputs from three evaluations (the same arithmetic as ``rk4``'s stage scan)
    k3, (ys, ks_before, auxs) = jax.lax.scan(recompute, pack(_tm(jax.numpy.zeros_like, x)),
                                             jax.numpy.array([0.0, 0.5, 0.5], dtype))
    cat = lambda a, b: jax.numpy.concatenate([a, b[None]])  # noqa: E731
    y4 = _axpy(dt, unpack(k3), x)
    ys = _tm(cat, ys, pack(y4))
    ks_before = _tm(cat, ks_before, k3)
    auxs = _tm(cat, auxs, pre(p, t + dt, y4))
    nodes = jax.numpy.array([0.0, 0.5, 0.5, 1.0], dtype)
    weights = jax.numpy.array([1.0, 2.0, 2.0, 1.0], dtype) / 6.0

    leaves, treedef = jax.tree_util.tree_flatten(p)
    want = [i for i, w in enumerate(pert.params) if w]

    # the parameters that carry a derivative paired too: their cotangents (each a sum over the
    # whole transposed right-hand side) then come from one fusion per pair
    sel0 = tuple(leaves[i] for i in want)
    ppack, punpack = _pairs(sel0) if paired else (_same, _same)
    pconj = conj if ppack is not _same else _same
    selp = ppack(sel0)

    def f_packed(selp, tt, yp, aux):
        q = list(leaves)
        for i, v in zip(want, punpack(selp)):
            q[i] = v
        return pack(post(jax.tree_util.tree_unflatten(treedef, q), tt, unpack(yp), aux))

    gc = conj(pack(g))

    def dot(a, b):
        return sum(jax.numpy.sum(u * v) for u, v in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)))

    def transpose(carry, stage):
        ct_k_next, ct_x, ct_p, ct_t, ct_dt = carry
        yp, kp_before, aux, node, w = stage
        h = node * dt
        ct_k = _tm(lambda gi, ci: scale(w * dt, gi) + ci, gc, ct_k_next)
        kp, vjp = jax.vjp(lambda sel, tt, y: f_packed(sel, tt, y, aux), selp, t + h, yp)
        ct_sel, ct_tt, ct_y = vjp(ct_k)
        # computed once, read by the two carries it feeds (``_by_one``, as ``_cotangent_once``)
        ct_y = _tm(lambda z: _by_one(z, h), ct_y)
        ct_x = _tm(jax.numpy.add, ct_x, ct_y)
        ct_p = [a + b for a, b in zip(ct_p, ct_sel)]
        if pert.dt:  # t + h, y = x + h k_before and x' = x + dt sum(b k)
            ct_dt = ct_dt + node * (ct_tt + dot(unpack(conj(ct_y)), unpack(kp_before))) + w * dot(g, unpack(kp))
        return (_tm(lambda z: scale(h, z), ct_y), ct_x, ct_p, ct_t + ct_tt, ct_dt), None

    zero = jax.numpy.zeros((), dtype)
    init = (_tm(jax.numpy.zeros_like, gc), gc, [jax.numpy.zeros_like(v) for v in selp], zero, zero)
    (_, ct_x, ct_p, ct_t, ct_dt), _ = jax.lax.scan(transpose, init, (ys, ks_before, auxs, nodes, weights), reverse=True)
    ct_leaves = [None] * len(leaves)
    ct_p = punpack(pconj(tuple(ct_p)))
    for i, v in zip(want, ct_p):
        ct_leaves[i] = v
    return (jax.tree_util.tree_unflatten(treedef, ct_leaves), ct_t.astype(jax.numpy.result_type(t)) if pert.t else None,
            unpack(conj(ct_x)), ct_dt if pert.dt else None)


rk4_adjoint.defvjp(_adjoint_fwd, _adjoint_bwd, symbolic_zeros=True)


def euler(f, t, x, dt, k1=None, scan_stages=False, pair_stages=False):
    """Explicit (forward) Euler, first order; stable for ``|1 + lambda dt| <= 1``."""
    return _axpy(dt, f(t, x) if k1 is None else k1, x)


INTEGRATORS = {"rk4": rk4, "euler": euler}
ORDER = {"rk4": 4, "euler": 1}


def amplification(integrator: str, z):
    """Stability function ``R(z)`` of the integrator for ``x' = lambda x``, ``z = lambda dt``."""
    if integrator == "rk4":
        return 1 + z + z**2 / 2 + z**3 / 6 + z**4 / 24
    return 1 + z
