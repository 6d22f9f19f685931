"""The plant at one state and the closed-loop right-hand side (docs/model.md §3–§4).

:class:`Plant` gathers ``M``, the unforced generalized force ``f0`` and the input
matrix ``E`` at one state, so that a control law makes ONE solve with ``M`` (one
Cholesky factorization) of only the columns it needs; :func:`closed_loop` is the
acceleration and the inputs of a controller on the robot, what the integrator calls.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp

from ._custom_types import Array, Float
from ._linalg import matvec, spd_solve
from ._mechanics import _damping_diag, _input_matrix, _mass_and_bias, _stiffness_diag
from ._robot import Robot


class Plant(eqx.Module):
    """The plant at one state: ``M``, ``f0`` and ``E``.

    ``f0 = -h - K q - C qd`` is the unforced generalized force, so the dynamics are
    ``M zdd = f0 + E u``. A law should gather its right-hand sides into one
    :meth:`solve` (one factorization of ``M``); it pays only for the columns it asks for.
    """

    M: Float[Array, "n n"]
    f0: Float[Array, " n"]
    E: Float[Array, "n m"]

    def solve(self, b):
        """``M^-1 b`` for ``b`` (n,) or (n, k) (elementwise Cholesky, :func:`spd_solve`)."""
        return spd_solve(self.M, b)

    def acceleration(self, u):
        """``zdd = M^-1 (f0 + E u)``."""
        return self.solve(self.f0 + matvec(self.E, u))

    @property
    def S0(self):
        """``M^-1 f0``, (n,)."""
        return self.solve(self.f0)

    @property
    def SE(self):
        """``M^-1 E``, (n, m)."""
        return self.solve(self.E)


def solve_plant(robot: Robot, z, zd) -> Plant:
    """``Plant`` at ``(z, zd)``: ``M``, ``f0`` and ``E``."""
    M, h = _mass_and_bias(robot, z, zd)
    p = robot.p
    elastic = _stiffness_diag(robot) * z[p:] + _damping_diag(robot) * zd[p:]
    f0 = -h - jnp.concatenate([jnp.zeros(p), elastic])
    return Plant(M=M, f0=f0, E=_input_matrix(robot, z))


def closed_loop(controller, phase, t, z, zd, xs, robot, maneuver, prepared):
    """``(zdd, u)`` of the closed loop at one state (one factorization of ``M``)."""
    plant = solve_plant(robot, z, zd)
    u, zdd = controller.control_and_acceleration(phase, t, z, zd, xs, robot, maneuver,
                                                 prepared, plant)
    return zdd, u
