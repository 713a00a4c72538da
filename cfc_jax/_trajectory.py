r"""Desired motion along the path: eq (77) and its derivatives.

.. math::
    c_{\tau d}(t) = c_0 + \frac{v_{max}}{w_\tau}\Big[\ln\frac{e^{w_\tau(t-t_{c1})}+1}{e^{w_\tau(t-t_{c2})}+1}
    + \ln\frac{e^{w_\tau(t-t_{c4})}+1}{e^{w_\tau(t-t_{c3})}+1}\Big]

Each ``ln(exp(z) + 1)`` is a softplus, so the velocity is a difference of logistic
sigmoids (a smooth trapezoid of height ``v_max``) and the acceleration a difference of
their derivatives. With Table 1 (``t_c3 = t_c4``) the second bracket vanishes and the
tool moves from 0.22 m to 0.37 m between about 2 s and 7 s.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ._checks import reals
from ._params import Params, takes_params


def still_from(p: Params):
    """The time [s] from which the path of eq 77 is still to e^-40: 40 / w_tau after its last corner."""
    return jnp.maximum(jnp.maximum(p.t_c1, p.t_c2), jnp.maximum(p.t_c3, p.t_c4)) + 40.0 / p.w_tau


@takes_params
@reals("t", finite=True)
def desired_tangential(p: Params, t):
    """``(c_tau_d [m], c_tau_d' [m/s], c_tau_d'' [m/s^2])`` at time ``t`` [s] (eq 77)."""
    # evaluated where the path is still, the sum of its four softplus terms does not cancel to
    # nothing at a huge t (also a traced one: jax.jit(desired_tangential)(p, 1e17)); before that
    # time the minimum is t itself, bit for bit
    return path_at(p, jnp.minimum(t, still_from(p)))


def path_at(p: Params, t):
    """``desired_tangential`` without the clamp, for the closed loop's step: a run's t stays
    below ``MAX_STEPS`` steps, where the cancellation costs below 1e-9 m, and the clamp would
    add 390 of the reduced model's 2579 compiled operations where every field is traced (an
    optimization's program; ``jax.jit(...).lower(...).compile().as_text()``)."""
    pos = vel = acc = 0.0
    for t_c, sign in ((p.t_c1, 1.0), (p.t_c2, -1.0), (p.t_c4, 1.0), (p.t_c3, -1.0)):
        z = p.w_tau * (t - t_c)
        sg = jax.nn.sigmoid(z)
        pos = pos + sign * jax.nn.softplus(z)
        vel = vel + sign * sg
        acc = acc + sign * sg * (1.0 - sg)
    pos = p.c0 + p.v_max / p.w_tau * pos
    vel = p.v_max * vel
    acc = p.v_max * p.w_tau * acc
    return pos, vel, acc


def desired_force(p: Params, t):
    """``(F_end [N], F_end' [N/s], F_end'' [N/s^2])``: constant demand (section 5)."""
    zero = jnp.zeros_like(p.F_end + t)
    return p.F_end + zero, zero, zero
