"""jaxflex: differentiable simulation and gain tuning of free-flying flexible robots.

``import jaxflex`` turns on float64 in JAX (``jax_enable_x64``), which the physics
needs, and changes no other setting of the process. :func:`configure` makes the
settings a program running many simulations on a CPU wants (persistent compilation
cache, XLA:CPU flags, single-threaded LAPACK, equinox's NaN error mode); the
``jaxflex`` command calls it. Plotting (``jaxflex.plot``, :func:`animate`,
:func:`reproduce`) and the notebook explorer load matplotlib on first use, never at
import.
"""

import importlib as _importlib
import importlib.metadata

from ._batch import gains_then_vmap as gains_then_vmap
from ._config import configure as configure  # first: it turns on x64
from ._controllers import STABILIZERS as STABILIZERS
from ._controllers import AbstractController as AbstractController
from ._controllers import OpenLoop as OpenLoop
from ._controllers import PaperController as PaperController
from ._controllers import Prepared as Prepared
from ._controllers import Stabilizer as Stabilizer
from ._controllers import closed_loop_eigenvalues as closed_loop_eigenvalues
from ._controllers import paper_composite_weights as paper_composite_weights
from ._controllers import paper_controller as paper_controller
from ._controllers import paper_decoupled_weights as paper_decoupled_weights
from ._linearize import DecoupledModel as DecoupledModel
from ._linearize import Linearization as Linearization
from ._linearize import decoupled_model as decoupled_model
from ._linearize import linearize as linearize
from ._maneuver import Maneuver as Maneuver
from ._maneuver import reference as reference
from ._maneuver import s_curve as s_curve
from ._mechanics import arm_points as arm_points
from ._mechanics import bias_forces as bias_forces
from ._mechanics import center_of_mass as center_of_mass
from ._mechanics import damping_matrix as damping_matrix
from ._mechanics import energy as energy
from ._mechanics import forward_dynamics as forward_dynamics
from ._mechanics import input_matrix as input_matrix
from ._mechanics import mass_matrix as mass_matrix
from ._mechanics import momentum as momentum
from ._mechanics import output_matrix as output_matrix
from ._mechanics import payload_position as payload_position
from ._mechanics import stiffness_matrix as stiffness_matrix
from ._mechanics import tip_deflections as tip_deflections
from ._metrics import Metrics as Metrics
from ._metrics import trajectory_metrics as trajectory_metrics
from ._modes import cantilever_roots as cantilever_roots
from ._modes import mode_curvature as mode_curvature
from ._modes import mode_shape as mode_shape
from ._modes import mode_slope as mode_slope
from ._montecarlo import AbstractScatter as AbstractScatter
from ._montecarlo import MonteCarloResult as MonteCarloResult
from ._montecarlo import Sample as Sample
from ._montecarlo import Scatter as Scatter
from ._montecarlo import monte_carlo as monte_carlo
from ._montecarlo import save_npz as save_npz
from ._plant import Plant as Plant
from ._riccati import LQRResult as LQRResult
from ._riccati import care as care
from ._riccati import lqr as lqr
from ._riccati import lyapunov as lyapunov
from ._robot import Actuator as Actuator
from ._robot import Robot as Robot
from ._simulate import SimulationError as SimulationError
from ._simulate import Status as Status
from ._simulate import Trajectory as Trajectory
from ._simulate import simulate as simulate
from ._simulate import simulate_batch as simulate_batch
from ._simulate import status_message as status_message
from ._solvers import StiffSwitch as StiffSwitch

# Loaded on first use (they need matplotlib, or ipywidgets for the explorer).
_LAZY = {
    "animate": ("jaxflex.plot._animate", "animate"),
    "reproduce": ("jaxflex.plot._reproduce", "reproduce"),
    "explore": ("jaxflex.plot._explore", "explore"),
    "plot": ("jaxflex.plot", None),
}


def __getattr__(name):
    if name in _LAZY:
        module, attr = _LAZY[name]
        mod = _importlib.import_module(module)
        return mod if attr is None else getattr(mod, attr)
    raise AttributeError(f"module 'jaxflex' has no attribute {name!r}")


def __dir__():
    return sorted([*globals(), *_LAZY])


try:
    __version__ = importlib.metadata.version("jaxflex")
except importlib.metadata.PackageNotFoundError:  # running from a source tree
    __version__ = "0.0.0"
