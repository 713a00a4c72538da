"""Fixed-step integrators for ``x' = f(t, x)`` over a pytree state.

Kept apart from the physics (as trajax's ``integrators.py``): each returns the
state after one step of size ``dt``.
"""

from __future__ import annotations

import jax

tree_map = jax.tree_util.tree_map


def axpy(a, x, y):
    return tree_map(lambda xi, yi: yi + a * xi, x, y)


def rk4(f, t, x, dt, k1=None, scan_stages=False, pair_stages=False):
    """Classical 4th-order Runge-Kutta; stable for ``|lambda dt| < ~2.8`` on the real axis.

    ``k1``: ``f(t, x)`` if the caller has it already (the sweep evaluates it for its metrics).
    ``scan_stages``: run the stages as a ``lax.scan`` over the nodes, so that ``f`` is traced
    and compiled once instead of four times. For the full model this compiles in 2.2 s instead
    of 3.6 s (its reverse-mode gradient in 9 s instead of 19 s) and runs faster too; the
    reduced model's small step runs faster unrolled (``benchmarks/throughput.py``). Same arithmetic
    either way.
    ``pair_stages`` (with ``scan_stages``): carry the stages' derivatives, and the state, two
    leaves at a time as complex numbers (``pair_leaves``), so that XLA's CPU backend computes both
    of a pair in one fusion. The full model's two joint accelerations then share their control
    law: 1.09-1.11x faster forward and 1.06-1.37x faster reverse mode (``benchmarks/throughput.py``,
    ``benchmarks/gradients.py``); the cotangent of each stage's input is computed once (``cotangent_once``).
    Same values to round-off. Worth it where every leaf is batched alike (under
    ``vmap`` a pair is batched if either half is) and only on a CPU (pick it with
    ``pairs_pay()``); ``f`` must return the structure and dtypes of ``x``.
    """
    if not scan_stages:
        k1 = f(t, x) if k1 is None else k1
        k2 = f(t + 0.5 * dt, axpy(0.5 * dt, k1, x))
        k3 = f(t + 0.5 * dt, axpy(0.5 * dt, k2, x))
        k4 = f(t + dt, axpy(dt, k3, x))
        return tree_map(lambda xi, a, b, c, d: xi + dt / 6.0 * (a + 2.0 * (b + c) + d), x, k1, k2, k3, k4)
    dtype = jax.numpy.result_type(dt)
    pack, unpack = pair_leaves(x) if pair_stages else (unpaired, unpaired)
    # x enters the stages packed as well: the backward pass then sums its cotangent two
    # leaves per fusion too (reverse mode 1.02-1.08x faster; the forward pass bit for bit the same)
    xp = pack(x)

    def stage(kp, node):
        h = node * dt
        y = axpy(h, unpack(kp), unpack(xp))
        if pack is not unpaired:
            y = unpack(cotangent_once(pack(y), h))
        k = pack(f(t + h, y))
        return k, k

    if k1 is None:
        # the first node is 0: x + 0 * k = x and t + 0 = t exactly (k starts at zero), but
        # for a state of -0.0, which the first stage sees as +0.0
        _, ks = jax.lax.scan(stage, pack(tree_map(jax.numpy.zeros_like, x)), jax.numpy.array([0.0, 0.5, 0.5, 1.0], dtype))
        ks = unpack(ks)
        return tree_map(lambda xi, a: xi + dt / 6.0 * (a[0] + 2.0 * (a[1] + a[2]) + a[3]), x, ks)
    _, ks = jax.lax.scan(stage, pack(k1), jax.numpy.array([0.5, 0.5, 1.0], dtype))
    ks = unpack(ks)
    return tree_map(lambda xi, a0, a: xi + dt / 6.0 * (a0 + 2.0 * (a[0] + a[1]) + a[2]), x, k1, ks)


def unpaired(v):
    return v


@jax.custom_jvp
def cotangent_once(zs, h):
    """``zs`` (a tuple of complex arrays), whose derivative XLA computes once.

    Why: the transpose of a stage's input ``y = x + h k`` sends the cotangent of ``y`` to
    both ``k`` and ``x``, two arrays of the transposed scan's carry, and XLA's CPU fusion
    recomputed that whole cotangent (the transposed right-hand side, ~390 operations for the
    full model's joint rates) once for each. The tangent here is divided by a run-time one,
    ``1 + 0 h``: XLA does not duplicate a division into several consumers, so the cotangent
    is computed once and read twice (the transposed stage: 1344 -> 752 operations; reverse
    mode 1.1-1.5x faster, ``benchmarks/gradients.py``). Identity in value; the tangent
    and cotangent are the same numbers (a division by exactly one, finite ``h``) except
    that XLA's CPU division flushes subnormal parts to zero and turns -0.0 into +0.0, and
    that a non-finite part turns its partner NaN, as complex division does."""
    return zs


@cotangent_once.defjvp
def _cotangent_once_jvp(primals, tangents):
    (zs, h), (ts, _) = primals, tangents
    # (the output does not depend on h: its tangent is not needed)
    return zs, tuple(by_one(z, h) for z in ts)


def by_one(z, h):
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


def pair_leaves(x):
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
        return unpaired, unpaired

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


def euler(f, t, x, dt, k1=None, scan_stages=False, pair_stages=False):
    """Explicit (forward) Euler, first order; stable for ``|1 + lambda dt| <= 1``."""
    return axpy(dt, f(t, x) if k1 is None else k1, x)


INTEGRATORS = {"rk4": rk4, "euler": euler}
ORDER = {"rk4": 4, "euler": 1}


def amplification(integrator: str, z):
    """Stability function ``R(z)`` of the integrator for ``x' = lambda x``, ``z = lambda dt``."""
    if integrator == "rk4":
        return 1 + z + z**2 / 2 + z**3 / 6 + z**4 / 24
    return 1 + z
