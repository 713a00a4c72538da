r"""Parameters of the plant, the environment, the trajectory and the controller.

One frozen dataclass, registered as a pytree: every number is an array leaf, so a
gain can be changed, swept with ``vmap`` or differentiated without recompiling.
The only static (shape- and code-deciding) field is ``profile``, the kind of
surface defect.

Sign conventions (docs/model_notes.md section 1, written down once here):

- Axes are those of eq (72): ``c_tau = x`` along the path, ``c_n = y`` normal to
  the nominal surface ``c_n_nom = 0``; joint angles are absolute.
- The real surface lies at ``c_n = s(c_tau) = h * profile(c_tau)``. ``h < 0`` lowers
  it: a cavity (section 5.1 writes ``h1 = -0.005``; section 5.2 writes ``0.005`` for
  the same 5 mm cavity, so its value is entered here as ``-0.005``).
- Eq (57): in contact ``F_en = k_e (c_n - s) <= 0``; the tool presses along ``-y``
  and Table 1's ``F_e1max = -10 N`` is a press. Out of contact ``F_en = 0``.
- Friction opposes the tangential velocity with magnitude ``mu |F_en|``.
"""

from __future__ import annotations

import dataclasses
import functools
import inspect
import warnings
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from ._checks import InputError, is_concrete, real_dtype, suggest

PROFILES = ("step", "uniform", "cavity", "ramp", "sine")

# field -> (unit, rule) ; rule is one of "any", "pos" (> 0), "nonneg" (>= 0), "gt-1" (> -1)
_FIELDS: dict[str, tuple[str, str]] = {
    # plant, eqs (65)-(71), section 5.2
    "a1": ("kg m^2", "pos"),
    "a2": ("kg m^2", "nonneg"),
    "a3": ("kg m^2", "pos"),
    "a4": ("N m s", "nonneg"),
    "a5": ("N m s", "nonneg"),
    "a6": ("N m", "any"),
    "a7": ("N m", "any"),
    "l1": ("m", "pos"),
    "l2": ("m", "pos"),
    "mu": ("-", "nonneg"),
    # environment, eqs (13), (57), (74)
    "k_e": ("N/m", "pos"),
    "h": ("m", "any"),
    "x_defect": ("m", "any"),
    "w_edge": ("m", "length"),
    "L_defect": ("m", "length"),
    # controller, eqs (22)-(30)
    "k_P": ("1/s^2", "pos"),
    "k_V": ("1/s", "pos"),
    "k_FP": ("-", "pos"),
    "k_FV": ("s", "nonneg"),
    "k_k": ("N/m", "nonneg"),
    "k_c": ("kg/s", "pos"),
    "w_f": ("rad/s", "pos"),
    "zeta_f": ("-", "pos"),
    # force demand, eq (28) and Table 1
    "F_end": ("N", "any"),
    # desired trajectory, eq (77) and Table 1
    "v_max": ("m/s", "nonneg"),
    "w_tau": ("1/s", "pos"),
    "c0": ("m", "any"),
    "t_c1": ("s", "any"),
    "t_c2": ("s", "any"),
    "t_c3": ("s", "any"),
    "t_c4": ("s", "any"),
    # smoothing of the non-smooth terms (0 = exact model)
    "eps_contact": ("m", "nonneg"),
    "eps_friction": ("m/s", "nonneg"),
    # what the controller gets wrong (0 = it knows the plant exactly); full model
    "k_e_error": ("-", "gt-1"),
    "arm_error": ("-", "gt-1"),
    "payload": ("kg", "nonneg"),
    # measurement noise per sensor sample (sampled control only)
    "sigma_F": ("N", "nonneg"),
    "sigma_q": ("rad", "nonneg"),
}
# Gravity [m/s^2] for the payload's share of a6, a7 (eq 68 holds it inside a6, a7).
GRAVITY = 9.81

ARRAY_FIELDS: tuple[str, ...] = tuple(_FIELDS)
UNITS: dict[str, str] = {k: u for k, (u, _) in _FIELDS.items()}
FIELDS: tuple[str, ...] = ARRAY_FIELDS + ("profile",)


@dataclasses.dataclass(frozen=True)
class Params:
    r"""All parameters of the closed loop (SI units; paper symbols).

    Plant (eqs 65-71, section 5.2): ``a1, a3`` inertia terms [kg m^2], ``a2`` coupling
    inertia [kg m^2], ``a4, a5`` viscous friction [N m s], ``a6, a7`` gravity terms
    [N m], ``l1, l2`` link lengths [m], ``mu`` dry friction coefficient [-] (eq 74).

    Environment (eqs 13, 57): ``k_e`` stiffness [N/m]; ``h`` signed offset of the real
    surface from the nominal one inside the defect [m] (``h < 0``: cavity);
    ``x_defect`` where the defect starts along the path [m]; ``w_edge`` width scale of
    its smooth edges [m]; ``L_defect`` length of a finite cavity or ramp, or the
    wavelength of the waviness [m]. ``profile`` (static) picks the shape, one of
    ``"step"`` (the paper's cavity, eq 57 with constant ``h`` past ``x_defect``),
    ``"uniform"`` (``h`` everywhere: the closed forms' setting), ``"cavity"`` (finite
    length), ``"ramp"`` and ``"sine"`` (waviness); see ``cfc_jax.surface``.

    Controller (eqs 22-30): ``k_P`` [1/s^2], ``k_V`` [1/s] tangential PD gains;
    ``k_FP`` [-], ``k_FV`` [s] force gains (eq 27); ``k_k`` [N/m], ``k_c`` [kg/s]
    virtual spring and damper (eq 29); ``w_f`` [rad/s] and ``zeta_f`` [-] cutoff and
    damping of the second-order force filter that estimates ``F_en'`` and ``F_en''``
    in the full model.

    Demand and trajectory (eq 77, Table 1): ``F_end`` [N] (negative presses), ``v_max``
    [m/s], ``w_tau`` [1/s], ``c0`` [m], ``t_c1..t_c4`` [s].

    Smoothing (for gradients; ``0`` is the exact model): ``eps_contact`` [m] replaces
    ``min(d, 0)`` in the contact law by ``-eps softplus(-d/eps)``; ``eps_friction``
    [m/s] replaces ``sign(v)`` by ``tanh(v/eps)``.

    Model mismatch (the controller's copy of the plant; 0 = exact knowledge, as in the
    article): ``k_e_error`` [-], the controller uses ``k_e_hat = k_e (1 + k_e_error)`` in
    eqs (23), (29), (30) (relative, so that sweeping ``k_e`` never creates a mismatch);
    ``arm_error`` [-], it uses ``a_i (1 + arm_error)`` for ``a1..a7``; ``payload`` [kg], a
    point mass at the tool that the plant carries and the controller does not know (it
    adds ``m l1^2, m l1 l2, m l2^2`` to ``a1, a2, a3`` and ``m g l1, m g l2`` to ``a6, a7``).
    The reduced model (exact cancellation) uses ``k_e_error`` only.

    Noise (sampled control, ``simulate(..., sensor_period=...)``): ``sigma_F`` [N] and
    ``sigma_q`` [rad], standard deviations of white Gaussian noise added to each sample of
    the force and of each joint angle.

    Construct with keywords; floats become arrays. With concrete values the
    constructor validates (``ValueError`` naming the field). ``replace(**fields)``
    returns a new validated instance.
    """

    a1: Any = 0.036
    a2: Any = 6e-5
    a3: Any = 0.031
    a4: Any = 0.54
    a5: Any = 0.51
    a6: Any = 0.05
    a7: Any = 0.025
    l1: Any = 0.22
    l2: Any = 0.22
    mu: Any = 0.04
    k_e: Any = 1000.0
    h: Any = -0.005
    x_defect: Any = 0.28
    w_edge: Any = 1e-3
    L_defect: Any = 0.05
    k_P: Any = 50.0
    k_V: Any = 1.0
    k_FP: Any = 1.0
    k_FV: Any = 0.01
    k_k: Any = 24000.0
    k_c: Any = 500.0
    w_f: Any = 2000.0
    zeta_f: Any = 1.0
    F_end: Any = -10.0
    v_max: Any = 0.03
    w_tau: Any = 5.0
    c0: Any = 0.22
    t_c1: Any = 2.0
    t_c2: Any = 7.0
    t_c3: Any = 8.0
    t_c4: Any = 8.0
    eps_contact: Any = 0.0
    eps_friction: Any = 0.0
    k_e_error: Any = 0.0
    arm_error: Any = 0.0
    payload: Any = 0.0
    sigma_F: Any = 0.0
    sigma_q: Any = 0.0
    profile: str = "step"

    def __post_init__(self):
        if self.profile not in PROFILES:
            raise InputError(
                f"profile={self.profile!r} is not one of {PROFILES}." + suggest(str(self.profile), PROFILES)
            )
        for name in ARRAY_FIELDS:
            value = getattr(self, name)
            real_dtype(f"Params.{name}", value)
            if is_concrete(value):
                arr = np.asarray(value, dtype=float)
                if arr.size == 0:
                    raise InputError(f"Params.{name} is an empty array; give a number or a non-empty array.")
                _check(name, arr)
                with jax.ensure_compile_time_eval():  # a value stays a value inside a caller's jit
                    with np.errstate(over="ignore"), warnings.catch_warnings():
                        warnings.simplefilter("ignore")  # (the overflow is refused next)
                        value = jnp.asarray(arr, dtype=jnp.result_type(float))
                if not np.all(np.isfinite(np.asarray(value))):
                    raise InputError(f"Params.{name} = {arr.max() if arr.ndim else arr:g} overflows {value.dtype} (the "
                                     "precision JAX computes in: jax_enable_x64 for float64).")
                # a nonzero value below the smallest normal number is 0 to XLA's CPU arithmetic
                # (it flushes subnormals): k_c = 1e-40 in float32 would run as k_c = 0, which
                # it must not be (elsewhere 0 is within the value itself of what was asked)
                tiny = float(jnp.finfo(value.dtype).tiny)
                lost = (arr != 0) & (np.abs(arr) < tiny)
                if _FIELDS[name][1] == "pos" and np.any(lost):
                    raise InputError(f"Params.{name} = {arr[lost].flat[0] if arr.ndim else arr:g} is below the smallest "
                                     f"normal {value.dtype} ({tiny:g}) and computes as 0"
                                     + (" (jax_enable_x64 computes in float64)" if value.dtype == jnp.float32 else "")
                                     + "; give a larger value.")
            object.__setattr__(self, name, value)
        shapes = {k: np.shape(getattr(self, k)) for k in ARRAY_FIELDS}
        try:
            np.broadcast_shapes(*shapes.values())
        except ValueError:
            batched = {k: s for k, s in shapes.items() if s != ()}
            raise InputError(
                "Params fields have shapes that do not broadcast together: "
                + ", ".join(f"{k} {s}" for k, s in batched.items()) + "."
            ) from None
        _check_joint(self)

    def replace(self, **fields) -> Params:
        """A copy with ``fields`` changed (validated like the constructor)."""
        check_field_names(fields)
        return dataclasses.replace(self, **fields)

    def as_dict(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in FIELDS}


def _check(name: str, arr: np.ndarray) -> None:
    unit, rule = _FIELDS[name]
    if not np.all(np.isfinite(arr)):
        raise InputError(f"Params.{name} must be finite, got {arr}.")
    if rule == "pos" and not np.all(arr > 0):
        why = " (eq 53 divides by it)" if name == "k_c" else ""
        raise InputError(f"Params.{name} [{unit}] must be > 0{why}, got {arr}.")
    if rule == "length" and not np.all(arr >= MIN_LENGTH):
        raise InputError(f"Params.{name} [{unit}] must be >= {MIN_LENGTH:g} m (below, the surface's slope h / {name} "
                         f"overflows), got {arr}.")
    if rule == "nonneg" and not np.all(arr >= 0):
        raise InputError(f"Params.{name} [{unit}] must be >= 0, got {arr}.")
    if rule == "gt-1" and not np.all(arr > -1):
        raise InputError(f"Params.{name} [{unit}] must be > -1 (a relative error; -1 would make the estimate 0), got {arr}.")


def with_fields(p: Params, **fields) -> Params:
    """A copy of ``p`` with ``fields`` changed, without the constructor's checks: for values
    known valid or traced (``replace`` turns each of ~40 fields into a device array, ~4 ms a
    call, which a check per optimizer step and scenario cannot afford)."""
    q = object.__new__(Params)
    for k in ARRAY_FIELDS:
        object.__setattr__(q, k, fields.get(k, getattr(p, k)))
    object.__setattr__(q, "profile", p.profile)
    return q


# the shortest edge or defect length taken: a nanometre (the slope of a 1 cm defect over it is
# 1e7, far from overflow; at 1e-300 m it is inf and the run NaN)
MIN_LENGTH = 1e-9


def check_values(p: Params, **fields) -> None:
    """Raise what ``p.replace(**fields)`` raises for bad values, without building the copy
    (whose ~40 fields each become a device array: ~4 ms a call). ``fields``: float NumPy
    arrays that broadcast together and against ``p``'s fields."""
    for name, values in fields.items():
        _check(name, values)
    if any(k in fields for k in ("a1", "a2", "a3")):
        _check_joint(with_fields(p, **fields))


def _check_joint(p: Params) -> None:
    a1, a2, a3 = p.a1, p.a2, p.a3
    if all(is_concrete(v) for v in (a1, a2, a3)):
        if not np.all(np.asarray(a1) * np.asarray(a3) > np.asarray(a2) ** 2):
            raise InputError("Params.a2 too large: the inertia matrix (eq 65) needs a1 a3 > a2^2.")
    # the contact regime's coefficients k_FP k_e and k_FV k_e (eqs 53, 61) and the terms they
    # multiply (h, F_end, xi) must stay finite in the working precision; 1e-12 of its largest
    # number leaves room for those factors (k_FP = 1e306 made every closed form NaN)
    top = float(jnp.finfo(jnp.result_type(float)).max) * 1e-12
    for gain in ("k_FP", "k_FV"):
        g, k_e = getattr(p, gain), p.k_e
        if is_concrete(g) and is_concrete(k_e):
            with np.errstate(over="ignore"):
                prod = np.abs(np.asarray(g, dtype=float)) * np.abs(np.asarray(k_e, dtype=float))
            if np.any(prod > top):
                i = np.unravel_index(np.argmax(prod), prod.shape)
                gi, ki = np.broadcast_arrays(np.asarray(g, dtype=float), np.asarray(k_e, dtype=float))
                raise InputError(f"Params.{gain} * k_e = {gi[i]:g} * {ki[i]:g} is beyond what "
                                 f"{jnp.result_type(float)} computes the contact loop with (eqs 53, 61; at most "
                                 f"{top:.3g}): give a smaller {gain} or k_e.")


def check_field_names(fields) -> None:
    """Refuse a name that is not a ``Params`` field, suggesting the closest."""
    unknown = [k for k in fields if k not in FIELDS]
    if unknown:
        raise InputError(f"Params has no field {unknown[0]!r}." + suggest(unknown[0], FIELDS))


def check_params(p, what: str) -> None:
    """Refuse anything but a ``Params`` as ``what``'s parameters."""
    if not isinstance(p, Params):
        raise InputError(f"{what} takes a cfc_jax.Params (cfc_jax.paper_params(), cfc_jax.Params(...)) as its "
                         f"parameters, got {type(p).__name__}.")


def takes_params(fn):
    """Decorate a function whose first argument is a ``Params``: anything else is refused in one
    line naming the function (before an AttributeError deep inside it)."""

    @functools.wraps(fn)
    def checked(p, *args, **kwargs):
        check_params(p, fn.__name__)
        return fn(p, *args, **kwargs)

    return checked


def broadcasting(*names: str):
    """Decorate a function of ``(p: Params, ...)`` that broadcasts its arguments ``names``
    against the parameters' fields: shapes that do not broadcast together are refused in one
    line naming them (before JAX's ``TypeError`` from deep inside)."""

    def wrap(fn):
        sig = inspect.signature(fn)

        @functools.wraps(fn)
        def checked(p, *args, **kwargs):
            given = sig.bind(p, *args, **kwargs).arguments
            shapes = {f"params.{k}": np.shape(getattr(p, k)) for k in ARRAY_FIELDS}
            shapes.update({n: np.shape(given[n]) for n in names if given.get(n) is not None})
            try:
                np.broadcast_shapes(*shapes.values())
            except ValueError:
                shown = ", ".join(f"{k} {s}" for k, s in shapes.items() if s != ())
                raise InputError(f"{fn.__name__}: shapes that do not broadcast together: {shown} (NumPy's rules; "
                                 "for every pair, index one with [:, None]).") from None
            return fn(p, *args, **kwargs)

        return checked

    return wrap


def check_one_set(p: Params, what: str, batch_hint: str, concrete: bool = False) -> None:
    """Refuse a batched ``Params`` (a field of shape other than ``()``) with one line that says
    "batched", names the field and ``batch_hint`` (where to ``vmap``); ``concrete``: refuse
    traced fields too (for what computes with NumPy)."""
    check_params(p, what)
    for k in ARRAY_FIELDS:
        v = getattr(p, k)
        if concrete and not is_concrete(v):
            raise InputError(f"{what} computes with NumPy and needs concrete parameters, but params.{k} is traced "
                             "(inside jax.jit, vmap or grad): call it outside, or close over the parameters as "
                             "constants.")
        shape = np.shape(v)
        if shape != ():
            raise InputError(f"{what} runs one parameter set, but params.{k} is batched (shape {shape}): {batch_hint}.")


def _flatten_with_keys(p: Params):
    children = tuple((jax.tree_util.GetAttrKey(k), getattr(p, k)) for k in ARRAY_FIELDS)
    return children, p.profile


def from_leaves(profile: str, children) -> Params:
    """A ``Params`` of the leaves ``children`` (in ``ARRAY_FIELDS`` order), without the
    constructor's checks: JAX rebuilds pytrees with tracers, ``None`` or ``in_axes`` ints as
    leaves, and a sweep builds its combinations from values it has validated already."""
    p = object.__new__(Params)
    for k, v in zip(ARRAY_FIELDS, children):
        object.__setattr__(p, k, v)
    object.__setattr__(p, "profile", profile)
    return p


jax.tree_util.register_pytree_with_keys(
    Params, _flatten_with_keys, from_leaves, lambda p: (tuple(getattr(p, k) for k in ARRAY_FIELDS), p.profile)
)


def paper_params(**overrides) -> Params:
    """Section 5.2 (the Fig 14 run), with the nonlinear plant.

    Sources: ``a1..a7, l1, l2, mu``: section 5.2. ``k_e = 1000``, ``k_P = 50``,
    ``k_V = 1``, ``k_FP = 1``, ``k_FV = 0.01``: section 5.1 (5.2 names no others).
    ``k_k = 24000``, ``k_c = 500``: section 5.2. ``h = -0.005`` m: the 5 mm cavity of
    section 5.2 in this package's sign convention (``h < 0`` lowers the surface),
    starting at ``x_defect = 0.28`` m (section 5.2). Trajectory and ``F_end = -10``:
    Table 1. Chosen here: ``w_edge = 1 mm`` (the paper gives no edge shape), the force
    filter ``w_f = 2000 rad/s``, ``zeta_f = 1`` (critically damped; the paper asks for
    a filter but gives none), ``L_defect = 0.05`` m (unused by the step profile).
    """
    check_field_names(overrides)
    return Params(**overrides)


def case_study_params(**overrides) -> Params:
    """Section 5.1 (Figs 10-12): the linear case studies.

    Sources: ``k_e = 1000``, ``h = -0.005``, ``k_P = 50``, ``k_V = 1``, ``k_FP = 1``,
    ``k_FV = 0.01``: section 5.1. ``k_c = 50``: Fig 10. ``k_k = 500``: Fig 11 (and
    the middle value of Fig 10). The rest as in ``paper_params``.
    """
    base = dict(k_k=500.0, k_c=50.0)
    base.update(overrides)
    check_field_names(overrides)
    return Params(**base)


@takes_params
def k_e_hat(p: Params):
    """The controller's estimate of the stiffness, ``k_e (1 + k_e_error)`` [N/m]."""
    return p.k_e * (1.0 + p.k_e_error)


@takes_params
def xi_0(p: Params):
    """Environment deformation under the demanded force, ``xi_0 = F_end / k_e`` [m] (eq 30), as the
    controller computes it: with its stiffness estimate ``k_e_hat`` (``k_e`` unless ``k_e_error``)."""
    return p.F_end / k_e_hat(p)
