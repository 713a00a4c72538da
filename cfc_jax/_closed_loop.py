r"""The two closed-loop models: right-hand sides and the signals they produce.

Each model is one function ``model(p, t, x) -> (x', signals)``. The integrator only
uses ``x'``; the signals are evaluated once per saved sample, and XLA removes from
the integration whatever ``x'`` does not need.

``reduced`` (section 4, Figs 10-12 and Fig 14's analytic curves): exact model
cancellation. The tangential error obeys eq (39); the normal direction is the
constraint ``U_n = U_v`` (eq 45) solved for ``c_n'`` (``reduced_normal_rate``; docs/model_notes.md section 4), which
covers case 1, 3 (in contact) and case 2 (off contact) with one formula.

``full`` (section 5.2, Fig 13): the joint-space plant of eq (1) with eqs (65)-(73)
and friction (74), under the controller of eqs (22)-(30) computed from what a real
controller measures: ``q``, ``q'`` and the normal force. ``F_en'`` and ``F_en''`` come
from a second-order state-variable filter of the measured force,
``F_f'' = w_f^2 (F_en - F_f) - 2 zeta_f w_f F_f'``, whose states give
``F_en' ~ F_f'`` and ``F_en'' ~ F_f''`` (cutoff ``w_f``, no algebraic loop).
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from . import _manipulator as man
from ._controller import combined_force_control, tangential_reference
from ._environment import contact, friction_force, friction_sign, surface, surface_and_slope
from ._params import Params
from ._trajectory import desired_force, desired_tangential


class ReducedState(NamedTuple):
    c_tau: object  # () tangential position [m]
    v_tau: object  # () tangential velocity [m/s]
    c_n: object  # () normal position [m]


class FullState(NamedTuple):
    q1: object  # () joint angle [rad], absolute
    q2: object  # () joint angle [rad], absolute
    w1: object  # () joint rate [rad/s]
    w2: object  # () joint rate [rad/s]
    F_f: object  # () filtered normal force [N]
    F_f_dot: object  # () its rate [N/s]: the estimate of F_en'


def reduced_normal_rate(p: Params, F_d, F_d_dot, F_en, chi, s_dot, c_n):
    r"""``c_n'`` [m/s] from the constraint ``U_n = U_v`` (eq 45), the reduced model.

    With the exact force ``F_en = k_e phi(c_n - s)``, ``F_en' = k_e chi (c_n' - s')``
    where ``chi = phi'`` (1 in contact, 0 off it, a sigmoid when smoothed), so eq 45 is
    linear in ``c_n'``:

    .. math::
        c_n' = \frac{k_{FP}\tilde F_{en} + k_{FV}(\dot F_{end} + k_e\chi\dot s)
               - k_k\xi + k_c\dot\xi_0}{k_{FV} k_e \chi + k_c}

    In contact this is eq (59) (``s' = 0`` inside a flat defect); off contact eq (51).
    The nominal surface is ``c_n_nom = 0``.
    """
    xi0 = F_d / p.k_e
    xi0_dot = F_d_dot / p.k_e
    xi = c_n - xi0
    num = p.k_FP * (F_d - F_en) + p.k_FV * (F_d_dot + p.k_e * chi * s_dot) - p.k_k * xi + p.k_c * xi0_dot
    return num / (p.k_FV * p.k_e * chi + p.k_c)


def reduced(p: Params, t, x: ReducedState):
    """Reduced closed loop: eq (39) tangentially, eq (45) solved for ``c_n'`` normally."""
    pos_d, vel_d, acc_d = desired_tangential(p, t)
    F_d, F_d_dot, _ = desired_force(p, t)
    a_tau = tangential_reference(p, pos_d, vel_d, acc_d, x.c_tau, x.v_tau)  # eq (39)
    s, s_x = surface_and_slope(p, x.c_tau)
    s_dot = s_x * x.v_tau
    F_en, chi = contact(p, x.c_n - s)
    c_n_dot = reduced_normal_rate(p, F_d, F_d_dot, F_en, chi, s_dot, x.c_n)
    dx = ReducedState(x.v_tau, a_tau, c_n_dot)

    xi0_dot = F_d_dot / p.k_e
    F_err = F_d - F_en
    F_err_dot = F_d_dot - p.k_e * chi * (c_n_dot - s_dot)
    xi, xi_dot = x.c_n - F_d / p.k_e, c_n_dot - xi0_dot
    fc = combined_force_control(p, F_err, F_err_dot, xi, xi_dot)
    signals = dict(
        c_tau=x.c_tau, c_n=x.c_n, F_en=F_en, F_err=F_err, xi=xi, xi_dot=xi_dot,
        U_n=fc.U_n, U_v=fc.U_v, U_F=fc.U_F, in_contact=(x.c_n - s) < 0, surface=s,
    )
    return dx, signals


def full(p: Params, t, x: FullState, trig=man.trig_isolated):
    r"""Full nonlinear closed loop in joint space.

    Control (eq 22 mapped to joints by ``u = J^T U``): with ``v_hat = E theta'_hat =
    [c_tau', F_f' / k_e]`` and ``q_hat' = J^-1 v_hat``, eq (10) gives
    ``J^T A = M J^-1`` and ``J^T H v_hat = C q_hat' - M J^-1 J' q_hat'``, so

    .. math::
        u = M J^{-1}(\beta - \dot J \hat{\dot q}) + C \hat{\dot q} + F + G + J^T F_C.

    Plant, eq (1): ``M q'' = u - C q' - F - G + J^T lambda`` with
    ``lambda = [-mu |F_en| sign(c_tau'), -F_en]`` (eq 74, friction opposing motion).

    ``trig(q1, q2, t) -> Trig`` evaluates the trigonometry (default: ``cfc_jax.sincos``
    behind conditionals, ``cfc_jax._manipulator.trig_isolated``); the tests pass one built on
    ``jnp.sin``/``jnp.cos`` to check that whole rollouts agree to round-off.
    """
    pos_d, vel_d, acc_d = desired_tangential(p, t)
    F_d, F_d_dot, _ = desired_force(p, t)
    tr = trig(x.q1, x.q2, t)
    c_tau, c_n = man.forward_kinematics(p, tr)
    j11, j12, j21, j22 = man.jacobian(p, tr)
    v_tau = j11 * x.w1 + j12 * x.w2  # eq (3)
    v_n = j21 * x.w1 + j22 * x.w2

    # environment: what the force sensor measures
    s = surface(p, c_tau)
    F_en, _ = contact(p, c_n - s)
    lam_tau = friction_force(p, F_en, v_tau)
    lam_n = -F_en

    # force filter: estimates of F_en' and F_en''
    F_hat_dot = x.F_f_dot
    F_hat_ddot = p.w_f**2 * (F_en - x.F_f) - 2.0 * p.zeta_f * p.w_f * x.F_f_dot

    # controller, eqs (23)-(30), from measured q, q', F_en and the filter
    beta_tau = tangential_reference(p, pos_d, vel_d, acc_d, c_tau, v_tau)
    beta_n = F_hat_ddot / p.k_e
    xi0 = F_d / p.k_e
    xi, xi_dot = c_n - xi0, v_n - F_d_dot / p.k_e
    F_err = F_d - F_en
    fc = combined_force_control(p, F_err, F_d_dot - F_hat_dot, xi, xi_dot)
    F_et = p.mu * jnp.abs(F_en) * friction_sign(p, v_tau)  # cancels the measured friction
    FC_tau, FC_n = F_et, fc.U_F + F_en  # eq (25) plus the reaction feed forward

    vh_tau, vh_n = v_tau, F_hat_dot / p.k_e
    qh1, qh2 = man.jac_solve(p, tr, vh_tau, vh_n)
    jd1, jd2 = man.jac_dot_times(p, tr, x.w1, x.w2, qh1, qh2)
    r1, r2 = man.jac_solve(p, tr, beta_tau - jd1, beta_n - jd2)  # J^-1 (beta - J' q_hat')

    # closed loop: M q'' = M J^-1(beta - J' q_hat') + C (q_hat' - q') + J^T (F_C + lambda)
    cq1, cq2 = man.coriolis_times(p, tr, x.w1, x.w2, qh1 - x.w1, qh2 - x.w2)
    f_tau, f_n = FC_tau + lam_tau, FC_n + lam_n
    b1 = cq1 + j11 * f_tau + j21 * f_n
    b2 = cq2 + j12 * f_tau + j22 * f_n
    m1, m2 = man.mass_solve(p, tr, b1, b2)
    dw1, dw2 = r1 + m1, r2 + m2
    dx = FullState(x.w1, x.w2, dw1, dw2, x.F_f_dot, F_hat_ddot)

    # signals (not needed by the integration)
    a11, a12, a22 = man.cartesian_inertia(p, tr)
    ch1, ch2 = man.coriolis_times(p, tr, x.w1, x.w2, qh1, qh2)
    fv1, fv2 = man.viscous(p, x.w1, x.w2)
    g1, g2 = man.gravity(p, tr)
    # J^-T z for the Cartesian terms H v_hat and B of eq (10)
    inv_det = 1.0 / man.jac_det(p, tr)

    def jt_solve(z1, z2):
        return (j22 * z1 - j21 * z2) * inv_det, (-j12 * z1 + j11 * z2) * inv_det

    hc1, hc2 = jt_solve(ch1, ch2)
    H1 = hc1 - (a11 * jd1 + a12 * jd2)
    H2 = hc2 - (a12 * jd1 + a22 * jd2)
    B1, B2 = jt_solve(fv1 + g1, fv2 + g2)
    um1 = a11 * beta_tau + a12 * beta_n + H1 + B1
    um2 = a12 * beta_tau + a22 * beta_n + H2 + B2
    U1, U2 = um1 + FC_tau, um2 + FC_n
    signals = dict(
        c_tau=c_tau, c_n=c_n, F_en=F_en, F_err=F_err, xi=xi, xi_dot=xi_dot,
        U_n=fc.U_n, U_v=fc.U_v, U_F=fc.U_F, in_contact=(c_n - s) < 0, surface=s,
        q=jnp.stack([x.q1, x.q2]), q_dot=jnp.stack([x.w1, x.w2]),
        u_m=jnp.stack([um1, um2]), F_et=F_et,
        u=jnp.stack([j11 * U1 + j21 * U2, j12 * U1 + j22 * U2]),
    )
    return dx, signals


MODELS = {"reduced": reduced, "full": full}
# Whether RK4 runs its stages as a scan (the right-hand side compiled once; see ``rk4``):
# measured faster to compile and to run for the full model, slower to run for the reduced one.
SCAN_STAGES = {"reduced": False, "full": True}


def initial_state(p: Params, model: str):
    """The start of section 5: the tool on the desired path at ``c_n = 0`` (the nominal
    surface; touching it with zero force where the real surface is nominal), moving
    with ``c_tau_d'(0)``; the force filter at the measured force."""
    pos_d, vel_d, _ = desired_tangential(p, jnp.zeros_like(p.c0))
    c_n = jnp.zeros_like(pos_d)
    if model == "reduced":
        return ReducedState(pos_d, vel_d, c_n)
    q1, q2 = man.inverse_kinematics(p, pos_d, c_n)
    tr = man.trig(q1, q2)
    w1, w2 = man.jac_solve(p, tr, vel_d, 0.0 * vel_d)
    F_en, _ = contact(p, c_n - surface(p, pos_d))
    return FullState(q1, q2, w1, w2, F_en, jnp.zeros_like(F_en))
