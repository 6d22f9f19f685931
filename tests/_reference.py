"""Independent reference formulations of the free-flying flexible robot (docs/model.md §1-§4).

Nothing here imports jaxflex internals. Two formulations:

1. ``quadrature Lagrangian`` (any ``n_e``): the position of every material point is written
   directly from docs/model.md §1; the kinetic energy is the Gauss-Legendre quadrature of
   ``1/2 rho |dr/dt|^2`` with the velocities from ``jax.jvp``; ``M`` is the Hessian of ``T``
   in the velocities, ``h = (d(M z')/dz) z' - dT/dz`` by automatic differentiation, the
   potential is the quadrature of ``1/2 EI w''^2`` and ``E`` comes from the virtual work of
   each actuator, the Jacobian of the kinematic quantity it acts on.
2. ``rigid Newton-Euler`` (``n_e = 0``), NumPy only: platform, links, payload and hub masses
   are separate rigid bodies / particles held together by pin joints; the body accelerations
   and the pin reactions solve one linear (KKT) system.

Parameters live in the frozen, hashable :class:`Params` (tuples of floats), so the jitted
functions take it as a static argument.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
from scipy.integrate import solve_ivp
from scipy.optimize import brentq

jax.config.update("jax_enable_x64", True)

N_QUAD = 64  # Gauss-Legendre points per link (exact to round-off for n_e <= 6)


# ----------------------------------------------------------------------------- parameters


@dataclasses.dataclass(frozen=True)
class Actuator:
    """A link actuator: ``link`` 0-based, ``kind`` "point" (moment at ``end``) or "patch"."""

    link: int
    kind: str
    start: float
    end: float


@dataclasses.dataclass(frozen=True)
class Params:
    n_links: int
    n_modes: int
    platform_mass: float
    platform_inertia: float
    shoulder: tuple  # (dx, dy) in platform axes, m
    link_mass: tuple  # (N,) kg
    link_length: tuple  # (N,) m
    EI: tuple  # (N,) N m^2
    payload_mass: float
    hub_mass: tuple  # (N,) point mass at the root of each link, kg
    actuators: tuple  # of Actuator
    damping_ratio: tuple = ()  # (N,) modal damping ratio per link; () = undamped

    @property
    def n(self):
        return 3 + self.n_links + self.n_links * self.n_modes

    @property
    def m(self):
        return 3 + self.n_links + len(self.actuators)


def _per_link(value, n_links):
    arr = np.broadcast_to(np.asarray(value, dtype=float), (n_links,))
    return tuple(float(v) for v in arr)


def default_actuators(link_length):
    acts = []
    for i, li in enumerate(link_length):
        acts.append(Actuator(i, "point", 0.0, 0.5 * li))
        acts.append(Actuator(i, "point", 0.0, li))
    return tuple(acts)


def make_params(
    n_links=2,
    n_modes=2,
    platform_mass=10.0,
    platform_inertia=None,
    shoulder=(0.5, 0.0),
    link_mass=1.0,
    link_length=1.0,
    EI=60.0,
    payload_mass=0.2,
    hub_mass=0.0,
    actuators="default",
    damping_ratio=0.0,
):
    """Any robot; docs/model.md §5's numbers by default (see :func:`paper_params`).

    ``platform_inertia=None`` -> the uniform square platform of half-side 0.5 m,
    m0 (a² + b²) / 3."""
    if platform_inertia is None:
        platform_inertia = platform_mass * (0.5**2 + 0.5**2) / 3.0
    lengths = _per_link(link_length, n_links)
    if isinstance(actuators, str):
        actuators = default_actuators(lengths) if actuators == "default" else ()
    return Params(
        n_links=int(n_links),
        n_modes=int(n_modes),
        platform_mass=float(platform_mass),
        platform_inertia=float(platform_inertia),
        shoulder=tuple(float(v) for v in np.asarray(shoulder, dtype=float).reshape(2)),
        link_mass=_per_link(link_mass, n_links),
        link_length=lengths,
        EI=_per_link(EI, n_links),
        payload_mass=float(payload_mass),
        hub_mass=_per_link(hub_mass, n_links),
        actuators=tuple(actuators),
        damping_ratio=_per_link(damping_ratio, n_links),
    )


def paper_params(n_links=2, n_modes=2, EI=60.0, **overrides):
    """The paper's robot, number by number from docs/model.md §5 (not from jaxflex).

    Platform ``m0 = 10`` kg, a uniform rectangle of half-sides ``a = b = 0.5`` m, so
    ``J0 = m0 (a² + b²) / 3 = 5/3`` kg m², shoulder at ``d = (a, 0)``; links ``l = 1``
    m, ``m_i = 1`` kg; payload ``m_p = 0.2`` kg; two point torquers per link at
    ``l/2`` and ``l``; no hubs, no damping. ``EI``: the printed 120 N m², or the
    calibrated 60 that the project's ``Robot.paper()`` uses (README, "Stiffness").
    """
    a = b = 0.5
    m0 = 10.0
    numbers = dict(
        platform_mass=m0,
        platform_inertia=m0 * (a**2 + b**2) / 3.0,
        shoulder=(a, 0.0),
        link_mass=1.0,
        link_length=1.0,
        EI=EI,
        payload_mass=0.2,
        hub_mass=0.0,
        actuators=default_actuators((1.0,) * n_links),  # point torquers at l/2 and l
        damping_ratio=0.0,
    )
    numbers.update(overrides)
    return make_params(n_links, n_modes, **numbers)


def _get(obj, *names, default=None):
    for name in names:
        if hasattr(obj, name):
            return getattr(obj, name)
    return default


def from_robot(robot):
    """Read the lead's ``jaxflex.Robot`` into :class:`Params` (tolerant to field names)."""
    n_links = int(_get(robot, "n_links", "N"))
    n_modes = int(_get(robot, "n_modes", "n_e", "ne"))
    lengths = _per_link(_get(robot, "link_length", "link_lengths", "length", "l"), n_links)
    acts = []
    if hasattr(robot, "actuator_link"):  # jaxflex.Robot stores the actuators field by field
        for k, link in enumerate(robot.actuator_link):
            kind = str(robot.actuator_kind[k])
            # A point torquer has one station (``end``); its start is 0 here, unused.
            start = float(robot.actuator_start[k]) if kind == "patch" else 0.0
            acts.append(Actuator(int(link), kind, start, float(robot.actuator_end[k])))
    else:
        for a in _get(robot, "actuators", default=()) or ():
            acts.append(Actuator(int(a.link), str(a.kind), float(a.start), float(a.end)))
    return Params(
        n_links=n_links,
        n_modes=n_modes,
        platform_mass=float(np.asarray(_get(robot, "platform_mass", "m0"))),
        platform_inertia=float(np.asarray(_get(robot, "platform_inertia", "J0"))),
        shoulder=tuple(
            float(v) for v in np.asarray(_get(robot, "shoulder"), dtype=float).reshape(2)
        ),
        link_mass=_per_link(_get(robot, "link_mass", "link_masses"), n_links),
        link_length=lengths,
        EI=_per_link(_get(robot, "EI", "flexural_rigidity"), n_links),
        payload_mass=float(np.asarray(_get(robot, "payload_mass", default=0.0))),
        hub_mass=_per_link(_get(robot, "hub_mass", default=0.0), n_links),
        actuators=tuple(acts),
        damping_ratio=_per_link(_get(robot, "damping_ratio", default=0.0), n_links),
    )


# ----------------------------------------------------------------------------- mode shapes


@functools.cache
def cantilever_roots(n):
    """First ``n`` roots of cos(x) cosh(x) = -1, i.e. of cos(x) + 1/cosh(x) = 0."""
    roots = []
    for j in range(1, n + 1):
        guess = (2 * j - 1) * math.pi / 2
        f = lambda x: math.cos(x) + 1.0 / math.cosh(x)
        x = brentq(f, guess - 0.6, guess + 0.6, xtol=1e-15, rtol=1e-15, maxiter=200)
        for _ in range(3):  # Newton polish
            x -= f(x) / (-math.sin(x) - math.tanh(x) / math.cosh(x))
        roots.append(x)
    return tuple(roots)


def _mode_constants(lam):
    # Cancellation-free constants: Phi(x) = A e^(x - lam) + B e^(-x) - cos x + sig sin x,
    # with A = (1 - sig) e^lam / 2 and B = (1 + sig) / 2, all O(1).
    el = math.exp(-lam)
    den = 1.0 - el * el + 2.0 * math.sin(lam) * el  # 2 e^-lam (sinh + sin)
    sig = (1.0 + el * el + 2.0 * math.cos(lam) * el) / den
    A = (math.sin(lam) - math.cos(lam) - el) / den  # (1 - sig) e^lam / 2
    B = 0.5 * (1.0 + sig)
    return sig, A, B


def mode_shape(j, xi, length, order=0):
    """Phi_j^(order)(xi; l) of docs/model.md §2 (j 0-based, order 0..3), int Phi^2 = l.

    Cancellation-free: with x = lam xi / l,
    Phi = A e^(x - lam) + B e^-x - cos x + sig sin x, A = (1 - sig) e^lam / 2, B = (1 + sig) / 2,
    and its derivatives term by term. Works on NumPy or JAX arrays.
    """
    lam = cantilever_roots(j + 1)[j]
    sig, A, B = _mode_constants(lam)
    k = lam / length
    xnp = jnp if isinstance(xi, jax.Array) else np
    x = k * xi
    ep, em, c, s = A * xnp.exp(x - lam), B * xnp.exp(-x), xnp.cos(x), xnp.sin(x)
    if order == 0:
        return ep + em - c + sig * s
    if order == 1:
        return k * (ep - em + s + sig * c)
    if order == 2:
        return k**2 * (ep + em + c - sig * s)
    if order == 3:
        return k**3 * (ep - em - s - sig * c)
    raise ValueError(order)


def mode_shape_naive(j, xi, length):
    lam = cantilever_roots(j + 1)[j]
    sig = (np.cosh(lam) + np.cos(lam)) / (np.sinh(lam) + np.sin(lam))
    x = lam * np.asarray(xi) / length
    return np.cosh(x) - np.cos(x) - sig * (np.sinh(x) - np.sin(x))


def mode_shape_d(j, xi, length, order=1):
    """Derivative of order ``order`` of Phi_j by automatic differentiation (for cross-checks)."""
    f = lambda s: mode_shape(j, s, length)
    for _ in range(order):
        f = jax.grad(f)
    return jnp.vectorize(f)(jnp.asarray(xi, dtype=float))


@functools.cache
def _mode_table(n_modes, length, xs, order):
    """Constant (n_e, len(xs)) NumPy table of Phi_j^(order) at the stations ``xs`` (tuple)."""
    xs = np.asarray(xs, dtype=float)
    if n_modes == 0:
        return np.zeros((0, xs.size))
    return np.stack([mode_shape(j, xs, length, order) for j in range(n_modes)]).reshape(
        n_modes, xs.size
    )


def _modes_at(p, i, xi, order=0):
    """(n_e,) + shape(xi) array of Phi_j^(order)(xi) for link i (xi: float or 1-D array)."""
    xi_np = np.asarray(xi, dtype=float)
    tab = _mode_table(p.n_modes, p.link_length[i], tuple(xi_np.ravel().tolist()), order)
    return jnp.asarray(tab.reshape((p.n_modes,) + xi_np.shape))


@functools.cache
def _gauss(n, length):
    x, w = np.polynomial.legendre.leggauss(n)
    return 0.5 * length * (x + 1.0), 0.5 * length * w


# ----------------------------------------------------------------------------- kinematics


def _e(t):
    return jnp.stack([jnp.cos(t), jnp.sin(t)])


def _nrm(t):
    return jnp.stack([-jnp.sin(t), jnp.cos(t)])


def _rot(t):
    c, s = jnp.cos(t), jnp.sin(t)
    return jnp.array([[c, -s], [s, c]])


def split(p, z):
    N, ne = p.n_links, p.n_modes
    return z[0:2], z[2], z[3 : 3 + N], z[3 + N :].reshape(N, ne)


def _link_tables(p):
    """Stacked constants of every link: stations (N, G+1) and Phi_j there (N, n_e, G+1).

    The stations are the Gauss nodes followed by the tip xi = l.
    """
    xs, tabs = [], []
    for i in range(p.n_links):
        li = p.link_length[i]
        xg, _ = _gauss(N_QUAD, li)
        x = np.concatenate([xg, [li]])
        xs.append(x)
        tabs.append(_mode_table(p.n_modes, li, tuple(x.tolist()), 0))
    return np.stack(xs), np.stack(tabs)


def points(p, z):
    """All material points used by the quadrature.

    Returns a dict: ``r0`` (2,), ``roots`` (N, 2), ``links`` (N, G, 2) at the Gauss nodes,
    ``tip`` (2,) the payload position. The chain b_{i+1} = r_i(l_i) is an (exclusive)
    cumulative sum of the root-to-tip vectors of the links.
    """
    r0, th0, th, q = split(p, z)
    s = r0 + _rot(th0) @ jnp.asarray(p.shoulder)
    xs, tabs = _link_tables(p)
    w = jnp.einsum("ij,ijg->ig", q, jnp.asarray(tabs))  # (N, G+1) deflections
    e, nr = _e(th).T, _nrm(th).T  # (N, 2)
    rel = jnp.asarray(xs)[..., None] * e[:, None, :] + w[..., None] * nr[:, None, :]
    chord = rel[:, -1]  # (N, 2) root-to-tip vector of each link
    roots = s + jnp.cumsum(chord, axis=0) - chord
    return dict(r0=r0, roots=roots, links=roots[:, None, :] + rel[:, :-1], tip=s + chord.sum(0))


def arm_point(p, z, i, xi):
    """Position of the material point at arc length ``xi`` of link ``i`` (0-based)."""
    r0, th0, th, q = split(p, z)
    b = r0 + _rot(th0) @ jnp.asarray(p.shoulder)
    for k in range(p.n_links):
        s = xi if k == i else p.link_length[k]
        w = q[k] @ _modes_at(p, k, s)
        r = b + s * _e(th[k]) + w * _nrm(th[k])
        if k == i:
            return r
        b = r
    raise IndexError(i)


@functools.partial(jax.jit, static_argnums=0)
def payload_position(p, z):
    return points(p, z)["tip"]


@functools.partial(jax.jit, static_argnums=0)
def tip_deflections(p, z):
    _, _, _, q = split(p, z)
    return jnp.stack(
        [q[i] @ _modes_at(p, i, p.link_length[i]) for i in range(p.n_links)]
    )


def _slope(p, z, i, xi):
    """Absolute tangent angle (linear beam theory) of link i at xi: th_i + w_i'(xi)."""
    _, _, th, q = split(p, z)
    return th[i] + q[i] @ _modes_at(p, i, xi, order=1)


# ----------------------------------------------------------------------------- energies


def _lumped(p):
    """Weights of all quadrature points: (links (N, G),)."""
    ws = []
    for i in range(p.n_links):
        _, wg = _gauss(N_QUAD, p.link_length[i])
        ws.append(p.link_mass[i] / p.link_length[i] * wg)
    return jnp.asarray(np.stack(ws))


@functools.partial(jax.jit, static_argnums=0)
def kinetic_energy(p, z, zd):
    pts, vel = jax.jvp(lambda zz: points(p, zz), (z,), (zd,))
    w = _lumped(p)
    T = 0.5 * p.platform_mass * jnp.sum(vel["r0"] ** 2)
    T += 0.5 * p.platform_inertia * zd[2] ** 2
    T += 0.5 * jnp.sum(w * jnp.sum(vel["links"] ** 2, axis=-1))
    T += 0.5 * p.payload_mass * jnp.sum(vel["tip"] ** 2)
    T += 0.5 * jnp.sum(jnp.asarray(p.hub_mass) * jnp.sum(vel["roots"] ** 2, axis=-1))
    return T


@functools.partial(jax.jit, static_argnums=0)
def potential_energy(p, z):
    _, _, _, q = split(p, z)
    V = 0.0
    for i in range(p.n_links):
        xg, wg = _gauss(N_QUAD, p.link_length[i])
        wpp = q[i] @ _modes_at(p, i, xg, order=2)
        V += 0.5 * p.EI[i] * jnp.sum(jnp.asarray(wg) * wpp**2)
    return V


def energy(p, z, zd):
    return kinetic_energy(p, z, zd), potential_energy(p, z)


@functools.partial(jax.jit, static_argnums=0)
def mass_matrix(p, z):
    """M = d²T/dzd² (forward-over-forward Hessian of the quadrature kinetic energy)."""
    hess = jax.jacfwd(jax.jacfwd(kinetic_energy, argnums=2), argnums=2)
    return hess(p, z, jnp.zeros_like(z))


@functools.partial(jax.jit, static_argnums=0)
def bias_forces(p, z, zd):
    gen_mom = lambda zz: jax.grad(kinetic_energy, argnums=2)(p, zz, zd)
    _, dp = jax.jvp(gen_mom, (z,), (zd,))
    return dp - jax.grad(kinetic_energy, argnums=1)(p, z, zd)


@functools.partial(jax.jit, static_argnums=0)
def stiffness_matrix(p):
    return jax.hessian(potential_energy, argnums=1)(p, jnp.zeros(p.n))


@functools.partial(jax.jit, static_argnums=0)
def input_matrix(p, z):
    """E(z) from the virtual work of each input (docs/model.md §4)."""
    N = p.n_links
    cols = []
    th0 = z[2]
    # Fx, Fy: force Rot(th0) e_k applied at the platform CM r0.
    for k in range(2):
        f = _rot(th0) @ jnp.eye(2)[k]
        J = jax.jacobian(lambda zz: zz[0:2])(z)
        cols.append(J.T @ f)
    ang = lambda fn: jax.grad(fn)(z)  # gradient of a kinematic angle
    # T1 on the platform angle.
    cols.append(ang(lambda zz: zz[2]))
    # T2: link-1 root angle minus platform angle.
    cols.append(ang(lambda zz: zz[3]) - ang(lambda zz: zz[2]))
    # T_{i+1}, i >= 2: root angle of link i minus tip slope of link i-1.
    for i in range(1, N):
        li = p.link_length[i - 1]
        root = ang(lambda zz, i=i: zz[3 + i])
        cols.append(root - ang(lambda zz, i=i, li=li: _slope(p, zz, i - 1, li)))
    for a in p.actuators:
        if a.kind == "point":
            cols.append(ang(lambda zz, a=a: _slope(p, zz, a.link, a.end)))
        elif a.kind == "patch":
            cols.append(
                ang(lambda zz, a=a: _slope(p, zz, a.link, a.end) - _slope(p, zz, a.link, a.start))
            )
        else:
            raise ValueError(a.kind)
    return jnp.stack(cols, axis=1)


@functools.partial(jax.jit, static_argnums=0)
def terms(p, z, zd):
    """(M, h, E) at one state; one compilation for the three (vmap it for a batch)."""
    return mass_matrix(p, z), bias_forces(p, z, zd), input_matrix(p, z)


def embed_modes(p, n_modes):
    """The same robot with ``n_modes >= p.n_modes`` modes, and where its coordinates sit.

    Modes do not depend on how many are kept, so the smaller model is the larger one on
    the subspace where the extra modal coordinates and velocities vanish: its ``M``, ``h``,
    ``E``, ``K`` are the rows (and columns) ``idx`` of the larger model's. Lets one compiled
    reference serve every ``n_e <= n_modes``.
    """
    big = dataclasses.replace(p, n_modes=n_modes)
    r = 3 + p.n_links
    idx = list(range(r))
    for i in range(p.n_links):
        idx += [r + i * n_modes + j for j in range(p.n_modes)]
    return big, np.asarray(idx)


def terms_embedded(p, z, zd, n_modes):
    """(M, h, E) of ``p`` computed with the ``n_modes``-mode reference (see embed_modes)."""
    big, idx = embed_modes(p, n_modes)
    z_big, zd_big = np.zeros(big.n), np.zeros(big.n)
    z_big[idx], zd_big[idx] = z, zd
    M, h, E = (np.asarray(a) for a in terms(big, z_big, zd_big))
    return M[np.ix_(idx, idx)], h[idx], E[idx]


def stiffness_embedded(p, n_modes):
    big, idx = embed_modes(p, n_modes)
    return np.asarray(stiffness_matrix(big))[np.ix_(idx, idx)]


def modal_masses(p):
    """(N n_e,) modal mass ``int_0^l rho_i Phi_j^2`` of each mode of each clamped link."""
    out = []
    for i in range(p.n_links):
        xg, wg = _gauss(N_QUAD, p.link_length[i])
        phi = np.asarray(_modes_at(p, i, xg))  # (n_e, G)
        out.append(p.link_mass[i] / p.link_length[i] * (phi**2) @ wg)
    return np.concatenate(out) if out else np.zeros(0)


def damping_matrix(p):
    """Modal damping ``C``: ``2 zeta_i sqrt(k_j m_j)`` on each mode of link i (N s/m).

    The classic viscous modal damping of a clamped-free link: ``k_j`` from the
    Hessian of the quadrature potential energy, ``m_j`` the modal mass by quadrature.
    """
    r = 3 + p.n_links
    C = np.zeros((p.n, p.n))
    if not p.damping_ratio or not p.n_modes:
        return C
    k = np.diag(np.asarray(stiffness_matrix(p)))[r:]
    zeta = np.repeat(np.asarray(p.damping_ratio), p.n_modes)
    C[r:, r:] = np.diag(2.0 * zeta * np.sqrt(k * modal_masses(p)))
    return C


def forward_dynamics(p, z, zd, u):
    M, h, E = (np.asarray(a) for a in terms(p, z, zd))
    rhs = (E @ np.asarray(u) - h - np.asarray(stiffness_matrix(p)) @ np.asarray(z)
           - damping_matrix(p) @ np.asarray(zd))
    return np.linalg.solve(M, rhs)


def _cross(a, b):
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


@functools.partial(jax.jit, static_argnums=0)
def momentum(p, z, zd):
    """(px, py, L) : linear momentum and angular momentum about the inertial origin."""
    pts, vel = jax.jvp(lambda zz: points(p, zz), (z,), (zd,))
    w = _lumped(p)
    hub = jnp.asarray(p.hub_mass)
    P = p.platform_mass * vel["r0"]
    P += jnp.sum(w[..., None] * vel["links"], axis=(0, 1))
    P += p.payload_mass * vel["tip"] + jnp.sum(hub[:, None] * vel["roots"], axis=0)
    L = p.platform_mass * _cross(pts["r0"], vel["r0"]) + p.platform_inertia * zd[2]
    L += jnp.sum(w * _cross(pts["links"], vel["links"]))
    L += p.payload_mass * _cross(pts["tip"], vel["tip"])
    L += jnp.sum(hub * _cross(pts["roots"], vel["roots"]))
    return jnp.array([P[0], P[1], L])


def total_mass(p):
    return p.platform_mass + sum(p.link_mass) + p.payload_mass + sum(p.hub_mass)


@functools.partial(jax.jit, static_argnums=0)
def center_of_mass(p, z):
    pts = points(p, z)
    w = _lumped(p)
    hub = jnp.asarray(p.hub_mass)
    s = p.platform_mass * pts["r0"] + jnp.sum(w[..., None] * pts["links"], axis=(0, 1))
    s += p.payload_mass * pts["tip"] + jnp.sum(hub[:, None] * pts["roots"], axis=0)
    return s / total_mass(p)


# ----------------------------------------------------------------------------- Newton-Euler


def _np_rot(t):
    c, s = math.cos(t), math.sin(t)
    return np.array([[c, -s], [s, c]])


def _perp(v):
    return np.array([-v[1], v[0]])


def rigid_body_states(p, z, zd):
    """Positions, angles and velocities of the bodies for rigid links (n_e = 0).

    Returns a list of bodies; each a dict with ``mass``, ``inertia`` (None for a particle),
    ``c`` (CM position), ``v`` (CM velocity), ``phi``, ``omega``.
    """
    assert p.n_modes == 0
    z, zd = np.asarray(z, float), np.asarray(zd, float)
    N = p.n_links
    r0, v0, th0, w0 = z[0:2], zd[0:2], z[2], zd[2]
    bodies = [dict(mass=p.platform_mass, inertia=p.platform_inertia, c=r0, v=v0, phi=th0,
                   omega=w0)]
    d = _np_rot(th0) @ np.asarray(p.shoulder)
    b, bd = r0 + d, v0 + w0 * _perp(d)
    links, hubs = [], []
    for i in range(N):
        li, th, om = p.link_length[i], z[3 + i], zd[3 + i]
        e = np.array([math.cos(th), math.sin(th)])
        hubs.append((b.copy(), bd.copy()))
        c, cd = b + 0.5 * li * e, bd + 0.5 * li * om * _perp(e)
        links.append(len(bodies))
        bodies.append(dict(mass=p.link_mass[i], inertia=p.link_mass[i] * li**2 / 12.0, c=c,
                           v=cd, phi=th, omega=om))
        b, bd = b + li * e, bd + li * om * _perp(e)
    tip = (b, bd)
    return bodies, links, hubs, tip


def newton_euler_accelerations(p, z, zd, u):
    """Rigid-link (n_e = 0) forward dynamics by Newton-Euler with pin reactions.

    Returns z'' in the generalized coordinates (x0, y0, th_0, th_1..th_N).
    """
    assert p.n_modes == 0
    u = np.asarray(u, float)
    N = p.n_links
    bodies, links, hubs, tip = rigid_body_states(p, z, zd)
    # Particles: payload at the tip of link N, hub masses at the link roots.
    pins = []  # (body_a, rho_a in body frame or None for particle, body_b, rho_b)
    pins.append((0, np.asarray(p.shoulder), links[0], np.array([-0.5 * p.link_length[0], 0.0])))
    for i in range(N - 1):
        pins.append((links[i], np.array([0.5 * p.link_length[i], 0.0]), links[i + 1],
                     np.array([-0.5 * p.link_length[i + 1], 0.0])))
    if p.payload_mass > 0:
        bodies.append(dict(mass=p.payload_mass, inertia=None, c=tip[0], v=tip[1]))
        pins.append((len(bodies) - 1, None, links[-1], np.array([0.5 * p.link_length[-1], 0.0])))
    for i in range(N):
        if p.hub_mass[i] > 0:
            bodies.append(dict(mass=p.hub_mass[i], inertia=None, c=hubs[i][0], v=hubs[i][1]))
            pins.append((len(bodies) - 1, None, links[i],
                         np.array([-0.5 * p.link_length[i], 0.0])))
    # Index of each body's coordinates.
    offs, n = [], 0
    for bd in bodies:
        offs.append(n)
        n += 2 if bd["inertia"] is None else 3
    Mb = np.zeros((n, n))
    F = np.zeros(n)
    for k, bd in enumerate(bodies):
        o = offs[k]
        Mb[o, o] = Mb[o + 1, o + 1] = bd["mass"]
        if bd["inertia"] is not None:
            Mb[o + 2, o + 2] = bd["inertia"]
    # External and internal loads.
    F[0:2] += _np_rot(z[2]) @ u[0:2]
    F[2] += u[2]
    for i in range(N):  # T_{i+2} (u[3+i]) acts +on link i, -on its predecessor
        T = u[3 + i]
        F[offs[links[i]] + 2] += T
        F[(offs[links[i - 1]] + 2) if i > 0 else 2] -= T
    for k, a in enumerate(p.actuators):
        if a.kind == "point":
            F[offs[links[a.link]] + 2] += u[3 + N + k]
        # a patch actuator does no work on a rigid link
    # Pin constraints: G a = gamma.
    G = np.zeros((2 * len(pins), n))
    gam = np.zeros(2 * len(pins))
    for r, (ka, ra, kb, rb) in enumerate(pins):
        for sign, k, rho in ((1.0, ka, ra), (-1.0, kb, rb)):
            o, bd = offs[k], bodies[k]
            G[2 * r : 2 * r + 2, o : o + 2] += sign * np.eye(2)
            if rho is not None:
                Rr = _np_rot(bd["phi"]) @ rho
                G[2 * r : 2 * r + 2, o + 2] += sign * _perp(Rr)
                gam[2 * r : 2 * r + 2] += sign * bd["omega"] ** 2 * Rr
    nc = G.shape[0]
    KKT = np.block([[Mb, G.T], [G, np.zeros((nc, nc))]])
    sol = np.linalg.solve(KKT, np.concatenate([F, gam]))
    acc = sol[:n]
    zdd = np.zeros(3 + N)
    zdd[0:3] = acc[0:3]
    for i in range(N):
        zdd[3 + i] = acc[offs[links[i]] + 2]
    return zdd


def newton_euler_simulate(p, z0, zd0, u_fn, t_final, t_eval, rtol=1e-11, atol=1e-13):
    """Integrate the Newton-Euler model with scipy (DOP853). ``u_fn(t, z, zd) -> u``."""
    n = 3 + p.n_links

    def rhs(t, x):
        z, zd = x[:n], x[n:]
        return np.concatenate([zd, newton_euler_accelerations(p, z, zd, u_fn(t, z, zd))])

    sol = solve_ivp(rhs, (0.0, t_final), np.concatenate([z0, zd0]), method="DOP853",
                    t_eval=t_eval, rtol=rtol, atol=atol)
    assert sol.success, sol.message
    return sol.t, sol.y[:n].T, sol.y[n:].T


def newton_euler_energy_momentum(p, z, zd):
    """Kinetic energy and (px, py, L about origin) of the rigid multibody state."""
    bodies, _, hubs, tip = rigid_body_states(p, z, zd)
    extra = [(p.payload_mass, *tip)] + [(p.hub_mass[i], *hubs[i]) for i in range(p.n_links)]
    T, P, L = 0.0, np.zeros(2), 0.0
    for bd in bodies:
        T += 0.5 * bd["mass"] * bd["v"] @ bd["v"] + 0.5 * bd["inertia"] * bd["omega"] ** 2
        P += bd["mass"] * bd["v"]
        L += bd["mass"] * (bd["c"][0] * bd["v"][1] - bd["c"][1] * bd["v"][0])
        L += bd["inertia"] * bd["omega"]
    for m, c, v in extra:
        T += 0.5 * m * v @ v
        P += m * v
        L += m * (c[0] * v[1] - c[1] * v[0])
    return T, np.array([P[0], P[1], L])
