"""cfc_jax: a differentiable, batched JAX simulator of the combined force-control
strategy for robotized machining of flexible surfaces with defects.

After P. Gierlak, "Combined strategy for control of interaction force between
manipulator and flexible environment", Acta Mechanica et Automatica (2017); equation
numbers in the docstrings are the article's. What the code relies on beyond the
article is in ``docs/model_notes.md`` and ``docs/perf_notes.md``.
"""

from ._arm import TWO_LINK, Arm, PlanarTwoLink
from ._board import Board
from ._checks import InputError
from ._closed_form import (
    CLOSED_FORM_UNITS,
    ClosedForm,
    SteadyState,
    Twin,
    closed_form,
    contact_margin,
    edge_jump,
    peak_rate,
    rest_bias,
    sharp_edge,
    steady_state,
    twin,
)
from ._closed_loop import MODELS, FullState, ReducedState, initial_state, reduced_normal_rate
from ._compile import compiler_options, loop_kernels, use_host_devices, use_loop_kernels
from ._controller import combined_force_control
from ._costs import AGGREGATES, TrackingCost, tracking_cost
from ._environment import contact, surface
from ._integrators import INTEGRATORS
from ._io import CfcWarning, code_version, package_version
from ._metrics import METRIC_UNITS, rollout_metrics, settled
from ._optimize import OptimizePlan, OptimizeResult, adam_optimizer, default_optimizer, optimize_gains, plan_optimize
from ._params import FIELDS, PROFILES, UNITS, Params, case_study_params, k_e_hat, paper_params, xi_0
from ._pareto import ParetoFront, pareto_front
from ._planning import CHECKPOINTS, DEFAULT_DT, reverse_checkpoint
from ._processes import ProcessLost, ProcessStopped, start_processes
from ._rollout import Rollout, simulate
from ._sincos import sincos
from ._stability import max_stable_dt, max_stable_dts, modes
from ._sweep import SweepPlan, SweepResult, plan_sweep, sweep
from ._trajectory import desired_tangential
from ._workspace import check_workspace

__version__ = package_version()

__all__ = [
    "AGGREGATES",
    "CHECKPOINTS",
    "CLOSED_FORM_UNITS",
    "DEFAULT_DT",
    "FIELDS",
    "INTEGRATORS",
    "METRIC_UNITS",
    "MODELS",
    "PROFILES",
    "TWO_LINK",
    "UNITS",
    "Arm",
    "Board",
    "CfcWarning",
    "ClosedForm",
    "FullState",
    "InputError",
    "OptimizePlan",
    "OptimizeResult",
    "Params",
    "ParetoFront",
    "PlanarTwoLink",
    "ProcessLost",
    "ProcessStopped",
    "ReducedState",
    "Rollout",
    "SteadyState",
    "SweepPlan",
    "SweepResult",
    "TrackingCost",
    "Twin",
    "adam_optimizer",
    "case_study_params",
    "check_workspace",
    "closed_form",
    "code_version",
    "combined_force_control",
    "compiler_options",
    "contact",
    "contact_margin",
    "default_optimizer",
    "desired_tangential",
    "edge_jump",
    "initial_state",
    "k_e_hat",
    "loop_kernels",
    "max_stable_dt",
    "max_stable_dts",
    "modes",
    "optimize_gains",
    "paper_params",
    "pareto_front",
    "peak_rate",
    "sharp_edge",
    "plan_optimize",
    "plan_sweep",
    "reduced_normal_rate",
    "rest_bias",
    "reverse_checkpoint",
    "rollout_metrics",
    "settled",
    "simulate",
    "sincos",
    "start_processes",
    "steady_state",
    "surface",
    "sweep",
    "tracking_cost",
    "twin",
    "use_host_devices",
    "use_loop_kernels",
    "xi_0",
]
