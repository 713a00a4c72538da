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

Contact holds where ``c_n < s``, i.e. ``xi < xi_b = h - xi_0``. Both regimes'
fixed points lie on the same side of ``xi_b``: their distances to it share the
numerator ``N = xi_0 (k_FP k_e + k_k) - k_k h``, and on the boundary both vector
fields have the sign of ``N``. So contact persists iff ``N <= 0`` (for a press,
``|F_end| >= k_e |h| k_k / (k_FP k_e + k_k)``), and a response switches regime at
most once.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from ._params import Params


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


def _regimes(p: Params, h):
    K = p.k_FP * p.k_e + p.k_k
    contact = (K, p.k_FP * p.k_e * h, p.k_FV * p.k_e + p.k_c)
    free = (p.k_k, p.k_FP * p.F_end, p.k_c)
    return contact, free


def contact_margin(p: Params, h=None):
    """``N = xi_0 (k_FP k_e + k_k) - k_k h`` [m N/m]: contact persists in the defect iff ``N <= 0``."""
    h = p.h if h is None else h
    return p.F_end / p.k_e * (p.k_FP * p.k_e + p.k_k) - p.k_k * h


def steady_state(p: Params, h=None) -> SteadyState:
    """Closed-form steady state in a defect of depth ``h`` (default ``p.h``), for any ``k_FP``.

    Off contact with ``k_k = 0`` there is no steady state (``xi`` drifts at
    ``k_FP F_end / k_c``): ``xi`` and ``tau`` are returned infinite.
    """
    h = p.h if h is None else h
    (aC, bC, cC), (aN, bN, cN) = _regimes(p, h)
    in_contact = contact_margin(p, h) <= 0
    xi_C = bC / aC
    safe_aN = jnp.where(aN > 0, aN, 1.0)
    xi_N = jnp.where(aN > 0, bN / safe_aN, jnp.sign(bN) * jnp.inf)
    tau_N = jnp.where(aN > 0, cN / safe_aN, jnp.inf)
    xi = jnp.where(in_contact, xi_C, xi_N)
    xi0 = p.F_end / p.k_e
    F_en = jnp.where(in_contact, p.k_e * (xi_C + xi0 - h), 0.0 * xi_C)
    return SteadyState(
        xi=xi,
        F_err=p.F_end - F_en,
        F_en=F_en,
        c_n=xi + xi0,
        tau=jnp.where(in_contact, cC / aC, tau_N),
        in_contact=in_contact,
    )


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
    xi0 = p.F_end / p.k_e
    xi_b = h - xi0
    regC, regN = _regimes(p, h)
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
      t: times [s], any shape.
    """
    h = p.h if h is None else h
    xi0 = p.F_end / p.k_e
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
    return ClosedForm(
        t=t + 0.0 * xi, xi=xi, xi_dot=xi_dot, F_en=F_en, F_err=p.F_end - F_en,
        c_n=xi + xi0, in_contact=in_contact, t_switch=t_sw,
    )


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
    xi0 = p.F_end / p.k_e
    alpha = p.k_FV * p.k_e / (p.k_FV * p.k_e + p.k_c)
    keeps = xi0 + (alpha - 1.0) * h <= 0
    ds = jnp.where(keeps, h, xi0 / (1.0 - alpha))
    return alpha * ds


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
    return jnp.maximum(rate0, jnp.where(crosses, rate_sw, 0.0))
