"""Small dense solves written out in elementwise ``jnp`` (no LAPACK custom calls).

The closed-loop right-hand side solves two small systems per evaluation: the mass
matrix ``M`` (SPD, n = 3 + N + N n_e, 9 for the paper robot) against ``[f0, E]``, and
the decoupling matrix ``D`` (p x p, 5 for the paper robot) in the inverse controller.

Why not ``jax.scipy.linalg.cho_solve`` / ``jnp.linalg.solve``:

* Under ``vmap`` on the CPU, a batched LAPACK call can deadlock jaxlib's thread pool
  (``jaxflex/_batch.py`` says when and why). So the simulation has no LAPACK call at
  all: under ``vmap`` an elementwise solve is just the vectorized axis of each
  operation, on any backend. (The LQR gains, which do call LAPACK, are solved one
  sample at a time before a batch's simulations: ``jaxflex.gains_then_vmap``.)
* The sizes are static and tiny, so the elimination unrolls at trace time into a few
  hundred fused elementwise operations (benchmarks/README.md measures the cost
  against LAPACK).

Every function is differentiable like any ``jnp`` code; :func:`spd_solve` and
:func:`lu_solve`, the ones the right-hand side uses, carry their own derivative (see
below).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def matvec(A, x):
    """``A @ x`` for a small ``A`` (r, c) and ``x`` (c,), written elementwise.

    On the CPU a ``dot`` of these tiny shapes is a kernel of its own (a library call
    with its dispatch cost); the product-and-sum form fuses with its neighbours.
    """
    return jnp.sum(A * x, axis=-1)


def cholesky_factor(M):
    """Lower Cholesky factor ``L`` of a symmetric positive definite ``M`` (n, n), ``M = L Lᵀ``.

    Column-oriented, unrolled over the static ``n``. A matrix that is not positive
    definite gives NaN (the square root of a negative pivot), as LAPACK's ``potrf``
    reports failure.
    """
    n = M.shape[-1]
    rows = jnp.arange(n)
    cols = []  # cols[j] = column j of L (zero above the diagonal)
    for j in range(n):
        s = M[:, j]
        for k in range(j):
            s = s - cols[k] * cols[k][j]
        d = jnp.sqrt(s[j])
        cols.append(jnp.where(rows >= j, s / d, 0.0))
    return jnp.stack(cols, axis=1)


def cholesky_substitute(L, b):
    """Solve ``L Lᵀ x = b`` given the factor ``L`` of :func:`cholesky_factor`; ``b`` (n,) or (n, k).

    Forward then back substitution, unrolled: ``2 n² k`` flops, so one factor serves
    several right-hand sides computed at different times.
    """
    n = L.shape[-1]
    vector = b.ndim == 1
    B = b[:, None] if vector else b
    y = []  # forward substitution, L y = b (rows of y)
    for i in range(n):
        s = B[i]
        for k in range(i):
            s = s - L[i, k] * y[k]
        y.append(s / L[i, i])
    x = [None] * n  # back substitution, Lᵀ x = y
    for i in reversed(range(n)):
        s = y[i]
        for k in range(i + 1, n):
            s = s - L[k, i] * x[k]
        x[i] = s / L[i, i]
    X = jnp.stack(x)
    return X[:, 0] if vector else X


def cholesky_solve(M, b):
    """Solve ``M x = b`` for a symmetric positive definite ``M`` (n, n); ``b`` (n,) or (n, k).

    :func:`cholesky_factor` then :func:`cholesky_substitute`; NaN if ``M`` is not
    positive definite.
    """
    return cholesky_substitute(cholesky_factor(M), b)


def _eliminate(Ab, n):
    """Gauss elimination with partial pivoting on the first ``n`` columns of ``Ab``.

    ``Ab`` is ``A`` (n, n) or an augmented ``[A | B]`` (n, n + k); the extra columns
    are carried through the row swaps and eliminations. Unrolled over the static ``n``.

    Returns:
        ``(Ab, steps, det)``: the eliminated matrix (upper triangular in its first ``n``
        columns), per column ``j`` the one-hot mask of the pivot row swapped into row
        ``j`` and the elimination factors, and ``det A`` (pivots and swaps).
    """
    rows = jnp.arange(n)
    det = jnp.ones((), Ab.dtype)
    steps = []
    for j in range(n):
        below = jnp.where(rows >= j, jnp.abs(Ab[:, j]), -1.0)
        piv = jnp.argmax(below)
        # Swap rows j and piv with one-hot masks (elementwise, no gather).
        at_piv = rows == piv
        row_piv = jnp.sum(jnp.where(at_piv[:, None], Ab, 0.0), axis=0)
        Ab = jnp.where((rows == j)[:, None], row_piv[None, :],
                       jnp.where(at_piv[:, None], Ab[j][None, :], Ab))
        pivot = Ab[j, j]
        det = det * jnp.where(piv == j, pivot, -pivot)
        factors = jnp.where(rows > j, Ab[:, j] / pivot, 0.0)
        Ab = Ab - factors[:, None] * Ab[j][None, :]
        steps.append((at_piv, factors))
    return Ab, steps, det


def _back_substitute(U, c):
    """Solve ``U x = c`` for the upper-triangular part of ``U`` (n, ≥ n), ``c`` (n,)."""
    n = c.shape[0]
    x = [None] * n
    for i in reversed(range(n)):
        s = c[i]
        for k in range(i + 1, n):
            s = s - U[i, k] * x[k]
        x[i] = s / U[i, i]
    return jnp.stack(x)


def gauss_factor(A):
    """Gauss elimination with partial pivoting of ``A`` (n, n), unrolled.

    Returns:
        ``(U, steps, det)``: the upper-triangular ``U``, per column ``j`` the one-hot
        mask of the pivot row swapped into row ``j`` and the elimination factors, and
        ``det A`` (from the pivots and the swaps). :func:`gauss_substitute` applies
        them to any right-hand side.
    """
    return _eliminate(A, A.shape[-1])


def gauss_substitute(U, steps, b):
    """Solve ``A x = b`` (b (n,)) with the elimination ``(U, steps)`` of :func:`gauss_factor`.

    Linear in ``b``: the row swaps and eliminations recorded for ``A``, then back
    substitution with ``U``.
    """
    rows = jnp.arange(U.shape[-1])
    for j, (at_piv, factors) in enumerate(steps):
        b_piv = jnp.sum(jnp.where(at_piv, b, 0.0))
        b = jnp.where(rows == j, b_piv, jnp.where(at_piv, b[j], b))
        b = b - factors * b[j]
    return _back_substitute(U, b)


def gauss_solve(A, b):
    """Solve ``A x = b`` (A (n, n), b (n,)) by Gauss elimination with partial pivoting.

    The elimination runs on the augmented matrix ``[A | b]``: under ``vmap`` on the
    CPU this takes one pass where :func:`gauss_factor` then :func:`gauss_substitute`
    take two (the second replays the recorded steps on the right-hand side), and it
    runs in about half their time.

    Returns:
        ``(x, det)``: the solution (n,) and ``det A`` (from the pivots and the row
        swaps), so that a caller checking the health of ``A`` pays no second
        factorization. A singular ``A`` gives inf/NaN in ``x`` and a ``det`` of 0 or NaN
        (test it with ``~(|det| > tol)``).
    """
    n = A.shape[-1]
    Ab, _, det = _eliminate(jnp.concatenate([A, b[:, None]], axis=1), n)
    return _back_substitute(Ab, Ab[:, n]), det


# ------------------------------------------------------------ differentiable solves
# Differentiating the unrolled eliminations op by op would carry every pivot, square
# root and division into the reverse pass. The derivative of a solve is a solve with
# the same factors, ``dx = A^-1 (db - dA x)``, so these two define it that way
# (``jax.custom_jvp``: forward and reverse mode; the tangent is linear in
# ``(dA, db)``, which JAX transposes for ``grad``). benchmarks/README.md measures
# what it saves.


@jax.custom_jvp
def spd_solve(M, b):
    """``M^-1 b`` for a symmetric positive definite ``M`` (n, n); ``b`` (n,) or (n, k).

    :func:`cholesky_solve`, differentiated as a solve (``dx = M^-1 (db - dM x)``).
    """
    return cholesky_solve(M, b)


@spd_solve.defjvp
def _spd_solve_jvp(primals, tangents):
    M, b = primals
    dM, db = tangents
    L = cholesky_factor(M)
    x = cholesky_substitute(L, b)
    return x, cholesky_substitute(L, db - jnp.matmul(dM, x))


@jax.custom_jvp
def lu_solve(A, b):
    """``A^-1 b`` for a general ``A`` (n, n), ``b`` (n,), by pivoted Gauss elimination.

    :func:`gauss_solve` (the augmented elimination) without the determinant,
    differentiated as a solve (its derivative replays one factorization on two
    right-hand sides).
    """
    return gauss_solve(A, b)[0]


@lu_solve.defjvp
def _lu_solve_jvp(primals, tangents):
    A, b = primals
    dA, db = tangents
    U, steps, _ = gauss_factor(A)
    x = gauss_substitute(U, steps, b)
    return x, gauss_substitute(U, steps, db - matvec(dA, x))
