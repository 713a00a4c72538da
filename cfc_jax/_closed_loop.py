r"""The two closed-loop models: right-hand sides and the signals they produce.

Each model is one function ``model(p, t, x) -> (x', signals)``. The integrator only
uses ``x'``; the signals are evaluated once per saved sample, and XLA removes from
the integration whatever ``x'`` does not need.

``reduced`` (section 4, Figs 10-12 and Fig 14's analytic curves): exact model
cancellation. The tangential error obeys eq (39); the normal direction is the
constraint ``U_n = U_v`` (eq 45) solved for ``c_n'`` (``reduced_normal_rate``; docs/model_notes.md section 4), which
covers case 1, 3 (in contact) and case 2 (off contact) with one formula.

``full`` (section 5.2, Fig 13): the joint-space plant of eq (1) with eqs (65)-(73)
and friction (74) (``arm_acceleration``), under the controller of eqs (22)-(30)
(``control_law``) computed from what a real controller measures: ``q``, ``q'`` and the
normal force. The controller's copy of the arm and of ``k_e`` may be wrong (``Params``'
``arm_error``, ``payload``, ``k_e_error``); ``cfc_jax._board`` runs the same law sampled. ``F_en'`` and ``F_en''`` come
from a second-order state-variable filter of the measured force,
``F_f'' = w_f^2 (F_en - F_f) - 2 zeta_f w_f F_f'``, whose states give
``F_en' ~ F_f'`` and ``F_en'' ~ F_f''`` (cutoff ``w_f``, no algebraic loop).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax.ad_checkpoint import checkpoint_name

from ._arm import TWO_LINK as arm
from ._arm import Trig
from ._checks import check_choice, reals
from ._controller import ForceControl, combined_force_control, tangential_reference
from ._environment import contact, friction_force, friction_sign, surface, surface_and_slope
from ._params import Params, k_e_hat, takes_params
from ._trajectory import desired_force, desired_tangential, path_at
from ._workspace import check_point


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


@takes_params
@reals("F_d", "F_d_dot", "F_en", "chi", "s_dot", "c_n", finite=True)
def reduced_normal_rate(p: Params, F_d, F_d_dot, F_en, chi, s_dot, c_n):
    r"""``c_n'`` [m/s] from the constraint ``U_n = U_v`` (eq 45), the reduced model.

    With the exact force ``F_en = k_e phi(c_n - s)``, ``F_en' = k_e chi (c_n' - s')``
    where ``chi = phi'`` (1 in contact, 0 off it, a sigmoid when smoothed), so eq 45 is
    linear in ``c_n'``:

    .. math::
        c_n' = \frac{k_{FP}\tilde F_{en} + k_{FV}(\dot F_{end} + k_e\chi\dot s)
               - k_k\xi + k_c\dot\xi_0}{k_{FV} k_e \chi + k_c}

    In contact this is eq (59) (``s' = 0`` inside a flat defect); off contact eq (51).
    The nominal surface is ``c_n_nom = 0``. ``xi_0`` is the controller's,
    ``F_end / k_e_hat``; the surface answers with the true ``k_e``.
    """
    k_hat = k_e_hat(p)
    xi0 = F_d / k_hat
    xi0_dot = F_d_dot / k_hat
    xi = c_n - xi0
    num = p.k_FP * (F_d - F_en) + p.k_FV * (F_d_dot + p.k_e * chi * s_dot) - p.k_k * xi + p.k_c * xi0_dot
    return num / (p.k_FV * p.k_e * chi + p.k_c)


def reduced(p: Params, t, x: ReducedState):
    """Reduced closed loop: eq (39) tangentially, eq (45) solved for ``c_n'`` normally."""
    pos_d, vel_d, acc_d = path_at(p, t)
    F_d, F_d_dot, _ = desired_force(p, t)
    a_tau = tangential_reference(p, pos_d, vel_d, acc_d, x.c_tau, x.v_tau)  # eq (39)
    s, s_x = surface_and_slope(p, x.c_tau)
    s_dot = s_x * x.v_tau
    F_en, chi = contact(p, x.c_n - s)
    c_n_dot = reduced_normal_rate(p, F_d, F_d_dot, F_en, chi, s_dot, x.c_n)
    dx = ReducedState(x.v_tau, a_tau, c_n_dot)
    return dx, reduced_signals(p, t, x, dx)


def reduced_signals(p: Params, t, x: ReducedState, dx: ReducedState) -> dict:
    """The signals of ``Rollout`` of the reduced model at ``(t, x)``, given its derivative
    ``dx = reduced(p, t, x)[0]`` (the division of eq 45 is not done again). ``reduced``
    returns these; a sweep computes them where its accumulators are updated, from the
    states and derivatives its steps keep anyway."""
    F_d, F_d_dot, _ = desired_force(p, t)
    s, s_x = surface_and_slope(p, x.c_tau)
    s_dot = s_x * x.v_tau
    F_en, chi = contact(p, x.c_n - s)
    c_n_dot = dx.c_n
    k_hat = k_e_hat(p)
    xi0_dot = F_d_dot / k_hat
    F_err = F_d - F_en
    F_err_dot = F_d_dot - p.k_e * chi * (c_n_dot - s_dot)
    xi, xi_dot = x.c_n - F_d / k_hat, c_n_dot - xi0_dot
    fc = combined_force_control(p, F_err, F_err_dot, xi, xi_dot)
    return dict(
        c_tau=x.c_tau, c_n=x.c_n, F_en=F_en, F_err=F_err, xi=xi, xi_dot=xi_dot,
        U_n=fc.U_n, U_v=fc.U_v, U_F=fc.U_F, in_contact=(x.c_n - s) < 0, surface=s,
    )


class Measurement(NamedTuple):
    """What the controller reads (scalars): joint angles [rad] and rates [rad/s], the normal
    force [N] and the estimates of its first [N/s] and second [N/s^2] derivatives."""

    q1: object
    q2: object
    w1: object
    w2: object
    F_en: object
    F_dot: object
    F_ddot: object


class Control(NamedTuple):
    """What the controller computes (scalars): joint torques ``u`` [N m], and for the record
    ``U_n, U_v, U_F`` [N] (eqs 26-29), ``u_m`` [N] the model-based part ``A beta + H E theta' + B``
    (Fig 14a) and ``F_et`` [N] the friction compensation (Fig 14b)."""

    u1: object
    u2: object
    U_n: object
    U_v: object
    U_F: object
    um1: object
    um2: object
    F_et: object


def control_law(p: Params, t, m: Measurement, tr: Trig) -> Control:
    r"""The combined force controller, eqs (22)-(30), mapped to joint torques by ``u = J^T U``.

    It knows the arm as ``controller_arm(p)`` and the surface stiffness as ``k_e_hat``.
    ``tr`` is the trigonometry of the measured angles. With ``v_hat = E theta'_hat =
    [c_tau', F_en'_hat / k_e_hat]`` and ``q_hat' = J^-1 v_hat``, eq (10) gives ``J^T A = M J^-1``
    and ``J^T H v_hat = C q_hat' - M J^-1 J' q_hat'``, so

    .. math::
        u = M J^{-1}(eta - \dot J \hat{\dot q}) + C \hat{\dot q} + F + G + J^T F_C,
        \qquad F_C = [F_{et},\; U_F + F_{en}].
    """
    return torques(p, tr, m, control_terms(p, t, m, tr))


class ControlTerms(NamedTuple):
    """The parts of the control law that the torques are made of (scalars)."""

    fc: ForceControl  # U_n, U_v, U_F [N]
    F_et: object  # friction compensation [N]
    FC_tau: object  # F_C, eq (25) with the reaction feed forward [N]
    FC_n: object
    r1: object  # J^-1 (beta - J' q_hat') [rad/s^2]
    r2: object
    qh1: object  # q_hat' = J^-1 v_hat [rad/s]
    qh2: object


def control_terms(p: Params, t, m: Measurement, tr: Trig) -> ControlTerms:
    """Eqs (23)-(30) up to the model-based torques (see ``control_law``)."""
    k_hat = k_e_hat(p)
    pos_d, vel_d, acc_d = path_at(p, t)
    F_d, F_d_dot, _ = desired_force(p, t)
    c_tau, c_n = arm.tool_position(p, tr)
    j11, j12, j21, j22 = arm.jacobian(p, tr)
    v_tau = j11 * m.w1 + j12 * m.w2  # eq (3)
    v_n = j21 * m.w1 + j22 * m.w2

    beta_tau = tangential_reference(p, pos_d, vel_d, acc_d, c_tau, v_tau)
    beta_n = m.F_ddot / k_hat
    xi, xi_dot = c_n - F_d / k_hat, v_n - F_d_dot / k_hat
    fc = combined_force_control(p, F_d - m.F_en, F_d_dot - m.F_dot, xi, xi_dot)
    F_et = p.mu * jnp.abs(m.F_en) * friction_sign(p, v_tau)  # cancels the measured friction
    FC_tau, FC_n = F_et, fc.U_F + m.F_en  # eq (25) plus the reaction feed forward

    qh1, qh2 = arm.jacobian_solve(p, tr, v_tau, m.F_dot / k_hat)
    jd1, jd2 = arm.jacobian_rate_times(p, tr, m.w1, m.w2, qh1, qh2)
    r1, r2 = arm.jacobian_solve(p, tr, beta_tau - jd1, beta_n - jd2)  # J^-1 (beta - J' q_hat')
    return ControlTerms(fc, F_et, FC_tau, FC_n, r1, r2, qh1, qh2)


def torques(p: Params, tr: Trig, m: Measurement, c: ControlTerms) -> Control:
    """``u = M_hat r + C_hat q_hat' + F_hat + G_hat + J^T F_C`` with the controller's arm."""
    a = arm.controller_model(p)
    r1, r2, qh1, qh2, FC_tau, FC_n = c.r1, c.r2, c.qh1, c.qh2, c.FC_tau, c.FC_n
    j11, j12, j21, j22 = arm.jacobian(p, tr)
    m11, m12, m22 = arm.mass_matrix(a, tr)
    cq1, cq2 = arm.coriolis_times(a, tr, m.w1, m.w2, qh1, qh2)
    fv1, fv2 = arm.viscous(a, m.w1, m.w2)
    g1, g2 = arm.gravity(a, tr)
    t1 = m11 * r1 + m12 * r2 + cq1 + fv1 + g1  # the model-based torques, J^T (A beta + H v_hat + B)
    t2 = m12 * r1 + m22 * r2 + cq2 + fv2 + g2
    inv_det = 1.0 / arm.jacobian_det(p, tr)
    um1 = (j22 * t1 - j21 * t2) * inv_det  # J^-T
    um2 = (-j12 * t1 + j11 * t2) * inv_det
    u1 = t1 + j11 * FC_tau + j21 * FC_n
    u2 = t2 + j12 * FC_tau + j22 * FC_n
    return Control(u1, u2, c.fc.U_n, c.fc.U_v, c.fc.U_F, um1, um2, c.F_et)


def arm_acceleration(p: Params, tr: Trig, w1, w2, u1, u2, lam_tau, lam_n):
    """Eq (1) solved for ``q''`` [rad/s^2] with the plant's arm (``plant_arm``, payload included):
    ``M q'' = u - C q' - F - G + J^T lambda``."""
    a = arm.plant(p)
    j11, j12, j21, j22 = arm.jacobian(p, tr)
    cw1, cw2 = arm.coriolis_times(a, tr, w1, w2, w1, w2)
    fv1, fv2 = arm.viscous(a, w1, w2)
    g1, g2 = arm.gravity(a, tr)
    b1 = u1 - cw1 - fv1 - g1 + j11 * lam_tau + j21 * lam_n
    b2 = u2 - cw2 - fv2 - g2 + j12 * lam_tau + j22 * lam_n
    return arm.mass_solve(a, tr, b1, b2)


def continuous_acceleration(p: Params, tr: Trig, w1, w2, c: ControlTerms, lam_tau, lam_n):
    r"""``q''`` of eq (1) under ``torques`` evaluated at the same instant, in one expression:
    ``q'' = r + M^-1 [(M_hat - M) r + C_hat q_hat' - C q' + (F_hat - F) + (G_hat - G) + J^T (F_C + lambda)]``
    (the same as ``arm_acceleration(torques(...))``; without mismatch the differences vanish and
    this is eq (31) joint-wise, with fewer operations per step)."""
    a, ah = arm.plant(p), arm.controller_model(p)
    j11, j12, j21, j22 = arm.jacobian(p, tr)
    f_tau, f_n = c.FC_tau + lam_tau, c.FC_n + lam_n
    e1, e2 = arm.model_error_torques(a, ah, tr, w1, w2, c.r1, c.r2, c.qh1, c.qh2)
    b1 = e1 + j11 * f_tau + j21 * f_n
    b2 = e2 + j12 * f_tau + j22 * f_n
    m1, m2 = arm.mass_solve(a, tr, b1, b2)
    return c.r1 + m1, c.r2 + m2


def contact_at(p: Params, tr: Trig, w1, w2):
    """The tool and the surface under it: ``(c_tau, c_n, v_tau, v_n, s, F_en, lam_tau, lam_n)``
    (eqs 3, 57, 72, 74) for the configuration ``tr`` and joint rates ``w``."""
    c_tau, c_n = arm.tool_position(p, tr)
    j11, j12, j21, j22 = arm.jacobian(p, tr)
    v_tau, v_n = j11 * w1 + j12 * w2, j21 * w1 + j22 * w2
    s = surface(p, c_tau)
    F_en, _ = contact(p, c_n - s)
    return c_tau, c_n, v_tau, v_n, s, F_en, friction_force(p, F_en, v_tau), -F_en


def force_filter_ddot(p: Params, F_en, F_f, F_f_dot):
    """The second-order state-variable filter's ``F_f''`` [N/s^2], the estimate of ``F_en''``."""
    return p.w_f**2 * (F_en - F_f) - 2.0 * p.zeta_f * p.w_f * F_f_dot


def plant_signals(p: Params, t, tr, x, ctl: Control, phys) -> dict:
    """The signals of ``Rollout`` from the true plant (``phys = contact_at(...)``) and the
    controller's output ``ctl``. ``xi`` is the controller's variable, ``c_n - F_d / k_e_hat``."""
    c_tau, c_n, v_tau, v_n, s, F_en, _, _ = phys
    F_d, F_d_dot, _ = desired_force(p, t)
    k_hat = k_e_hat(p)
    return dict(
        c_tau=c_tau, c_n=c_n, F_en=F_en, F_err=F_d - F_en, xi=c_n - F_d / k_hat, xi_dot=v_n - F_d_dot / k_hat,
        U_n=ctl.U_n, U_v=ctl.U_v, U_F=ctl.U_F, in_contact=(c_n - s) < 0, surface=s,
        q=jnp.stack([x.q1, x.q2]), q_dot=jnp.stack([x.w1, x.w2]),
        u_m=jnp.stack([ctl.um1, ctl.um2]), F_et=ctl.F_et, u=jnp.stack([ctl.u1, ctl.u2]),
    )


def full(p: Params, t, x: FullState, trig=arm.kinematics_isolated):
    r"""Full nonlinear closed loop in joint space, continuous control.

    The controller (``control_law``) reads the exact ``q``, ``q'`` and normal force; it
    estimates ``F_en'`` and ``F_en''`` with the filter states (``F_en' ~ F_f'``,
    ``F_en'' ~ F_f''``). The plant (``arm_acceleration``) is eq (1) with
    ``lambda = [-mu |F_en| sign(c_tau'), -F_en]`` (eq 74, friction opposing motion).
    Without mismatch the model-based terms cancel and this is eq (31). The acceleration is
    written as one expression (``continuous_acceleration``), equal to the plant under the
    torques; the sampled controller (``cfc_jax._board``) applies the torques themselves.

    ``trig(q1, q2, t) -> Trig`` evaluates the trigonometry (default: ``cfc_jax.sincos``
    behind conditionals, ``cfc_jax._arm.trig_isolated``); the tests pass one built on
    ``jnp.sin``/``jnp.cos`` to check that whole rollouts agree to round-off.
    """
    # named, so that a checkpoint around an evaluation can keep these six values for the
    # backward pass and recompute only the arithmetic after them (``REMAT_POLICY``)
    tr = Trig(*(checkpoint_name(v, "trig") for v in trig(x.q1, x.q2, t)))
    phys = contact_at(p, tr, x.w1, x.w2)
    F_en, lam_tau, lam_n = phys[5], phys[6], phys[7]
    F_ddot = force_filter_ddot(p, F_en, x.F_f, x.F_f_dot)
    m = Measurement(x.q1, x.q2, x.w1, x.w2, F_en, x.F_f_dot, F_ddot)
    terms = control_terms(p, t, m, tr)
    dw1, dw2 = continuous_acceleration(p, tr, x.w1, x.w2, terms, lam_tau, lam_n)
    dx = FullState(x.w1, x.w2, dw1, dw2, x.F_f_dot, F_ddot)
    return dx, plant_signals(p, t, tr, x, torques(p, tr, m, terms), phys)


def full_trig(p: Params, t, x: FullState) -> Trig:
    """The trigonometry ``full`` evaluates at ``(t, x)`` (``PARTS``)."""
    return arm.kinematics_isolated(x.q1, x.q2, t)


def full_given_trig(p: Params, t, x: FullState, tr: Trig):
    """``full(p, t, x)[0]`` from its trigonometry ``tr = full_trig(p, t, x)``, computed before;
    the same values and derivatives (``trig_given``)."""
    return full(p, t, x, trig=lambda q1, q2, _: arm.kinematics_given(q1, q2, tr))[0]


MODEL_NAMES = ("reduced", "full")
MODELS = {"reduced": reduced, "full": full}
# The signals from a state and its derivative, where a model has them apart (``reduced_signals``).
SIGNALS = {"reduced": reduced_signals}
# A model's derivative in two parts, ``(pre(p, t, x) -> aux, post(p, t, x, aux) -> x')``, for
# ``rk4_adjoint``: each stage's transpose takes ``aux`` from the stage's recomputation instead
# of evaluating it again (the full model's trigonometry: the transposed stage 1323 -> 1063
# operations; reverse mode 1.01-1.02x faster, ``benchmarks/gradients.py``).
PARTS = {"full": (full_trig, full_given_trig)}
# What reverse mode keeps of each right-hand side evaluation (``jax.checkpoint`` policies;
# None: no checkpoint around it). The full model keeps its trigonometry and recomputes the
# rest when it transposes a stage: the stage scan then stacks six residuals per stage
# instead of ~80 (full model, B 256, 2000 steps, f64: reverse mode 0.58 -> 0.47 s against a
# 0.08 s rollout, ``benchmarks/gradients.py``). The reduced model's evaluation is cheap as it is.
REMAT_POLICY = {"reduced": None, "full": jax.checkpoint_policies.save_only_these_names("trig")}
# With paired stages (``rk4(..., pair_stages=True)``, whose stage input's cotangent is computed
# once) the transpose recomputes the trigonometry anyway, and keeping nothing is 1.04x faster
# in reverse mode (``benchmarks/gradients.py``); without pairing, keeping it is 1.07x faster.
PAIRED_REMAT_POLICY = {"reduced": None, "full": jax.checkpoint_policies.nothing_saveable}
# Whether RK4 runs its stages as a scan (the right-hand side compiled once; see ``rk4``):
# measured faster to compile and to run for the full model, slower to run for the reduced one.
SCAN_STAGES = {"reduced": False, "full": True}


@takes_params
def initial_state(p: Params, model: str):
    """The start of section 5: the tool on the desired path at ``c_n = 0`` (the nominal
    surface; touching it with zero force where the real surface is nominal), moving
    with ``c_tau_d'(0)``; the force filter at the measured force."""
    check_choice("model", model, MODEL_NAMES)
    pos_d, vel_d, _ = desired_tangential(p, jnp.zeros_like(p.c0))
    c_n = jnp.zeros_like(pos_d)
    if model == "reduced":
        return ReducedState(pos_d, vel_d, c_n)
    check_point(p, pos_d, c_n, "initial_state")
    q1, q2 = arm.inverse_kinematics(p, pos_d, c_n)
    tr = arm.kinematics(q1, q2)
    w1, w2 = arm.jacobian_solve(p, tr, vel_d, 0.0 * vel_d)
    F_en, _ = contact(p, c_n - surface(p, pos_d))
    return FullState(q1, q2, w1, w2, F_en, jnp.zeros_like(F_en))
