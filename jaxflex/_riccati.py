"""Continuous-time LQR in pure JAX: CARE, Lyapunov solver and LQR gain.

The algebraic Riccati equation (CARE) solved here is

    A^T S + S A - S B R^-1 B^T S + Q = 0,

and ``S`` is its stabilizing solution (all eigenvalues of ``A - B R^-1 B^T S`` in the
open left half-plane). Everything on the computational path is made of operations
that every XLA backend has (matmul, LU, QR, Cholesky); there is no nonsymmetric
eigendecomposition or Schur form in the solve or in its derivative, so it runs,
and differentiates, under ``jax.jit``, ``jax.vmap``, ``jax.grad`` and ``jax.jvp`` on
CPU and GPU alike.

Forward solver:

1. Matrix sign function of the Hamiltonian
   ``H = [[A, -G], [-Q, -A^T]]`` with ``G = B R^-1 B^T``, by the scaled Newton
   iteration ``Z <- (Z / c + c Z^-1) / 2`` with determinant scaling
   ``c = |det Z|^(1/2n)``. It is run on the symmetric matrix ``W = J Z``
   (``J = [[0, I], [-I, 0]]``), symmetrized at each step, which keeps the Hamiltonian
   structure (Byers 1987). A bounded ``lax.while_loop`` stops when the relative change
   is small.
2. The stable invariant subspace ``[I; S]`` is the null space of ``sign(H) + I``;
   ``S`` comes from the overdetermined system
   ``[Z12; Z22 + I] S = -[Z11 + I; Z21]`` solved by QR.
3. Three Newton-Kleinman steps in residual form, each one Lyapunov solve, polish
   ``S`` to working accuracy.

Derivative: implicit differentiation of the CARE (a ``jax.custom_jvp``; reverse mode
is its transpose). The forward iterations are never unrolled. For tangents
``(dA, dG, dQ)`` the tangent ``dS`` solves the Lyapunov equation

    Acl^T dS + dS Acl + (dA^T S + S dA + dQ - S dG S) = 0,   Acl = A - G S,

and ``dG = dB R^-1 B^T + B R^-1 dB^T - B R^-1 dR R^-1 B^T`` follows by ordinary
autodiff of ``G = B R^-1 B^T``, as does the gain ``K = R^-1 B^T S``.

Lyapunov equations (the Newton-Kleinman steps and the tangent above) are solved by
the matrix sign function of ``[[Acl, 0], [C, -Acl^T]]`` (Roberts 1980), ``O(n^3)`` per
step; a `jax.lax.custom_linear_solve` gives them implicit derivatives and a
transpose, so ``jax.grad`` through `care` costs one more Lyapunov solve. This needs
``Acl`` Hurwitz, which the stabilizing solution guarantees; a solve that does not
converge returns NaN, which the callers turn into an error.

Only the symmetric parts of ``Q`` and ``R`` are used, so gradients with respect to
``Q`` and ``R`` are symmetric matrices.
"""

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl
import numpy as np
from jaxtyping import Array, ArrayLike, Complex, Float

from ._checks import check_definite, check_finite, check_semidefinite, check_symmetric, is_concrete

# Newton iterations for the sign function: at most this many (it typically needs
# 10-25 with determinant scaling).
_SIGN_MAXITER = 100
# Newton-Kleinman polishing steps after the sign-function estimate.
_NEWTON_STEPS = 3

# Tolerances of the concrete-input checks (relative to the matrix norms involved).
_PBH_RTOL = 1.5e-8  # PBH rank test: singular value below this * norm counts as zero


class LQRResult(NamedTuple):
    """Result of [`jaxflex.lqr`][], unpackable as ``K, S, E = lqr(A, B, Q, R)``.

    Attributes:
        K: State-feedback gain; the control law is ``u = -K x``.
        S: Stabilizing solution of the continuous-time algebraic Riccati equation.
        E: Closed-loop eigenvalues, the eigenvalues of ``A - B K``. Not
            differentiable (computed under ``jax.lax.stop_gradient``). ``None`` when
            ``lqr`` was called with ``eigenvalues=False``.
    """

    K: Float[Array, "m n"]
    S: Float[Array, "n n"]
    E: Complex[Array, " n"] | None


# ---------------------------------------------------------------------------
# Input checks (outside the traced path)
# ---------------------------------------------------------------------------


def _as_array(x):
    # Nested lists and scalars become NumPy arrays; JAX arrays and tracers pass through.
    return x if isinstance(x, (jax.Array, np.ndarray)) else np.asarray(x)


def _float_dtype(*xs):
    dtype = jnp.result_type(*xs)
    if jnp.issubdtype(dtype, jnp.complexfloating):
        raise ValueError(f"expected real matrices, got dtype {dtype}")
    if not jnp.issubdtype(dtype, jnp.floating):
        dtype = jnp.result_type(float)
    return dtype


def _check_square(name: str, x, n: int | None = None, what: str = "") -> None:
    shape = np.shape(x)
    if n is None and (len(shape) != 2 or shape[0] != shape[1]):
        raise ValueError(f"{name} has shape {shape}; expected a square matrix (n, n)")
    if n is not None and shape != (n, n):
        raise ValueError(f"{name} has shape {shape}; expected ({n}, {n}){what}")


def _check_real_finite(name: str, x) -> None:
    dtype = jnp.result_type(x)
    if jnp.issubdtype(dtype, jnp.complexfloating):
        raise ValueError(f"{name} has dtype {dtype}; expected a real matrix")
    check_finite(name, x)


def _check_lqr_args(A, B, Q, R) -> None:
    """Shape checks always (shapes are static); value checks on concrete inputs."""
    _check_square("A", A)
    n = np.shape(A)[0]
    b_shape = np.shape(B)
    if len(b_shape) != 2 or b_shape[0] != n or b_shape[1] < 1:
        raise ValueError(
            f"B must have shape ({n}, m) with m >= 1 (as many rows as A, whose shape is "
            f"{np.shape(A)}), got shape {b_shape}"
        )
    m = b_shape[1]
    _check_square("Q", Q, n, f" (n x n with n = {n} states, from A)")
    _check_square("R", R, m, f" (m x m with m = {m} inputs, from B)")
    for name, x in (("A", A), ("B", B), ("Q", Q), ("R", R)):
        _check_real_finite(name, x)
    check_symmetric("Q", Q)
    check_symmetric("R", R)
    check_semidefinite("Q", Q)
    check_definite("R", R)
    if is_concrete(A) and is_concrete(B):
        An = np.asarray(A, dtype=float)
        Bn = np.asarray(B, dtype=float)
        lam = np.linalg.eigvals(An)
        scale = max(1.0, float(np.linalg.norm(np.hstack([An, Bn]), 2)))
        eye = np.eye(n)
        for mu in lam[lam.real >= -_PBH_RTOL * scale]:
            # Rank is invariant under row scaling: equilibrate the rows of the PBH matrix
            # so that stiff rows (modal stiffness ~1e4-1e6) do not set the tolerance for
            # the small entries of B. Then the test is scale-free: ||rows|| = 1.
            pbh = np.hstack([An - mu * eye, Bn])
            pbh = pbh / np.maximum(np.linalg.norm(pbh, axis=1, keepdims=True), 1e-300)
            smin = np.linalg.svd(pbh, compute_uv=False)[-1]
            if smin <= _PBH_RTOL * np.sqrt(n):
                raise ValueError(
                    f"(A, B) must be stabilizable, but the mode of A with eigenvalue "
                    f"{complex(mu):.6g} (real part >= 0) is uncontrollable from B: PBH test "
                    f"gives smallest singular value {smin:.3g} of the row-equilibrated "
                    f"[A - mu I, B] (tolerance {_PBH_RTOL * np.sqrt(n):.3g})"
                )
        if is_concrete(Q):
            Qn = np.asarray(Q, dtype=float)
            scale = max(1.0, float(np.linalg.norm(np.vstack([An, Qn]), 2)))
            for mu in lam[np.abs(lam.real) <= _PBH_RTOL * scale]:
                smin = np.linalg.svd(np.vstack([An - mu * eye, Qn]), compute_uv=False)[-1]
                if smin <= _PBH_RTOL * scale:
                    raise ValueError(
                        f"Q leaves the mode of A with eigenvalue {complex(mu):.6g} on the "
                        f"imaginary axis unobserved (smallest singular value {smin:.3g} of "
                        f"[A - mu I; Q]), so no stabilizing CARE solution exists; expected "
                        f"(Q, A) without unobservable imaginary-axis modes"
                    )


# ---------------------------------------------------------------------------
# Numerical kernels (pure jnp, traced)
# ---------------------------------------------------------------------------


def _sym(x):
    return 0.5 * (x + x.T)


def _lyap_sign(A: Float[Array, "n n"], C: Float[Array, "n n"]) -> Float[Array, "n n"]:
    """Solve ``A^T X + X A + C = 0`` for Hurwitz ``A`` by the matrix sign function.

    Newton's sign iteration on ``M = [[A, 0], [C, -A^T]]`` keeps the block-triangular
    form ``[[A_k, 0], [C_k, -A_k^T]]`` and converges to ``[[-I, 0], [2 X, I]]``
    (Roberts 1980); each step costs one ``n x n`` LU. Returns NaN if ``A_k`` does not
    converge to ``-I`` (``A`` is not Hurwitz). Not differentiable by itself: see
    `_lyap_solve`.
    """
    n = A.shape[0]
    dtype = A.dtype
    eye = jnp.eye(n, dtype=dtype)

    def step(Ak, Ck):
        lu, piv = jsl.lu_factor(Ak)
        c = jnp.exp(jnp.mean(jnp.log(jnp.abs(jnp.diagonal(lu)))))  # |det Ak|^(1/n)
        Ainv = jsl.lu_solve((lu, piv), eye)
        return 0.5 * (Ak / c + c * Ainv), 0.5 * (Ck / c + c * (Ainv.T @ Ck @ Ainv))

    (Ak, Ck), converged = _newton_loop(step, (A, C))
    ok = converged & (jnp.max(jnp.abs(Ak + eye)) <= _converged_tol(dtype))
    return jnp.where(ok, 0.5 * Ck, jnp.nan)


def _newton_loop(step, init):
    """Run a quadratically convergent matrix iteration ``x <- step(*x)`` to convergence.

    The relative 1-norm change ``delta`` of the first matrix is monitored; the loop
    stops when it is below ``eps^0.6``, when it stagnates at the rounding level (no
    longer halves once below 1e-3), when it is NaN, or after `_SIGN_MAXITER` steps.
    Returns the final iterate and whether it converged (not NaN, not out of steps).
    """
    dtype = init[0].dtype
    tol = jnp.finfo(dtype).eps ** 0.6
    inf = jnp.asarray(jnp.inf, dtype)

    def done(delta, delta_prev):
        stagnated = (delta_prev < 1e-3) & (delta > 0.5 * delta_prev)
        return (delta <= tol) | stagnated

    def cond(carry):
        _, k, delta, delta_prev = carry
        return (k < _SIGN_MAXITER) & ~done(delta, delta_prev)

    def body(carry):
        x, k, delta, _ = carry
        x_new = step(*x)
        d = jnp.linalg.norm(x_new[0] - x[0], 1) / jnp.linalg.norm(x_new[0], 1)
        d = jnp.where(jnp.isnan(d), -1.0, d)
        return x_new, k + 1, d, delta

    x, _, delta, delta_prev = jax.lax.while_loop(cond, body, (tuple(init), 0, inf, inf))
    return x, (delta >= 0) & done(delta, delta_prev)


def _converged_tol(dtype):
    return 100 * jnp.sqrt(jnp.finfo(dtype).eps)


def _lyap_solve(A: Float[Array, "n n"], C: Float[Array, "n n"]) -> Float[Array, "n n"]:
    """Solve ``A^T X + X A + C = 0`` (``A`` Hurwitz), differentiably.

    A `jax.lax.custom_linear_solve` around `_lyap_sign`: linear in ``C`` with a
    transpose (the adjoint operator ``Y -> A Y + Y A^T`` is the Lyapunov operator of
    ``A^T``), so forward- and reverse-mode derivatives with respect to ``A`` and ``C``
    are implicit ones, never unrolled iterations.
    """

    def matvec(X):
        return A.T @ X + X @ A

    def solve(_, b):
        return _lyap_sign(A, -b)

    def transpose_solve(_, b):
        return _lyap_sign(A.T, -b)

    return jax.lax.custom_linear_solve(matvec, -C, solve, transpose_solve)


def _care_residual(A, G, Q, S):
    return A.T @ S + S @ A - S @ G @ S + Q


def _relative_residual(A, G, Q, S):
    res = jnp.linalg.norm(_care_residual(A, G, Q, S))
    nS = jnp.linalg.norm(S)
    scale = jnp.linalg.norm(Q) + 2 * jnp.linalg.norm(A) * nS + jnp.linalg.norm(G) * nS**2
    return res / jnp.maximum(scale, jnp.finfo(S.dtype).tiny)


def _care_impl(A, G, Q):
    """Stabilizing CARE solution, NaN where the solve failed. Not for autodiff."""
    n = A.shape[0]
    dtype = A.dtype
    eps = jnp.finfo(dtype).eps
    eye = jnp.eye(n, dtype=dtype)
    zero = jnp.zeros((n, n), dtype=dtype)
    J = jnp.block([[zero, eye], [-eye, zero]])
    W0 = jnp.block([[-Q, -A.T], [-A, G]])  # J H, symmetric

    def step(W):
        lu, piv = jsl.lu_factor(W)
        c = jnp.exp(jnp.mean(jnp.log(jnp.abs(jnp.diagonal(lu)))))  # |det W|^(1/2n)
        return (_sym(0.5 * (W / c + c * (J @ jsl.lu_solve((lu, piv), J)))),)

    (W,), converged = _newton_loop(step, (W0,))
    Z = -J @ W  # sign(H)
    M = jnp.concatenate([Z[:n, n:], Z[n:, n:] + eye], axis=0)
    rhs = -jnp.concatenate([Z[:n, :n] + eye, Z[n:, :n]], axis=0)
    q, r = jnp.linalg.qr(M)
    S = _sym(jsl.solve_triangular(r, q.T @ rhs))

    def newton_kleinman(_, S):
        return _sym(S + _lyap_sign(A - G @ S, _care_residual(A, G, Q, S)))

    S = jax.lax.fori_loop(0, _NEWTON_STEPS, newton_kleinman, S)

    relres = _relative_residual(A, G, Q, S)
    ok = converged & (relres <= 10 * jnp.sqrt(eps)) & jnp.all(jnp.isfinite(S))
    return jnp.where(ok, S, jnp.nan)


@jax.custom_jvp
def _care_core(A, G, Q):
    return _care_impl(A, G, Q)


@_care_core.defjvp
def _care_core_jvp(primals, tangents):
    A, G, Q = primals
    dA, dG, dQ = tangents
    S = _care_impl(A, G, Q)
    rhs = dA.T @ S + S @ dA + dQ - S @ dG @ S
    dS = _sym(_lyap_solve(A - G @ S, rhs))
    return S, dS


def _care_symmetric(A, B, Q, R):
    """Common part of `care` and `lqr`: returns (A, B, S, Cholesky factor of R)."""
    Q = _sym(Q)
    R = _sym(R)
    cR = jsl.cho_factor(R, lower=True)
    G = _sym(B @ jsl.cho_solve(cR, B.T))
    S = _care_core(A, G, Q)
    S = eqx.error_if(
        S,
        ~jnp.all(jnp.isfinite(S)),
        "care/lqr: the CARE solve failed (non-finite result). Check that (A, B) is "
        "stabilizable, Q is positive semidefinite without unobservable imaginary-axis "
        "modes, R is positive definite and all inputs are finite.",
    )
    return A, B, S, cR


def _as_float(*xs):
    dtype = _float_dtype(*xs)
    return tuple(jnp.asarray(x, dtype) for x in xs)


@eqx.filter_jit
def _lyapunov_jit(A, Q):
    X = _lyap_solve(A, Q)
    return eqx.error_if(
        X,
        ~jnp.all(jnp.isfinite(X)),
        "lyapunov: the solve failed (non-finite result); A must be Hurwitz and all inputs finite.",
    )


@eqx.filter_jit
def _lqr_jit(A, B, Q, R):
    A, B, S, cR = _care_symmetric(A, B, Q, R)
    return jsl.cho_solve(cR, B.T @ S), S


@eqx.filter_jit
def _closed_loop_eigvals(A, B, K):
    # Compiled apart from the solve, so that `care` and `lqr` with or without
    # eigenvalues share one compiled Riccati solve per shape.
    return jnp.linalg.eigvals(jax.lax.stop_gradient(A - B @ K))


# ---------------------------------------------------------------------------
# Public API
# ---------------------------------------------------------------------------


def lyapunov(A: Float[ArrayLike, "n n"], Q: Float[ArrayLike, "n n"]) -> Float[Array, "n n"]:
    """Solve the continuous Lyapunov equation ``A^T X + X A + Q = 0`` for Hurwitz ``A``.

    Uses the matrix sign function of ``[[A, 0], [Q, -A^T]]`` (Newton's iteration with
    determinant scaling, one ``n x n`` LU per step, typically 10-30 steps): only
    GPU-friendly operations, ``O(n^3)`` per step. Works under ``jit`` and ``vmap``;
    derivatives with respect to ``A`` and ``Q`` (forward and reverse mode) come from
    `jax.lax.custom_linear_solve`, i.e. by solving one more Lyapunov equation, not by
    differentiating the iterations. ``X`` is symmetric when ``Q`` is.

    Args:
        A: Hurwitz matrix (all eigenvalues in the open left half-plane), shape
            ``(n, n)``.
        Q: Right-hand side, shape ``(n, n)``.

    Returns:
        The solution ``X``, shape ``(n, n)``.

    Raises:
        ValueError: Before any computation, if ``A`` is not square or ``Q`` is not
            ``(n, n)``, or, for concrete (non-tracer) inputs, if either contains NaN or
            inf or ``A`` is not Hurwitz.
        RuntimeError: At run time (also under ``jit``), if the iteration fails and the
            solution would be non-finite, e.g. a traced ``A`` that is not Hurwitz (the
            ``eqx.error_if`` error, as in `care`; NaN instead in equinox's ``nan`` mode).
    """
    A, Q = _as_array(A), _as_array(Q)
    _check_square("A", A)
    n = np.shape(A)[0]
    _check_square("Q", Q, n, f" (same as A, whose shape is {np.shape(A)})")
    _check_real_finite("A", A)
    _check_real_finite("Q", Q)
    if is_concrete(A):
        lam = np.linalg.eigvals(np.asarray(A, dtype=float))
        if lam.size and np.max(lam.real) >= 0:
            raise ValueError(
                f"A must be Hurwitz (all eigenvalues with negative real part), got an "
                f"eigenvalue {complex(lam[np.argmax(lam.real)]):.6g}"
            )
    return _lyapunov_jit(*_as_float(A, Q))


def care(
    A: Float[ArrayLike, "n n"],
    B: Float[ArrayLike, "n m"],
    Q: Float[ArrayLike, "n n"],
    R: Float[ArrayLike, "m m"],
) -> Float[Array, "n n"]:
    """Stabilizing solution of the continuous-time algebraic Riccati equation.

    Solves ``A^T S + S A - S B R^-1 B^T S + Q = 0`` for the symmetric ``S`` that makes
    ``A - B R^-1 B^T S`` Hurwitz, by the matrix sign function of the Hamiltonian
    followed by Newton-Kleinman polishing (see the module docstring). Works under
    ``jit``, ``vmap``, ``grad`` and ``jvp``; derivatives come from implicit
    differentiation of the Riccati equation (one Lyapunov solve), not from unrolling
    the iterations. Only the symmetric parts of ``Q`` and ``R`` are used.

    Args:
        A: State matrix, shape ``(n, n)``.
        B: Input matrix, shape ``(n, m)``.
        Q: State weight, symmetric positive semidefinite, shape ``(n, n)``.
        R: Input weight, symmetric positive definite, shape ``(m, m)``.

    Returns:
        ``S``, the stabilizing solution, symmetric, shape ``(n, n)``.

    Raises:
        ValueError: Before any computation, if a shape is wrong (always checked, shapes
            being static) or, for inputs that are concrete arrays rather than JAX
            tracers: an input has NaN or inf, ``Q`` or ``R`` is not symmetric, ``Q`` is
            not positive semidefinite, ``R`` is not positive definite, ``(A, B)`` is
            not stabilizable, or ``Q`` leaves an imaginary-axis mode of ``A``
            unobserved. The message names the argument.
        RuntimeError: At run time (also under ``jit``, where the value checks above
            cannot run) if the solve fails and ``S`` would be non-finite: the
            ``eqx.error_if`` error (``equinox.EquinoxRuntimeError``; under an outer
            ``jax.jit`` JAX re-raises it as its own runtime error, or as a ``ValueError``,
            with the same message). Under ``vmap`` it is raised if any batch element
            fails. This is equinox's ``EQX_ON_ERROR=raise`` mode; in the ``nan`` mode
            that jaxflex selects by default (see the package docstring), the failed
            result is NaN instead (every entry of ``K``, ``S`` and ``E``; only the
            failing elements under ``vmap``), so that one failing sample of a batch
            does not abort the others.
    """
    A, B, Q, R = (_as_array(x) for x in (A, B, Q, R))
    _check_lqr_args(A, B, Q, R)
    # Shares its compiled computation with `lqr`.
    return _lqr_jit(*_as_float(A, B, Q, R))[1]


def lqr(
    A: Float[ArrayLike, "n n"],
    B: Float[ArrayLike, "n m"],
    Q: Float[ArrayLike, "n n"],
    R: Float[ArrayLike, "m m"],
    *,
    eigenvalues: bool = True,
) -> LQRResult:
    """Continuous-time linear-quadratic regulator, as ``control.lqr``.

    Minimizes ``∫ (x^T Q x + u^T R u) dt`` for ``x' = A x + B u`` with the feedback
    ``u = -K x``, ``K = R^-1 B^T S``, where ``S`` is the stabilizing CARE solution
    from [`jaxflex.care`][]. ``K`` and ``S`` are differentiable with respect to all
    four inputs (implicit differentiation, see `care`).

    Args:
        A: State matrix, shape ``(n, n)``.
        B: Input matrix, shape ``(n, m)``.
        Q: State weight, symmetric positive semidefinite, shape ``(n, n)``.
        R: Input weight, symmetric positive definite, shape ``(m, m)``.
        eigenvalues: Whether to compute the closed-loop eigenvalues ``E``. They need a
            nonsymmetric eigendecomposition (``jnp.linalg.eigvals``), which is not
            differentiable here (``stop_gradient``) and which some GPU backends lack;
            pass ``False`` to skip it (``E`` is then ``None``).

    Returns:
        ``LQRResult(K, S, E)``: gain ``K`` of shape ``(m, n)``, Riccati solution ``S``
        of shape ``(n, n)``, closed-loop eigenvalues ``E`` of ``A - B K`` of shape
        ``(n,)`` (complex; ``None`` if ``eigenvalues=False``).

    Raises:
        ValueError: As for `care`, before any computation.
        RuntimeError: As for `care`, at run time.
    """
    A, B, Q, R = (_as_array(x) for x in (A, B, Q, R))
    _check_lqr_args(A, B, Q, R)
    A, B, Q, R = _as_float(A, B, Q, R)
    K, S = _lqr_jit(A, B, Q, R)
    E = _closed_loop_eigvals(A, B, K) if eigenvalues else None
    return LQRResult(K=K, S=S, E=E)
