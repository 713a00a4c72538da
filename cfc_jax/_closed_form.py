r"""Closed forms of the reduced normal loop: cases 1-3 of section 4 (eqs 46-64).

Everything follows from eq (45) ``U_n = U_v`` with a constant defect ``h`` (nominal
surface ``c_n_nom = 0``, constant demand ``F_end``, ``xi_0 = F_end / k_e``). Each regime
is a first-order linear ODE ``c xi' + a xi = b``:

- in contact (cases 1 and 3, eq 59, valid for any ``k_FP``):
  ``a = k_FP k_e + k_k``, ``b = k_FP k_e h``, ``c = k_FV k_e + k_c``;
- off contact (case 2, eq 52): ``a = k_k``, ``b = k_FP F_end``, ``c = k_c``.

Steady values (the printed eqs 60-62 and 64 drop ``k_FP``; these hold for any):
``xi = k_FP k_e h / (k_FP k_e + k_k)``, ``F_err = k_e (h - xi) = k_e h k_k / (k_FP k_e + k_k)``,
``tau = (k_FV k_e + k_c) / (k_FP k_e + k_k)`` in contact; ``xi = k_FP F_end / k_k``,
``F_err = F_end``, ``tau = k_c / k_k`` off contact (eq 54 with ``k_FP``).

A controller whose stiffness estimate is wrong, ``k_e_hat = k_e (1 + k_e_error)``, uses
``xi_0 = F_end / k_e_hat`` in eqs (29)-(30) while the surface answers with the true ``k_e``;
then ``b = k_FP k_e h + k_FP F_end (1 - k_e / k_e_hat)`` in contact (off contact unchanged),
and ``F_err_ss = (k_e k_k h + k_k F_end (1 - k_e / k_e_hat)) / (k_FP k_e + k_k)``: a stiffness
overestimate makes the tool press less by ``k_k F_end (1 - k_e/k_e_hat) / (k_FP k_e + k_k)``
even on the nominal surface (docs/model_notes.md section 7). These are the slow dynamics;
whether the fast ones are stable is ``cfc_jax.modes``' question.

Contact holds where ``c_n < s``, i.e. ``xi < xi_b = h - xi_0``. Both regimes'
fixed points lie on the same side of ``xi_b``: their distances to it share the
numerator ``N = xi_0 (k_FP k_e + k_k) - k_k h``, and on the boundary both vector
fields have the sign of ``N``. So contact persists iff ``N <= 0`` (for a press,
``|F_end| >= k_e |h| k_k / (k_FP k_e + k_k)``), and a response switches regime at
most once.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ._arm import TWO_LINK as arm
from ._checks import InputError, check_choice, is_concrete, reals, seconds, whole_number
from ._environment import surface_and_slope
from ._params import Params, broadcasting, takes_params, xi_0
from ._stability import loop_stable, rest_stable
from ._trajectory import desired_tangential, still_from
from ._workspace import check_point, path_in_workspace

# The public forms are jit-compiled: called eagerly, each of their few dozen jnp operations
# was compiled and dispatched on its own (about 40 small compiles, ~1 s, at a first call with
# new shapes); under a caller's jit or vmap the inner jit is inlined.

# Units of the closed-form twins a sweep reports beside its metrics (``steady_state``, ``peak_rate``).
CLOSED_FORM_UNITS = {
    "xi_ss": "m",
    "F_err_ss": "N",
    "F_en_ss": "N",
    "tau": "s",
    "in_contact": "bool",
    "xi_dot_max": "m/s",
    "exact": "bool",
    "at_rest": "bool",
}


class SteadyState(NamedTuple):
    """Steady state of the reduced loop in a defect of depth ``h`` (arrays broadcast)."""

    xi: jnp.ndarray  # [m] eq (30) at t -> inf
    F_err: jnp.ndarray  # [N] F_end - F_en
    F_en: jnp.ndarray  # [N] normal force (0 off contact)
    c_n: jnp.ndarray  # [m] tool height
    tau: jnp.ndarray  # [s] time constant of the approach
    in_contact: jnp.ndarray  # bool


class ClosedForm(NamedTuple):
    """Time response of the reduced normal loop to a constant defect."""

    t: jnp.ndarray  # [s]
    xi: jnp.ndarray  # [m]
    xi_dot: jnp.ndarray  # [m/s]
    F_en: jnp.ndarray  # [N]
    F_err: jnp.ndarray  # [N]
    c_n: jnp.ndarray  # [m]
    in_contact: jnp.ndarray  # bool
    t_switch: jnp.ndarray  # [s] when contact is made or lost (inf: never)


def _mismatch(p: Params):
    # 1 - k_e / k_e_hat: 0 (exactly) when the controller knows the stiffness
    return p.k_e_error / (1.0 + p.k_e_error)


def regimes(p: Params, h, F_bias=0.0):
    """``((a, b, c) in contact, (a, b, c) off contact)``: the reduced normal loop ``c xi' + a xi = b``
    in each regime (eqs 53, 61), at a defect of depth ``h`` [m] with a residual force ``F_bias`` [N]."""
    K = p.k_FP * p.k_e + p.k_k
    contact = (K, p.k_FP * p.k_e * h + p.k_FP * p.F_end * _mismatch(p) + F_bias, p.k_FV * p.k_e + p.k_c)
    free = (p.k_k, p.k_FP * p.F_end + F_bias, p.k_c)
    return contact, free


@takes_params
@reals("h", "F_bias", finite=True)
@broadcasting("h", "F_bias")
@jax.jit
def contact_margin(p: Params, h=None, F_bias=0.0):
    """``N = xi_0 (k_FP k_e + k_k) - k_k h + k_FP F_end (1 - k_e / k_e_hat) + F_bias`` [N]: contact
    persists in the defect iff ``N <= 0`` (``xi_0 = F_end / k_e_hat``; the last two terms are
    the mismatch's, see ``steady_state``)."""
    h = p.h if h is None else h
    return xi_0(p) * (p.k_FP * p.k_e + p.k_k) - p.k_k * h + p.k_FP * p.F_end * _mismatch(p) + F_bias


@takes_params
@reals("c_tau_d", "c_n", finite=True)
@broadcasting("c_tau_d", "c_n")
def rest_bias(p: Params, c_tau_d, c_n, iterations: int = 4):
    r"""``F_bias`` [N] of an arm model error for the tool held at rest at ``c_tau_d`` [m] (the
    desired position) and height ``c_n`` [m].

    At rest the controller's gravity ``G_hat`` (``arm_error``, no ``payload``) misses the
    plant's ``G`` by ``Delta G = G_hat - G``; in Cartesian terms ``g = J^-T Delta G``. The
    tangential PD loop answers ``g_tau`` with a position error, ``c_tau = c_tau_d +
    g_tau / (A_hat_11 k_P)`` (found by fixed-point iteration, since ``g`` depends on the
    configuration); through the controller's inertia ``A_hat`` its reference leaks into
    the normal row, and the normal loop settles at ``U_F = -F_bias`` with
    ``F_bias = g_n - (A_hat_12 / A_hat_11) g_tau`` (eq 31 with the residual). Zero without
    arm mismatch.
    """
    iterations = whole_number("iterations", iterations, minimum=0)
    if iterations > MAX_REST_ITERATIONS:
        raise InputError(f"iterations must be at most {MAX_REST_ITERATIONS} (the fixed point converges in about 4), "
                         f"got {iterations}.")
    check_point(p, c_tau_d, c_n, "rest_bias")
    return _rest_bias(p, c_tau_d, c_n, iterations)[0]


MAX_REST_ITERATIONS = 1000


@functools.partial(jax.jit, static_argnames="iterations")
def _rest_bias(p: Params, c_tau_d, c_n, iterations: int):
    """``(F_bias, c_tau)``: ``rest_bias`` and the tangential position [m] the tool rests at."""

    def residual(c_tau):
        q1, q2 = arm.inverse_kinematics(p, c_tau, c_n)
        tr = arm.kinematics(q1, q2)
        gh1, gh2 = arm.gravity(arm.controller_model(p), tr)
        g1, g2 = arm.gravity(arm.plant(p), tr)
        j11, j12, j21, j22 = arm.jacobian(p, tr)
        d1, d2 = gh1 - g1, gh2 - g2
        inv_det = 1.0 / arm.jacobian_det(p, tr)
        g_tau, g_n = (j22 * d1 - j21 * d2) * inv_det, (-j12 * d1 + j11 * d2) * inv_det
        a11, a12, _ = arm.cartesian_inertia(arm.controller_model(p), tr)
        return c_tau_d + g_tau / (a11 * p.k_P), g_n - a12 / a11 * g_tau

    # (a loop, not unrolled: its program does not grow with the iterations)
    c_tau = c_tau_d + 0.0 * c_n
    if iterations:  # (the first pass gives the carry the parameters' batch shape)
        c_tau = jax.lax.fori_loop(1, iterations, lambda _, c: residual(c)[0], residual(c_tau)[0])
    c_tau, F_bias = residual(c_tau)
    return F_bias, c_tau


@takes_params
@reals("h", "F_bias", finite=True)
@broadcasting("h", "F_bias")
@jax.jit
def steady_state(p: Params, h=None, F_bias=0.0) -> SteadyState:
    """Closed-form steady state in a defect of depth ``h`` (default ``p.h``), for any ``k_FP``,
    with the controller's stiffness estimate ``k_e_hat`` (``k_e_error``) and a constant
    residual force ``F_bias`` [N] of its arm model (``U_F = -F_bias`` at rest; ``rest_bias``).

    In contact ``(k_FP k_e + k_k) xi = k_FP k_e h + k_FP F_end (1 - k_e / k_e_hat) + F_bias``,
    off contact ``k_k xi = k_FP F_end + F_bias``. Off contact with ``k_k = 0`` there is no
    steady state (``xi`` drifts at ``k_FP F_end / k_c``): ``xi`` and ``tau`` are returned infinite.
    """
    h = p.h if h is None else h
    (aC, bC, cC), (aN, bN, cN) = regimes(p, h, F_bias)
    in_contact = contact_margin(p, h, F_bias) <= 0
    xi_C = bC / aC
    safe_aN = jnp.where(aN > 0, aN, 1.0)
    xi_N = jnp.where(aN > 0, bN / safe_aN, jnp.sign(bN) * jnp.inf)
    tau_N = jnp.where(aN > 0, cN / safe_aN, jnp.inf)
    xi = jnp.where(in_contact, xi_C, xi_N)
    xi0 = xi_0(p)
    F_en = jnp.where(in_contact, p.k_e * (xi_C + xi0 - h), 0.0 * xi_C)
    xi, F_en = _nan_where_nan(xi, h, F_bias), _nan_where_nan(F_en, h, F_bias)
    return SteadyState(
        xi=xi,
        F_err=p.F_end - F_en,
        F_en=F_en,
        c_n=xi + xi0,
        tau=jnp.where(in_contact, cC / aC, tau_N),
        in_contact=in_contact,
    )


def _nan_where_nan(value, *inputs):
    """``value``, NaN where an input is NaN (traced: a concrete NaN is refused): a branch
    picked by a comparison with NaN (false) gave a finite, plausible value."""
    bad = functools.reduce(jnp.logical_or, [jnp.isnan(v) for v in inputs if v is not None], False)
    return jnp.where(bad, jnp.nan, value)


def _expm1_ratio(x):
    # (1 - exp(-x)) / x, equal to 1 at x = 0
    small = jnp.abs(x) < 1e-8
    xs = jnp.where(small, 1.0, x)
    return jnp.where(small, 1.0 - 0.5 * x, -jnp.expm1(-xs) / xs)


def _log1p_ratio(x):
    # -log(1 - x) / x, equal to 1 at x = 0
    small = jnp.abs(x) < 1e-8
    xs = jnp.where(small, 0.5, x)
    return jnp.where(small, 1.0 + 0.5 * x, -jnp.log1p(-xs) / xs)


def _linear_response(abc, xi_init, t):
    # solution of c xi' + a xi = b from xi_init, also for a = 0 (linear drift)
    a, b, c = abc
    return xi_init + (b - a * xi_init) * (t / c) * _expm1_ratio(a * t / c)


def _response(p: Params, h, xi_init):
    # regime at the start, the regimes before/after the (single) switch, and its time
    xi0 = xi_0(p)
    xi_b = h - xi0
    regC, regN = regimes(p, h)
    d0 = xi_init - xi_b
    start_in = jnp.where(d0 == 0, contact_margin(p, h) < 0, d0 < 0)

    def pick(c, x, y):
        return tuple(jnp.where(c, xa, ya) for xa, ya in zip(x, y))

    r0 = pick(start_in, regC, regN)
    r1 = pick(start_in, regN, regC)
    a0, b0, c0 = r0
    rate0 = b0 - a0 * xi_init
    safe_rate = jnp.where(rate0 == 0, 1.0, rate0)
    r = jnp.where(rate0 == 0, -1.0, (xi_b - xi_init) / safe_rate)  # (c0-scaled) distance to the boundary
    crosses = (r > 0) & (a0 * r < 1)
    t_sw = jnp.where(crosses, c0 * r * _log1p_ratio(jnp.where(crosses, a0 * r, 0.0)), jnp.inf)
    return start_in, r0, r1, xi_b, t_sw, crosses


@takes_params
@reals("t", "h", "xi_init", finite=True)
@broadcasting("t", "h", "xi_init")
def closed_form(p: Params, t, h=None, xi_init=None) -> ClosedForm:
    r"""Time response of the reduced normal loop, cases 1-3 of section 4.

    The surface is ``h`` (default ``p.h``) for all time and the tool starts at
    ``xi(0) = xi_init`` (default ``-xi_0``: at ``c_n = 0`` with zero speed, as
    ``simulate`` starts). The regime (contact or not) is picked from the start and
    switched once if the response crosses the surface. Special cases:

    - case 1 (``h = 0``, ``k_k = k_c = 0``): eqs (49)-(50),
      ``F_en = F_end (1 - exp(-k_FP t / k_FV))``;
    - case 2 (off contact, ``xi_init = 0``): eqs (54)-(55) with ``k_FP``;
    - case 3 (in contact, ``xi_init = 0``): eq (61) with ``k_FP``.

    Args:
      p: parameters (arrays broadcast against ``t``).
      t: times [s] from the start (``>= 0``), any shape; a traced ``t < 0`` gives NaN.
    """
    if is_concrete(t) and np.any(np.asarray(t) < 0):
        raise InputError(f"t must be >= 0 (seconds from the start), got a minimum of {float(np.min(t)):g} s.")
    return _closed_form(p, t, h, xi_init)


@jax.jit
def _closed_form(p: Params, t, h, xi_init) -> ClosedForm:
    h = p.h if h is None else h
    xi0 = xi_0(p)
    xi_i = -xi0 if xi_init is None else xi_init
    start_in, r0, r1, xi_b, t_sw, crosses = _response(p, h, xi_i)
    before = t < t_sw
    xi = jnp.where(
        before,
        _linear_response(r0, xi_i, t),
        _linear_response(r1, xi_b, jnp.where(before, 0.0, t - jnp.where(crosses, t_sw, 0.0))),
    )
    a, b, c = tuple(jnp.where(before, x, y) for x, y in zip(r0, r1))
    xi_dot = (b - a * xi) / c
    F_en = p.k_e * jnp.minimum(xi + xi0 - h, 0.0)
    in_contact = jnp.where(before, start_in, ~start_in)
    # before the start (a traced t < 0, refused where t is concrete) there is no response
    xi, xi_dot, F_en = (jnp.where(t >= 0, v, jnp.nan) for v in (xi, xi_dot, F_en))
    return ClosedForm(
        t=t + 0.0 * xi, xi=xi, xi_dot=xi_dot, F_en=F_en, F_err=p.F_end - F_en,
        c_n=xi + xi0, in_contact=in_contact & (t >= 0), t_switch=t_sw,
    )


@takes_params
@reals("h", finite=True)
@broadcasting("h")
@jax.jit
def edge_jump(p: Params, h=None):
    r"""``xi`` just after a sharp step of the surface by ``h`` [m], met in the flat steady
    state (``xi = 0``, pressing).

    In contact, eq (45) solved for ``c_n'`` (``cfc_jax._closed_loop.reduced_normal_rate``)
    carries the surface rate through with the factor
    ``alpha = k_FV k_e / (k_FV k_e + k_c)``: the derivative term ``k_FV F_err'`` of eq (27)
    answers a step of the surface with a step of the tool, ``alpha`` times as large. Eq
    (61) starts from ``xi(0) = 0`` and so leaves this out. The tool follows until the
    step ends or the surface leaves it (``xi_0 + (alpha - 1) s = 0``)."""
    h = p.h if h is None else h
    # the flat steady state: xi = 0, or the mismatch's offset (xi is the controller's)
    xi_flat = p.k_FP * p.F_end * _mismatch(p) / (p.k_FP * p.k_e + p.k_k)
    d_flat = xi_flat + xi_0(p)  # penetration there, c_n - s [m]
    alpha = p.k_FV * p.k_e / (p.k_FV * p.k_e + p.k_c)
    keeps = d_flat + (alpha - 1.0) * h <= 0
    ds = jnp.where(keeps, h, d_flat / (1.0 - alpha))
    return _nan_where_nan(xi_flat + alpha * ds, h)


@takes_params
@reals("h", "xi_init", finite=True)
@broadcasting("h", "xi_init")
@jax.jit
def peak_rate(p: Params, h=None, xi_init=None):
    """Largest ``|xi'|`` [m/s] after a sharp defect edge of depth ``h``, starting from
    ``xi_init`` (default ``edge_jump(p, h)``). The rate decays within each regime, so the
    peak is at the start or just after the switch of regime, where it is ``N / c`` of
    the new regime (eq 55's ``k_FP F_end / k_c`` for a deep cavity)."""
    h = p.h if h is None else h
    xi_init = edge_jump(p, h) if xi_init is None else xi_init
    start_in, (a0, b0, c0), (_, _, c1), _, _, crosses = _response(p, h, xi_init)
    rate0 = jnp.abs(b0 - a0 * xi_init) / c0
    rate_sw = jnp.abs(contact_margin(p, h)) / c1
    return _nan_where_nan(jnp.maximum(rate0, jnp.where(crosses, rate_sw, 0.0)), h, xi_init)


# The sweep measures the peak rate in the defect window, which opens 5 edge widths past the
# edge (``in_defect``); the rate of a first-order regime has decayed by ``exp(-delay / tau)``
# there, and a smooth edge crossed in a time comparable to ``tau`` drives a slower rise than a
# step. Both stay below ~2 % where the path takes at most this share of the response's fastest
# time constant from the edge's middle to the window (tests/test_sweep.py: 0.7 % agrees to 3 %).
EDGE_SHARPNESS = 0.01
_BISECTIONS = 64  # halvings of [0, t]: the path's time at a position to 2^-64 of the run


def _path_time(p: Params, x, t_hi):
    """The time [s] in ``[0, t_hi]`` at which the desired path (eq 77), moving forward, reaches
    ``x`` [m] (bisection; ``t_hi`` where it never does)."""
    def halve(_, lo_hi):
        lo, hi = lo_hi
        mid = 0.5 * (lo + hi)
        below = desired_tangential(p, mid)[0] < x
        return jnp.where(below, mid, lo), jnp.where(below, hi, mid)

    lo, hi = jnp.broadcast_arrays(jnp.zeros_like(t_hi + x), t_hi + 0.0 * x)
    return jax.lax.fori_loop(0, _BISECTIONS, halve, (lo, hi))[1]


@takes_params
@reals("t_final", finite=True)
@broadcasting("t_final")
@jax.jit
def sharp_edge(p: Params, t_final=10.0):
    """Whether ``peak_rate`` is the peak rate a run of ``t_final`` [s] shows in the defect
    (``in_defect``): the path starts before the edge, moves forward, is past the window's
    opening (``x_defect + 5 w_edge``) before ``t_final``, and takes at most ``EDGE_SHARPNESS``
    of the response's fastest time constant (``c / a`` of each regime it passes through) from
    the edge's middle to that opening. Where it takes longer, the rate measured there has
    decayed from the peak of a sharp step (the article's paper values: by orders of magnitude)."""
    x_mid, x_open = p.x_defect, p.x_defect + 5.0 * p.w_edge
    t_end = jnp.minimum(t_final, still_from(p))
    forward = (p.v_max > 0) & (p.t_c1 <= p.t_c2) & (p.t_c4 <= p.t_c3) & (p.c0 < p.x_defect - 5.0 * p.w_edge)
    reached = desired_tangential(p, t_end)[0] > x_open
    delay = _path_time(p, x_open, t_end) - _path_time(p, x_mid, t_end)
    _, (a0, _, c0), (a1, _, c1), _, _, crosses = _response(p, p.h, edge_jump(p, p.h))
    tau = jnp.minimum(c0 / a0, jnp.where(crosses, c1 / a1, jnp.inf))
    return forward & reached & (delay <= EDGE_SHARPNESS * tau)


# A run ends at rest only where the surface under the tool is still: its rate times the loop's
# time constant (the lag of a first-order loop behind a ramp) must stay below this share of
# the end's defect depth or press depth ``|xi_0|``, whichever is larger.
AT_REST_RTOL = 1e-4


class Twin(NamedTuple):
    """The closed form of what a run ends in (``twin``): its steady state, and whether the run
    can end at rest at all (arrays broadcast)."""

    steady: SteadyState
    h_end: jnp.ndarray  # [m] the surface under the tool at the end
    F_bias: jnp.ndarray  # [N] the arm model error's residual force there (full model)
    stable: jnp.ndarray  # bool: the loop is linearly stable over the run (``loop_stable``), in the arm's reach
    at_rest: jnp.ndarray  # bool: a finite, stable steady state, the surface under the tool still at the end
    exact: jnp.ndarray  # bool: exact contact (eps_contact = 0), the contact law of the closed forms

    @property
    def holds(self):
        """Where the twin is a comparison for the run: ``at_rest & exact``."""
        return self.at_rest & self.exact


@takes_params
def twin(p: Params, model: str = "reduced", t_final: float = 10.0) -> Twin:
    r"""The closed-form steady state of what ``simulate(p, model, t_final)`` ends in.

    Every field that moves the end's steady state is in it: the surface under the tool at
    the end, ``h_end = s(c_tau_d(t_final))`` (the profile, ``x_defect``, ``L_defect``, the
    trajectory; the run may end before the defect or past a finite cavity), the stiffness
    estimate (``k_e_error``), and in the full model the arm model error (``arm_error``,
    ``payload``) as the residual force ``F_bias = rest_bias(p, c_tau_d, c_n)`` at rest (the
    reduced model has no arm). ``at_rest`` is false where the surface still moves under the
    tool at the end (a waviness or a ramp passed over at speed) or where the loop has no
    finite steady state (``k_k = 0`` off contact), and where the loop is linearly unstable
    somewhere along the run (``stable``, ``loop_stable``: in the full model a stiffness
    underestimate against a wide force filter) or, with an arm model error, where the whole
    full loop is unstable at rest at the start or the end (``rest_stable``: its tangential loop
    against the inertia and gravity errors): there the run has no steady state. ``exact``
    is false with smooth contact (``eps_contact > 0``), whose force law the closed forms do not
    take. Where either is false (``holds``) the twin is no comparison. A noise-free board leaves the fixed point where it
    is (every held and filtered signal is constant there); noise does not, and the twin is
    then the noise-free loop's.
    """
    check_choice("model", model, ("reduced", "full"))
    t_final = seconds("t_final", t_final)
    with jax.ensure_compile_time_eval():
        if all(is_concrete(v) and np.ndim(v) == 0 for v in (p.t_c1, p.t_c2, p.t_c3, p.t_c4, p.w_tau)):
            # where the path is still, also under a caller's jit (where t_final is traced once
            # it is an array): its four softplus terms do not cancel at a huge t_final
            t_final = min(t_final, float(still_from(p)))
    # the whole loop's linearization at rest only where an arm model error can unsettle it
    # (without one the tangential loop is the exact PD loop of eq 30, stable for k_P, k_V > 0);
    # it costs 2.6 s of compile time (full model, jax 0.10.2)
    mismatched = model == "full" and not all(is_concrete(v) and not np.any(np.asarray(v))
                                             for v in (p.arm_error, p.payload))
    return _twin(p, jnp.asarray(t_final, jnp.result_type(float)), model=model, mismatched=mismatched)


# one compiled program per model and shapes (eagerly, its few hundred operations were each
# compiled and dispatched on their own: 2-5 s at the first call with new shapes)
@functools.partial(jax.jit, static_argnames=("model", "mismatched"))
def _twin(p: Params, t_final, model: str, mismatched: bool = False) -> Twin:
    x_end, v_end, _ = desired_tangential(p, t_final)
    h_end, slope = surface_and_slope(p, x_end)
    ss = steady_state(p, h_end)
    F_bias = jnp.zeros_like(ss.xi)
    if model == "full":
        # exactly 0 without an arm model error (rest_bias computes it to round-off, ~1e-17 N)
        F_bias = jnp.where((p.arm_error != 0) | (p.payload != 0), rest_bias(p, x_end, ss.c_n), 0.0)
        ss = steady_state(p, h_end, F_bias)
    # [m/s] the surface under the tool, its largest rate over the last 10 % of the run (at the
    # end alone a trough or crest of a waviness, passed at speed, has a zero rate)
    def surface_rate(t):
        x, v, _ = desired_tangential(p, t)
        return surface_and_slope(p, x)[1] * v

    ts = jnp.linspace(0.9 * t_final, t_final, 33)
    rate = jnp.max(jnp.abs(jax.vmap(surface_rate)(ts)), axis=0)
    lag = jnp.where(rate == 0, 0.0, jnp.abs(rate) * jnp.where(jnp.isfinite(ss.tau), ss.tau, jnp.inf))
    stable = loop_stable(p, model, t_final, ss.in_contact)
    if model == "full":  # (an arm that cannot follow the path has no rest to come to)
        stable = stable & path_in_workspace(p, t_final)
    if mismatched:
        # the whole loop (tangential loop, arm errors) where the tool rests: at the end, and
        # at the start, where it rests until the path starts
        x0 = desired_tangential(p, jnp.zeros_like(t_final))[0]
        for x in (x_end, x0):
            h_x = surface_and_slope(p, x)[0]
            F_bias_x, c_tau = _rest_bias(p, x, steady_state(p, h_x).c_n, 4)
            s = steady_state(p, h_x, F_bias_x)
            stable = stable & rest_stable(p, t_final, c_tau, s.c_n, s.F_en)
    at_rest = (lag <= AT_REST_RTOL * jnp.maximum(jnp.abs(h_end), jnp.abs(xi_0(p)))) & jnp.isfinite(ss.xi) & stable
    return Twin(ss, h_end, F_bias, stable, at_rest, p.eps_contact == 0)
