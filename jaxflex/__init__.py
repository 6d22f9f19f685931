"""jaxflex: differentiable simulation and gain tuning of free-flying flexible robots.

Importing jaxflex turns on float64 in JAX (``jax_enable_x64``): the physics is
computed in double precision throughout.
"""

import importlib.metadata

import jax as _jax

_jax.config.update("jax_enable_x64", True)

from ._controllers import STABILIZERS as STABILIZERS
from ._controllers import AbstractController as AbstractController
from ._controllers import OpenLoop as OpenLoop
from ._controllers import PaperController as PaperController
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
from ._modes import cantilever_roots as cantilever_roots
from ._modes import mode_curvature as mode_curvature
from ._modes import mode_shape as mode_shape
from ._modes import mode_slope as mode_slope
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

try:
    __version__ = importlib.metadata.version("jaxflex")
except importlib.metadata.PackageNotFoundError:  # running from a source tree
    __version__ = "0.0.0"
