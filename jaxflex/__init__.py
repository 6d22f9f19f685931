"""jaxflex: differentiable simulation and gain tuning of free-flying flexible robots.

Importing jaxflex turns on float64 in JAX (``jax_enable_x64``): the physics is
computed in double precision throughout.

It also turns on JAX's persistent compilation cache (in ``~/.cache/jaxflex/xla``,
or ``$JAXFLEX_CACHE_DIR``) unless the user configured one already or set
``JAXFLEX_COMPILATION_CACHE=0``: a closed-loop simulation takes tens of seconds to
compile on a small CPU, and the second ``jaxflex reproduce`` should not pay it again.
For the compiled programs to be cacheable they must hold no host callbacks, so
jaxflex asks equinox (if it is not imported yet and the user set nothing) for
``EQX_ON_ERROR=nan``: diffrax's in-graph sanity checks (save times inside
``[t0, t1]``, ...) then return NaN instead of calling back to Python. jaxflex checks
all of those inputs in Python before integrating, and reports a NaN that reaches a
simulation as its ``Status.NONFINITE``.
"""

import importlib.metadata
import os as _os
import sys as _sys

if "equinox" not in _sys.modules:
    _os.environ.setdefault("EQX_ON_ERROR", "nan")
if "numpy" not in _sys.modules:
    # The LAPACK behind JAX's CPU linear algebra: multi-threaded solves of the small
    # matrices here (n <= 40) only add synchronization cost.
    _os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")


# XLA:CPU settings measured on the paper robot (jaxflex/_xla.py): the plain scheduler
# for every program, here, before JAX starts its CPU backend; and the classic code
# generator for the forward simulation programs, as their compiler option.
from . import _xla  # noqa: E402

_xla.set_cpu_flags()

import jax as _jax  # noqa: E402

_jax.config.update("jax_enable_x64", True)
if (
    _os.environ.get("JAXFLEX_COMPILATION_CACHE", "1") != "0"
    and _jax.config.jax_compilation_cache_dir is None
):
    _jax.config.update(
        "jax_compilation_cache_dir",
        _os.environ.get(
            "JAXFLEX_CACHE_DIR", _os.path.join(_os.path.expanduser("~"), ".cache", "jaxflex", "xla")
        ),
    )
    _jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)

from ._controllers import STABILIZERS as STABILIZERS
from ._controllers import AbstractController as AbstractController
from ._controllers import OpenLoop as OpenLoop
from ._controllers import PaperController as PaperController
from ._controllers import Prepared as Prepared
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
from ._reproduce import reproduce as reproduce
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


def __getattr__(name):
    # Plotting and animation need matplotlib: loaded on first use, never at import.
    if name == "animate":
        from ._animate import animate

        return animate
    if name == "plot":
        import importlib

        return importlib.import_module(".plot", __name__)
    if name == "explore":  # the notebook explorer needs ipywidgets and matplotlib
        from ._explore import explore

        return explore
    raise AttributeError(f"module 'jaxflex' has no attribute {name!r}")


try:
    __version__ = importlib.metadata.version("jaxflex")
except importlib.metadata.PackageNotFoundError:  # running from a source tree
    __version__ = "0.0.0"
