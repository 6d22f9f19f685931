"""Self-checks of the independent NumPy/SciPy baseline (benchmarks/scipy_baseline.py).

These test the baseline against physics and against itself (finite differences,
quadrature), never against jaxflex, so that it can serve as an independent reference.
"""

import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.integrate import solve_ivp

sys.path.insert(0, str(Path(__file__).parents[1] / "benchmarks"))
import scipy_baseline as sb  # noqa: E402


@pytest.fixture(scope="module")
def p():
    return sb.paper_params()


def _random_state(p, seed=0, scale_q=0.02):
    rng = np.random.default_rng(seed)
    n, nq = p["n"], p["n_rigid"]
    z = np.zeros(n)
    z[:nq] = rng.normal(size=nq)
    z[nq:] = scale_q * rng.normal(size=n - nq)
    zd = rng.normal(size=n)
    zd[nq:] *= 0.5
    return z, zd


# ---------------------------------------------------------------- mode shapes (§2)


def test_cantilever_roots():
    lam = sb.cantilever_roots(6)
    np.testing.assert_allclose(lam[:4], [1.875104, 4.694091, 7.854757, 10.995541], atol=1e-6)
    np.testing.assert_allclose(np.cos(lam) + 1.0 / np.cosh(lam), 0.0, atol=1e-14)


@pytest.mark.parametrize("length", [1.0, 0.7])
def test_mode_shapes(length):
    ms = sb.ModeShapes(6, length)
    xi, w = ms.quadrature()
    gram = (ms(xi) * w) @ ms(xi).T
    np.testing.assert_allclose(gram, length * np.eye(6), atol=1e-12)  # int Phi^2 = l, orthogonal
    np.testing.assert_allclose(np.abs(ms(length)), 2.0, rtol=1e-12)
    # clamped at 0, free at l (relative to the size of each derivative)
    for d in (0, 1):
        assert np.all(np.abs(ms(0.0, d)) < 1e-12 * ms.k**d)
    for d in (2, 3):
        assert np.all(np.abs(ms(length, d)) < 1e-11 * ms.k**d)
    # closed-form modal integrals
    np.testing.assert_allclose(ms(xi) @ w, 2 * ms.sig * length / ms.lam, atol=1e-13)
    np.testing.assert_allclose(ms(xi) @ (w * xi), 2 * length**2 / ms.lam**2, atol=1e-13)
    # derivatives consistent (finite differences)
    h = 1e-6 * length
    for d in range(3):
        fd = (ms(xi + h, d) - ms(xi - h, d)) / (2 * h)
        np.testing.assert_allclose(fd, ms(xi, d + 1), atol=1e-6 * np.max(ms.k) ** (d + 1))


def test_mode_shapes_cancellation_free():
    """Against the naive formula in extended precision: the stable form keeps its digits."""
    ms = sb.ModeShapes(6, 1.0)
    xi = np.linspace(0.0, 1.0, 201)
    ld = np.longdouble
    lam = ms.lam.astype(ld)
    sig = (np.cosh(lam) + np.cos(lam)) / (np.sinh(lam) + np.sin(lam))
    x = np.outer(lam, xi.astype(ld))
    naive_ld = np.cosh(x) - np.cos(x) - sig[:, None] * (np.sinh(x) - np.sin(x))
    ref = naive_ld.astype(float) * ms.scale[:, None]
    err = np.abs(ms(xi) - ref).max()
    x64 = np.outer(ms.lam, xi)
    naive64 = np.cosh(x64) - np.cos(x64) - ms.sig[:, None] * (np.sinh(x64) - np.sin(x64))
    err_naive = np.abs(naive64 * ms.scale[:, None] - ref).max()
    if np.finfo(ld).eps < 1e-18:  # 80-bit long double available: reference good to ~1e-12
        assert err < 1e-11
        assert err < 0.01 * err_naive  # the naive float64 form loses digits (~1e-9 here)


# ---------------------------------------------------------------- dynamics (§3, §4)


def _mass_matrix_by_quadrature(p, z, eps=1e-6):
    """Independent M: quadrature of rho J^T J with J from finite differences of positions."""
    n, N = p["n"], p["n_links"]
    ms = p["modes"][0]
    xi, w = ms.quadrature()
    s = xi / ms.l
    pts = np.concatenate([s, [1.0]])

    def pos(zz):
        return sb.link_positions(p, zz, pts)  # (N, P+1, 2)

    J = np.zeros((N, len(pts), 2, n))
    for k in range(n):
        dz = np.zeros(n)
        dz[k] = eps
        J[..., k] = (pos(z + dz) - pos(z - dz)) / (2 * eps)
    M = np.zeros((n, n))
    M[0, 0] = M[1, 1] = p["m0"]
    M[2, 2] = p["J0"]
    for i in range(N):
        wi = w * p["l"][i] / ms.l * p["rho"][i]
        M += np.einsum("p,pan,pam->nm", wi, J[i, :-1], J[i, :-1])
    M += p["m_p"] * J[N - 1, -1].T @ J[N - 1, -1]
    return M


@pytest.mark.parametrize("n_links,n_modes", [(2, 2), (1, 0), (3, 3)])
def test_mass_matrix_spd_and_matches_quadrature(n_links, n_modes):
    p = sb.paper_params(n_links=n_links, n_modes=n_modes)
    for seed in range(3):
        z, _ = _random_state(p, seed, scale_q=0.1)
        M = sb.mass_matrix(p, z)
        np.testing.assert_allclose(M, M.T, atol=1e-14)
        assert np.linalg.eigvalsh(M).min() > 0
        np.testing.assert_allclose(M, _mass_matrix_by_quadrature(p, z), atol=1e-7)


@pytest.mark.parametrize("n_links,n_modes", [(2, 2), (3, 1)])
def test_bias_forces_match_lagrangian(n_links, n_modes):
    """h = (d(M z')/dz) z' - dT/dz, by central differences of the closed-form M."""
    p = sb.paper_params(n_links=n_links, n_modes=n_modes)
    z, zd = _random_state(p, 1, scale_q=0.1)
    n, eps = p["n"], 1e-6
    h_fd = np.zeros(n)
    for k in range(n):
        dz = np.zeros(n)
        dz[k] = eps
        dM = (sb.mass_matrix(p, z + dz) - sb.mass_matrix(p, z - dz)) / (2 * eps)
        h_fd += dM @ zd * zd[k]
        h_fd[k] -= 0.5 * zd @ dM @ zd
    h = sb.bias_forces(p, z, zd)
    np.testing.assert_allclose(h, h_fd, atol=1e-7 * np.abs(h_fd).max())


def test_stiffness_and_input_matrix(p):
    K = sb.stiffness_matrix(p)
    nq = p["n_rigid"]
    lam = sb.cantilever_roots(2)
    np.testing.assert_allclose(np.diag(K)[nq:], np.tile(60.0 * lam**4, 2))
    assert not np.any(K[:nq]) and not np.any(K[:, :nq])
    z = np.zeros(p["n"])
    z[2] = 0.3
    E = sb.input_matrix(p, z)
    assert E.shape == (9, 9)
    np.testing.assert_allclose(E[:2, :2], [[np.cos(0.3), -np.sin(0.3)],
                                           [np.sin(0.3), np.cos(0.3)]])
    ms = p["modes"][0]
    # T3 (column 4): dth_2 - dth_1 - Phi'(l_1) dq_1  (E21)
    np.testing.assert_allclose(E[:, 4], np.r_[0, 0, 0, -1, 1, -ms(1.0, 1), 0, 0])
    # point actuator at the tip of link 2 (column 8): dth_2 + Phi'(l) dq_2
    np.testing.assert_allclose(E[:, 8], np.r_[0, 0, 0, 0, 1, 0, 0, ms(1.0, 1)])
    pp = sb.make_params(n_links=1, n_modes=2, m0=1.0, J0=1.0, lengths=1.0, masses=1.0,
                        EI=1.0, actuators=[("patch", 0, 0.2, 0.6)])
    Ep = sb.input_matrix(pp, np.zeros(pp["n"]))
    np.testing.assert_allclose(Ep[:, -1], np.r_[0, 0, 0, 0, ms(0.6, 1) - ms(0.2, 1)])


def _momenta(p, z, zd):
    """Linear momentum dT/d(x0', y0') and angular momentum about the origin."""
    n, N = p["n"], p["n_links"]
    lin = (sb.mass_matrix(p, z) @ zd)[:2]
    ms = p["modes"][0]
    xi, w = ms.quadrature()
    pts = np.concatenate([xi / ms.l, [1.0]])
    eps = 1e-6
    r = sb.link_positions(p, z, pts)
    v = (sb.link_positions(p, z + eps * zd, pts) - sb.link_positions(p, z - eps * zd, pts)) / (
        2 * eps)
    cross = r[..., 0] * v[..., 1] - r[..., 1] * v[..., 0]
    ang = p["m0"] * (z[0] * zd[1] - z[1] * zd[0]) + p["J0"] * zd[2]
    for i in range(N):
        ang += p["rho"][i] * (w * p["l"][i] / ms.l) @ cross[i, :-1]
    ang += p["m_p"] * cross[N - 1, -1]
    assert n == len(z)
    return lin, ang


def _moving_state(p):
    """Paper initial configuration, deflected links, moving rigid coordinates."""
    n = p["n"]
    z0 = np.zeros(n)
    z0[:5] = sb.PAPER_Y0
    z0[5:] = [0.01, 0.001, -0.01, 0.001]
    zd0 = np.zeros(n)
    zd0[:5] = [0.3, -0.2, 0.5, -0.7, 0.9]
    return z0, zd0


def _simulate(p, z0, zd0, u, t1):
    n = p["n"]

    def rhs(t, x):
        return np.concatenate([x[n:], sb.forward_dynamics(p, x[:n], x[n:], u)])

    sol = solve_ivp(rhs, (0.0, t1), np.concatenate([z0, zd0]), method="DOP853",
                    rtol=1e-10, atol=1e-10, t_eval=np.linspace(0.0, t1, 21))
    assert sol.success
    return sol


@pytest.mark.slow
def test_energy_and_momentum_conserved(p):
    z0, zd0 = _moving_state(p)
    n = p["n"]
    sol = _simulate(p, z0, zd0, np.zeros(p["m"]), 2.0)
    T, V = np.array([sb.energy(p, x[:n], x[n:]) for x in sol.y.T]).T
    H = T + V
    assert V.max() > 0.03 * H[0]  # the flexible modes carry a real share of the energy
    assert np.max(np.abs(H - H[0])) / abs(H[0]) < 1e-7
    lin0, ang0 = _momenta(p, z0, zd0)
    for x in sol.y.T[::5]:
        lin, ang = _momenta(p, x[:n], x[n:])
        np.testing.assert_allclose(lin, lin0, atol=1e-8 * np.abs(lin0).max())
        assert abs(ang - ang0) < 1e-7 * max(1.0, abs(ang0))


def test_joint_torques_keep_momenta(p):
    """T2, T3 are internal: momenta stay constant (short run, constant torques)."""
    z0, zd0 = _moving_state(p)
    n = p["n"]
    u = np.zeros(p["m"])
    u[3], u[4] = 2.0, -1.5
    sol = _simulate(p, z0, zd0, u, 0.3)
    lin0, ang0 = _momenta(p, z0, zd0)
    lin, ang = _momenta(p, sol.y[:n, -1], sol.y[n:, -1])
    np.testing.assert_allclose(lin, lin0, atol=1e-8 * np.abs(lin0).max())
    assert abs(ang - ang0) < 1e-7 * max(1.0, abs(ang0))
    assert np.max(np.abs(sol.y[:n, -1] - sol.y[:n, 0])) > 1e-2  # the torques did act


# ---------------------------------------------------------------- controllers (§6)


def test_s_curve():
    y0, y1 = np.array([0.0, 1.0]), np.array([2.0, -1.0])
    yr, yd, ydd = sb.s_curve(np.array([0.0, 5.0, 7.0]), y0, y1)
    np.testing.assert_allclose(yr, [y0, y1, y1])
    np.testing.assert_allclose(yd, 0.0, atol=1e-15)
    np.testing.assert_allclose(ydd, 0.0, atol=1e-15)
    t = np.linspace(0.1, 4.9, 7)
    h = 1e-6
    r = sb.s_curve(t, y0, y1)
    np.testing.assert_allclose((sb.s_curve(t + h, y0, y1)[0] - sb.s_curve(t - h, y0, y1)[0])
                               / (2 * h), r[1], atol=1e-8)
    np.testing.assert_allclose((sb.s_curve(t + h, y0, y1)[1] - sb.s_curve(t - h, y0, y1)[1])
                               / (2 * h), r[2], atol=1e-8)
    c = sb.Controller(sb.paper_params(n_links=1, n_modes=0), "inverse", [0, 0, 0, 0],
                      [1, 2, 3, 4])
    for tt in (-1.0, 0.3, 2.5, 6.0):
        for a, b in zip(c.ref(tt), sb.s_curve(tt, c.y0, c.ystar)):
            np.testing.assert_allclose(a, b, atol=1e-14)


@pytest.mark.slow
def test_inverse_controller_tracks(p):
    res = sb.run_paper("none", t_final=10.0, p=p)
    assert np.max(np.abs(res["err"])) < 1e-5
    assert np.max(np.abs(res["tip"])) > 1e-3  # the links do vibrate
    np.testing.assert_allclose(res["y"][-1], sb.PAPER_YSTAR, atol=1e-5)


def test_composite_lqr_stable(p):
    F, S, eig = sb.composite_lqr(p, sb.PAPER_YSTAR)
    assert F.shape == (p["m"], 2 * p["n"])
    assert np.all(eig.real < 0)
    np.testing.assert_allclose(S, S.T, atol=1e-9 * np.abs(S).max())
    Ff, eig_f, _ = sb.decoupled_lqr(p, sb.PAPER_YSTAR)
    assert Ff.shape == (p["n_act"], 8)
    assert np.all(eig_f.real < 0)
