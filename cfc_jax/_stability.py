r"""Step-size limits from the closed loop's linearization (docs/model_notes.md section 5).

The modes of the closed loop, for a given set of gains:

- tangential (eq 39): roots of ``s^2 + k_V s + k_P``;
- reduced, normal: ``-(k_FP k_e + k_k) / (k_FV k_e + k_c)`` in contact (eq 59),
  ``-k_k / k_c`` off it (eq 53);
- full, normal, in contact on a flat surface, with the normal effective inertia
  ``m`` and the force filter ``G = w^2 / (s^2 + 2 zeta w s + w^2)``:
  ``m s^2 (1 - G) + k_FV k_e s G + k_c s + k_FP k_e + k_k = 0``, i.e. the quartic
  ``m s^4 + (2 zeta w m + k_c) s^3 + (K + 2 zeta w k_c) s^2
  + ((k_FV k_e + k_c) w^2 + 2 zeta w K) s + K w^2`` with ``K = k_FP k_e + k_k``;
  off contact ``m s^2 + k_c s + k_k`` and the filter's own two poles.
  ``m`` varies along the path; it is sampled there.
- with a stiffness estimate ``k_e_hat = k_e (1 + e)`` the controller's ``beta_n =
  F_f'' / k_e_hat`` no longer cancels the inertia: ``m s^2 (1 - r G) + ...`` with
  ``r = k_e / k_e_hat``, which adds ``m w^2 (1 - r)`` to the quartic's ``s^2``
  coefficient (``w^2 (m - r m_hat)`` when the controller's inertia ``m_hat`` is wrong too:
  ``arm_error``, ``payload``). An underestimate (``e < 0``) makes it smaller and, past
  ``m w^2 e / (1 + e) < -(K + 2 zeta w k_c)``, negative: unstable, the sooner the wider
  the filter. The reduced model is the limit ``w -> inf`` (exact ``F_en''``): there the
  fast mode ``m (1 - r) s + (k_FV k_e + k_c) = 0`` is unstable for any underestimate,
  and it is reported with the reduced model's modes (an overestimate's is stable and not
  part of the reduced model's equations: it does not bound the step).
- sampled control (``sampled=True``): the integration step sees only the plant between
  control instants (torques held): in contact the arm on the surface with its joints'
  viscous friction, ``m s^2 + b s + k_e = 0``; the stability of the sampled loop itself is the control
  period's, judged by running it (``diverged``).

A step ``dt`` is stable when ``|R(lambda dt)| <= 1`` for every mode, ``R`` being the
integrator's stability function. This is a linear estimate: the model is only
piecewise linear (contact) and the full model nonlinear, so ``simulate`` also flags
divergence at run time.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from ._arm import TWO_LINK as arm
from ._checks import InputError, check_choice, flag, seconds
from ._closed_loop import MODELS, FullState, full
from ._integrators import INTEGRATORS, amplification
from ._params import Params, check_one_set
from ._trajectory import desired_tangential
from ._workspace import check_workspace


@jax.jit
def _path_mass(p: Params, ts):
    # one compiled program (not a dozen eagerly dispatched ops, each compiled on first use)
    return _mass_at(p, desired_tangential(p, ts)[0])


def _mass_at(p: Params, x_path):
    """The plant's and the controller's normal inertia [kg] and the joints' normal viscous
    friction [kg/s] with the tool at path position ``x_path`` [m], pressed ``F_end / k_e``."""
    x_path, y = jnp.broadcast_arrays(x_path, p.F_end / p.k_e)  # (a swept k_e batches y alone)
    q1, q2 = arm.inverse_kinematics(p, x_path, y)
    tr = arm.kinematics(q1, q2)
    # the plant's (payload included) and the controller's normal inertia, and the normal
    # component of the joints' viscous friction, (J^-T diag(a4, a5) J^-1)_22 [kg/s]
    j11, j12, _, _ = arm.jacobian(p, tr)
    damping = (p.a4 * j12 * j12 + p.a5 * j11 * j11) / arm.jacobian_det(p, tr) ** 2
    return (arm.normal_effective_mass(arm.plant(p), tr), arm.normal_effective_mass(arm.controller_model(p), tr),
            damping)


def _hurwitz(c):
    """Whether every root of the real polynomial ``c`` (highest power first, degree 2 or 4, a
    positive leading coefficient) has a negative real part: the Routh-Hurwitz conditions,
    traceable (``jit``, ``vmap``) where ``np.roots`` is not."""
    positive = functools.reduce(jnp.logical_and, [jnp.asarray(v) > 0 for v in c])
    if len(c) == 3:
        return positive
    a4, a3, a2, a1, a0 = c
    d2 = a3 * a2 - a4 * a1
    return positive & (d2 > 0) & (a1 * d2 - a3 * a3 * a0 > 0)


PATH_SAMPLES = 33  # points of the path at which the arm's inertia is taken (``modes``, ``loop_stable``)


def _contact_quartic(k_FP, k_FV, k_k, k_c, k_e, w, z, m, m_hat, ratio) -> list:
    """The in-contact normal loop's characteristic quartic (highest power first) with the force
    filter, the plant's inertia ``m``, the controller's ``m_hat`` and ``ratio = k_e / k_e_hat``
    (the module's docstring); NumPy or traced values."""
    K = k_FP * k_e + k_k
    return [m, 2 * z * w * m + k_c, K + 2 * z * w * k_c + w**2 * (m - ratio * m_hat),
            (k_FV * k_e + k_c) * w**2 + 2 * z * w * K, K * w**2]


def loop_stable(p: Params, model: str, t_final, in_contact_end):
    """Whether the normal loop is linearly stable over a run of ``t_final`` [s]: in contact at
    ``PATH_SAMPLES`` points of the path (the tool presses from the start; the full model's
    quartic with the force filter, with the plant's and the controller's inertia there: a
    stiffness underestimate can be unstable where the arm is heavy and stable where it is
    light), and in the regime it ends in (``in_contact_end``; off contact
    ``m s^2 + k_c s + k_k``) at the end. The reduced model's modes are first order. Traceable,
    parameters broadcast; ``modes`` gives the roots of one set."""
    K, c = p.k_FP * p.k_e + p.k_k, p.k_FV * p.k_e + p.k_c
    if model == "reduced":
        return jnp.where(in_contact_end, (K > 0) & (c > 0), (p.k_k > 0) & (p.k_c > 0))
    w, z = p.w_f, p.zeta_f
    ratio = 1.0 / (1.0 + p.k_e_error)  # k_e / k_e_hat

    def in_contact(x):
        m, m_hat, _ = _mass_at(p, x)
        return _hurwitz(_contact_quartic(p.k_FP, p.k_FV, p.k_k, p.k_c, p.k_e, w, z, m, m_hat, ratio))

    def off_contact(x):
        return _hurwitz([_mass_at(p, x)[0], p.k_c, p.k_k])

    ts = jnp.linspace(0.0, t_final, PATH_SAMPLES)
    along = jax.vmap(lambda t: in_contact(desired_tangential(p, t)[0]))(ts).all(axis=0)
    x_end = desired_tangential(p, ts[-1])[0]
    end = jnp.where(in_contact_end, in_contact(x_end), off_contact(x_end))
    return _hurwitz([1.0, 2 * z * w, w**2]) & along & end


def _roots(coefficients) -> np.ndarray:
    """``np.roots``, refusing coefficients beyond double precision (a payload or a w_f of 1e300)."""
    c = np.asarray(coefficients, dtype=float)
    if not np.all(np.isfinite(c)):
        raise InputError(f"the linearized loop's coefficients overflow ({c.tolist()}): the parameters are beyond "
                         "what double precision can hold together.")
    return np.roots(c)


def _np(x):
    return np.asarray(x, dtype=float)


def modes(p: Params, model: str, t_final: float = 10.0, sampled: bool = False) -> list[tuple[complex, str]]:
    """Eigenvalues [1/s] of the linearized closed loop, each with a label (``sampled``: of
    the plant between control instants, which is what bounds the integration step).

    ``model``: one of ``MODELS``; ``p``: one concrete parameter set (NumPy computes the roots).
    The full model's path must stay in the arm's workspace (``check_workspace``): the arm's
    inertia along it decides its modes."""
    check_choice("model", model, MODELS)
    check_one_set(p, "modes", "call it once per set, or max_stable_dts for a sequence of sets", concrete=True)
    t_final = seconds("t_final", t_final)
    sampled = flag("sampled", sampled)
    with jax.ensure_compile_time_eval():  # values also under a caller's jit (parameters closed over)
        if model == "full":
            check_workspace(p, t_final)
        with np.errstate(over="ignore", invalid="ignore"):  # (an overflow is refused by _roots)
            return _modes(p, model, t_final, sampled)


def _modes(p: Params, model: str, t_final: float, sampled: bool) -> list[tuple[complex, str]]:
    k_P, k_V, k_e = _np(p.k_P), _np(p.k_V), _np(p.k_e)
    k_FP, k_FV, k_k, k_c = _np(p.k_FP), _np(p.k_FV), _np(p.k_k), _np(p.k_c)
    one_minus_r = _np(p.k_e_error) / (1.0 + _np(p.k_e_error))  # 1 - k_e / k_e_hat
    out: list[tuple[complex, str]] = []

    def ends(with_damping=False):
        # (plant, controller) normal inertia [kg] where the plant's is least and most
        m_n, m_hat, b = (np.asarray(v) for v in _path_mass(p, jnp.linspace(0.0, t_final, PATH_SAMPLES)))
        idx = (int(np.argmin(m_n)), int(np.argmax(m_n)))
        if with_damping:
            return [(float(m_n[i]), float(b[i])) for i in idx]
        return [(float(m_n[i]), float(m_hat[i])) for i in idx]

    if sampled:
        for m, b in ends(with_damping=True):
            for r in _roots([m, b, k_e]):
                out.append((complex(r), f"arm on the surface, torques held, m = {m:.3g} kg, joint friction {b:.3g} kg/s"))
        return out
    for r in _roots([1.0, k_V, k_P]):
        out.append((complex(r), "tangential error (eq 39)"))
    K = k_FP * k_e + k_k
    if model == "reduced":
        out.append((complex(-K / (k_FV * k_e + k_c)), "normal, in contact (eq 59)"))
        out.append((complex(-k_k / k_c), "normal, off contact (eq 53)"))
        if one_minus_r < 0:  # (an overestimate's fast mode is stable, and the reduced model has none)
            for m, _ in ends():
                out.append((complex(-(k_FV * k_e + k_c) / (m * one_minus_r)),
                            f"normal, in contact, fast: stiffness estimate k_e_error = {float(p.k_e_error):+.3g} "
                            f"with exact F_en'' (filter w_f -> inf), m = {m:.3g} kg"))
        return out
    w, z = _np(p.w_f), _np(p.zeta_f)
    ratio = 1.0 - one_minus_r  # k_e / k_e_hat
    for m, m_h in ends():
        for r in _roots(_contact_quartic(k_FP, k_FV, k_k, k_c, k_e, w, z, m, m_h, ratio)):
            out.append((complex(r), f"normal, in contact, force filter, m = {m:.3g} kg"))
        for r in _roots([m, k_c, k_k]):
            out.append((complex(r), f"normal, off contact, m = {m:.3g} kg"))
    for r in _roots([1.0, 2 * z * w, w**2]):
        out.append((complex(r), "force filter"))
    return out


def _limits(mode_lists, integrator: str):
    """``max_stable_dt``'s bisection for several mode lists at once: ``(dt_max, limiting)``,
    arrays ``(n,)`` of the largest stable steps [s] and of the index of each list's limiting
    mode.

    Why batched: a sweep checks the step on up to 64 combinations, and one bisection is 60
    rounds of NumPy calls on a few numbers (~3 ms, mostly call overhead): 64 in a row took
    0.21 s, most of a 4096-combination sweep's call. The lists are padded with zero modes,
    which any step keeps stable (``R(0) = 1``); each row takes the steps it took alone.
    """
    # An unstable loop diverges at any step size; bound the step by the stable modes.
    kept = [[i for i, m in enumerate(ms) if m[0].real <= 1e-9] or list(range(len(ms))) for ms in mode_lists]
    rows = [[ms[i][0] for i in k] for ms, k in zip(mode_lists, kept)]
    lams = np.zeros((len(rows), max(len(r) for r in rows)), complex)
    pad = np.ones(lams.shape, bool)
    for i, r in enumerate(rows):
        lams[i, : len(r)], pad[i, : len(r)] = r, False
    lo = np.zeros(len(rows))
    hi = 10.0 / np.maximum(np.abs(lams).max(axis=1), 1e-12)
    with np.errstate(invalid="ignore", over="ignore"):  # an infinite mode (a gain of 1e-320) bounds the step to 0
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            ok = np.all(np.abs(amplification(integrator, lams * mid[:, None])) <= 1.0 + 1e-12, axis=1)
            lo, hi = np.where(ok, mid, lo), np.where(ok, hi, mid)
        # the limiting mode: the one that goes unstable just above the bound (padding never is)
        z = np.abs(amplification(integrator, lams * (hi * 1.0001)[:, None]))
    z[pad] = -np.inf
    # back to each list's own index
    return lo, np.array([k[int(w)] for k, w in zip(kept, np.argmax(z, axis=1))])


def max_stable_dt(p: Params, model: str, integrator: str = "rk4", t_final: float = 10.0, sampled: bool = False):
    """Largest stable step [s] and the mode that limits it, ``(dt_max, (lambda, label))``.

    Needs concrete, unbatched parameters.
    """
    check_choice("integrator", integrator, tuple(INTEGRATORS))
    check_one_set(p, "max_stable_dt", "call it once per set, or max_stable_dts for a sequence of sets", concrete=True)
    ms = modes(p, model, t_final, sampled)
    (bound,), (worst,) = _limits([ms], integrator)
    return float(bound), ms[int(worst)]


def max_stable_dts(ps, model: str, integrator: str = "rk4", t_final: float = 10.0, sampled: bool = False):
    """``max_stable_dt``'s bounds [s] for a sequence of concrete, unbatched parameters, as one
    array ``(n,)``: the same numbers, found together."""
    check_choice("integrator", integrator, tuple(INTEGRATORS))
    if isinstance(ps, Params) or not hasattr(ps, "__iter__"):
        raise InputError(f"max_stable_dts takes a sequence of unbatched Params, got {type(ps).__name__} (for one set: "
                         "max_stable_dt).")
    ps = list(ps)
    for i, p in enumerate(ps):
        check_one_set(p, f"max_stable_dts (item {i})", "give one Params per set", concrete=True)
    ms = [modes(p, model, t_final, sampled) for p in ps]
    return _limits(ms, integrator)[0] if ms else np.zeros(0)


def rest_stable(p: Params, t, c_tau, c_n, F_en):
    """Whether the full closed loop (``_closed_loop.full``: arm, controller, force filter,
    contact) is linearly stable at rest with the tool at ``(c_tau, c_n)`` [m] pressing
    ``F_en`` [N]: every eigenvalue of its 6 x 6 Jacobian in the joint state (``jax.jacfwd``)
    has a negative real part. It holds what ``loop_stable``'s normal loop leaves out: the
    tangential loop, and an arm model error (``arm_error``, ``payload``), whose inertia and
    gravity errors can make it unstable (``k_P = 10`` with ``arm_error = 0.2``: a pair at
    ``+0.97 +- 3.3j`` 1/s, the run diverges at 0.87 s). ``t`` [s] enters only through the
    desired signals, which shift the rate, not its Jacobian. Traceable; parameters and
    points broadcast (a batch is vmapped); an unreachable point is not stable."""
    shape = np.broadcast_shapes(*(np.shape(v) for v in jax.tree_util.tree_leaves(p)),
                                *(np.shape(v) for v in (t, c_tau, c_n, F_en)))
    if shape != ():
        flat = [jnp.broadcast_to(v, shape).reshape(-1) for v in (t, c_tau, c_n, F_en)]
        ps = jax.tree_util.tree_map(lambda v: jnp.broadcast_to(v, shape).reshape(-1), p)
        return jax.vmap(rest_stable)(ps, *flat).reshape(shape)
    q1, q2 = arm.inverse_kinematics(p, c_tau, c_n)
    zero = jnp.zeros_like(q1)
    x0 = jnp.stack([q1, q2, zero, zero, F_en + zero, zero])

    def rate(v):
        return jnp.stack(full(p, t, FullState(*v))[0])

    eig = jnp.linalg.eigvals(jax.jacfwd(rate)(x0))
    return jnp.all(eig.real < 0)
