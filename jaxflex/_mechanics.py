"""Mechanics of the floating platform with flexible links, docs/model.md §1–§4, closed form.

Kinematics. The velocity of the point at arc length ``xi`` of link i is linear in
``zd`` and in a small function basis of ``xi``:

    r_i'(xi) = (G_0 + xi G_1 + sum_j Phi_j(xi) G_{2+j}) zd,

with ``G_0`` the Jacobian of the link root ``b_i``, ``G_1 = nrm(th_i)`` in the
``th_i`` column, and ``G_{2+j}`` = ``-q_ij e(th_i)`` in the ``th_i`` column and
``nrm(th_i)`` in the ``q_ij`` column. The velocity-product (bias) part of the
acceleration has the same structure, ``a_bias(xi) = c_0 + xi c_1 + sum_j Phi_j c_{2+j}``.

Mass matrix and bias forces. With the link's Gram matrix of inertia integrals
``W_ab = int rho f_a f_b dxi`` over the basis ``f = (1, xi, Phi_1, ..)``, precomputed
once (``_modes.modal_integrals``) and scaled by the link's mass and length,

    M = sum_links sum_ab W_ab G_a^T G_b  (+ platform, hubs, payload),
    h = sum_links sum_ab W_ab G_a^T c_b  (+ hubs, payload),

which is Lagrange's ``(d(M zd)/dz) zd - dT/dz`` for a system of particles
(``h = sum m J^T Jdot zd``). No quadrature and no autodiff at run time: a few
thousand floating-point operations for the paper robot. ``tests/_reference.py``
holds the independent autodiff-of-quadrature formulation this is tested against.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from ._checks import check_instance, check_int, check_state
from ._custom_types import Array, Float
from ._linalg import matvec, spd_solve
from ._modes import cantilever_roots, modal_integrals
from ._robot import Robot, validate_robot


def _rot(t):
    c, s = jnp.cos(t), jnp.sin(t)
    return jnp.array([[c, -s], [s, c]])


def _tip_values(n_modes: int) -> np.ndarray:
    """``Phi_j(l) = phi_j(1) = 2 (-1)^(j+1)`` for the normalized cantilever modes."""
    return 2.0 * (-1.0) ** np.arange(n_modes)


class _Kinematics(eqx.Module):
    """Per-body Jacobian and bias coefficients of one configuration (internal)."""

    G: list  # per link: (nb, 2, n) velocity coefficients of the basis
    c: list  # per link: (nb, 2) bias-acceleration coefficients (None without zd)
    P: list  # per link: (nb, 2) position coefficients
    roots_G: list  # per link: (2, n) Jacobian of the link root
    tip_G: Array  # (2, n) Jacobian of the last tip (payload)
    tip_c: Array | None
    tip_P: Array


def _onehot(n: int, i) -> np.ndarray:
    v = np.zeros(n)
    v[i] = 1.0
    return v


def _combine(coef, X):
    """``sum_a coef[a] X[a]``, written elementwise: XLA fuses it with its neighbours,
    where a ``dot`` of these tiny shapes would be a kernel of its own."""
    return jnp.sum(coef.reshape((-1,) + (1,) * (X.ndim - 1)) * X, axis=0)


def _tip_basis(robot: Robot, i: int):
    """Basis values ``(1, l, Phi_1(l), ..)`` at the tip of link i: the deflected tip is
    ``sum_a tip[a] f_a``, for positions, velocities and bias accelerations alike."""
    return jnp.concatenate([jnp.ones(1), robot.link_length[i][None],
                            jnp.asarray(_tip_values(robot.n_modes))])


def _kinematics(robot: Robot, z, zd=None) -> _Kinematics:
    # Built from broadcasts against constant one-hot patterns rather than scatters
    # (``.at[].set``): XLA compiles and runs the fused elementwise form much faster.
    n, N = robot.n, robot.n_links
    th0 = z[2]
    R0 = _rot(th0)
    d = robot.shoulder
    # Root of link 1: the shoulder s = r0 + Rot(th0) d.
    R0d = matvec(R0, d)
    P0 = z[:2] + R0d
    G0 = jnp.asarray(np.eye(2, n)) + jnp.stack([-R0d[1], R0d[0]])[:, None] * _onehot(n, 2)
    c0 = None if zd is None else -(zd[2] ** 2) * R0d

    Gs, cs, Ps, roots = [], [], [], []
    for i in range(N):
        ti = robot.theta_index(i)
        qs = robot.q_slice(i)
        th = z[ti]
        e = jnp.stack([jnp.cos(th), jnp.sin(th)])
        nr = jnp.stack([-jnp.sin(th), jnp.cos(th)])
        q = z[qs]
        oh_t = _onehot(n, ti)
        G1 = nr[:, None] * oh_t
        oh_q = np.eye(n)[qs]  # (ne, n) one-hot rows of this link's modal coordinates
        Gm = (-q[:, None, None] * e[None, :, None]) * oh_t + nr[None, :, None] * oh_q[:, None, :]
        G = jnp.concatenate([G0[None], G1[None], Gm], axis=0)  # (2 + ne, 2, n)
        P = jnp.concatenate([P0[None], e[None], q[:, None] * nr[None, :]], axis=0)
        if zd is not None:
            w = zd[ti]
            qd = zd[qs]
            c1 = -(w**2) * e
            cm = -2.0 * w * qd[:, None] * e[None, :] - (w**2) * q[:, None] * nr[None, :]
            c = jnp.concatenate([c0[None], c1[None], cm], axis=0)
        else:
            c = None
        Gs.append(G)
        cs.append(c)
        Ps.append(P)
        roots.append(G0)
        # Root of the next link = deflected tip POSITION of this one (xi = l).
        coef = _tip_basis(robot, i)
        G0 = _combine(coef, G)
        P0 = _combine(coef, P)
        c0 = None if c is None else _combine(coef, c)
    return _Kinematics(G=Gs, c=cs, P=Ps, roots_G=roots, tip_G=G0, tip_c=c0, tip_P=P0)


def _link_gram(robot: Robot, i: int):
    """``W_ab = int_0^l rho f_a f_b dxi`` for link i, basis (1, xi, Phi_1, ..), kg·m^k."""
    g = jnp.asarray(modal_integrals(robot.n_modes))
    length = robot.link_length[i]
    scale = jnp.concatenate([jnp.ones(1), length[None], jnp.ones(robot.n_modes)])
    return robot.link_mass[i] * g * scale[:, None] * scale[None, :]


def _mass_and_bias(robot: Robot, z, zd=None):
    """``(M, h)`` at one state; ``h = 0`` when ``zd`` is not given.

    Hubs and payload are point masses at a link's root (basis function 1) and at the
    last tip (the basis combination ``_tip_basis``), so they fold into
    the links' Gram matrices, and all links and both outputs go through ONE
    contraction ``sum_{l,a,b,k} W_lab G_laki [G_lbkj | c_lbk]`` (two dots), where the
    per-link, per-body products of the first version took 20 kernels: 1.7x faster
    for one state, 1.8x under ``vmap`` (benchmarks/README.md). A broadcast-and-sum
    form of the same contraction is faster still for one state but 1.9x slower
    under ``vmap``, and batches are what the library is for.
    """
    kin = _kinematics(robot, z, zd)
    n, N, ne = robot.n, robot.n_links, robot.n_modes
    nb = 2 + ne
    G = jnp.stack(kin.G)  # (N, nb, 2, n)
    W = jnp.stack([_link_gram(robot, i) for i in range(N)])  # (N, nb, nb)
    root = np.zeros((nb, nb))
    root[0, 0] = 1.0
    last = np.zeros(N)
    last[-1] = 1.0
    tip = _tip_basis(robot, N - 1)
    W = (W + robot.hub_mass[:, None, None] * root
         + (robot.payload_mass * last)[:, None, None] * (tip[:, None] * tip[None, :]))
    right = G if zd is None else jnp.concatenate([G, jnp.stack(kin.c)[..., None]], axis=-1)
    MH = jnp.einsum("lab,laki,lbkj->ij", W, G, right)  # (n, n [+ 1])
    platform = jnp.concatenate(
        [jnp.stack([robot.platform_mass, robot.platform_mass, robot.platform_inertia]),
         jnp.zeros(n - 3)]
    )
    M = platform[:, None] * np.eye(n) + MH[:, :n]
    h = jnp.zeros(n) if zd is None else MH[:, n]
    return M, h


def _mass_matrix(robot, z):
    return _mass_and_bias(robot, z)[0]


def _stiffness_diag(robot: Robot) -> Float[Array, " nq"]:
    lam4 = jnp.asarray(cantilever_roots(robot.n_modes)) ** 4
    per_link = robot.EI[:, None] * lam4[None, :] / robot.link_length[:, None] ** 3
    return per_link.reshape(-1)


def _damping_diag(robot: Robot) -> Float[Array, " nq"]:
    k = _stiffness_diag(robot).reshape(robot.n_links, robot.n_modes)
    c = 2.0 * robot.damping_ratio[:, None] * jnp.sqrt(k * robot.link_mass[:, None])
    return c.reshape(-1)


def _embed_diag(robot: Robot, diag) -> Array:
    full = jnp.concatenate([jnp.zeros(robot.p), diag])
    return full[:, None] * np.eye(robot.n)


def _input_pattern(robot: Robot):
    """Constant part of ``E`` (the +-1 entries) and the row selectors of the slopes."""
    n, p = robot.n, robot.p
    E = np.zeros((n, robot.m))
    E[2, 2] = 1.0  # T1 on the platform
    E[robot.theta_index(0), 3] += 1.0  # shoulder T2: T2 (dth_1 - dth_0)
    E[2, 3] -= 1.0
    for i in range(1, robot.n_links):
        E[robot.theta_index(i), 3 + i] += 1.0
        E[robot.theta_index(i - 1), 3 + i] -= 1.0
    for k, link in enumerate(robot.actuator_link):
        if robot.actuator_kind[k] == "point":
            E[robot.theta_index(link), p + k] += 1.0
    return E


def _slope_layout(robot: Robot):
    """Where the mode slopes enter ``E``: one term per (joint or actuator) station.

    Returns ``(kind, link, sign, col, sel, onehot)``: per term the station kind
    (``"joint"``, ``"end"``, ``"start"``), the link it bends, its sign and input
    column, plus the constant selector ``sel`` (n, K, ne) of that link's modal rows
    and the one-hot ``onehot`` (K, m) of its column.
    """
    n, p, ne, m = robot.n, robot.p, robot.n_modes, robot.m
    terms = [("joint", i - 1, -1.0, 3 + i) for i in range(1, robot.n_links)]
    for k, (link, kind) in enumerate(zip(robot.actuator_link, robot.actuator_kind)):
        terms.append(("end", link, 1.0, p + k))
        if kind == "patch":  # modes only, the difference of the end slopes
            terms.append(("start", link, -1.0, p + k))
    K = len(terms)
    sel = np.zeros((n, K, ne))
    onehot = np.zeros((K, m))
    for t, (_, link, sign, col) in enumerate(terms):
        sel[robot.q_slice(link), t, :] = sign * np.eye(ne)
        onehot[t, col] = 1.0
    return terms, sel, onehot


def _input_matrix(robot: Robot, z) -> Array:
    n, m = robot.n, robot.m
    c, s = jnp.cos(z[2]), jnp.sin(z[2])
    # Thrust in platform axes: Rot(th0) in the (x0, y0) rows, (Fx, Fy) columns.
    pc = np.zeros((n, m))
    pc[0, 0] = pc[1, 1] = 1.0
    ps = np.zeros((n, m))
    ps[0, 1], ps[1, 0] = -1.0, 1.0
    E = jnp.asarray(_input_pattern(robot)) + c * pc + s * ps
    terms, sel, onehot = _slope_layout(robot)
    if not robot.n_modes or not terms:
        return E
    # All station slopes in one vectorized evaluation: joints act on the deflected tip
    # slope of the previous link, point torquers at their station, patches at both ends.
    station = []
    for kind, link, _, col in terms:
        if kind == "joint":
            station.append(robot.link_length[link])
        else:
            k = col - robot.p
            station.append(robot.actuator_end[k] if kind == "end" else robot.actuator_start[k])
    lengths = robot.link_length[np.array([t[1] for t in terms])]
    slopes = _slopes(jnp.stack(station), lengths, robot.n_modes)  # (K, ne)
    # sum_k,j sel[r,k,j] slopes[k,j] onehot[k,c], elementwise (see _combine)
    return E + jnp.sum((sel * slopes)[..., None] * onehot[None, :, None, :], axis=(1, 2))


def _slopes(xi, lengths, n_modes: int):
    """``Phi_j'(xi_k; l_k)`` for stations ``xi`` (K,) on links of lengths ``lengths`` (K,)."""
    from ._modes import _shape_derivatives

    lam = cantilever_roots(n_modes)
    return _shape_derivatives((xi / lengths)[:, None], lam, 1) * (lam / lengths[:, None])


def _generalized_forces(robot: Robot, z, zd, u) -> Array:
    """``E u - h - K z - C zd`` and the mass matrix, for one state."""
    M, h = _mass_and_bias(robot, z, zd)
    q, qd = z[robot.p :], zd[robot.p :]
    elastic = jnp.concatenate(
        [jnp.zeros(robot.p), _stiffness_diag(robot) * q + _damping_diag(robot) * qd]
    )
    rhs = matvec(_input_matrix(robot, z), u) - h - elastic
    return M, rhs


def _forward_dynamics(robot: Robot, z, zd, u) -> Array:
    M, rhs = _generalized_forces(robot, z, zd, u)
    return spd_solve(M, rhs)  # elementwise Cholesky, no LAPACK call (see _linalg)


def _momentum(robot: Robot, z, zd):
    kin = _kinematics(robot, z)
    p_lin = robot.platform_mass * zd[:2]
    r0 = z[:2]
    L = robot.platform_mass * (r0[0] * zd[1] - r0[1] * zd[0]) + robot.platform_inertia * zd[2]

    def cross(a, b):
        return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]

    for i in range(robot.n_links):
        W = _link_gram(robot, i)
        V = kin.G[i] @ zd  # (nb, 2) velocity coefficients
        p_lin = p_lin + W[0] @ V
        L = L + jnp.sum(W * cross(kin.P[i][:, None, :], V[None, :, :]))
        vr = kin.roots_G[i] @ zd
        p_lin = p_lin + robot.hub_mass[i] * vr
        L = L + robot.hub_mass[i] * cross(kin.P[i][0], vr)
    vt = kin.tip_G @ zd
    p_lin = p_lin + robot.payload_mass * vt
    L = L + robot.payload_mass * cross(kin.tip_P, vt)
    return p_lin[0], p_lin[1], L


def _center_of_mass(robot: Robot, z):
    kin = _kinematics(robot, z)
    total = robot.platform_mass + robot.payload_mass
    moment = robot.platform_mass * z[:2] + robot.payload_mass * kin.tip_P
    for i in range(robot.n_links):
        W = _link_gram(robot, i)
        moment = moment + W[0] @ kin.P[i] + robot.hub_mass[i] * kin.P[i][0]
        total = total + robot.link_mass[i] + robot.hub_mass[i]
    return moment / total


def _tip_deflections(robot: Robot, z):
    q = z[robot.p :].reshape(robot.n_links, robot.n_modes)
    return q @ jnp.asarray(_tip_values(robot.n_modes))


def _arm_points(robot: Robot, z, k: int):
    from ._modes import mode_shape

    kin = _kinematics(robot, z)
    out = []
    for i in range(robot.n_links):
        xi = jnp.linspace(0.0, 1.0, k) * robot.link_length[i]
        basis = jnp.concatenate(
            [jnp.ones((k, 1)), xi[:, None], mode_shape(xi, robot.link_length[i], robot.n_modes)],
            axis=1,
        )
        out.append(basis @ kin.P[i])
    return jnp.stack(out)


def _payload_position(robot: Robot, z):
    return _kinematics(robot, z).tip_P


# ----------------------------------------------------------------- public API
# Each public function validates what it can (shapes always; values when concrete),
# then calls a jitted pure core. Inside a user's jit/vmap/grad the checks see
# tracers and only the shape checks run.


def _entry(robot, **state):
    check_instance("robot", robot, Robot, "a jaxflex.Robot")
    validate_robot(robot)
    check_state(robot, **state)


_jit_mass_and_bias = eqx.filter_jit(_mass_and_bias)


def mass_matrix(robot: Robot, z) -> Float[Array, "n n"]:
    """Mass matrix ``M(z) = d²T/dzd²`` (kg, kg m, kg m² by block), symmetric positive definite.

    Args:
        robot: the robot.
        z: generalized coordinates, shape (n,) (m, rad, m for modal coordinates).

    Returns:
        ``M``, shape (n, n).

    Raises:
        ValueError: wrong shape or a non-finite value in ``z``.
    """
    _entry(robot, z=z)
    return _jit_mass_and_bias(robot, jnp.asarray(z, float))[0]


def bias_forces(robot: Robot, z, zd) -> Float[Array, " n"]:
    """Velocity-product forces ``h(z, zd) = (d(M zd)/dz) zd - dT/dz`` (N, N m), shape (n,)."""
    _entry(robot, z=z, zd=zd)
    return _jit_mass_and_bias(robot, jnp.asarray(z, float), jnp.asarray(zd, float))[1]


@eqx.filter_jit
def _stiffness_jit(robot):
    return _embed_diag(robot, _stiffness_diag(robot))


def stiffness_matrix(robot: Robot) -> Float[Array, "n n"]:
    """Stiffness ``K = [[0, 0], [0, K1]]``, ``K1 = diag(EI lam_j^4 / l^3)`` (N/m), (n, n)."""
    _entry(robot)
    return _stiffness_jit(robot)


@eqx.filter_jit
def _damping_jit(robot):
    return _embed_diag(robot, _damping_diag(robot))


def damping_matrix(robot: Robot) -> Float[Array, "n n"]:
    """Modal damping ``C``: ``2 zeta_i sqrt(K1_jj m_i)`` on the modal coordinates (N s/m).

    The modal damping ratio ``zeta_i`` is relative to each mode of the clamped–free
    link (modal mass ``int rho Phi_j^2 = m_i``). Zero unless the robot asks for it.
    """
    _entry(robot)
    return _damping_jit(robot)


_input_matrix_jit = eqx.filter_jit(_input_matrix)


def input_matrix(robot: Robot, z) -> Float[Array, "n m"]:
    """Control influence matrix ``E(z)`` of docs/model.md §4 (depends on ``th_0`` only), (n, m)."""
    _entry(robot, z=z)
    return _input_matrix_jit(robot, jnp.asarray(z, float))


_forward_dynamics_jit = eqx.filter_jit(_forward_dynamics)


def forward_dynamics(robot: Robot, z, zd, u) -> Float[Array, " n"]:
    """Accelerations ``zdd = M^-1 (E u - h - K z - C zd)``.

    Args:
        robot: the robot.
        z, zd: coordinates and velocities, shape (n,).
        u: inputs ``(Fx, Fy, T1, T2.., link actuators)``, shape (m,) (N, N m).

    Returns:
        ``zdd``, shape (n,).
    """
    _entry(robot, z=z, zd=zd, u=u)
    return _forward_dynamics_jit(
        robot, jnp.asarray(z, float), jnp.asarray(zd, float), jnp.asarray(u, float)
    )


@eqx.filter_jit
def _energy(robot, z, zd):
    M = _mass_matrix(robot, z)
    q = z[robot.p :]
    return 0.5 * zd @ M @ zd, 0.5 * q @ (_stiffness_diag(robot) * q)


def energy(robot: Robot, z, zd) -> tuple[Float[Array, ""], Float[Array, ""]]:
    """Kinetic and potential (elastic) energy ``(T, V)``, J."""
    _entry(robot, z=z, zd=zd)
    return _energy(robot, jnp.asarray(z, float), jnp.asarray(zd, float))


_momentum_jit = eqx.filter_jit(_momentum)


def momentum(robot: Robot, z, zd):
    """Linear momentum ``(px, py)`` (kg m/s) and angular momentum about the origin (kg m²/s).

    Returns:
        ``(px, py, L)``, three scalars.
    """
    _entry(robot, z=z, zd=zd)
    return _momentum_jit(robot, jnp.asarray(z, float), jnp.asarray(zd, float))


_com_jit = eqx.filter_jit(_center_of_mass)


def center_of_mass(robot: Robot, z) -> Float[Array, " 2"]:
    """Centre of mass of the whole system in the inertial frame, m, shape (2,)."""
    _entry(robot, z=z)
    return _com_jit(robot, jnp.asarray(z, float))


_tip_jit = eqx.filter_jit(_tip_deflections)


def tip_deflections(robot: Robot, z) -> Float[Array, " N"]:
    """Tip deflection ``w_i(l_i)`` of each link, m, shape (N,)."""
    _entry(robot, z=z)
    return _tip_jit(robot, jnp.asarray(z, float))


_arm_jit = eqx.filter_jit(_arm_points)


def arm_points(robot: Robot, z, k: int = 21) -> Float[Array, "N k 2"]:
    """``k`` points along each deformed link (root to tip) in the inertial frame, m."""
    _entry(robot, z=z)
    k = check_int("k", k, 2)
    return _arm_jit(robot, jnp.asarray(z, float), k)


_payload_jit = eqx.filter_jit(_payload_position)


def payload_position(robot: Robot, z) -> Float[Array, " 2"]:
    """Inertial position of the payload (tip of the last link), m, shape (2,)."""
    _entry(robot, z=z)
    return _payload_jit(robot, jnp.asarray(z, float))


def output_matrix(robot: Robot) -> Float[Array, "p n"]:
    """``C0``: picks the outputs ``y = (x0, y0, th_0 .. th_N)`` out of ``z``, (p, n)."""
    return jnp.eye(robot.p, robot.n)
