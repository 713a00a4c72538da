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

A step ``dt`` is stable when ``|R(lambda dt)| <= 1`` for every mode, ``R`` being the
integrator's stability function. This is a linear estimate: the model is only
piecewise linear (contact) and the full model nonlinear, so ``simulate`` also flags
divergence at run time.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from . import _manipulator as man
from ._integrators import amplification
from ._params import Params
from ._trajectory import desired_tangential


@jax.jit
def _path_mass(p: Params, ts):
    # one compiled program (not a dozen eagerly dispatched ops, each compiled on first use)
    x_path = desired_tangential(p, ts)[0]
    y = jnp.full_like(x_path, p.F_end / p.k_e)
    q1, q2 = man.inverse_kinematics(p, x_path, y)
    return man.normal_effective_mass(p, man.trig(q1, q2))


def _np(x):
    return np.asarray(x, dtype=float)


def modes(p: Params, model: str, t_final: float = 10.0) -> list[tuple[complex, str]]:
    """Eigenvalues [1/s] of the linearized closed loop, each with a label."""
    k_P, k_V, k_e = _np(p.k_P), _np(p.k_V), _np(p.k_e)
    k_FP, k_FV, k_k, k_c = _np(p.k_FP), _np(p.k_FV), _np(p.k_k), _np(p.k_c)
    out: list[tuple[complex, str]] = []
    for r in np.roots([1.0, k_V, k_P]):
        out.append((complex(r), "tangential error (eq 39)"))
    K = k_FP * k_e + k_k
    if model == "reduced":
        out.append((complex(-K / (k_FV * k_e + k_c)), "normal, in contact (eq 59)"))
        out.append((complex(-k_k / k_c), "normal, off contact (eq 53)"))
        return out
    w, z = _np(p.w_f), _np(p.zeta_f)
    m_n = np.asarray(_path_mass(p, jnp.linspace(0.0, t_final, 33)))
    for m in (float(m_n.min()), float(m_n.max())):
        quartic = [m, 2 * z * w * m + k_c, K + 2 * z * w * k_c, (k_FV * k_e + k_c) * w**2 + 2 * z * w * K, K * w**2]
        for r in np.roots(quartic):
            out.append((complex(r), f"normal, in contact, force filter, m = {m:.3g} kg"))
        for r in np.roots([m, k_c, k_k]):
            out.append((complex(r), f"normal, off contact, m = {m:.3g} kg"))
    for r in np.roots([1.0, 2 * z * w, w**2]):
        out.append((complex(r), "force filter"))
    return out


def _stable(lams, integrator, dt) -> bool:
    z = np.asarray(lams) * dt
    return bool(np.all(np.abs(amplification(integrator, z)) <= 1.0 + 1e-12))


def max_stable_dt(p: Params, model: str, integrator: str = "rk4", t_final: float = 10.0):
    """Largest stable step [s] and the mode that limits it, ``(dt_max, (lambda, label))``.

    Needs concrete, unbatched parameters.
    """
    ms = modes(p, model, t_final)
    # An unstable loop diverges at any step size; bound the step by the stable modes.
    ms = [m for m in ms if m[0].real <= 1e-9] or ms
    lams = np.array([m[0] for m in ms])
    fastest = ms[int(np.argmax(np.abs(lams)))]
    lo, hi = 0.0, 10.0 / max(abs(fastest[0]), 1e-12)
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if _stable(lams, integrator, mid) else (lo, mid)
    # the limiting mode: the one that goes unstable just above the bound
    z = np.abs(amplification(integrator, lams * hi * 1.0001))
    return lo, ms[int(np.argmax(z))]
