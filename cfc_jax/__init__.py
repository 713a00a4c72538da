"""cfc_jax: a differentiable, batched JAX simulator of the combined force-control
strategy for robotized machining of flexible surfaces with defects."""

import importlib.metadata

from ._closed_form import ClosedForm as ClosedForm
from ._closed_form import SteadyState as SteadyState
from ._closed_form import closed_form as closed_form
from ._closed_form import contact_margin as contact_margin
from ._closed_form import edge_jump as edge_jump
from ._closed_form import peak_rate as peak_rate
from ._closed_form import steady_state as steady_state
from ._closed_loop import FullState as FullState
from ._closed_loop import ReducedState as ReducedState
from ._closed_loop import initial_state as initial_state
from ._controller import combined_force_control as combined_force_control
from ._environment import contact as contact
from ._environment import surface as surface
from ._optimize import OptimizeResult as OptimizeResult
from ._optimize import ParetoFront as ParetoFront
from ._optimize import adam_optimizer as adam_optimizer
from ._optimize import default_optimizer as default_optimizer
from ._optimize import optimize_gains as optimize_gains
from ._optimize import pareto_front as pareto_front
from ._optimize import tracking_cost as tracking_cost
from ._params import FIELDS as FIELDS
from ._params import PROFILES as PROFILES
from ._params import UNITS as UNITS
from ._params import Params as Params
from ._params import case_study_params as case_study_params
from ._params import paper_params as paper_params
from ._params import xi_0 as xi_0
from ._rollout import Rollout as Rollout
from ._rollout import simulate as simulate
from ._stability import max_stable_dt as max_stable_dt
from ._stability import modes as modes
from ._sweep import SweepResult as SweepResult
from ._sweep import rollout_metrics as rollout_metrics
from ._sweep import sweep as sweep
from ._sweep import use_host_devices as use_host_devices
from ._trajectory import desired_tangential as desired_tangential

try:
    __version__ = importlib.metadata.version("cfc_jax")
except importlib.metadata.PackageNotFoundError:  # running from a source tree
    __version__ = "0.0.0+unknown"
