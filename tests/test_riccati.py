"""Tests of the pure-JAX CARE / LQR / Lyapunov solvers against SciPy and finite differences."""

import functools
import os
import re
import subprocess
import sys
import textwrap

import equinox._errors
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg as sl
from helpers import RTOL_SCIPY

from jaxflex._riccati import LQRResult, care, lqr, lyapunov

# Named tolerances.
RTOL_RESIDUAL = 1e-12  # Riccati residual relative to ||Q|| + 2||A|| ||S|| + ||G|| ||S||^2
RTOL_GAIN = 1e-10  # K against R^-1 B^T S computed in NumPy
RTOL_EIG = 1e-8  # closed-loop eigenvalues against numpy.linalg.eigvals
RTOL_FD = 1e-6  # gradients against finite differences
RTOL_SAME = 1e-10  # jit / vmap / jvp against the plain computation


# ---------------------------------------------------------------------------
# Problems
# ---------------------------------------------------------------------------


def random_system(n, m, seed, shift=0.3):
    """Random (A, B, Q, R); A = randn/sqrt(n) + shift I has unstable eigenvalues."""
    rng = np.random.default_rng(seed)
    A = rng.standard_normal((n, n)) / np.sqrt(n) + shift * np.eye(n)
    B = rng.standard_normal((n, m))
    C = rng.standard_normal((n, n))
    Q = C @ C.T / n + 1e-2 * np.eye(n)
    X = rng.standard_normal((m, m))
    R = X @ X.T / m + 0.5 * np.eye(m)
    return A, B, Q, R


def oscillator_chain(n_rigid, omegas, m, zeta, seed):
    """A lightly damped (or undamped) chain like the linearized flexible robot.

    ``p = n_rigid + len(omegas)`` coordinates with a full mass matrix ``M``; the
    stiffness has ``n_rigid`` zero (rigid-body, double-integrator) modes and flexible
    modes at ``omegas`` (rad/s), modal damping ratio ``zeta``. State ``(q, q')``,
    ``A = [[0, I], [-M^-1 K, -M^-1 D]]``, ``B = [[0], [M^-1 E]]``.
    """
    rng = np.random.default_rng(seed)
    p = n_rigid + len(omegas)
    X = rng.standard_normal((p, p))
    M = X @ X.T / p + np.eye(p)
    w = np.r_[np.zeros(n_rigid), np.asarray(omegas, dtype=float)]
    U, _ = np.linalg.qr(rng.standard_normal((p, p)))
    Phi = np.linalg.solve(np.linalg.cholesky(M).T, U)  # mass-normalized modes
    Phi_inv = np.linalg.inv(Phi)
    K = Phi_inv.T @ np.diag(w**2) @ Phi_inv
    D = Phi_inv.T @ np.diag(2 * zeta * w) @ Phi_inv
    E = rng.standard_normal((p, m)) + 2 * np.eye(p, m)
    Minv = np.linalg.inv(M)
    A = np.block([[np.zeros((p, p)), np.eye(p)], [-Minv @ K, -Minv @ D]])
    B = np.vstack([np.zeros((p, m)), Minv @ E])
    return A, B


def robot18(zeta=0.0):
    """18 states: 5 rigid + 4 flexible coordinates (27..200 rad/s), 9 inputs."""
    A, B = oscillator_chain(5, [27.0, 63.0, 118.0, 200.0], 9, zeta, seed=0)
    Q = np.diag(np.r_[np.ones(5), 0.8 * np.ones(4), 0.1 * np.ones(9)])
    return A, B, Q, np.eye(9)


def robot8(zeta=0.0):
    """8 states: 4 flexible coordinates (27..200 rad/s), 4 inputs, paper's Q_f."""
    A, B = oscillator_chain(0, [27.0, 63.0, 118.0, 200.0], 4, zeta, seed=1)
    Q = np.diag([1.0, 1.0, 0.8, 0.8, 0.3, 0.3, 0.2, 0.2])
    return A, B, Q, np.eye(4)


# Shapes are limited to the two of the robot (18 x 9 and 8 x 4): every new shape costs
# an XLA compilation of several seconds on CPU.
RANDOM_CASES = [(18, 9, 0, 0.3), (18, 9, 1, 0.3), (18, 9, 2, 1.0), (8, 4, 0, 0.3), (8, 4, 1, 2.0)]
PROBLEMS = {
    **{
        f"random-n{n}-m{m}-seed{s}-shift{c}": functools.partial(random_system, n, m, s, c)
        for n, m, s, c in RANDOM_CASES
    },
    "robot18-undamped": robot18,
    "robot18-damped": functools.partial(robot18, zeta=0.002),
    "robot8-undamped": robot8,
    "robot8-damped": functools.partial(robot8, zeta=0.002),
}


def relative_residual(A, B, Q, R, S):
    G = B @ np.linalg.solve(R, B.T)
    res = A.T @ S + S @ A - S @ G @ S + Q
    nS = np.linalg.norm(S)
    scale = np.linalg.norm(Q) + 2 * np.linalg.norm(A) * nS + np.linalg.norm(G) * nS**2
    return np.linalg.norm(res) / scale


def rel(x, y):
    return np.linalg.norm(np.asarray(x) - np.asarray(y)) / np.linalg.norm(np.asarray(y))


def match_eigenvalues(E, E_ref):
    """Largest distance from an eigenvalue of either set to the nearest in the other."""
    E, E_ref = np.asarray(E), np.asarray(E_ref)
    d = np.abs(E[:, None] - E_ref[None, :])
    return max(d.min(axis=0).max(), d.min(axis=1).max())


# ---------------------------------------------------------------------------
# Forward solution
# ---------------------------------------------------------------------------


def test_problems_are_representative():
    for n, m, s, c in RANDOM_CASES:
        lam = np.linalg.eigvals(random_system(n, m, s, c)[0])
        assert np.sum(lam.real > 0) > 0  # unstable open loop
    # The robot-like problems have rigid (zero) and undamped (imaginary) modes.
    lam = np.linalg.eigvals(robot18()[0])
    assert np.sum(np.abs(lam) < 1e-4) == 10 and np.max(np.abs(lam.imag)) > 190


@pytest.mark.parametrize("name", list(PROBLEMS))
def test_care_matches_scipy(name):
    A, B, Q, R = PROBLEMS[name]()
    S = np.asarray(care(A, B, Q, R))
    S_ref = sl.solve_continuous_are(A, B, Q, R)
    assert S.shape == A.shape and S.dtype == np.float64
    assert np.array_equal(S, S.T)
    assert relative_residual(A, B, Q, R, S) < RTOL_RESIDUAL
    assert rel(S, S_ref) < RTOL_SCIPY


@pytest.mark.parametrize(
    "name", ["random-n18-m9-seed0-shift0.3", "robot18-undamped", "robot8-damped"]
)
def test_lqr_gain_and_eigenvalues(name):
    A, B, Q, R = PROBLEMS[name]()
    result = lqr(A, B, Q, R)
    assert isinstance(result, LQRResult)
    K, S, E = result
    n, m = B.shape
    assert K.shape == (m, n) and S.shape == (n, n) and E.shape == (n,)
    assert jnp.iscomplexobj(E)
    np.testing.assert_array_equal(S, care(A, B, Q, R))
    K_ref = np.linalg.solve(R, B.T @ np.asarray(S))
    assert rel(K, K_ref) < RTOL_GAIN
    assert np.all(np.asarray(E).real < 0)
    E_ref = np.linalg.eigvals(A - B @ np.asarray(K))
    assert match_eigenvalues(E, E_ref) < RTOL_EIG * np.max(np.abs(E_ref))
    K2, S2, E2 = lqr(A, B, Q, R, eigenvalues=False)
    assert E2 is None
    np.testing.assert_array_equal(K2, K)
    np.testing.assert_array_equal(S2, S)


def test_accepts_nested_lists():
    args = robot8()
    K, S, E = lqr(*(x.tolist() for x in args))
    K_ref, S_ref, E_ref = lqr(*args)
    np.testing.assert_array_equal(K, K_ref)
    np.testing.assert_array_equal(S, S_ref)
    np.testing.assert_array_equal(care(*(x.tolist() for x in args)), S_ref)


# One jitted lqr shared by the tests below, so that each shape compiles once.
lqr_jit = jax.jit(lqr)


def test_analytic_solution():
    # One controlled scalar mode x1' = a x1 + b u with cost q x1^2 + r u^2, plus two
    # stable, uncontrolled, unweighted modes: S = diag(s, 0, 0) with
    # s = r (a + sqrt(a^2 + b^2 q / r)) / b^2, and E = {-sqrt(a^2 + b^2 q / r), -1, -2}.
    a, b, q, r = 1.5, 2.0, 3.0, 0.5
    A = np.diag([a, -1.0, -2.0])
    B = np.array([[b], [0.0], [0.0]])
    K, S, E = lqr_jit(A, B, np.diag([q, 0.0, 0.0]), np.array([[r]]))
    s = r * (a + np.sqrt(a**2 + b**2 * q / r)) / b**2
    np.testing.assert_allclose(S, np.diag([s, 0.0, 0.0]), rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(K, [[b * s / r, 0.0, 0.0]], rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(np.sort(E.real), [-np.sqrt(a**2 + b**2 * q / r), -2, -1])
    np.testing.assert_allclose(E.imag, 0.0, atol=1e-13)


@pytest.mark.parametrize("n", [3, 18])
def test_lyapunov_matches_scipy(n):
    rng = np.random.default_rng(n)
    A = rng.standard_normal((n, n)) - 2.0 * np.sqrt(n) * np.eye(n)
    assert np.all(np.linalg.eigvals(A).real < 0)
    Qs = rng.standard_normal((n, n))
    for Q in (Qs, Qs @ Qs.T):  # general and symmetric right-hand side
        X = np.asarray(lyapunov(A, Q))
        X_ref = sl.solve_continuous_lyapunov(A.T, -Q)  # scipy solves a X + X a^H = q
        assert rel(X, X_ref) < RTOL_SCIPY
        assert rel(A.T @ X + X @ A, -Q) < RTOL_SCIPY


def test_lyapunov_gradient():
    rng = np.random.default_rng(0)
    n = 3
    A = rng.standard_normal((n, n)) - 3.0 * np.eye(n)
    Q = rng.standard_normal((n, n))
    W = rng.standard_normal((n, n))

    def f(A, Q):
        return jnp.sum(lyapunov(A, Q) * W)

    gA, gQ = jax.jit(jax.grad(f, argnums=(0, 1)))(A, Q)
    for arg, g in ((0, gA), (1, gQ)):
        D = rng.standard_normal((n, n))

        def ft(t, arg=arg, D=D):
            # Independent reference: SciPy's Bartels-Stewart solver (a X + X a^H = q).
            At, Qt = (A + t * D, Q) if arg == 0 else (A, Q + t * D)
            return np.sum(sl.solve_continuous_lyapunov(At.T, -Qt) * W)

        fd = directional_fd(ft)
        assert abs(np.sum(g * D) - fd) < RTOL_FD * abs(fd)


def test_no_nonsymmetric_eig_in_solve_or_gradient():
    A, B, Q, R = robot18()

    def f(A, B, Q, R):
        K, S, _ = lqr(A, B, Q, R, eigenvalues=False)
        return jnp.sum(S) + jnp.sum(K) + jnp.sum(care(A, B, Q, R))

    jaxpr = str(jax.make_jaxpr(jax.value_and_grad(f, argnums=(0, 1, 2, 3)))(A, B, Q, R))
    assert re.search(r"\b(eig|schur)\b", jaxpr) is None
    assert re.search(r"\beigh?\b", jaxpr) is None
    # With eigenvalues=True the eigendecomposition appears, but outside any gradient.
    assert re.search(r"\beig\b", str(jax.make_jaxpr(lqr)(A, B, Q, R)))


# ---------------------------------------------------------------------------
# Gradients
# ---------------------------------------------------------------------------


def directional_fd(f, h=1e-5):
    """Fourth-order central difference of t -> f(t) at t = 0.

    Used with random directions of unit-size entries. The step is small because the
    problems are stiff: the flexible-mode rows of A reach 4e4 and the position rows of
    B are zero, so a step of 1e-3 already changes the system qualitatively; at 1e-5 the
    error is about 1e-10 relative (measured), well inside ``RTOL_FD``.
    """
    return float((f(-2 * h) - 8 * f(-h) + 8 * f(h) - f(2 * h)) / (12 * h))


def loss(A, B, Q, R, W, V):
    K, S, _ = lqr(A, B, Q, R, eigenvalues=False)
    return jnp.sum(S * W) + jnp.sum(K * V)


loss_grad = jax.jit(jax.grad(loss, argnums=(0, 1, 2, 3)))


def loss_weights(B, seed):
    rng = np.random.default_rng(seed)
    n, m = B.shape
    return rng.standard_normal((n, n)), rng.standard_normal((m, n))


@pytest.mark.parametrize("name", ["robot18-undamped", "robot8-undamped", "robot8-damped"])
def test_gradient_matches_finite_differences(name):
    args = PROBLEMS[name]()
    W, V = loss_weights(args[1], seed=1)
    grads = loss_grad(*args, W, V)
    rng = np.random.default_rng(2)
    for i, (x, g) in enumerate(zip(args, grads)):
        assert g.shape == x.shape and np.all(np.isfinite(g))
        for _ in range(2):
            D = rng.standard_normal(x.shape)
            if i >= 2:
                D = 0.5 * (D + D.T)  # keep Q and R symmetric

            def f(t, i=i, D=D):
                return loss(*(a + t * D if j == i else a for j, a in enumerate(args)), W, V)

            fd = directional_fd(f)
            ad = float(np.sum(np.asarray(g) * D))
            assert abs(ad - fd) < RTOL_FD * abs(fd), (name, "ABQR"[i], ad, fd)


def test_gradient_wrt_q_and_r_is_symmetric():
    A, B, Q, R = robot8()
    _, _, gQ, gR = loss_grad(A, B, Q, R, *loss_weights(B, seed=3))
    np.testing.assert_allclose(gQ, gQ.T, atol=1e-12 * np.max(np.abs(gQ)))
    np.testing.assert_allclose(gR, gR.T, atol=1e-12 * np.max(np.abs(gR)))


def test_jit_and_vmap_agree_with_unbatched():
    A, B, Q0, R = robot8()
    W, V = loss_weights(B, seed=4)
    Qs = np.stack([Q0, 2.0 * Q0, Q0 + 0.05 * np.eye(8)])
    rng = np.random.default_rng(5)
    tangents = [rng.standard_normal(x.shape) for x in (A, B, Q0, R)]
    tangents[2:] = [0.5 * (T + T.T) for T in tangents[2:]]

    def one(Q):
        # Forward solve, reverse-mode gradient and forward-mode derivative (in all four
        # arguments at once) for one Q: one compilation for the whole batched check.
        _, jv = jax.jvp(lambda *a: loss(*a, W, V), (A, B, Q, R), tuple(tangents))
        return lqr(A, B, Q, R), loss_grad(A, B, Q, R, W, V), jv

    batched, batched_g, batched_jv = jax.jit(jax.vmap(one))(Qs)
    for k in range(3):
        ref = lqr(A, B, Qs[k], R)
        ref_g = loss_grad(A, B, Qs[k], R, W, V)
        for field in ("K", "S"):
            assert rel(getattr(batched, field)[k], getattr(ref, field)) < RTOL_SAME
        assert match_eigenvalues(batched.E[k], ref.E) < RTOL_SAME * np.max(np.abs(ref.E))
        for g, g_ref in zip(batched_g, ref_g):
            assert rel(g[k], g_ref) < RTOL_SAME
        ad = sum(np.sum(g * T) for g, T in zip(ref_g, tangents))
        assert abs(batched_jv[k] - ad) < RTOL_SAME * abs(ad)
    # The three weightings really differ.
    S0 = lqr(A, B, Q0, R).S
    assert rel(batched.S[1], S0) > 1e-3 and rel(batched.S[2], S0) > 1e-3


# ---------------------------------------------------------------------------
# Errors
# ---------------------------------------------------------------------------

_A, _B, _Q, _R = random_system(3, 2, 0)


def _replace(**kw):
    args = {"A": _A, "B": _B, "Q": _Q, "R": _R}
    args.update(kw)
    return args["A"], args["B"], args["Q"], args["R"]


def _with(x, index, value):
    x = np.array(x, dtype=float)
    x[index] = value
    return x


_UNSTABILIZABLE = (np.diag([1.0, -1.0, 2.0]), np.array([[1.0], [0.0], [0.0]]), np.eye(3), np.eye(1))

BAD_INPUTS = {
    "A-not-square": (_replace(A=np.ones((3, 2))), r"\bA\b.*shape"),
    "A-not-2d": (_replace(A=np.ones(3)), r"\bA\b.*shape"),
    "B-rows": (_replace(B=np.ones((4, 2))), r"\bB\b.*shape"),
    "Q-shape": (_replace(Q=np.eye(2)), r"\bQ\b.*shape"),
    "Q-not-symmetric": (_replace(Q=_with(_Q, (0, 1), _Q[0, 1] + 0.1)), r"\bQ\b.*symmetric"),
    "Q-not-psd": (_replace(Q=np.diag([1.0, -0.5, 1.0])), r"\bQ\b.*positive semidefinite"),
    "R-shape": (_replace(R=np.eye(3)), r"\bR\b.*shape"),
    "R-not-symmetric": (_replace(R=np.array([[1.0, 0.5], [0.0, 1.0]])), r"\bR\b.*symmetric"),
    "R-not-pd": (_replace(R=np.diag([1.0, 0.0])), r"\bR\b.*positive definite"),
    "R-negative": (_replace(R=-np.eye(2)), r"\bR\b.*positive definite"),
    "A-complex": (_replace(A=_A + 1j), r"\bA\b.*real"),
    "A-nan": (_replace(A=_with(_A, (1, 2), np.nan)), r"\bA\b.*finite.*nan"),
    "B-inf": (_replace(B=_with(_B, (0, 0), np.inf)), r"\bB\b.*finite.*inf"),
    "Q-nan": (_replace(Q=_with(_Q, (2, 2), np.nan)), r"\bQ\b.*finite"),
    "R-inf": (_replace(R=_with(_R, (1, 1), np.inf)), r"\bR\b.*finite"),
    "not-stabilizable": (_UNSTABILIZABLE, r"\(A, B\).*stabilizable.*eigenvalue 2"),
    "unobservable-imaginary-mode": (
        (
            np.array([[0.0, 1.0], [-4.0, 0.0]]),
            np.array([[0.0], [1.0]]),
            np.zeros((2, 2)),
            np.eye(1),
        ),
        r"\bQ\b.*imaginary axis",
    ),
}


@pytest.mark.parametrize("fn", [lqr, care], ids=["lqr", "care"])
@pytest.mark.parametrize("case", list(BAD_INPUTS))
def test_bad_inputs_raise_value_error(fn, case):
    args, pattern = BAD_INPUTS[case]
    with pytest.raises(ValueError, match=pattern):
        fn(*args)


def test_shape_errors_raised_under_jit():
    with pytest.raises(ValueError, match=r"\bB\b"):
        lqr_jit(_A, np.ones((4, 2)), _Q, _R)


def _assert_fails_loudly(fn, message):
    """A run-time solver failure under ``jit`` is never a silent wrong number.

    What it becomes depends on equinox's error mode, which its checks read from
    ``equinox._errors.EQX_ON_ERROR`` (``jaxflex.configure()``, which conftest calls, asks
    for ``nan``): ``raise`` gives an
    error with ``message`` (JAX re-raises the callback error as RuntimeError or
    ValueError depending on the path); ``nan`` makes every entry of the result NaN.
    """
    mode = equinox._errors.EQX_ON_ERROR  # the mode equinox's checks use in this process
    if mode == "nan":
        leaves = jax.tree.leaves(jax.block_until_ready(fn()))
        assert leaves and all(bool(np.all(np.isnan(np.asarray(x)))) for x in leaves), leaves
    else:
        with pytest.raises((RuntimeError, ValueError), match=message):
            jax.block_until_ready(fn())


def test_lyapunov_bad_inputs():
    with pytest.raises(ValueError, match=r"\bA\b.*shape"):
        lyapunov(np.ones((2, 3)), np.eye(2))
    with pytest.raises(ValueError, match=r"\bQ\b.*shape"):
        lyapunov(-np.eye(2), np.eye(3))
    with pytest.raises(ValueError, match=r"\bA\b.*Hurwitz"):
        lyapunov(np.diag([-1.0, 0.5, -2.0]), np.eye(3))
    with pytest.raises(ValueError, match=r"\bQ\b.*finite"):
        lyapunov(-np.eye(2), _with(np.eye(2), (0, 1), np.nan))
    # Traced, so the concrete check cannot run: the run-time check does.
    _assert_fails_loudly(lambda: jax.jit(lyapunov)(np.diag([-1.0, 0.5, -2.0]), np.eye(3)),
                         "lyapunov: the solve failed")


@pytest.mark.parametrize(
    "args",
    [
        _UNSTABILIZABLE,
        (_with(_UNSTABILIZABLE[0], (1, 1), np.nan), *_UNSTABILIZABLE[1:]),
        (-np.eye(3), _UNSTABILIZABLE[1], np.eye(3), -np.eye(1)),  # R negative definite
    ],
    ids=["not-stabilizable", "A-nan", "R-negative"],
)
def test_failure_under_jit_is_not_silent(args):
    _assert_fails_loudly(lambda: lqr_jit(*args), "CARE solve failed")


@pytest.mark.slow
def test_failure_under_jit_raises_in_raise_mode():
    """The same failure in a fresh interpreter with ``EQX_ON_ERROR=raise``: the run-time
    check raises with its message (the in-process tests run in jaxflex's ``nan`` mode)."""
    code = textwrap.dedent("""
        import jax, numpy as np
        import jaxflex as jf
        A = np.diag([1.0, 1.0, 2.0]); B = np.array([[1.0], [0.0], [0.0]])
        try:
            jax.jit(jf.lqr)(A, B, np.eye(3), np.eye(1)).K.block_until_ready()
        except Exception as e:
            print("RAISED", type(e).__name__, str(e).replace("\\n", " ")[:2000])
        else:
            print("NO ERROR")
    """)
    env = {**os.environ, "EQX_ON_ERROR": "raise", "JAXFLEX_COMPILATION_CACHE": "0"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                         text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "RAISED" in out.stdout and "CARE solve failed" in out.stdout, out.stdout[-2000:]
