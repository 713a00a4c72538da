"""The reverse mode of one RK4 step, written out (``rk4_adjoint``).

JAX derives the transpose of ``rk4``'s stage scan by itself; here it is written by hand, so
that a backward step recomputes the stage inputs from three evaluations and transposes each
stage once (see ``rk4_adjoint``). Used by ``simulate(checkpoint="steps")`` for the full model.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
from jax.custom_derivatives import SymbolicZero

from ._integrators import axpy, by_one, pair_leaves, pairs_pay, rk4, staged, tree_map, unpaired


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
    mode 4.1-4.9x -> 3.9-4.2x a forward rollout; ``benchmarks/gradients.py``). The same
    values as JAX's derivative of ``rk4`` to round-off (``tests/test_integrators.py``).

    ``parts``: ``None``, or ``(pre(p, t, y) -> aux, post(p, t, y, aux) -> y')`` with
    ``post(p, t, y, pre(p, t, y)) == f(p, t, y)``: each stage's transpose then takes ``aux``
    from the stage's recomputation instead of evaluating it again. The transpose holds ``aux``
    constant, so ``post`` must carry the derivative through ``aux`` itself, as
    ``cfc_jax._arm.trig_given`` does for the full model's trigonometry; a ``post`` that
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
    g = tree_map(lambda gi, xi: jax.numpy.zeros_like(xi) if isinstance(gi, SymbolicZero) else gi, g, x,
            is_leaf=lambda v: isinstance(v, SymbolicZero))
    pack, unpack = pair_leaves(x) if pairs_pay() else (unpaired, unpaired)
    paired = pack is not unpaired
    # A cotangent is paired with a tangent as Re(c v): the real pair (a, b) of a packed tangent
    # a + i b has the cotangent a - i b, so cotangents are packed conjugated.
    conj = (lambda zs: tuple(jax.numpy.conj(z) for z in zs)) if paired else unpaired

    def scale(s, z):  # s z for a real s, as the real arithmetic of the unpacked leaves
        return jax.lax.complex(s * jax.numpy.real(z), s * jax.numpy.imag(z)) if paired else s * z

    pre, post = parts if parts is not None else (lambda p, t, y: (), lambda p, t, y, aux: f(p, t, y))

    def recompute(kp, node):
        h = node * dt
        y = axpy(h, unpack(kp), x)
        aux = pre(p, t + h, y)
        return pack(post(p, t + h, y, aux)), (pack(y), kp, aux)

    # the stage inputs from three evaluations (the same arithmetic as ``rk4``'s stage scan)
    k3, (ys, ks_before, auxs) = jax.lax.scan(recompute, pack(tree_map(jax.numpy.zeros_like, x)),
                                             jax.numpy.array([0.0, 0.5, 0.5], dtype))
    cat = lambda a, b: jax.numpy.concatenate([a, b[None]])  # noqa: E731
    y4 = axpy(dt, unpack(k3), x)
    ys = tree_map(cat, ys, pack(y4))
    ks_before = tree_map(cat, ks_before, k3)
    auxs = tree_map(cat, auxs, pre(p, t + dt, y4))
    nodes = jax.numpy.array([0.0, 0.5, 0.5, 1.0], dtype)
    weights = jax.numpy.array([1.0, 2.0, 2.0, 1.0], dtype) / 6.0

    leaves, treedef = jax.tree_util.tree_flatten(p)
    want = [i for i, w in enumerate(pert.params) if w]

    # the parameters that carry a derivative paired too: their cotangents (each a sum over the
    # whole transposed right-hand side) then come from one fusion per pair
    sel0 = tuple(leaves[i] for i in want)
    ppack, punpack = pair_leaves(sel0) if paired else (unpaired, unpaired)
    pconj = conj if ppack is not unpaired else unpaired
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
        ct_k = tree_map(lambda gi, ci: scale(w * dt, gi) + ci, gc, ct_k_next)
        kp, vjp = jax.vjp(lambda sel, tt, y: f_packed(sel, tt, y, aux), selp, t + h, yp)
        ct_sel, ct_tt, ct_y = vjp(ct_k)
        # computed once, read by the two carries it feeds (``by_one``, as ``cotangent_once``)
        ct_y = tree_map(lambda z: by_one(z, h), ct_y)
        ct_x = tree_map(jax.numpy.add, ct_x, ct_y)
        ct_p = [a + b for a, b in zip(ct_p, ct_sel)]
        if pert.dt:  # t + h, y = x + h k_before and x' = x + dt sum(b k)
            ct_dt = ct_dt + node * (ct_tt + dot(unpack(conj(ct_y)), unpack(kp_before))) + w * dot(g, unpack(kp))
        return (tree_map(lambda z: scale(h, z), ct_y), ct_x, ct_p, ct_t + ct_tt, ct_dt), None

    zero = jax.numpy.zeros((), dtype)
    init = (tree_map(jax.numpy.zeros_like, gc), gc, [jax.numpy.zeros_like(v) for v in selp], zero, zero)
    (_, ct_x, ct_p, ct_t, ct_dt), _ = jax.lax.scan(transpose, init, (ys, ks_before, auxs, nodes, weights), reverse=True)
    ct_leaves = [None] * len(leaves)
    ct_p = punpack(pconj(tuple(ct_p)))
    for i, v in zip(want, ct_p):
        ct_leaves[i] = v
    return (jax.tree_util.tree_unflatten(treedef, ct_leaves), ct_t.astype(jax.numpy.result_type(t)) if pert.t else None,
            unpack(conj(ct_x)), ct_dt if pert.dt else None)


rk4_adjoint.defvjp(_adjoint_fwd, _adjoint_bwd, symbolic_zeros=True)
