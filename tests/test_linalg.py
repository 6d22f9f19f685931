"""The elementwise small solves of jaxflex/_linalg.py against NumPy's LAPACK."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxflex  # noqa: F401  (float64)
from jaxflex._linalg import (
    cholesky_factor,
    cholesky_solve,
    cholesky_substitute,
    gauss_solve,
    lu_solve,
    matvec,
    spd_solve,
)

RTOL = 1e-12  # relative to the condition-scaled size of the answer


def _spd(n, seed):
    rng = np.random.default_rng(seed)
    X = rng.standard_normal((n, n))
    return X @ X.T + 0.1 * np.eye(n), rng.standard_normal((n, 3))


@pytest.mark.parametrize("n", [1, 2, 5, 9, 14])
def test_cholesky_solve_matches_numpy(n):
    M, b = _spd(n, n)
    scale = np.linalg.cond(M) * np.abs(np.linalg.solve(M, b)).max()
    np.testing.assert_allclose(cholesky_solve(M, b), np.linalg.solve(M, b), atol=RTOL * scale)
    np.testing.assert_allclose(cholesky_solve(M, b[:, 0]), np.linalg.solve(M, b[:, 0]),
                               atol=RTOL * scale)


def test_cholesky_of_an_indefinite_matrix_is_nan():
    out = cholesky_solve(np.diag([1.0, -1.0, 2.0]), np.ones(3))
    assert np.isnan(np.asarray(out)).any()


@pytest.mark.parametrize("n", [1, 2, 5, 8])
def test_gauss_solve_matches_numpy(n):
    rng = np.random.default_rng(10 + n)
    A, b = rng.standard_normal((n, n)), rng.standard_normal(n)
    x, det = gauss_solve(A, b)
    scale = np.linalg.cond(A) * np.abs(np.linalg.solve(A, b)).max()
    np.testing.assert_allclose(x, np.linalg.solve(A, b), atol=RTOL * scale)
    np.testing.assert_allclose(det, np.linalg.det(A), rtol=1e-12)


def test_gauss_solve_needs_and_does_pivoting():
    """A zero leading entry: elimination without row swaps would divide by zero."""
    A = np.array([[0.0, 2.0, 1.0], [1.0, 1.0, 0.0], [3.0, 0.0, 1.0]])
    b = np.array([1.0, 2.0, 3.0])
    x, det = gauss_solve(A, b)
    np.testing.assert_allclose(x, np.linalg.solve(A, b), rtol=1e-14)
    np.testing.assert_allclose(det, np.linalg.det(A), rtol=1e-14)


def test_singular_matrix_is_reported_by_det():
    """The documented behaviour: a singular A gives det 0 (or NaN) and a non-finite x.

    Here the elimination is exact (the second pivot is 4 - 2 * 2 = 0 in floating
    point), so det is exactly 0: a NaN det would be a broken elimination, not this
    matrix, and fails. Callers test ``~(|det| > tol)``, which also holds.
    """
    A = np.array([[1.0, 2.0], [2.0, 4.0]])
    x, det = gauss_solve(A, np.ones(2))
    assert float(det) == 0.0, det
    assert not np.all(np.isfinite(np.asarray(x)))
    # Nearly singular: det is small and finite, x finite (no false alarm).
    x, det = gauss_solve(A + np.diag([0.0, 1e-9]), np.ones(2))
    np.testing.assert_allclose(float(det), 1e-9, rtol=1e-6)
    assert np.all(np.isfinite(np.asarray(x)))


@pytest.mark.slow
def test_vmap_and_grad_agree_with_lapack():
    rng = np.random.default_rng(3)
    A = jnp.asarray(rng.standard_normal((4, 5, 5)) + 3 * np.eye(5))
    b = jnp.asarray(rng.standard_normal((4, 5)))
    np.testing.assert_allclose(jax.vmap(lambda a, c: gauss_solve(a, c)[0])(A, b),
                               jnp.linalg.solve(A, b[..., None])[..., 0], rtol=1e-12)
    M = jnp.einsum("bij,bkj->bik", A, A)
    np.testing.assert_allclose(jax.vmap(cholesky_solve)(M, b),
                               jnp.linalg.solve(M, b[..., None])[..., 0], rtol=1e-11)
    g_ours = jax.grad(lambda a: jnp.sum(gauss_solve(a, b[0])[0] ** 2))(A[0])
    g_lapack = jax.grad(lambda a: jnp.sum(jnp.linalg.solve(a, b[0]) ** 2))(A[0])
    np.testing.assert_allclose(g_ours, g_lapack, rtol=1e-10)
    # The Cholesky reads the lower triangle only: compare along symmetric directions.
    S = rng.standard_normal((5, 5))
    S = S + S.T
    g_ours = jax.grad(lambda m: jnp.sum(cholesky_solve(m, b[0]) ** 2))(M[0])
    g_lapack = jax.grad(lambda m: jnp.sum(jnp.linalg.solve(m, b[0]) ** 2))(M[0])
    np.testing.assert_allclose(jnp.vdot(g_ours, S), jnp.vdot(g_lapack, S), rtol=1e-9)


def test_cholesky_factor_and_substitute_reuse_one_factor():
    rng = np.random.default_rng(7)
    A = rng.standard_normal((6, 6))
    M = A @ A.T + 6 * np.eye(6)
    L = np.asarray(cholesky_factor(M))
    np.testing.assert_allclose(L, np.linalg.cholesky(M), rtol=1e-12, atol=1e-12)
    for b in (rng.standard_normal(6), rng.standard_normal((6, 3))):
        np.testing.assert_allclose(cholesky_substitute(L, b), np.linalg.solve(M, b),
                                   rtol=1e-10, atol=1e-12)


def test_matvec_matches_numpy():
    rng = np.random.default_rng(8)
    A, x = rng.standard_normal((4, 7)), rng.standard_normal(7)
    np.testing.assert_allclose(matvec(A, x), A @ x, rtol=1e-14, atol=1e-14)


@pytest.mark.slow
def test_custom_derivatives_of_the_solves_match_lapack_and_finite_differences():
    # spd_solve and lu_solve define their derivative as a solve (custom_jvp). Check
    # reverse mode against LAPACK's autodiff, forward mode against central
    # differences, both for the matrix and the right-hand side, and under vmap.
    rng = np.random.default_rng(11)
    A = jnp.asarray(rng.standard_normal((5, 5)) + 2 * np.eye(5))
    M = A @ A.T + np.eye(5)
    b = jnp.asarray(rng.standard_normal(5))
    B = jnp.asarray(rng.standard_normal((5, 3)))
    S = jnp.asarray(rng.standard_normal((5, 5)))
    S = S + S.T  # M is symmetric: perturb it symmetrically
    cases = [
        (spd_solve, jnp.linalg.solve, M, b, S),
        (spd_solve, jnp.linalg.solve, M, B, S),
        (lu_solve, jnp.linalg.solve, A, b,
         jnp.asarray(rng.standard_normal((5, 5)))),
    ]
    for ours, lapack, X, c, dX in cases:
        w = jnp.asarray(rng.standard_normal(c.shape))
        for argnum in (0, 1):
            g_ours = jax.grad(lambda *a: jnp.sum(w * ours(*a)), argnums=argnum)(X, c)
            g_ref = jax.grad(lambda *a: jnp.sum(w * lapack(*a)), argnums=argnum)(X, c)
            if argnum == 0 and ours is not lu_solve:  # symmetric directions only
                g_ours, g_ref = jnp.sum(g_ours * S), jnp.sum(g_ref * S)
            np.testing.assert_allclose(g_ours, g_ref, rtol=1e-10, atol=1e-12)
        dc = jnp.asarray(rng.standard_normal(c.shape))
        _, tangent = jax.jvp(ours, (X, c), (dX, dc))
        h = 1e-6
        fd = (ours(X + h * dX, c + h * dc) - ours(X - h * dX, c - h * dc)) / (2 * h)
        np.testing.assert_allclose(tangent, fd, rtol=1e-7, atol=1e-9)
    batched = jax.vmap(jax.grad(lambda a, c: jnp.sum(lu_solve(a, c) ** 2)))(
        jnp.stack([A, A.T]), jnp.stack([b, -b]))
    np.testing.assert_allclose(
        batched[1], jax.grad(lambda a: jnp.sum(jnp.linalg.solve(a, -b) ** 2))(A.T),
        rtol=1e-10)
