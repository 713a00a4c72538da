r"""The manipulator: the ``Arm`` interface the controller and the closed loop call, and the
article's two-link planar arm behind it (eqs 1-11 and 65-73).

Everything is written out for the 2x2 case (closed-form inverses, trigonometry of
``q2 - q1`` from the angle-sum identities) so that one evaluation needs the sines and
cosines of ``q1`` and ``q2`` only, from two calls of ``cfc_jax.sincos`` (one argument
reduction and two short polynomials each, docs/perf_notes.md).
"""

from __future__ import annotations

from typing import NamedTuple, Protocol

import jax
import jax.numpy as jnp
import numpy as np

from ._params import GRAVITY, Params, with_fields
from ._sincos import quadrant, reduced_kernels, sincos


class Trig(NamedTuple):
    """Trigonometric terms of a configuration (all scalars, dimensionless)."""

    s1: jnp.ndarray  # sin q1
    c1: jnp.ndarray  # cos q1
    s2: jnp.ndarray  # sin q2
    c2: jnp.ndarray  # cos q2
    s21: jnp.ndarray  # sin(q2 - q1)
    c21: jnp.ndarray  # cos(q2 - q1)


def trig(q1, q2) -> Trig:
    """The six trigonometric terms of ``(q1, q2)`` [rad]; ``q2 - q1`` by the angle-sum identities."""
    (s1, c1), (s2, c2) = sincos(q1), sincos(q2)
    return Trig(s1, c1, s2, c2, s2 * c1 - c2 * s1, c2 * c1 + s2 * s1)


def _kernels(q1, q2):
    return reduced_kernels(q1) + reduced_kernels(q2)


def _finish(n1, s1, c1, n2, s2, c2) -> Trig:
    (s1, c1), (s2, c2) = quadrant(n1, s1, c1), quadrant(n2, s2, c2)
    return Trig(s1, c1, s2, c2, s2 * c1 - c2 * s1, c2 * c1 + s2 * s1)


@jax.custom_jvp
def trig_isolated(q1, q2, token) -> Trig:
    """``trig`` evaluated behind conditionals on the unbatched runtime scalar ``token``.

    XLA's CPU fusion recomputes a shared value inside every fusion that reads it: with
    ``jnp.sin``/``jnp.cos`` the full model's RK4 step held 60 sines where 8 suffice
    (docs/perf_notes.md), and the polynomial ``sincos`` is duplicated the same way (each of
    ``sin x``, ``cos x`` selects from both kernels by quadrant). Fusion does not cross a
    conditional: the first one computes the reduction and the two kernels of each angle once,
    the second applies the quadrants and the angle-sum identities once. Measured on the full
    model (B 4096, 2 host devices, f64): 1.9x faster than without them (9.0 against 4.7 M/s)
    (``benchmarks/throughput.py``). Under ``vmap`` over ``token`` the conditionals become selects (correct,
    no gain).
    """
    pred = jnp.isfinite(token)
    k = jax.lax.cond(pred, _kernels, _kernels, q1, q2)
    return jax.lax.cond(pred, _finish, _finish, *k)


@trig_isolated.defjvp
def _trig_isolated_jvp(primals, tangents):
    # Exact derivatives (d sin q = cos q dq, as ``sincos``), from the values themselves.
    # Without this rule, differentiation ran through the argument reduction, the kernel
    # polynomials and both conditionals: derivatives of the polynomials (close to, not
    # equal to, cos and sin), and a backward pass that transposed all of that per stage.
    (q1, q2, token), (dq1, dq2, _) = primals, tangents
    tr = trig_isolated(q1, q2, token)
    return tr, _trig_tangent(tr, dq1, dq2)


def _trig_tangent(tr: Trig, dq1, dq2) -> Trig:
    """The tangent of ``trig(q1, q2)`` for ``(dq1, dq2)``, from its values ``tr``."""
    d21 = dq2 - dq1
    return Trig(tr.c1 * dq1, -tr.s1 * dq1, tr.c2 * dq2, -tr.s2 * dq2, tr.c21 * d21, -tr.s21 * d21)


@jax.custom_jvp
def trig_given(q1, q2, tr: Trig) -> Trig:
    """``tr``, the trigonometry of ``(q1, q2)`` computed before, with the derivatives of
    ``trig`` with respect to ``q1``, ``q2`` (from the values; none with respect to ``tr``).
    ``rk4_adjoint`` hands a stage's trigonometry from its recomputation to its transpose
    with it, so the transpose does not evaluate it again."""
    return tr


@trig_given.defjvp
def _trig_given_jvp(primals, tangents):
    (_, _, tr), (dq1, dq2, _) = primals, tangents
    return tr, _trig_tangent(tr, dq1, dq2)


def plant_arm(p: Params) -> Params:
    """The arm the plant is: ``a1..a7`` with the ``payload`` [kg], a point mass at the tool.

    At the tool ``(l1 cos q1 + l2 cos q2, l1 sin q1 + l2 sin q2)`` a mass ``m`` adds
    ``m l1^2``, ``m l1 l2 cos(q2 - q1)``, ``m l2^2`` to eq (65)'s ``M`` and
    ``m g (l1 cos q1, l2 cos q2)`` to eq (68)'s ``G``."""
    m = p.payload
    return with_fields(p, a1=p.a1 + m * p.l1 * p.l1, a2=p.a2 + m * p.l1 * p.l2, a3=p.a3 + m * p.l2 * p.l2,
                 a6=p.a6 + m * GRAVITY * p.l1, a7=p.a7 + m * GRAVITY * p.l2)


def controller_arm(p: Params) -> Params:
    """The arm the controller believes in: ``a_i (1 + arm_error)`` for ``a1..a7``, no payload."""
    f = 1.0 + p.arm_error
    return with_fields(p, **{k: getattr(p, k) * f for k in ("a1", "a2", "a3", "a4", "a5", "a6", "a7")})


def forward_kinematics(p: Params, tr: Trig):
    """Eq (72): tool position ``(c_tau, c_n)`` [m] from absolute joint angles."""
    return p.l1 * tr.c1 + p.l2 * tr.c2, p.l1 * tr.s1 + p.l2 * tr.s2


def jacobian(p: Params, tr: Trig):
    """Eq (73): ``J = [[-l1 s1, -l2 s2], [l1 c1, l2 c2]]`` as a tuple ``(J11, J12, J21, J22)``."""
    return -p.l1 * tr.s1, -p.l2 * tr.s2, p.l1 * tr.c1, p.l2 * tr.c2


def jac_det(p: Params, tr: Trig):
    """``det J = l1 l2 sin(q2 - q1)`` [m^2]; zero at the stretched or folded arm."""
    return p.l1 * p.l2 * tr.s21


def jac_solve(p: Params, tr: Trig, v1, v2):
    """``J^-1 v``: joint rates [rad/s] for a Cartesian velocity ``v`` [m/s] (eq 7)."""
    inv_det = 1.0 / jac_det(p, tr)
    return (p.l2 * tr.c2 * v1 + p.l2 * tr.s2 * v2) * inv_det, -(p.l1 * tr.c1 * v1 + p.l1 * tr.s1 * v2) * inv_det


def jac_dot_times(p: Params, tr: Trig, w1, w2, z1, z2):
    """``J'(q, q') z`` for joint rates ``w = q'`` (the ``J' q'`` term of eq 5 when ``z = w``)."""
    return (
        -p.l1 * tr.c1 * w1 * z1 - p.l2 * tr.c2 * w2 * z2,
        -p.l1 * tr.s1 * w1 * z1 - p.l2 * tr.s2 * w2 * z2,
    )


def mass_matrix(p: Params, tr: Trig):
    """Eq (65): ``M(q)`` as ``(M11, M12, M22)`` [kg m^2] (symmetric)."""
    return p.a1, p.a2 * tr.c21, p.a3


def mass_solve(p: Params, tr: Trig, b1, b2):
    """``M(q)^-1 b`` by the closed-form 2x2 inverse."""
    m11, m12, m22 = mass_matrix(p, tr)
    inv_det = 1.0 / (m11 * m22 - m12 * m12)
    return (m22 * b1 - m12 * b2) * inv_det, (m11 * b2 - m12 * b1) * inv_det


def coriolis_times(p: Params, tr: Trig, w1, w2, z1, z2):
    """Eq (66): ``C(q, q') z`` with ``C = [[0, -a2 s21 w2], [a2 s21 w1, 0]]`` [N m]."""
    return -p.a2 * tr.s21 * w2 * z2, p.a2 * tr.s21 * w1 * z1


def viscous(p: Params, w1, w2):
    """Eq (67): ``F(q') = [a4 q1', a5 q2']`` [N m]."""
    return p.a4 * w1, p.a5 * w2


def gravity(p: Params, tr: Trig):
    """Eq (68): ``G(q) = [a6 cos q1, a7 cos q2]`` [N m]."""
    return p.a6 * tr.c1, p.a7 * tr.c2


def cartesian_inertia(p: Params, tr: Trig):
    """Eq (10): ``A = J^-T M J^-1`` as ``(A11, A12, A22)`` [kg]."""
    # A = (J M^-1 J^T)^-1
    j11, j12, j21, j22 = jacobian(p, tr)
    x11, x21 = mass_solve(p, tr, j11, j12)  # M^-1 J^T, first column
    x12, x22 = mass_solve(p, tr, j21, j22)  # second column
    g11 = j11 * x11 + j12 * x21
    g12 = j11 * x12 + j12 * x22
    g22 = j21 * x12 + j22 * x22
    inv = 1.0 / (g11 * g22 - g12 * g12)
    return g22 * inv, -g12 * inv, g11 * inv


def normal_effective_mass(p: Params, tr: Trig):
    """``1 / (J M^-1 J^T)_22`` [kg]: the inertia of the normal loop while the tangential
    error dynamics are enforced (row 2 of eq 31 after eliminating row 1)."""
    j11, j12, j21, j22 = jacobian(p, tr)
    x12, x22 = mass_solve(p, tr, j21, j22)
    return 1.0 / (j21 * x12 + j22 * x22)


def inverse_kinematics(p: Params, x, y):
    """Elbow configuration ``q = (q1, q2)`` [rad] reaching ``(x, y)`` with ``q1 > q2``.

    For Table 1's start ``(0.22, 0)`` with ``l1 = l2 = 0.22`` this is
    ``(pi/3, -pi/3)`` (docs/model_notes.md section 2).
    """
    r2 = x * x + y * y
    r = jnp.sqrt(r2)
    cos_a = (p.l1 * p.l1 + r2 - p.l2 * p.l2) / (2.0 * p.l1 * r)
    q1 = jnp.arctan2(y, x) + jnp.arccos(jnp.clip(cos_a, -1.0, 1.0))
    q2 = jnp.arctan2(y - p.l1 * jnp.sin(q1), x - p.l1 * jnp.cos(q1))
    return q1, q2


def reachable(p: Params, x, y) -> np.ndarray:
    """Whether ``(x, y)`` lies strictly inside the annulus the arm reaches (numpy)."""
    r = np.hypot(np.asarray(x), np.asarray(y))
    l1, l2 = np.asarray(p.l1), np.asarray(p.l2)
    return (r < l1 + l2) & (r > np.abs(l1 - l2))


def model_error_torques(a: Params, ah: Params, tr: Trig, w1, w2, r1, r2, qh1, qh2):
    """``(M_hat - M) r + C_hat(q, q') q_hat' - C(q, q') q' + (F_hat - F) + (G_hat - G)`` [N m]: what
    the controller's copy of the arm ``ah`` (``controller_arm``) gets wrong against the plant's
    ``a`` (``plant_arm``) at joint accelerations ``r`` and the joint rates ``q_hat'`` it believes
    in, written out for the two-link arm (the differences of ``a1..a7`` first, so that without
    mismatch every term is an exact zero)."""
    d1, d2, d3 = ah.a1 - a.a1, (ah.a2 - a.a2) * tr.c21, ah.a3 - a.a3
    e1 = (d1 * r1 + d2 * r2 - tr.s21 * w2 * (ah.a2 * qh2 - a.a2 * w2) + (ah.a4 - a.a4) * w1
          + (ah.a6 - a.a6) * tr.c1)
    e2 = (d2 * r1 + d3 * r2 + tr.s21 * w1 * (ah.a2 * qh1 - a.a2 * w1) + (ah.a5 - a.a5) * w2
          + (ah.a7 - a.a7) * tr.c2)
    return e1, e2


class Arm(Protocol):
    """What the controller, the closed loop, the board and the closed forms ask of a manipulator
    (eqs 1-11): its configuration's kinematic terms, the tool's position and Jacobian (and the
    Jacobian's rate), the terms of eq (1) (mass matrix, Coriolis, viscous and gravity torques),
    and which copy of the arm the plant is and which the controller believes in.

    Every method is pure and unbatched; ``kin`` is what ``kinematics`` returns for a
    configuration, so that the trigonometry of one state is evaluated once. Joint-space
    vectors are tuples of scalars."""

    def kinematics(self, q1, q2): ...
    def kinematics_isolated(self, q1, q2, token): ...
    def kinematics_given(self, q1, q2, kin): ...
    def tool_position(self, p: Params, kin): ...
    def jacobian(self, p: Params, kin): ...
    def jacobian_det(self, p: Params, kin): ...
    def jacobian_solve(self, p: Params, kin, v1, v2): ...
    def jacobian_rate_times(self, p: Params, kin, w1, w2, z1, z2): ...
    def mass_matrix(self, p: Params, kin): ...
    def mass_solve(self, p: Params, kin, b1, b2): ...
    def coriolis_times(self, p: Params, kin, w1, w2, z1, z2): ...
    def viscous(self, p: Params, w1, w2): ...
    def gravity(self, p: Params, kin): ...
    def model_error_torques(self, plant: Params, model: Params, kin, w1, w2, r1, r2, qh1, qh2): ...
    def plant(self, p: Params) -> Params: ...
    def controller_model(self, p: Params) -> Params: ...
    def inverse_kinematics(self, p: Params, x, y): ...
    def normal_effective_mass(self, p: Params, kin): ...
    def cartesian_inertia(self, p: Params, kin): ...


class PlanarTwoLink:
    """The article's planar two-link arm with lumped parameters ``a1..a7`` (eqs 65-73), as an
    ``Arm``: the functions of this module."""

    kinematics = staticmethod(trig)
    kinematics_isolated = staticmethod(trig_isolated)
    kinematics_given = staticmethod(trig_given)
    tool_position = staticmethod(forward_kinematics)
    jacobian = staticmethod(jacobian)
    jacobian_det = staticmethod(jac_det)
    jacobian_solve = staticmethod(jac_solve)
    jacobian_rate_times = staticmethod(jac_dot_times)
    mass_matrix = staticmethod(mass_matrix)
    mass_solve = staticmethod(mass_solve)
    coriolis_times = staticmethod(coriolis_times)
    viscous = staticmethod(viscous)
    gravity = staticmethod(gravity)
    model_error_torques = staticmethod(model_error_torques)
    plant = staticmethod(plant_arm)
    controller_model = staticmethod(controller_arm)
    inverse_kinematics = staticmethod(inverse_kinematics)
    normal_effective_mass = staticmethod(normal_effective_mass)
    cartesian_inertia = staticmethod(cartesian_inertia)


# The arm every model runs on. Its methods are the functions above, so a model traced through
# the interface is the same program, operation for operation.
TWO_LINK: Arm = PlanarTwoLink()
