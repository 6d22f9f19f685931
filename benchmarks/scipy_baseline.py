"""Plain NumPy/SciPy implementation of the jaxflex model and the paper's controllers.

Written from ``docs/model.md`` alone, independently of the ``jaxflex`` package. It serves
two purposes:

* the speed baseline jaxflex is benchmarked against: a vectorized NumPy right-hand
  side integrated with ``scipy.integrate.solve_ivp``;
* an independent second implementation that the jaxflex tests compare against.

Model (docs/model.md §1–§4)
----------------------
Generalized coordinates ``z = (x0, y0, th_0, th_1 .. th_N, q_1(n_e), .., q_N(n_e))``,
inputs ``u = (Fx, Fy, T1, T2 .. T_{N+1}, link actuators link by link)``, thrust in
platform axes.

The mass matrix and the bias forces are closed-form, with no autodiff and no
quadrature at run time.  The velocity of a point ``xi`` of link ``i`` is affine in the
basis functions ``f(xi) = (1, xi, Phi_1(xi), .., Phi_ne(xi))``::

    r_i'(xi) = sum_k f_k(xi) C_ik z'          (C_ik: 2 x n, depend on z only)
    r_i''(xi)|_{z''=0} = sum_k f_k(xi) A_ik   (A_ik: 2-vectors, depend on z, z')

so with the precomputed Gram matrix ``W_i = rho_i int f f^T dxi = L_i L_i^T`` (the modal
inertia integrals ``int Phi_j``, ``int xi Phi_j``, ``int Phi_j Phi_k``, ...)::

    M   = sum_i sum_kl W_i,kl C_ik^T C_il = X^T X,     X rows = L_i^T C_i
    h   = sum_i sum_kl W_i,kl C_ik^T A_il = X^T Y,     Y rows = L_i^T A_i

(platform and payload rows appended).  ``h = sum int rho J^T (J' z') dxi`` is the
velocity-product term of Lagrange's equations, equal to ``(d(M z')/dz) z' - dT/dz``
(checked by finite differences in the self-check tests).

Run ``python benchmarks/scipy_baseline.py`` for the composite paper maneuver.
"""

from __future__ import annotations

import math
import time

import numpy as np
from scipy.integrate import solve_ivp
from scipy.linalg import solve_continuous_are
from scipy.optimize import brentq

# --------------------------------------------------------------------------------------
# §2 Mode shapes
# --------------------------------------------------------------------------------------

_GL_NODES, _GL_WEIGHTS = np.polynomial.legendre.leggauss(120)


def cantilever_roots(n_modes: int) -> np.ndarray:
    """First ``n_modes`` roots of ``cos x cosh x = -1`` (as ``cos x + 1/cosh x = 0``)."""
    f = lambda x: np.cos(x) + 1.0 / np.cosh(x)
    return np.array(
        [brentq(f, (j - 1) * np.pi, j * np.pi, xtol=1e-15, rtol=1e-15)
         for j in range(1, n_modes + 1)]
    )


class ModeShapes:
    """Normalized clamped-free modes of one link of length ``l`` (cancellation-free).

    ``Phi_j = cosh x - cos x - sig_j (sinh x - sin x)``, ``x = lam_j xi / l``, is evaluated
    as ``eps_j/2 e^(x-lam_j) + (1+sig_j)/2 e^-x - cos x + sig_j sin x`` with
    ``eps_j = (1 - sig_j) e^lam_j`` computed without cancellation, then scaled so that
    ``int_0^l Phi_j^2 = l``.
    """

    def __init__(self, n_modes: int, length: float):
        self.n = n_modes
        self.l = float(length)
        lam = cantilever_roots(n_modes)
        self.lam = lam
        self.k = lam / self.l
        self.sig = (np.cosh(lam) + np.cos(lam)) / (np.sinh(lam) + np.sin(lam))
        em = np.exp(-lam)
        self.eps = 2.0 * (np.sin(lam) - np.cos(lam) - em) / (1.0 - em**2 + 2.0 * np.sin(lam) * em)
        self.scale = np.ones(n_modes)
        xi, w = self.quadrature()
        norm2 = (self(xi) ** 2) @ w
        self.scale = np.sqrt(self.l / norm2) if n_modes else self.scale

    def quadrature(self):
        """Gauss-Legendre nodes and weights on [0, l] (exact here to machine precision)."""
        return 0.5 * self.l * (_GL_NODES + 1.0), 0.5 * self.l * _GL_WEIGHTS

    def __call__(self, xi, deriv: int = 0) -> np.ndarray:
        """``d^deriv Phi_j / dxi^deriv`` at ``xi``; shape ``(n_modes,) + shape(xi)``."""
        xi = np.asarray(xi, dtype=float)
        x = np.multiply.outer(self.k, xi)
        sh = (-1,) + (1,) * xi.ndim
        lam, sig, eps = self.lam.reshape(sh), self.sig.reshape(sh), self.eps.reshape(sh)
        gp = 0.5 * eps * np.exp(x - lam)  # (1 - sig)/2 e^x
        gm = 0.5 * (1.0 + sig) * np.exp(-x)  # (1 + sig)/2 e^-x
        c, s = np.cos(x), np.sin(x)
        if deriv == 0:
            val = gp + gm - c + sig * s
        elif deriv == 1:
            val = gp - gm + s + sig * c
        elif deriv == 2:
            val = gp + gm + c - sig * s
        elif deriv == 3:
            val = gp - gm - s - sig * c
        else:
            raise ValueError("deriv must be 0..3")
        return (self.scale * self.k**deriv).reshape(sh) * val


# --------------------------------------------------------------------------------------
# §5 Parameters
# --------------------------------------------------------------------------------------


def make_params(
    *,
    n_links: int,
    n_modes: int,
    m0: float,
    J0: float,
    d=(0.5, 0.0),
    lengths,
    masses,
    EI,
    m_p: float = 0.0,
    actuators=None,
    beta_damping: float = 0.0,
    label: str = "",
) -> dict:
    """General parameter set with every constant the right-hand side needs precomputed.

    ``actuators``: list of ``("point", link, xi)`` or ``("patch", link, xi_a, xi_b)``
    (``link`` 0-based); default: point actuators at ``l/2`` and ``l`` of every link.
    ``beta_damping``: stiffness-proportional structural damping ``D1 = beta K1`` (default 0).
    """
    N, ne = int(n_links), int(n_modes)
    ell = np.broadcast_to(np.asarray(lengths, float), (N,)).copy()
    mi = np.broadcast_to(np.asarray(masses, float), (N,)).copy()
    EIv = np.broadcast_to(np.asarray(EI, float), (N,)).copy()
    rho = mi / ell
    nq = 3 + N
    n = nq + N * ne
    K = 2 + ne
    modes = [ModeShapes(ne, ell[i]) for i in range(N)]

    if actuators is None:
        actuators = [("point", i, f * ell[i]) for i in range(N) for f in (0.5, 1.0)]
    # link by link, stations in increasing order
    actuators = sorted(actuators, key=lambda a: (a[1], a[2]))
    for act in actuators:
        if not (0 <= act[1] < N and all(0.0 <= x <= ell[act[1]] for x in act[2:])):
            raise ValueError(f"actuator {act!r} is not on a link")
        if act[0] == "patch" and not act[2] < act[3]:
            raise ValueError(f"patch actuator {act!r} needs xi_a < xi_b")
    s = len(actuators)
    m = nq + s

    # modal Gram matrices W_i = rho int f f^T, f = (1, xi, Phi_1..Phi_ne) and tip values
    W = np.zeros((N, K, K))
    ftip = np.zeros((N, K))
    int_phi = np.zeros((N, ne))
    int_xphi = np.zeros((N, ne))
    for i in range(N):
        xi, w = modes[i].quadrature()
        f = np.vstack([np.ones_like(xi), xi, modes[i](xi)])
        W[i] = rho[i] * (f * w) @ f.T
        ftip[i] = np.concatenate([[1.0, ell[i]], modes[i](ell[i])])
        int_phi[i] = modes[i](xi) @ w
        int_xphi[i] = modes[i](xi) @ (w * xi)
    Lc = np.linalg.cholesky(W)  # W = L L^T
    LT = np.transpose(Lc, (0, 2, 1)).copy()

    lam_all = np.concatenate([modes[i].lam for i in range(N)]) if ne else np.zeros(0)
    K1 = np.diag(np.concatenate([EIv[i] * modes[i].lam**4 / ell[i] ** 3 for i in range(N)])
                 if ne else np.zeros(0))
    Kmat = np.zeros((n, n))
    Kmat[nq:, nq:] = K1
    Dmat = beta_damping * Kmat

    # constant part of the input matrix E (the thrust block Rot(th_0) is filled per call)
    E = np.zeros((n, m))
    E[2, 2] = 1.0  # T1 on the platform
    E[3, 3], E[2, 3] = 1.0, -1.0  # shoulder T2
    for i in range(1, N):  # joint T_{i+2} between tip of link i-1 and link i (0-based)
        col = 3 + i
        E[3 + i, col] = 1.0
        E[3 + i - 1, col] = -1.0
        if ne:
            E[nq + (i - 1) * ne: nq + i * ne, col] = -modes[i - 1](ell[i - 1], 1)  # E21
    for k, act in enumerate(actuators):
        col = nq + k
        i = act[1]
        qs = slice(nq + i * ne, nq + (i + 1) * ne)
        if act[0] == "point":
            E[3 + i, col] = 1.0
            if ne:
                E[qs, col] = modes[i](act[2], 1)
        elif act[0] == "patch":
            if ne:
                E[qs, col] = modes[i](act[3], 1) - modes[i](act[2], 1)
        else:
            raise ValueError(f"unknown actuator type {act[0]!r}")

    # platform rows of X (sqrt of its diagonal inertia)
    Xplat = np.zeros((3, n))
    Xplat[0, 0] = Xplat[1, 1] = np.sqrt(m0)
    Xplat[2, 2] = np.sqrt(J0)

    # flat indices into C (N, K, 2, n) for the z-dependent entries filled in _kinematics
    i_rep = np.repeat(np.arange(N), ne)
    j_rep = np.tile(np.arange(ne), N)
    idx_th = 3 + np.arange(N)
    idx_q = nq + np.arange(N * ne)
    cidx = lambda i, k, a, c: ((i * K + k) * 2 + a) * n + c
    a2 = np.arange(2)
    C_flat_idx = np.concatenate([
        cidx(np.arange(N)[:, None], 1, a2, idx_th[:, None]).ravel(),
        cidx(i_rep[:, None], 2 + j_rep[:, None], a2, idx_q[:, None]).ravel(),
        cidx(i_rep[:, None], 2 + j_rep[:, None], a2, idx_th[i_rep][:, None]).ravel(),
    ]) if ne else cidx(np.arange(N)[:, None], 1, a2, idx_th[:, None]).ravel()
    Jb1 = np.zeros(2 * n)  # J(b_1) flattened (2, n); the th_0 column is set per call
    Jb1[0] = Jb1[n + 1] = 1.0
    return dict(
        label=label, n_links=N, n_modes=ne, n=n, n_rigid=nq, n_act=s, m=m, K=K,
        m0=float(m0), J0=float(J0), d=np.asarray(d, float), d_tuple=(float(d[0]), float(d[1])),
        l=ell, masses=mi, rho=rho,
        EI=EIv, m_p=float(m_p), sqrt_mp=np.sqrt(float(m_p)), actuators=actuators,
        modes=modes, lam=lam_all, W=W, LT=LT, ftip=ftip, int_phi=int_phi,
        int_xphi=int_xphi, K1=K1, Kmat=Kmat, Dmat=Dmat, beta_damping=beta_damping,
        E_const=E, Xplat=Xplat,
        phi_tip=ftip[:, 2:].copy(),
        i_rep=i_rep, C_flat_idx=C_flat_idx, ftip1=ftip[:, None, 1:].copy(), Jb1=Jb1,
    )


def paper_params(n_links: int = 2, n_modes: int = 2, EI: float = 60.0) -> dict:
    """Paper parameters (§5). ``EI = 60`` is the calibrated preset used for the
    reproduction; ``EI = 120`` is the value printed in the paper."""
    a = b = 0.5
    m0 = 10.0
    label = {60.0: "paper, calibrated EI = 60", 120.0: "paper, printed EI = 120"}.get(
        float(EI), f"paper geometry, EI = {EI}"
    )
    return make_params(
        n_links=n_links, n_modes=n_modes, m0=m0, J0=m0 * (a**2 + b**2) / 3.0, d=(a, 0.0),
        lengths=1.0, masses=1.0, EI=EI, m_p=0.2, label=label,
    )


# --------------------------------------------------------------------------------------
# §3 Dynamics
# --------------------------------------------------------------------------------------


def _kinematics(p, z, zd=None):
    """Return ``X`` (rows: sqrt-inertia-weighted Jacobians) and, if ``zd`` is given, ``Y``
    (velocity-product accelerations, same weighting), with ``M = X^T X``, ``h = X^T Y``.

    Link i: ``r_i'(xi) = sum_k f_k(xi) C_ik z'`` with ``f = (1, xi, Phi_1..Phi_ne)``::

        C_i0 = J(b_i) (root),  C_i1 = [n_i at th_i],
        C_i,1+j = [n_i at q_ij, -q_ij e_i at th_i]

    and ``r_i''|_{z''=0} = sum_k f_k(xi) A_ik`` with ``A_i0 = b_i''|_{z''=0}``,
    ``A_i1 = -th_i'^2 e_i``, ``A_i,1+j = -2 th_i' q_ij' e_i - th_i'^2 q_ij n_i``.
    Roots: ``b_1 = r0 + Rot(th_0) d``, ``b_{i+1} = r_i(l_i)``.
    """
    N, ne, n, K = p["n_links"], p["n_modes"], p["n"], p["K"]
    ftip1 = p["ftip1"]  # (N, 1, K-1): (l_i, Phi_j(l_i))
    th0 = float(z[2])
    th = z[3:3 + N]
    q = z[3 + N:]
    ct, st = np.cos(th), np.sin(th)
    e = np.array([ct, st]).T  # (N, 2) root tangents
    nr = np.array([-st, ct]).T  # (N, 2) root normals
    c0, s0 = math.cos(th0), math.sin(th0)
    dx, dy = p["d_tuple"]
    Rd = np.array([c0 * dx - s0 * dy, s0 * dx + c0 * dy])  # Rot(th_0) d

    # z-dependent entries of C, in one flat assignment: n_i at (i, 1, th_i),
    # n_i at (i, 1+j, q_ij), -q_ij e_i at (i, 1+j, th_i)
    vals = np.empty(p["C_flat_idx"].size)
    vals[: 2 * N] = nr.ravel()
    if ne:
        nh = 2 * N * ne
        vals[2 * N: 2 * N + nh].reshape(N, ne, 2)[:] = nr[:, None, :]
        np.multiply(q.reshape(N, ne, 1), -e[:, None, :],
                    out=vals[2 * N + nh:].reshape(N, ne, 2))
    C = np.zeros(N * K * 2 * n)
    C[p["C_flat_idx"]] = vals
    C = C.reshape(N, K, 2 * n)
    # root Jacobians: J(b_1), then J(b_{i+1}) = J(b_i) + sum_{k>=1} f_k(l_i) C_ik
    Jb1 = p["Jb1"].copy()
    Jb1[2], Jb1[n + 2] = -Rd[1], Rd[0]  # d/dth_0 of Rot(th_0) d
    roots = np.empty((N + 1, 2 * n))
    roots[0] = 0.0
    np.add.accumulate((ftip1 @ C[:, 1:])[:, 0], axis=0, out=roots[1:])
    roots += Jb1
    C[:, 0] = roots[:-1]
    X = np.concatenate([p["Xplat"], (p["LT"] @ C).reshape(N * K * 2, n),
                        p["sqrt_mp"] * roots[-1].reshape(2, n)])
    if zd is None:
        return X, None

    thd0 = float(zd[2])
    thd = zd[3:3 + N]
    w2 = thd * thd
    A = np.empty((N, K, 2))
    A[:, 1] = -w2[:, None] * e
    if ne:
        qd = zd[3 + N:].reshape(N, ne)
        qq = q.reshape(N, ne)
        A[:, 2:] = (-2.0 * (thd[:, None] * qd)[:, :, None] * e[:, None, :]
                    - (w2[:, None] * qq)[:, :, None] * nr[:, None, :])
    aroots = np.empty((N + 1, 2))
    aroots[0] = 0.0
    np.add.accumulate((ftip1 @ A[:, 1:])[:, 0], axis=0, out=aroots[1:])
    aroots -= (thd0 * thd0) * Rd  # b_1'' = -th_0'^2 Rot(th_0) d
    A[:, 0] = aroots[:-1]
    Y = np.concatenate([np.zeros(3), (p["LT"] @ A).ravel(), p["sqrt_mp"] * aroots[-1]])
    return X, Y


def mass_matrix(p, z):
    """Mass matrix ``M(z) = d^2 T / dz'^2`` (closed form)."""
    X, _ = _kinematics(p, np.asarray(z, float))
    return X.T @ X


def bias_forces(p, z, zd):
    """Bias forces ``h(z, z') = (d(M z')/dz) z' - dT/dz`` (closed form)."""
    X, Y = _kinematics(p, np.asarray(z, float), np.asarray(zd, float))
    return X.T @ Y


def mass_and_bias(p, z, zd):
    """``(M, h)`` from one kinematics pass (what the right-hand sides use)."""
    X, Y = _kinematics(p, z, zd)
    return X.T @ X, X.T @ Y


def stiffness_matrix(p):
    """``K = [[0, 0], [0, K1]]``."""
    return p["Kmat"].copy()


def input_matrix(p, z):
    """Control influence matrix ``E(th_0)`` (§4), shape ``(n, m)``."""
    th0 = z[2]
    E = p["E_const"].copy()
    c, s = np.cos(th0), np.sin(th0)
    E[0, 0], E[0, 1], E[1, 0], E[1, 1] = c, -s, s, c
    return E


def forward_dynamics(p, z, zd, u):
    """``z'' = M^-1 (E u - h - K z - D z')`` (``D = 0`` by default)."""
    z, zd, u = (np.asarray(a, float) for a in (z, zd, u))
    M, h = mass_and_bias(p, z, zd)
    f = input_matrix(p, z) @ u - h - p["Kmat"] @ z - p["Dmat"] @ zd
    return np.linalg.solve(M, f)


def energy(p, z, zd):
    """Kinetic and potential energy ``(T, V)``."""
    X, _ = _kinematics(p, np.asarray(z, float))
    v = X @ zd
    return 0.5 * v @ v, 0.5 * z @ p["Kmat"] @ z


def tip_deflections(p, z):
    """Tip deflections ``w_i(l_i)`` of every link; ``z`` may be ``(n,)`` or ``(T, n)``."""
    z = np.asarray(z, float)
    N, ne, nq = p["n_links"], p["n_modes"], p["n_rigid"]
    q = z[..., nq:].reshape(z.shape[:-1] + (N, ne))
    return np.einsum("...ij,ij->...i", q, p["phi_tip"])


def link_positions(p, z, xi):
    """Inertial positions ``r_i(xi)`` of points of every link: ``xi`` shape ``(P,)`` in
    units of the link length (0..1); returns ``(N, P, 2)`` (used by checks/plots)."""
    z = np.asarray(z, float)
    N, ne, nq = p["n_links"], p["n_modes"], p["n_rigid"]
    th0 = z[2]
    R0 = np.array([[np.cos(th0), -np.sin(th0)], [np.sin(th0), np.cos(th0)]])
    b = z[:2] + R0 @ p["d"]
    out = np.zeros((N, len(xi), 2))
    for i in range(N):
        s = np.asarray(xi, float) * p["l"][i]
        th = z[3 + i]
        qi = z[nq + i * ne: nq + (i + 1) * ne]
        w = qi @ p["modes"][i](s) if ne else 0.0 * s
        e = np.array([np.cos(th), np.sin(th)])
        nr = np.array([-np.sin(th), np.cos(th)])
        out[i] = b + np.outer(s, e) + np.outer(w, nr)
        b = b + p["l"][i] * e + (qi @ p["phi_tip"][i]) * nr
    return out


# --------------------------------------------------------------------------------------
# §6 Controllers
# --------------------------------------------------------------------------------------

PAPER_Y0 = np.array([5.0, -10.0, np.deg2rad(60.0), np.deg2rad(45.0), np.deg2rad(90.0)])
PAPER_YSTAR = np.array([0.0, 0.0, np.deg2rad(90.0), np.deg2rad(90.0), 0.0])
TAU = 5.0
T_SWITCH = 5.0
LAM_E = 1.0


def s_curve(t, y0, ystar, tau=TAU):
    """Quintic S-curve reference and its first two time derivatives.

    ``t`` scalar -> arrays ``(p,)``; ``t`` array ``(T,)`` -> arrays ``(T, p)``."""
    t = np.asarray(t, float)
    s = np.clip(t / tau, 0.0, 1.0)
    inside = (t >= 0.0) & (t <= tau)
    S = s**3 * (10.0 - 15.0 * s + 6.0 * s**2)
    Sd = np.where(inside, 30.0 * s**2 * (1.0 - s) ** 2 / tau, 0.0)
    Sdd = np.where(inside, 60.0 * s * (1.0 - s) * (1.0 - 2.0 * s) / tau**2, 0.0)
    dy = np.asarray(ystar, float) - np.asarray(y0, float)
    return (np.asarray(y0) + np.multiply.outer(S, dy), np.multiply.outer(Sd, dy),
            np.multiply.outer(Sdd, dy))


def target_state(p, ystar):
    """``x* = (y*, q = 0, z' = 0)`` as a ``(2n,)`` vector."""
    x = np.zeros(2 * p["n"])
    x[: p["n_rigid"]] = ystar
    return x


def linearize(p, ystar):
    """``A = [[0, I], [-M*^-1 K, 0]]``, ``B = [[0], [M*^-1 E(th_0*)]]`` at the target."""
    n = p["n"]
    zs = target_state(p, ystar)[:n]
    Ms = mass_matrix(p, zs)
    Es = input_matrix(p, zs)
    A = np.zeros((2 * n, 2 * n))
    A[:n, n:] = np.eye(n)
    A[n:, :n] = -np.linalg.solve(Ms, p["Kmat"])
    B = np.zeros((2 * n, p["m"]))
    B[n:] = np.linalg.solve(Ms, Es)
    return A, B


def composite_Q(p):
    """Q = diag(1 x rigid positions, 0.8 x modal, 0.3 x rigid velocities, 0.2 x modal
    velocities) (velocity weights: the project's documented choice, ratio of Q_f)."""
    nq, nf = p["n_rigid"], p["n"] - p["n_rigid"]
    return np.diag(np.concatenate([np.full(nq, 1.0), np.full(nf, 0.8),
                                   np.full(nq, 0.3), np.full(nf, 0.2)]))


def composite_lqr(p, ystar, Q=None, R=None):
    """Composite LQR (eq. 12): returns ``F`` (m x 2n), ``S`` and the closed-loop eigenvalues."""
    A, B = linearize(p, ystar)
    Q = composite_Q(p) if Q is None else Q
    R = np.eye(p["m"]) if R is None else R
    S = solve_continuous_are(A, B, Q, R)
    F = np.linalg.solve(R, B.T @ S)
    return F, S, np.linalg.eigvals(A - B @ F)


def flexible_model(p, ystar):
    """Reduced flexible model of §6.2: ``Mh q'' + K1 q = Ef u_f``; returns
    ``(Mh, Ef, A_f, B_f)``."""
    nq, n = p["n_rigid"], p["n"]
    nf = n - nq
    zs = target_state(p, ystar)[:n]
    Ms = mass_matrix(p, zs)
    Es = input_matrix(p, zs)
    M12, M22 = Ms[:nq, nq:], Ms[nq:, nq:]
    E11, E12 = Es[:nq, :nq], Es[:nq, nq:]
    E21, E22 = Es[nq:, :nq], Es[nq:, nq:]
    Mh = M22 - E21 @ np.linalg.solve(E11, M12)
    Ef = E22 - E21 @ np.linalg.solve(E11, E12)
    Af = np.zeros((2 * nf, 2 * nf))
    Af[:nf, nf:] = np.eye(nf)
    Af[nf:, :nf] = -np.linalg.solve(Mh, p["K1"])
    Bf = np.zeros((2 * nf, p["n_act"]))
    Bf[nf:] = np.linalg.solve(Mh, Ef)
    return Mh, Ef, Af, Bf


def decoupled_lqr(p, ystar, Qf=None, Rf=None):
    """Decoupled flexible-mode LQR (eq. 13-18): returns ``F_f`` (s x 2 n_f), the
    closed-loop eigenvalues of the reduced model, and ``S_f``."""
    _, _, Af, Bf = flexible_model(p, ystar)
    nf = p["n"] - p["n_rigid"]
    if Qf is None:
        if nf != 4:
            raise ValueError("the paper's Q_f is for 4 modal coordinates; pass Qf")
        Qf = np.diag([1.0, 1.0, 0.8, 0.8, 0.3, 0.3, 0.2, 0.2])
    Rf = np.eye(p["n_act"]) if Rf is None else Rf
    Sf = solve_continuous_are(Af, Bf, Qf, Rf)
    Ff = np.linalg.solve(Rf, Bf.T @ Sf)
    return Ff, np.linalg.eigvals(Af - Bf @ Ff), Sf


class Controller:
    """Closed loop for one phase. ``mode``: ``"inverse"`` (u_f = 0), ``"decoupled"``,
    ``"velocity"`` (inverse controller + u_f stabilizer) or ``"composite"`` (LQR alone).
    State ``x = (z, z', x_s)``."""

    def __init__(self, p, mode, y0, ystar, *, tau=TAU, lam_e=LAM_E, lam_v=1.0,
                 F=None, Ff=None):
        self.p, self.mode = p, mode
        self.y0, self.ystar, self.tau = np.asarray(y0, float), np.asarray(ystar, float), tau
        n, nq = p["n"], p["n_rigid"]
        self.n, self.nq = n, nq
        self.P2, self.P1, self.P0 = 3.0 * lam_e, 3.0 * lam_e**2, lam_e**3
        self.xstar = target_state(p, ystar)
        self.F = composite_lqr(p, ystar)[0] if (mode == "composite" and F is None) else F
        self.Ff = decoupled_lqr(p, ystar)[0] if (mode == "decoupled" and Ff is None) else Ff
        self.Kv = lam_v * p["E_const"][nq:, nq:].T  # u_f = -lam E22^T q'
        self.dy = self.ystar - self.y0
        self.has_damping = bool(np.any(p["Dmat"]))
        self.k1 = np.diag(p["K1"]).copy()
        self.uf0 = np.zeros(p["n_act"])
        if mode not in ("inverse", "decoupled", "velocity", "composite"):
            raise ValueError(f"unknown mode {mode!r}")

    def ref(self, t):
        """Reference ``(y_r, y_r', y_r'')`` at a scalar time (fast path of ``s_curve``)."""
        s = t / self.tau
        if s <= 0.0:
            S = Sd = Sdd = 0.0
        elif s >= 1.0:
            S, Sd, Sdd = 1.0, 0.0, 0.0
        else:
            S = s**3 * (10.0 - 15.0 * s + 6.0 * s * s)
            Sd = 30.0 * s * s * (1.0 - s) ** 2 / self.tau
            Sdd = 60.0 * s * (1.0 - s) * (1.0 - 2.0 * s) / self.tau**2
        return self.y0 + S * self.dy, Sd * self.dy, Sdd * self.dy

    def evaluate(self, t, x):
        """Return ``(x', u)``."""
        p, n, nq = self.p, self.n, self.nq
        z, zd, xs = x[:n], x[n:2 * n], x[2 * n:]
        M, h = mass_and_bias(p, z, zd)
        # right-hand sides [ -h - K z - D z',  E(th_0) ], solved together: M^-1 [f, E]
        rhs = np.empty((n, 1 + p["m"]))
        rhs[:, 1:] = p["E_const"]
        c0, s0 = math.cos(z[2]), math.sin(z[2])
        rhs[0, 1], rhs[0, 2], rhs[1, 1], rhs[1, 2] = c0, -s0, s0, c0
        f = rhs[:, 0]
        np.negative(h, out=f)
        f[nq:] -= self.k1 * z[nq:]
        if self.has_damping:
            f -= p["Dmat"] @ zd
        sol = np.linalg.solve(M, rhs)
        yr, yrd, yrdd = self.ref(t)
        e = z[:nq] - yr
        if self.mode == "composite":
            u = -self.F @ (x[:2 * n] - self.xstar)
        else:
            if self.mode == "inverse":
                uf = self.uf0
                a = sol[:nq, 0]
            else:
                if self.mode == "decoupled":
                    uf = -self.Ff @ np.concatenate([z[nq:], zd[nq:]])
                else:
                    uf = -self.Kv @ zd[nq:]
                a = sol[:nq, 0] + sol[:nq, 1 + nq:] @ uf  # C0 M^-1 (-h - K z + E2 u_f)
            v = yrdd - self.P2 * (zd[:nq] - yrd) - self.P1 * e - self.P0 * xs
            ur = np.linalg.solve(sol[:nq, 1:1 + nq], v - a)  # D = C0 M^-1 E1
            u = np.concatenate([ur, uf])
        zdd = sol[:, 0] + sol[:, 1:] @ u
        return np.concatenate([zd, zdd, e]), u

    def rhs(self, t, x):
        return self.evaluate(t, x)[0]


def _phases(stabilizer, t_final, t_switch):
    if stabilizer in ("none", "inverse"):
        return [("inverse", 0.0, t_final)]
    if stabilizer == "composite_alone":
        return [("composite", 0.0, t_final)]
    if stabilizer in ("composite", "decoupled", "velocity"):
        return [("inverse", 0.0, t_switch), (stabilizer, t_switch, t_final)]
    raise ValueError(f"unknown stabilizer {stabilizer!r}")


def run_paper(stabilizer: str = "composite", t_final: float = 20.0, rtol: float = 1e-6,
              atol: float = 1e-9, method: str = "RK45", t_eval=None, *, p=None,
              t_switch: float = T_SWITCH, y0=PAPER_Y0, ystar=PAPER_YSTAR) -> dict:
    """The paper maneuver (§6) with the inverse controller until ``t_switch`` then
    ``stabilizer`` (``"composite"``, ``"decoupled"``, ``"velocity"``), or ``"none"``
    (inverse alone) / ``"composite_alone"`` (LQR from t = 0). Two ``solve_ivp`` calls
    joined at ``t_switch``.

    Output times: ``t_eval`` if given, else the solver's steps (the switch instant is
    reported once, with the left, pre-switch control). ``wall_time`` (and ``cpu_time``,
    the process CPU time) cover the solves and the gain computations, not the output
    post-processing.
    """
    p = paper_params() if p is None else p
    n, nq = p["n"], p["n_rigid"]
    x0 = np.zeros(2 * n + nq)
    x0[:nq] = y0
    t0, c0 = time.perf_counter(), time.process_time()
    phases = [(Controller(p, mode, y0, ystar), ta, tb)
              for mode, ta, tb in _phases(stabilizer, t_final, t_switch)]
    ts, xs, us, nfev = [], [], [], 0
    x = x0
    for k, (ctrl, ta, tb) in enumerate(phases):
        last = k == len(phases) - 1
        te_solve = None
        if t_eval is not None:
            te = np.asarray(t_eval, float)
            te = te[(te >= ta) & (te <= tb)] if k == 0 else te[(te > ta) & (te <= tb)]
            n_keep = te.size
            # a segment that feeds the next one must end at tb
            te_solve = te if (last or (te.size and te[-1] == tb)) else np.append(te, tb)
        sol = solve_ivp(ctrl.rhs, (ta, tb), x, method=method, rtol=rtol, atol=atol,
                        t_eval=te_solve)
        if not sol.success:
            raise RuntimeError(sol.message)
        nfev += sol.nfev
        x = sol.y[:, -1].copy()
        t_seg, y_seg = sol.t, sol.y.T
        if t_eval is None:
            if k > 0:  # the switch instant is already the last point of the previous phase
                t_seg, y_seg = t_seg[1:], y_seg[1:]
        else:
            t_seg, y_seg = t_seg[:n_keep], y_seg[:n_keep]
        ts.append(t_seg)
        xs.append((ctrl, y_seg))
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    for (ctrl, y_seg), t_seg in zip(xs, ts):
        us.append(np.array([ctrl.evaluate(t, xx)[1] for t, xx in zip(t_seg, y_seg)]).reshape(
            len(t_seg), p["m"]))
    ts_all = np.concatenate(ts)
    X = np.concatenate([y for _, y in xs])
    z, zd, xsint = X[:, :n], X[:, n:2 * n], X[:, 2 * n:]
    yr, yrd, _ = s_curve(ts_all, y0, ystar)
    return dict(
        stabilizer=stabilizer, ts=ts_all, z=z, zd=zd, x_s=xsint, u=np.concatenate(us),
        y=z[:, :nq], y_ref=yr, yd_ref=yrd, err=z[:, :nq] - yr, tip=tip_deflections(p, z),
        nfev=nfev, wall_time=wall, cpu_time=cpu, t_switch=t_switch, params=p,
        y0=np.asarray(y0, float), ystar=np.asarray(ystar, float),
    )


def _summary(res):
    """Headline numbers of a ``run_paper`` result (errors split at ``t_switch``)."""
    ts, err, tip = res["ts"], res["err"], res["tip"]
    before = ts <= res["t_switch"]
    after = ~before
    out = dict(
        wall=res["wall_time"], cpu=res["cpu_time"], nfev=res["nfev"],
        final_err=res["y"][-1] - res["ystar"],
        final_tip=tip[-1], peak_tip=np.max(np.abs(tip), axis=0),
        max_err_before=np.max(np.abs(err[before]), axis=0) if before.any() else None,
        max_err_after=np.max(np.abs(err[after]), axis=0) if after.any() else None,
    )
    return out


if __name__ == "__main__":
    res = run_paper("composite", t_final=20.0, rtol=1e-6, atol=1e-9)
    sm = _summary(res)
    np.set_printoptions(precision=4, suppress=False, linewidth=120)
    print(f"composite paper maneuver ({res['params']['label']}), RK45 rtol 1e-6 atol 1e-9")
    print(f"wall time        : {sm['wall']:.3f} s (process CPU time {sm['cpu']:.3f} s)")
    print(f"RHS calls (nfev) : {sm['nfev']}")
    print(f"final y - y*     : {sm['final_err']}")
    print(f"final tip defl.  : {sm['final_tip']} m")
    print(f"peak |tip defl.| : {sm['peak_tip']} m")
    print(f"max |y - y_r| t<=5 s: {sm['max_err_before']}")
    print(f"max |y - y_r| t>5 s : {sm['max_err_after']}")
