"""The full and reduced closed loops of cfc_jax (step cavity, exact contact, eq 77 path)
in plain array code: only NumPy ufuncs and arithmetic, so the same functions run
vectorized over NumPy arrays and as scalar code under Numba.

Parameter tuple ``P`` (all floats), in this order. The right-hand sides take the desired
tangential motion ``(pos_d, vel_d, acc_d)`` as arguments: it depends on time only, so a
peer computes it once per stage time for the whole batch (``desired``).

The literal constants are module globals (``ZERO``, ``HALF``, ``ONE``, ``TWO``): Python floats here, which
NumPy treats as weakly typed (a float32 batch stays float32); the Numba peer recompiles these
functions with float32 globals for its float32 mode, so that no literal promotes it to float64.
"""

import numpy as np

ZERO, HALF, ONE, TWO = 0.0, 0.5, 1.0, 2.0

NAMES = ("a1", "a2", "a3", "l1", "l2", "mu", "k_e", "h", "x_defect", "w_edge", "k_P", "k_V", "k_FP", "k_FV", "k_k",
         "k_c", "w_f", "zeta_f", "F_end", "v_max", "w_tau", "c0", "t_c1", "t_c2", "t_c3", "t_c4")


def pack(p):
    """Tuple of floats from a cfc_jax.Params (unbatched)."""
    return tuple(float(getattr(p, n)) for n in NAMES)


def _softplus(z):
    return np.maximum(z, ZERO) + np.log1p(np.exp(-np.abs(z)))


def _sigmoid(z):
    return HALF * (ONE + np.tanh(HALF * z))


def desired(t, v_max, w_tau, c0, t_c1, t_c2, t_c3, t_c4):
    z1, z2, z3, z4 = w_tau * (t - t_c1), w_tau * (t - t_c2), w_tau * (t - t_c4), w_tau * (t - t_c3)
    s1, s2, s3, s4 = _sigmoid(z1), _sigmoid(z2), _sigmoid(z3), _sigmoid(z4)
    pos = c0 + v_max / w_tau * (_softplus(z1) - _softplus(z2) + _softplus(z3) - _softplus(z4))
    vel = v_max * (s1 - s2 + s3 - s4)
    acc = v_max * w_tau * (s1 * (ONE - s1) - s2 * (ONE - s2) + s3 * (ONE - s3) - s4 * (ONE - s4))
    return pos, vel, acc


def desired_of(t, P):
    """``desired`` at time ``t`` with the trajectory fields of ``P``."""
    return desired(t, P[19], P[20], P[21], P[22], P[23], P[24], P[25])


def full_rhs(q1, q2, w1, w2, Ff, Ffd, pos_d, vel_d, acc_d, P):
    (a1, a2, a3, l1, l2, mu, k_e, h, x_d, w_e, k_P, k_V, k_FP, k_FV, k_k, k_c, w_f, z_f, F_d,
     v_max, w_tau, c0, t_c1, t_c2, t_c3, t_c4) = P
    s1, c1, s2, c2 = np.sin(q1), np.cos(q1), np.sin(q2), np.cos(q2)
    s21 = s2 * c1 - c2 * s1
    c21 = c2 * c1 + s2 * s1
    x = l1 * c1 + l2 * c2
    y = l1 * s1 + l2 * s2
    j11, j12, j21, j22 = -l1 * s1, -l2 * s2, l1 * c1, l2 * c2
    vx = j11 * w1 + j12 * w2
    vy = j21 * w1 + j22 * w2
    surf = h * HALF * (ONE + np.tanh((x - x_d) / w_e))
    F = k_e * np.minimum(y - surf, ZERO)
    sgn = np.sign(vx)
    lam_t = -mu * np.abs(F) * sgn
    lam_n = -F
    Fdd = w_f * w_f * (F - Ff) - TWO * z_f * w_f * Ffd
    beta_t = acc_d + k_V * (vel_d - vx) + k_P * (pos_d - x)
    beta_n = Fdd / k_e
    xi = y - F_d / k_e
    U_F = k_FP * (F_d - F) - k_FV * Ffd - k_k * xi - k_c * vy
    FC_t = mu * np.abs(F) * sgn
    FC_n = U_F + F
    inv_det = ONE / (l1 * l2 * s21)
    vh_n = Ffd / k_e
    qh1 = (l2 * c2 * vx + l2 * s2 * vh_n) * inv_det
    qh2 = -(l1 * c1 * vx + l1 * s1 * vh_n) * inv_det
    jd1 = -l1 * c1 * w1 * qh1 - l2 * c2 * w2 * qh2
    jd2 = -l1 * s1 * w1 * qh1 - l2 * s2 * w2 * qh2
    b1, b2 = beta_t - jd1, beta_n - jd2
    r1 = (l2 * c2 * b1 + l2 * s2 * b2) * inv_det
    r2 = -(l1 * c1 * b1 + l1 * s1 * b2) * inv_det
    cq1 = -a2 * s21 * w2 * (qh2 - w2)
    cq2 = a2 * s21 * w1 * (qh1 - w1)
    ft, fn = FC_t + lam_t, FC_n + lam_n
    e1 = cq1 + j11 * ft + j21 * fn
    e2 = cq2 + j12 * ft + j22 * fn
    m12 = a2 * c21
    idet = ONE / (a1 * a3 - m12 * m12)
    m1 = (a3 * e1 - m12 * e2) * idet
    m2 = (a1 * e2 - m12 * e1) * idet
    return w1, w2, r1 + m1, r2 + m2, Ffd, Fdd


def reduced_rhs(ct, vt, cn, pos_d, vel_d, acc_d, P):
    (a1, a2, a3, l1, l2, mu, k_e, h, x_d, w_e, k_P, k_V, k_FP, k_FV, k_k, k_c, w_f, z_f, F_d,
     v_max, w_tau, c0, t_c1, t_c2, t_c3, t_c4) = P
    a_t = acc_d + k_V * (vel_d - vt) + k_P * (pos_d - ct)
    th = np.tanh((ct - x_d) / w_e)
    s = h * HALF * (ONE + th)
    s_dot = h * HALF * (ONE - th * th) / w_e * vt
    d = cn - s
    F = k_e * np.minimum(d, ZERO)
    chi = HALF - HALF * np.sign(d)  # 1 in contact, 0 off it (d = 0 counts as off, as in cfc_jax up to 1/2)
    chi = np.floor(chi)
    xi = cn - F_d / k_e
    cn_dot = (k_FP * (F_d - F) + k_FV * k_e * chi * s_dot - k_k * xi) / (k_FV * k_e * chi + k_c)
    return vt, a_t, cn_dot
