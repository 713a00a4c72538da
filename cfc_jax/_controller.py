r"""The combined force controller: eqs (22)-(30).

.. math::
    U = A(q)\beta + H(q, \dot q) E\dot\theta + B(q, \dot q) + F_C,\qquad
    F_C = [F_{et},\; U_F + \hat F_{en}]^T,\qquad U_F = U_n - U_v

    U_n = k_{FP}\tilde F_{en} + k_{FV}\dot{\tilde F}_{en},\qquad
    U_v = k_k \xi + k_c \dot\xi,\qquad \xi = c_n - \xi_0 - c_{n\,nom}

The normal part of ``F_C`` carries the measured reaction ``F_en`` as a feed forward,
the twin of the friction compensation ``F_et`` in the tangential part. Eq (31)
(``A (E theta'' - beta) = [0; U_F]``) holds only with it (docs/model_notes.md section 1);
without it the reaction acts as an extra spring and the flat-surface force settles
at ``k_FP / (1 + k_FP) F_end`` for ``k_k = 0``.

The sign of eq (31) is the stable one: a force short of the (negative) demand makes
``U_F < 0`` and drives the tool further into the surface. Eq (32) prints the
opposite sign, a slip.
"""

from __future__ import annotations

from typing import NamedTuple

from ._checks import reals
from ._params import Params, takes_params


class ForceControl(NamedTuple):
    """The two elementary strategies and their combination (scalars) [N]."""

    U_n: object  # eq (27): force strategy
    U_v: object  # eq (29): virtual spring-damper to the nominal surface
    U_F: object  # eq (26): U_n - U_v


@takes_params
@reals("F_err", "F_err_dot", "xi", "xi_dot", finite=True)
def combined_force_control(p: Params, F_err, F_err_dot, xi, xi_dot) -> ForceControl:
    """Eqs (26), (27), (29) from the force error [N], its rate [N/s] and ``xi`` [m], ``xi'`` [m/s]."""
    U_n = p.k_FP * F_err + p.k_FV * F_err_dot
    U_v = p.k_k * xi + p.k_c * xi_dot
    return ForceControl(U_n, U_v, U_n - U_v)


def tangential_reference(p: Params, pos_d, vel_d, acc_d, c_tau, v_tau):
    r"""Tangential part of ``beta`` (eq 23, with the error rate where the paper writes
    ``K_V c_tau'``): ``c_tau_d'' + k_V (c_tau_d' - c_tau') + k_P (c_tau_d - c_tau)`` [m/s^2]."""
    return acc_d + p.k_V * (vel_d - v_tau) + p.k_P * (pos_d - c_tau)
