"""The linear models of docs/model.md §6 against independent constructions.

- ``linearize``'s ``(A, B)`` against the Jacobian (``jax.jacfwd``) of the nonlinear
  ``forward_dynamics`` at the target, and against ``A = [[0, I], [-M⁻¹K, -M⁻¹C]]``,
  ``B = [[0], [M⁻¹E]]`` assembled from the quadrature Lagrangian of
  ``tests/_reference.py`` (whose parameters are the paper's numbers, not read back);
- ``decoupled_model``'s ``Mh, Ef, A_f, B_f`` against their definition from the
  reference's blocks of ``M`` and ``E``;
- modal damping (``zeta != 0``): ``damping_matrix``, the ``-C zd`` term of the forward
  dynamics and the ``-M⁻¹C`` block of both linear models, against the reference;
- ``output_matrix``.

Every model here is the paper robot, undamped and with a different damping ratio per
link; nothing is integrated.
"""

from __future__ import annotations

import _reference as R
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import RTOL_MODEL

import jaxflex as jf

DAMPING = (0.02, 0.05)  # modal damping ratio per link, one different value per link
# The Jacobian by forward-mode autodiff (through the Cholesky solve of the forward
# dynamics) and linearize's blocks (LAPACK solves with M): the same numbers by two
# routes, apart by rounding amplified by cond(M) ~ 1e3; measured 3e-13 per block.
RTOL_JACOBIAN = 1e-11


def _rel(a, b):
    a, b = np.asarray(a), np.asarray(b)
    return float(np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-300))


def _blocks(X, n):
    """The four ``n x n``-row blocks of a ``(2n, k)`` matrix."""
    return {"top-left": X[:n, :n], "top-right": X[:n, n:], "bottom-left": X[n:, :n],
            "bottom-right": X[n:, n:]} if X.shape[1] == 2 * n else {"top": X[:n], "bottom": X[n:]}


def _assert_blocks_close(got, want, n, rtol):
    """Each block relative to its own size (the blocks differ by 1e6 in scale); a zero
    block must be exactly zero."""
    for name, g in _blocks(np.asarray(got), n).items():
        w = _blocks(np.asarray(want), n)[name]
        if not np.any(w):
            assert np.all(np.asarray(g) == 0.0), name
        else:
            assert _rel(g, w) < rtol, (name, _rel(g, w))


@pytest.fixture(scope="module", params=["undamped", "damped"])
def case(request):
    """``(robot, reference params, y*, z*)``; the reference built from docs/model.md §5."""
    zeta = DAMPING if request.param == "damped" else (0.0, 0.0)
    robot = jf.Robot.paper(damping_ratio=list(zeta))
    params = R.paper_params(damping_ratio=zeta)
    maneuver = jf.Maneuver.paper()
    return robot, params, maneuver.y_target, np.asarray(maneuver.target_state(robot))


@pytest.fixture(scope="module")
def reference_terms(case):
    """The reference's ``M, E, K, C`` at the target."""
    robot, params, _, z_star = case
    M, _, E = (np.asarray(a) for a in R.terms(params, z_star, np.zeros(robot.n)))
    return M, E, np.asarray(R.stiffness_matrix(params)), R.damping_matrix(params)


@eqx.filter_jit
def _jacobians(robot, x, u):
    """``d(zd, zdd)/dx`` and ``d(zd, zdd)/du`` of the nonlinear model at ``(x, u)``; one
    compile serves both cases (the damping ratio is an array leaf of the robot)."""
    n = robot.n

    def f(x, u):
        return jnp.concatenate([x[n:], jf.forward_dynamics(robot, x[:n], x[n:], u)])

    return jax.jacfwd(f, argnums=(0, 1))(x, u)


def test_linearize_is_the_jacobian_of_the_forward_dynamics(case):
    robot, _, y_star, z_star = case
    n = robot.n

    x_star = jnp.concatenate([jnp.asarray(z_star), jnp.zeros(n)])
    A_ad, B_ad = _jacobians(robot, x_star, jnp.zeros(robot.m))
    A, B = jf.linearize(robot, y_star)
    _assert_blocks_close(A, A_ad, n, RTOL_JACOBIAN)
    _assert_blocks_close(B, B_ad, n, RTOL_JACOBIAN)


def test_linearize_against_the_reference_model(case, reference_terms):
    robot, _, y_star, _ = case
    M, E, K, C = reference_terms
    n = robot.n
    A_ref = np.block([[np.zeros((n, n)), np.eye(n)],
                      [-np.linalg.solve(M, K), -np.linalg.solve(M, C)]])
    B_ref = np.concatenate([np.zeros((n, robot.m)), np.linalg.solve(M, E)])
    A, B = jf.linearize(robot, y_star)
    _assert_blocks_close(A, A_ref, n, RTOL_MODEL)
    _assert_blocks_close(B, B_ref, n, RTOL_MODEL)


def test_decoupled_model_from_its_definition(case, reference_terms):
    """docs/model.md §6.2: ``Mh = M22 - E21 E11⁻¹ M12``, ``Ef = E22 - E21 E11⁻¹ E12``,
    ``A_f = [[0, I], [-Mh⁻¹K1, -Mh⁻¹C1]]``, ``B_f = [[0], [Mh⁻¹Ef]]``."""
    robot, _, y_star, _ = case
    M, E, K, C = reference_terms
    p, nq, s = robot.p, robot.nq, robot.n_actuators
    Mh = M[p:, p:] - E[p:, :p] @ np.linalg.solve(E[:p, :p], M[:p, p:])
    Ef = E[p:, p:] - E[p:, :p] @ np.linalg.solve(E[:p, :p], E[:p, p:])
    K1, C1 = K[p:, p:], C[p:, p:]
    A_f = np.block([[np.zeros((nq, nq)), np.eye(nq)],
                    [-np.linalg.solve(Mh, K1), -np.linalg.solve(Mh, C1)]])
    B_f = np.concatenate([np.zeros((nq, s)), np.linalg.solve(Mh, Ef)])
    model = jf.decoupled_model(robot, y_star)
    assert _rel(model.Mh, Mh) < RTOL_MODEL
    assert _rel(model.Ef, Ef) < RTOL_MODEL
    _assert_blocks_close(model.A_f, A_f, nq, RTOL_MODEL)
    _assert_blocks_close(model.B_f, B_f, nq, RTOL_MODEL)
    # E21 != 0 (joint torque on a deflected slope): Mh is not M22, nor symmetric.
    assert _rel(Mh, M[p:, p:]) > 1e-3 and _rel(Mh, Mh.T) > 1e-6


def test_damping_matrix_and_the_damping_force_against_the_reference(case):
    robot, params, _, _ = case
    C = np.asarray(jf.damping_matrix(robot))
    C_ref = R.damping_matrix(params)
    if params.damping_ratio == (0.0, 0.0):
        assert np.all(C == 0.0)
    else:
        assert _rel(C, C_ref) < RTOL_MODEL
        assert np.all(np.diag(C_ref)[robot.p:] > 0)
    # The forward dynamics carry -C zd: at a moving, deflected state, against the
    # reference's M⁻¹(E u - h - K z - C zd).
    rng = np.random.default_rng(4)
    z = np.concatenate([np.asarray(jf.Maneuver.paper().y0), 0.02 * rng.standard_normal(robot.nq)])
    zd = rng.standard_normal(robot.n)
    u = rng.standard_normal(robot.m)
    zdd = eqx.filter_jit(jf.forward_dynamics)(robot, z, zd, u)
    assert _rel(zdd, R.forward_dynamics(params, z, zd, u)) < RTOL_MODEL


def test_output_matrix_picks_the_rigid_coordinates():
    for robot in (jf.Robot.paper(), jf.Robot.make(3, 1)):
        C0 = np.asarray(jf.output_matrix(robot))
        assert C0.shape == (robot.p, robot.n)
        z = np.random.default_rng(robot.n).standard_normal(robot.n)
        # y = (x0, y0, th_0, th_1 .. th_N): the first p coordinates, nothing of q.
        np.testing.assert_array_equal(C0 @ z, z[: robot.p])
        np.testing.assert_array_equal(C0[:, robot.p:], 0.0)
