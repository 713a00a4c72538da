r"""Sampled-data control: the controller of section 5.2 as it runs on a controller board.

The article's conclusion: the control "calculated at 1 kHz and the measurement performed at
10 kHz are standard solutions", the second derivative of the measured force "must be
filtered", and the measurement and control elements of Fig 13 add delays. Here:

- **Sensors** sample ``q``, ``q'`` and the normal force every ``sensor_period``; white
  Gaussian noise of standard deviation ``Params.sigma_q`` [rad] is added to each joint angle
  and ``Params.sigma_F`` [N] to the force (velocities are sampled without noise).
- **Estimator**: the derivatives ``F_en'``, ``F_en''`` come from the same second-order
  state-variable filter as in the continuous model, ``F_f'' = w_f^2 (F - F_f) - 2 zeta_f w_f
  F_f'``, discretized exactly for a piecewise-constant input (zero-order hold over a sensor
  period): ``z_{k+1} = Phi z_k + Gamma F_k`` with ``[Phi Gamma] = expm([[A, B], [0, 0]] T)``.
  Why this one: it tends to the continuous controller as the period shrinks (so sampled and
  continuous runs can be compared, and converge), it is stable for any ``w_f T`` (Euler or
  Tustin versions of a 2000 rad/s filter are not, or warp it, at 1 kHz), it gives both
  derivatives at every sample without an algebraic loop, and its bandwidth ``w_f`` is a
  ``Params`` leaf (swept, optimized) with one damping ``zeta_f``. A Savitzky-Golay window
  delays by half its length and a tracking differentiator has a nonlinear gain that
  neither the linear analysis nor the closed forms can follow.
- **Delay**: the controller uses the sample taken ``delay`` sensor periods ago.
- **Control**: every ``control_period`` the law of ``cfc_jax._closed_loop.control_law`` is
  evaluated from the latest (delayed) sample, and its torques are held (zero-order hold)
  until the next period. The plant, eq (1), is integrated with step ``dt`` in between.

Both periods are whole multiples of ``dt``. The counters are unbatched, so under ``vmap``
the sampling and control instants stay real branches.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ._arm import TWO_LINK as arm
from ._checks import InputError, is_concrete, seconds, whole_number
from ._closed_loop import (
    Control,
    Measurement,
    arm_acceleration,
    contact_at,
    control_law,
    force_filter_ddot,
    initial_state,
    plant_signals,
)
from ._integrators import INTEGRATORS, staged
from ._params import Params


@dataclasses.dataclass(frozen=True)
class Board:
    """The controller as it runs on a board (full model): ``simulate``, ``sweep`` and
    ``optimize_gains`` take one as ``board=``.

    ``control_period`` [s]: the control is computed every period from the latest measurement
    and held (zero-order hold); ``None``: at every sensor sample. ``sensor_period`` [s]:
    ``q``, ``q'`` and the force are sampled at this period and ``F_en'``, ``F_en''`` come from
    the discrete force filter (bandwidth ``Params.w_f``); ``None``: every integration step.
    ``delay``: the measurements reach the controller this many sensor periods late. Both
    periods must be whole multiples of the integration step ``dt``; ``Board()`` (both
    ``None``, no delay) is the continuous controller."""

    control_period: float | None = None
    sensor_period: float | None = None
    delay: int = 0

    def __post_init__(self):
        # checked where it is made, as plain numbers: a Board compares (and a store's identity
        # round-trips through JSON) the same whichever number types built it
        for name in ("control_period", "sensor_period"):
            v = getattr(self, name)
            if v is not None:
                object.__setattr__(self, name, seconds(f"Board.{name}", v, " or None"))
        object.__setattr__(self, "delay", whole_number("Board.delay (in sensor periods)", self.delay, 0))

    @property
    def sampled(self) -> bool:
        """Whether this runs the sampled controller (a period is given)."""
        return self.control_period is not None or self.sensor_period is not None

    def as_dict(self) -> dict:
        """The settings that differ from ``Board()``, ``{name: value}`` (plain values)."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)
                if getattr(self, f.name) != f.default}


CONTINUOUS = Board()


def as_board(board) -> Board:
    """``board`` checked to be a ``Board`` (``None``: the continuous controller)."""
    if board is None:
        return CONTINUOUS
    if not isinstance(board, Board):
        raise InputError(f"board must be a cfc_jax.Board(control_period=..., sensor_period=..., delay=...) or None, "
                         f"got {board!r}.")
    return board


class Sampling(NamedTuple):
    """The board's settings. ``delay`` and ``noisy`` decide the program (static); the
    periods are runtime values (``counts``), so one compiled program runs every rate."""

    n_control: int  # integration steps per control period
    n_sensor: int  # integration steps per sensor period
    delay: int  # sensor periods the controller's measurements are held back
    noisy: bool  # a random key is given: noise is drawn

    def static(self) -> Sampling:
        """The part that decides the program (the periods zeroed)."""
        return self._replace(n_control=0, n_sensor=0)

    def counts(self):
        """``int32 (2,)``: steps per control period, per sensor period."""
        return jnp.array([self.n_control, self.n_sensor], jnp.int32)


class ArmState(NamedTuple):
    q1: object  # () joint angle [rad], absolute
    q2: object  # () [rad]
    w1: object  # () joint rate [rad/s]
    w2: object  # () [rad/s]


class BoardState(NamedTuple):
    """Plant, estimator, measurements in flight and the held control."""

    q1: object  # () [rad]
    q2: object  # () [rad]
    w1: object  # () [rad/s]
    w2: object  # () [rad/s]
    F_f: object  # () estimator state: filtered force [N]
    F_f_dot: object  # () its rate [N/s]
    buf: object  # (delay + 1, 7) samples in flight, oldest first: the fields of Measurement
    held: Control  # the torques (and their record) held since the last control instant


def _whole(name: str, period, dt: float) -> int:
    try:
        v = float(period)
    except (TypeError, ValueError):
        raise InputError(f"{name} must be a number of seconds or None, got {period!r}.") from None
    if isinstance(period, bool) or not (math.isfinite(v) and v > 0):
        raise InputError(f"{name} must be a positive number of seconds or None, got {period!r}.")
    n = round(v / dt)
    # (a float32 period, 1e-3 as 0.0010000000475, is a multiple to 5e-8)
    if n < 1 or abs(n * dt - v) > 1e-6 * v:
        raise InputError(f"{name}={v!r} s is not a whole multiple of dt={dt!r} s ({v / dt:.7g} steps); "
                         f"give a multiple of dt, or a dt that divides it.")
    return int(n)


def is_key(key) -> bool:
    """One ``jax.random`` key: a typed key of shape ``()``, or raw ``uint32`` key data ``(2,)``."""
    dtype, shape = getattr(key, "dtype", None), getattr(key, "shape", None)
    if dtype is None:
        return False
    if jax.dtypes.issubdtype(dtype, jax.dtypes.prng_key):
        return shape == ()
    return dtype == jnp.uint32 and shape == (2,)


def key_parts(key) -> tuple[str, np.ndarray]:
    """``(implementation name, uint32 key data)`` of a key or of a stack of keys (typed, or raw
    threefry data): plain values to hash, store, and turn back into keys with
    ``jax.random.wrap_key_data(data, impl=name)``."""
    if jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key):
        return str(jax.random.key_impl(key)), np.asarray(jax.random.key_data(key))
    return "threefry2x32", np.asarray(key)


def asks_for_board(model: str, board: Board) -> bool:
    """Whether the settings run the sampled controller (the step is then bounded by the plant
    between control instants, ``max_stable_dt(..., sampled=True)``)."""
    return model == "full" and board.sampled


def _noisy_params(p: Params) -> bool:
    return any(is_concrete(v) and np.any(np.asarray(v) > 0) for v in (p.sigma_F, p.sigma_q))


def plan(p: Params, model: str, dt: float, t_final: float, board: Board = CONTINUOUS, key=None) -> Sampling | None:
    """Validate the board's settings; ``None`` for the continuous controller.

    ``sensor_period=None`` with a ``control_period``: the sensors sample every ``dt``.
    ``control_period=None`` with a ``sensor_period``: the control is computed at every sample.
    """
    board = as_board(board)
    delay = whole_number("delay (in sensor periods)", board.delay, 0)
    if key is not None and not is_key(key):
        shape = getattr(key, "shape", None)
        got = f"an array of shape {shape}" if shape is not None else repr(key)
        raise InputError(f"key must be one jax.random key (jax.random.key(0); for several, vmap over "
                         f"jax.random.split(key, n)), got {got}.")
    if not board.sampled:
        if delay:
            raise InputError("delay counts sensor periods: give sensor_period (e.g. sensor_period=1e-4) with it.")
        if key is not None:
            raise InputError("a noise key draws sensor noise on a board: give model='full' with "
                             "board=Board(sensor_period=...) and sigma_F or sigma_q > 0, or leave the key(s) out.")
        if _noisy_params(p):
            raise InputError("sigma_F, sigma_q > 0 draw noise per sensor sample: give model='full', "
                             "board=Board(sensor_period=...) (e.g. 1e-4) and a key (jax.random.key(0)).")
        return None
    if model != "full":
        raise InputError(f"sampled control, delay and noise run on model='full'; the {model} model is the "
                         "continuous exact-cancellation limit (section 4).")
    n_s = 1 if board.sensor_period is None else _whole("sensor_period", board.sensor_period, dt)
    n_c = n_s if board.control_period is None else _whole("control_period", board.control_period, dt)
    for name, n in (("sensor_period", n_s), ("control_period", n_c)):
        if n * dt >= t_final and n > 1:  # (no sample or control update after the start)
            raise InputError(f"{name}={n * dt:g} s is not shorter than the run (t_final={t_final:g} s): nothing is "
                             "sampled or updated after t = 0.")
    if delay * n_s * dt >= t_final:
        raise InputError(f"delay={delay} sensor periods ({delay * n_s * dt:g} s) is not shorter than the run "
                         f"(t_final={t_final:g} s).")
    if key is None and _noisy_params(p):
        raise InputError("a noisy run (sigma_F or sigma_q > 0) needs a key: simulate(..., key=jax.random.key(0)); "
                         "the same key repeats the run bit for bit.")
    return Sampling(n_c, n_s, int(delay), key is not None)


def estimator_matrices(p: Params, period):
    r"""``(Phi (2, 2), Gamma (2,))``: the force filter over one sensor period ``period`` [s]
    with the input held, exact and finite for every ``w_f T`` and ``zeta_f``.

    ``A = [[0, 1], [-w^2, -2 zeta w]] = sigma I + N`` with ``sigma = -zeta w`` and ``N^2 =
    delta^2 I``, ``delta^2 = w^2 (zeta^2 - 1)``, so ``Phi = e^{A T} = c I + s N`` with ``c =
    e^{sigma T} cosh(delta T)`` and ``s = e^{sigma T} sinh(delta T) / delta`` (``cos``, ``sin``
    for ``zeta < 1``). Overdamped, both are written with the slow root ``r_1 = -w / (zeta +
    sqrt(zeta^2 - 1))`` only, ``c = e^{r_1 T} (1 + e^{-2 delta T}) / 2``, ``s = e^{r_1 T} T (1 -
    e^{-2 delta T}) / (2 delta T)``, so nothing overflows (``jax.scipy.linalg.expm``, scaling and
    squaring, returns NaN at ``w_f T = 100``, jax 0.10.2). The filter's DC gain is 1, so ``Gamma =
    (I - Phi) [1, 0]^T``. Checked against SciPy's ``expm`` where that is accurate, as a semigroup
    and by central differences over ``w_f T`` in [1e-8, 1e4], ``zeta_f`` in [1e-3, 1e4]
    (``tests/test_rules.py``)."""
    w, z, T = p.w_f, p.zeta_f, period
    d2 = z * z - 1.0  # delta^2 / w^2
    q = d2 * (w * T) ** 2  # (delta T)^2: c and s / T are entire functions of it
    near = jnp.abs(q) < 1e-3  # near critical damping: their Taylor series (error < 3e-17)
    over = (q > 0) & ~near
    d2_safe = jnp.where(near, 1.0, jnp.abs(d2))  # (double where: finite derivatives in every branch)
    root = jnp.sqrt(d2_safe)
    x = w * root * T  # |delta| T
    e_sig = jnp.exp(-z * w * T)
    e1 = jnp.exp(-w * T / (z + root))  # e^{r_1 T}
    c_s_near = (e_sig * (1.0 + q / 2 + q * q / 24 + q**3 / 720), e_sig * (1.0 + q / 6 + q * q / 120 + q**3 / 5040))
    c_s_over = (0.5 * e1 * (1.0 + jnp.exp(-2.0 * x)), -e1 * jnp.expm1(-2.0 * x) / (2.0 * x))
    c_s_under = (e_sig * jnp.cos(x), e_sig * jnp.sin(x) / x)
    c, ratio = (jnp.where(near, a, jnp.where(over, b, u)) for a, b, u in zip(c_s_near, c_s_over, c_s_under))
    s = T * ratio
    zw = z * w
    phi = jnp.stack([jnp.stack([c + s * zw, s]), jnp.stack([-s * w * w, c - s * zw])])
    return phi, jnp.stack([1.0 - phi[0, 0], -phi[1, 0]])


def _measurement_vector(m: Measurement):
    return jnp.stack(list(m))


def initial(p: Params, s: Sampling) -> BoardState:
    """At rest on the path (``initial_state``), the estimator at the measured force, the
    buffer full of that first (noise-free) sample, the control of that sample."""
    x = initial_state(p, "full")
    tr = arm.kinematics(x.q1, x.q2)
    F_en = contact_at(p, tr, x.w1, x.w2)[5]
    m = Measurement(x.q1, x.q2, x.w1, x.w2, F_en, x.F_f_dot, force_filter_ddot(p, F_en, x.F_f, x.F_f_dot))
    held = control_law(p, jnp.zeros_like(x.q1), m, tr)
    buf = jnp.tile(_measurement_vector(m)[None], (s.delay + 1, 1))
    return BoardState(x.q1, x.q2, x.w1, x.w2, x.F_f, x.F_f_dot, buf, held)


def stepper(p: Params, s: Sampling, counts, dt, integrator: str, key=None):
    """``advance(i, t, x) -> x``: integration step ``i`` (at time ``t``) of the board and plant;
    ``counts = (n_control, n_sensor)`` (``Sampling.counts``, traced or not)."""
    n_control, n_sensor = counts[0], counts[1]
    Phi, Gam = estimator_matrices(p, n_sensor.astype(jnp.result_type(float)) * dt)
    step = INTEGRATORS[integrator]
    if key is not None and not jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key):
        key = jax.random.wrap_key_data(key)

    def measure(i, x: BoardState) -> BoardState:
        tr = arm.kinematics(x.q1, x.q2)
        F_en = contact_at(p, tr, x.w1, x.w2)[5]
        q1, q2 = x.q1, x.q2
        if s.noisy:
            n = jax.random.normal(jax.random.fold_in(key, i), (3,), dtype=jnp.result_type(float))
            q1, q2, F_en = q1 + p.sigma_q * n[0], q2 + p.sigma_q * n[1], F_en + p.sigma_F * n[2]
        m = Measurement(q1, q2, x.w1, x.w2, F_en, x.F_f_dot, force_filter_ddot(p, F_en, x.F_f, x.F_f_dot))
        F_f = Phi[0, 0] * x.F_f + Phi[0, 1] * x.F_f_dot + Gam[0] * F_en
        F_f_dot = Phi[1, 0] * x.F_f + Phi[1, 1] * x.F_f_dot + Gam[1] * F_en
        buf = jnp.concatenate([x.buf[1:], _measurement_vector(m)[None]])
        return x._replace(F_f=F_f, F_f_dot=F_f_dot, buf=buf)

    def control(t, x: BoardState) -> BoardState:
        m = Measurement(*x.buf[0])
        return x._replace(held=control_law(p, t, m, arm.kinematics(m.q1, m.q2)))

    def advance(i, t, x: BoardState) -> BoardState:
        x = jax.lax.cond(i % n_sensor == 0, measure, lambda i, x: x, i, x)
        x = jax.lax.cond(i % n_control == 0, control, lambda t, x: x, t, x)
        u1, u2 = x.held.u1, x.held.u2

        def f(tt, a: ArmState):
            tr = arm.kinematics_isolated(a.q1, a.q2, tt)
            _, _, _, _, _, _, lam_tau, lam_n = contact_at(p, tr, a.w1, a.w2)
            dw1, dw2 = arm_acceleration(p, tr, a.w1, a.w2, u1, u2, lam_tau, lam_n)
            return ArmState(a.w1, a.w2, dw1, dw2)

        a = step(f, t, ArmState(x.q1, x.q2, x.w1, x.w2), dt, **staged(True))
        return x._replace(q1=a.q1, q2=a.q2, w1=a.w1, w2=a.w2)

    return advance


def signals(p: Params, t, x: BoardState) -> dict:
    """The signals of ``Rollout``: the true plant, and the control held at ``t``."""
    tr = arm.kinematics(x.q1, x.q2)
    return plant_signals(p, t, tr, x, x.held, contact_at(p, tr, x.w1, x.w2))
