"""Linearization at the target and the decoupled flexible-mode reduction, docs/model.md §6.

At the target ``x* = (y*, q = 0, zd = 0)`` the velocity products and the
dependence of ``E`` on ``th_0`` multiply zeros, so

    A = [[0, I], [-M*^-1 K, -M*^-1 C]],   B = [[0], [M*^-1 E(th_0*)]],

with ``C`` the (default zero) modal damping; docs/model.md's ``A`` is the ``C = 0`` case.
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax.numpy as jnp

from ._checks import check_finite, check_instance, check_shape
from ._custom_types import Array, Float
from ._mechanics import (
    _damping_diag,
    _embed_diag,
    _input_matrix,
    _mass_matrix,
    _stiffness_diag,
)
from ._robot import Robot, validate_robot


class Linearization(NamedTuple):
    """``x' = A (x - x*) + B u`` with ``x = (z, zd)``."""

    A: Float[Array, "2n 2n"]
    B: Float[Array, "2n m"]


class DecoupledModel(NamedTuple):
    """Flexible-mode model with the rigid outputs held (``y'' = 0``), docs/model.md §6.2.

    ``Mh q'' + C1 q' + K1 q = Ef u_f``; ``x_f = (q, q')``, ``x_f' = A_f x_f + B_f u_f``.
    """

    Mh: Float[Array, "nq nq"]
    Ef: Float[Array, "nq s"]
    A_f: Float[Array, "2nq 2nq"]
    B_f: Float[Array, "2nq s"]


def _target_z(robot: Robot, y_star):
    return jnp.concatenate([jnp.asarray(y_star, float), jnp.zeros(robot.nq)])


def _linearize(robot: Robot, y_star) -> Linearization:
    n = robot.n
    z = _target_z(robot, y_star)
    M = _mass_matrix(robot, z)
    K = _embed_diag(robot, _stiffness_diag(robot))
    C = _embed_diag(robot, _damping_diag(robot))
    Minv_K = jnp.linalg.solve(M, K)
    Minv_C = jnp.linalg.solve(M, C)
    Minv_E = jnp.linalg.solve(M, _input_matrix(robot, z))
    A = jnp.block([[jnp.zeros((n, n)), jnp.eye(n)], [-Minv_K, -Minv_C]])
    B = jnp.concatenate([jnp.zeros((n, robot.m)), Minv_E], axis=0)
    return Linearization(A, B)


def _decoupled_model(robot: Robot, y_star) -> DecoupledModel:
    p, nq = robot.p, robot.nq
    z = _target_z(robot, y_star)
    M = _mass_matrix(robot, z)
    E = _input_matrix(robot, z)
    M12, M22 = M[:p, p:], M[p:, p:]
    E11, E12 = E[:p, :p], E[:p, p:]
    E21, E22 = E[p:, :p], E[p:, p:]
    Mh = M22 - E21 @ jnp.linalg.solve(E11, M12)
    Ef = E22 - E21 @ jnp.linalg.solve(E11, E12)
    K1 = jnp.diag(_stiffness_diag(robot))
    C1 = jnp.diag(_damping_diag(robot))
    A_f = jnp.block(
        [[jnp.zeros((nq, nq)), jnp.eye(nq)], [-jnp.linalg.solve(Mh, K1), -jnp.linalg.solve(Mh, C1)]]
    )
    B_f = jnp.concatenate([jnp.zeros((nq, robot.n_actuators)), jnp.linalg.solve(Mh, Ef)], axis=0)
    return DecoupledModel(Mh, Ef, A_f, B_f)


def _check(robot, y_star):
    check_instance("robot", robot, Robot, "a jaxflex.Robot")
    validate_robot(robot)
    check_shape("y_star", y_star, (robot.p,))
    check_finite("y_star", y_star)


_linearize_jit = eqx.filter_jit(_linearize)
_decoupled_jit = eqx.filter_jit(_decoupled_model)


def linearize(robot: Robot, y_star) -> Linearization:
    """``(A, B)`` of the model linearized at the target outputs ``y_star`` (m, rad).

    Raises:
        ValueError: ``y_star`` is not of shape (p,) or is not finite.
    """
    _check(robot, y_star)
    return _linearize_jit(robot, jnp.asarray(y_star, float))


def decoupled_model(robot: Robot, y_star) -> DecoupledModel:
    """``(Mh, Ef, A_f, B_f)`` of docs/model.md §6.2 at the target outputs ``y_star``.

    Raises:
        ValueError: ``y_star`` has the wrong shape, or the robot has no modes/actuators.
    """
    _check(robot, y_star)
    if robot.nq == 0 or robot.n_actuators == 0:
        raise ValueError(
            f"decoupled_model needs flexible links and link actuators; robot has "
            f"n_modes = {robot.n_modes}, n_actuators = {robot.n_actuators}"
        )
    return _decoupled_jit(robot, jnp.asarray(y_star, float))
