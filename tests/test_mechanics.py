"""Model tests (docs/model.md §1-§4): jaxflex's mechanics against independent references.

The references live in ``tests/_reference.py`` and share no code with jaxflex:

- a quadrature Lagrangian (positions written from docs/model.md §1, kinetic energy by
  Gauss-Legendre quadrature, ``M`` and ``h`` by automatic differentiation, ``V`` by
  quadrature of ``EI w''^2``, ``E`` from the virtual work of each actuator);
- a rigid-body Newton-Euler model with pin reactions (``n_e = 0``), in NumPy / SciPy.

Invariants (energy, momenta, centre of mass) are evaluated with the reference along
jaxflex's trajectories, so they check the integrated model, not jaxflex's bookkeeping.
"""

import _reference as R
import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg
from helpers import RTOL_MODEL  # M, h, E, K against the quadrature Lagrangian

import jaxflex as jf

# ----------------------------------------------------------------------------- tolerances
RTOL_SYMMETRY = 1e-13  # |M - M^T| / |M|
RTOL_KINEMATICS = 1e-12  # positions, energies, momenta, centre of mass against the reference
SIM_RTOL, SIM_ATOL = 1e-10, 1e-12  # tight integration tolerances for the invariants
SIM_T_FINAL = 5.0  # s
DRIFT_ENERGY = 1e-8  # max |E(t) - E(0)| / E(0) over the run
DRIFT_MOMENTUM = 1e-8  # max |p(t) - p(0)| / |p(0)| and |L(t) - L(0)| / |L(0)|
DRIFT_COM = 1e-8  # max |c(t) - c(0) - t v_c| / (|v_c| T) : uniform motion of the centre of mass
# Locked joint: the cantilever frequencies lam_j^2 sqrt(EI / (rho l^4)) are exact for
# the assumed modes (they are the eigenfunctions); what is left is the rounding of the
# generalized eigensolve, measured 3.2e-15.
FREQ_CLAMPED = 1e-12
FREQ_HINGED = 1e-2  # free joint: hinged-free beam, first three modes (Ritz with 1 + n_e functions)
FREQ_VS_REFERENCE = 1e-9  # jaxflex's linearized frequencies against the reference's
RTOL_RIGID_ACC = 1e-9  # n_e = 0 forward dynamics against Newton-Euler
# 5 s trajectories, jaxflex (Dopri8, rtol 1e-10) against solve_ivp (DOP853, rtol 1e-11)
# on Newton-Euler: the global error of the two integrations, measured 9e-11 (z) and
# 4.6e-10 (zd) relative to max(1, |z|); ten times that.
TOL_RIGID_SIM = 5e-9
TOL_MODE = 1e-12  # mode shapes: normalization, orthogonality, |Phi(l)| = 2, reference
TOL_MODE_BC = 1e-10  # boundary conditions, scaled by k_j^order
Q_SCALE = 0.05  # modal coordinates of the random states (moderate deflections)

SOLVER = diffrax.Dopri8()  # 8th order: ~4x fewer steps than Tsit5 at these tolerances


def _rel(a, b):
    a, b = np.asarray(a), np.asarray(b)
    return float(np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-300))


def _random_state(robot, rng, q_scale=Q_SCALE):
    p = robot.p
    z = rng.normal(size=robot.n)
    z[:2] *= 2.0
    z[p:] *= q_scale
    zd = rng.normal(size=robot.n)
    zd[p:] *= 0.5
    return z, zd


def _varied(n_links, n_modes):
    """Per-link parameters all different, an offset shoulder, hubs, point and patch
    actuators: ``(robot, reference params)``, both built from the same numbers."""
    lengths = [1.0, 0.8, 1.2][:n_links]
    numbers = dict(platform_mass=10.0, shoulder=(0.5, 0.1), link_mass=[1.0, 0.7, 1.3][:n_links],
                   link_length=lengths, EI=[60.0, 45.0, 80.0][:n_links], payload_mass=0.2,
                   hub_mass=[0.1, 0.05, 0.2][:n_links])
    # (link, kind, start, end): point torquers at l/2 and l of every link, one patch.
    stations = [(i, "point", 0.0, f * li) for i, li in enumerate(lengths) for f in (0.5, 1.0)]
    stations.append((n_links - 1, "patch", 0.2 * lengths[-1], 0.7 * lengths[-1]))
    acts = [jf.Actuator(i, kind, start if kind == "patch" else None, end)
            for i, kind, start, end in stations]
    robot = jf.Robot.make(n_links, n_modes, actuators=acts, **numbers)
    params = R.make_params(n_links, n_modes, actuators=tuple(R.Actuator(*a) for a in stations),
                           **numbers)
    assert R.from_robot(robot) == params  # the robot holds the numbers it was given
    return robot, params


class _Sines(eqx.Module):
    """Smooth open-loop input ``u_k(t) = amp_k sin(freq_k t + phase_k)`` (array leaves)."""

    amp: jax.Array
    freq: jax.Array
    phase: jax.Array

    def __call__(self, t, z, zd):
        return self.amp * jnp.sin(self.freq * t + self.phase)

    def numpy(self, t):
        return np.asarray(self.amp) * np.sin(np.asarray(self.freq) * t + np.asarray(self.phase))


def _sines(m, amp):
    k = np.arange(1, m + 1)
    return _Sines(jnp.asarray(amp, float), jnp.asarray(0.4 + 0.37 * k), jnp.asarray(0.3 * k))


# ----------------------------------------------------------------------------- mode shapes


def test_mode_shapes_up_to_six():
    n_e, length = 6, 1.3
    lam = np.asarray(jf.cantilever_roots(n_e))
    np.testing.assert_allclose(lam, R.cantilever_roots(n_e), rtol=1e-14)
    np.testing.assert_allclose(np.cos(lam) * np.cosh(lam), -1.0, atol=1e-9)
    xg, wg = R._gauss(R.N_QUAD, length)

    @jax.jit
    def lead(x):  # one compilation for everything below
        curv = lambda s: jf.mode_curvature(s, length, n_e)
        ends = jnp.stack([jf.mode_shape(0.0, length, n_e), jf.mode_slope(0.0, length, n_e),
                          jf.mode_shape(length, length, n_e), curv(length),
                          jax.jacfwd(curv)(jnp.asarray(length))])
        return (jf.mode_shape(x, length, n_e), jf.mode_slope(x, length, n_e), curv(x), ends)

    phi, slope, curv, ends = (np.asarray(a) for a in lead(jnp.asarray(xg)))  # (G, n_e) ...
    gram = (phi * wg[:, None]).T @ phi / length
    assert np.max(np.abs(gram - np.eye(n_e))) < TOL_MODE
    ref = np.stack([R.mode_shape(j, xg, length) for j in range(n_e)], axis=1)
    assert np.max(np.abs(phi - ref)) < TOL_MODE
    phi0, dphi0, phi_l, ddphi_l, dddphi_l = ends
    np.testing.assert_allclose(np.abs(phi_l), 2.0, atol=TOL_MODE)
    k = lam / length
    assert np.max(np.abs(phi0)) < TOL_MODE_BC  # Phi(0) = 0
    assert np.max(np.abs(dphi0) / k) < TOL_MODE_BC  # Phi'(0) = 0
    assert np.max(np.abs(ddphi_l) / k**2) < TOL_MODE_BC  # Phi''(l) = 0
    assert np.max(np.abs(dddphi_l) / k**3) < TOL_MODE_BC  # third derivative at l = 0
    # Derivatives against the reference's closed forms.
    for order, got in ((1, slope), (2, curv)):
        want = np.stack([R.mode_shape(j, xg, length, order) for j in range(n_e)], axis=1)
        assert np.max(np.abs(got - want) / k**order) < TOL_MODE


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda: jf.cantilever_roots(-1), r"^n_modes = -1; expected an integer >= 0"),
        (lambda: jf.cantilever_roots(2.0), r"^n_modes = 2\.0; expected an integer"),
        (lambda: jf.cantilever_roots([2]), r"^n_modes = \[2\]; expected an integer"),
        (lambda: jf.mode_shape(0.5, 1.0, -2), r"^n_modes = -2; expected"),
        (lambda: jf.mode_shape(0.5, -1.0, 2),
         r"^length = -1\.0; expected a finite number > 0 \(m\)"),
        (lambda: jf.mode_slope(0.5, 0.0, 2), r"^length = 0\.0; expected a finite number > 0 \(m\)"),
        (lambda: jf.mode_curvature(0.5, np.inf, 2), r"^length = inf; expected a finite number$"),
        (lambda: jf.mode_curvature(0.5, [1.0, 2.0], 2), r"^length has shape \(2,\); expected"),
        (lambda: jf.mode_shape([0.2, 1.5], 1.0, 2),
         r"^xi = \[0\.2 1\.5\] m is outside the link; expected 0 <= xi <= length = 1\.0"),
        (lambda: jf.mode_slope(-0.1, 1.0, 2), r"^xi = -0\.1 m is outside the link"),
        (lambda: jf.mode_curvature(np.nan, 1.0, 2), r"^xi = nan; expected a finite number$"),
    ],
)
def test_bad_mode_arguments_raise(call, match):
    with pytest.raises(ValueError, match=match):
        call()


# ----------------------------------------------------------------------------- parameters


@pytest.mark.parametrize("preset, n_modes, EI", [("paper", 2, 60.0), ("paper", 0, 60.0),
                                                 ("paper_printed", 2, 120.0)])
def test_paper_presets_hold_the_papers_numbers(preset, n_modes, EI):
    """``Robot.paper()`` against docs/model.md §5 written out in the reference (J0 = 5/3 kg m²,
    shoulder (0.5, 0), payload 0.2 kg, ...), with the calibrated EI = 60 N m² (the
    printed 120 in ``paper_printed``)."""
    robot = getattr(jf.Robot, preset)(2, n_modes)
    assert R.from_robot(robot) == R.paper_params(2, n_modes, EI=EI)
    np.testing.assert_array_equal(robot.platform_size, [0.5, 0.5])
    assert robot.n_actuators == 4 and set(robot.actuator_kind) == {"point"}


# ----------------------------------------------------------------------------- M, h, E, K


N_MODES_MAX = 4  # one compiled reference per N serves n_e = 0..4 (R.embed_modes)

_jf_terms = eqx.filter_jit(
    lambda r, z, zd: (jf.mass_matrix(r, z), jf.bias_forces(r, z, zd), jf.input_matrix(r, z))
)


def test_mass_matrix_symmetric_positive_definite():
    rng = np.random.default_rng(1)
    for robot, _ in (_varied(2, 2), _varied(3, 4)):
        for _ in range(5):
            z, _ = _random_state(robot, rng, q_scale=0.2)
            M = np.asarray(_jf_terms(robot, z, np.zeros_like(z))[0])
            assert np.max(np.abs(M - M.T)) <= RTOL_SYMMETRY * np.max(np.abs(M))
            assert np.linalg.eigvalsh(0.5 * (M + M.T)).min() > 0.0


@pytest.mark.parametrize("n_modes", [0, 1, 2, 3, 4])
@pytest.mark.parametrize("n_links", [1, 2, 3])
def test_model_matrices_against_quadrature(n_links, n_modes):
    robot, p = _varied(n_links, n_modes)
    rng = np.random.default_rng(10 * n_links + n_modes)
    K = np.asarray(jf.stiffness_matrix(robot))
    if n_modes:
        assert _rel(K, R.stiffness_embedded(p, N_MODES_MAX)) < RTOL_MODEL
    else:
        assert np.all(K == 0)
    for _ in range(2):
        z, zd = _random_state(robot, rng)
        Mr, hr, Er = R.terms_embedded(p, z, zd, N_MODES_MAX)
        M, h, E = _jf_terms(robot, z, zd)
        assert _rel(M, Mr) < RTOL_MODEL
        assert _rel(h, hr) < RTOL_MODEL
        assert _rel(E, Er) < RTOL_MODEL


@eqx.filter_jit
def _jf_kinematics(robot, z, zd, u):
    return dict(
        energy=jnp.stack(jf.energy(robot, z, zd)),
        momentum=jnp.stack(jf.momentum(robot, z, zd)),
        com=jf.center_of_mass(robot, z),
        payload=jf.payload_position(robot, z),
        tips=jf.tip_deflections(robot, z),
        arm=jf.arm_points(robot, z, 5),  # (N, 5, 2), root to tip
        zdd=jf.forward_dynamics(robot, z, zd, u),
    )


def test_kinematics_energy_momentum_against_quadrature():
    robot, p = _varied(3, N_MODES_MAX)
    stations = [[s * li for s in np.linspace(0.0, 1.0, 5)] for li in p.link_length]

    @jax.jit
    def ref(z, zd):
        return dict(
            energy=jnp.stack(R.energy(p, z, zd)),
            momentum=R.momentum(p, z, zd),
            com=R.center_of_mass(p, z),
            payload=R.payload_position(p, z),
            tips=R.tip_deflections(p, z),
            arm=jnp.array(
                [[R.arm_point(p, z, i, s) for s in row] for i, row in enumerate(stations)]
            ),
        )

    rng = np.random.default_rng(7)
    for _ in range(3):
        z, zd = _random_state(robot, rng)
        u = rng.normal(size=robot.m)
        got, want = _jf_kinematics(robot, z, zd, u), ref(z, zd)
        for key in ("energy", "momentum", "com", "payload", "tips", "arm"):
            assert _rel(got[key], want[key]) < RTOL_KINEMATICS, key
        assert _rel(got["zdd"], R.forward_dynamics(p, z, zd, u)) < RTOL_MODEL


# ----------------------------------------------------------------------------- invariants


@pytest.fixture(scope="module")
def free_runs():
    """Paper robot from a random state: u = 0, and joint torques T2, T3 only (5 s each)."""
    robot = jf.Robot.paper(2, 2)
    p = R.paper_params(2, 2)
    rng = np.random.default_rng(3)
    z0, zd0 = _random_state(robot, rng, q_scale=0.02)
    zd0 *= 0.3
    joint = np.zeros(robot.m)
    joint[3:5] = (1.0, 0.5)  # T2 (shoulder), T3 (elbow), N m
    runs = {}
    for name, amp in (("free", np.zeros(robot.m)), ("joint", joint)):
        traj = jf.simulate(robot, (z0, zd0), _sines(robot.m, amp), SIM_T_FINAL, n_save=51,
                           solver=SOLVER, rtol=SIM_RTOL, atol=SIM_ATOL)
        assert int(traj.status) == 0
        z, zd = np.asarray(traj.z), np.asarray(traj.zd)
        runs[name] = dict(
            ts=np.asarray(traj.ts),
            E=np.array([sum(float(e) for e in R.energy(p, a, b)) for a, b in zip(z, zd)]),
            P=np.array([np.asarray(R.momentum(p, a, b)) for a, b in zip(z, zd)]),
            com=np.array([np.asarray(R.center_of_mass(p, a)) for a in z]),
            mass=R.total_mass(p),
        )
    return runs


def _momentum_drift(run):
    P = run["P"]
    lin = np.max(np.linalg.norm(P[:, :2] - P[0, :2], axis=1)) / np.linalg.norm(P[0, :2])
    ang = np.max(np.abs(P[:, 2] - P[0, 2])) / abs(P[0, 2])
    return lin, ang


def _com_drift(run):
    v = run["P"][0, :2] / run["mass"]
    dev = run["com"] - run["com"][0] - run["ts"][:, None] * v
    return np.max(np.linalg.norm(dev, axis=1)) / (np.linalg.norm(v) * run["ts"][-1])


@pytest.mark.slow
def test_energy_and_momenta_conserved_without_input(free_runs):
    run = free_runs["free"]
    E = run["E"]
    assert np.max(np.abs(E - E[0])) / E[0] < DRIFT_ENERGY
    lin, ang = _momentum_drift(run)
    assert lin < DRIFT_MOMENTUM and ang < DRIFT_MOMENTUM
    assert _com_drift(run) < DRIFT_COM


@pytest.mark.slow
def test_momenta_conserved_under_joint_torques(free_runs):
    run = free_runs["joint"]
    assert np.ptp(run["E"]) > 1e-3 * run["E"][0]  # the joint torques do work ...
    lin, ang = _momentum_drift(run)  # ... but are internal
    assert lin < DRIFT_MOMENTUM and ang < DRIFT_MOMENTUM
    assert _com_drift(run) < DRIFT_COM


# ----------------------------------------------------------------------------- frequencies


def test_cantilever_frequencies_on_a_massive_platform():
    n_e = 4
    heavy = dict(platform_mass=1e9, platform_inertia=1e9, payload_mass=0.0, actuators="none")
    robot = jf.Robot.make(1, n_e, **heavy)
    p = R.make_params(1, n_e, **heavy)
    z0 = np.zeros(robot.n)
    M, K = np.asarray(jf.mass_matrix(robot, z0)), np.asarray(jf.stiffness_matrix(robot))
    EI, rho, length = p.EI[0], p.link_mass[0] / p.link_length[0], p.link_length[0]
    scale = np.sqrt(EI / (rho * length**4))
    lam = np.asarray(R.cantilever_roots(n_e))

    # Whole model: four rigid modes (x0, y0, overall rotation, free joint) at ~0.
    w2 = scipy.linalg.eigh(K, M, eigvals_only=True)
    assert np.all(np.abs(w2[:4]) < 1e-6 * w2[4])
    flex = np.sqrt(w2[4:])
    # The free joint makes the link a hinged-free beam: tan(lam) = tanh(lam).
    lam_hinged = np.array([3.926602312047919, 7.068582745628732, 10.210176122813030])
    assert np.max(np.abs(flex[:3] / (lam_hinged**2 * scale) - 1.0)) < FREQ_HINGED
    Mr, Kr = np.asarray(R.mass_matrix(p, z0)), np.asarray(R.stiffness_matrix(p))
    ref = np.sqrt(scipy.linalg.eigh(Kr[3:, 3:], Mr[3:, 3:], eigvals_only=True)[1:])
    assert np.max(np.abs(flex / ref - 1.0)) < FREQ_VS_REFERENCE

    # Joint locked too (platform and th_1 fixed): the clamped-free cantilever.
    q = slice(robot.p, robot.n)
    clamped = np.sqrt(scipy.linalg.eigh(K[q, q], M[q, q], eigvals_only=True))
    assert np.max(np.abs(clamped / (lam**2 * scale) - 1.0)) < FREQ_CLAMPED


# ----------------------------------------------------------------------------- rigid limit


@pytest.mark.parametrize("n_links", [1, 2, 3])
def test_rigid_forward_dynamics_against_newton_euler(n_links):
    robot, p = _varied(n_links, 0)
    rng = np.random.default_rng(20 + n_links)
    for _ in range(3):
        z, zd = _random_state(robot, rng)
        u = rng.normal(size=robot.m)
        zdd = jf.forward_dynamics(robot, z, zd, u)
        assert _rel(zdd, R.newton_euler_accelerations(p, z, zd, u)) < RTOL_RIGID_ACC


@pytest.mark.slow
def test_rigid_simulation_against_newton_euler():
    robot = jf.Robot.paper(2, 0, hub_mass=0.1)
    p = R.paper_params(2, 0, hub_mass=0.1)
    rng = np.random.default_rng(5)
    z0, zd0 = _random_state(robot, rng)
    zd0 *= 0.3
    law = _sines(robot.m, 0.5 + rng.uniform(size=robot.m))
    ts = np.linspace(0.0, SIM_T_FINAL, 26)
    traj = jf.simulate(robot, (z0, zd0), law, SIM_T_FINAL, ts=ts, solver=SOLVER,
                       rtol=SIM_RTOL, atol=SIM_ATOL)
    assert int(traj.status) == 0
    _, z_ne, zd_ne = R.newton_euler_simulate(p, z0, zd0, lambda t, z, zd: law.numpy(t),
                                             SIM_T_FINAL, ts)
    assert np.max(np.abs(np.asarray(traj.z) - z_ne)) < TOL_RIGID_SIM * max(1.0, np.abs(z_ne).max())
    assert np.max(np.abs(np.asarray(traj.zd) - zd_ne)) < TOL_RIGID_SIM * max(
        1.0, np.abs(zd_ne).max()
    )


# ----------------------------------------------------------------------------- bad input


_STATION = r"actuator_(start|end)\[0\] = "  # a point torquer's start and end coincide


def _make(**kw):
    return lambda: jf.Robot.make(2, 2, **kw)


@pytest.mark.parametrize(
    "build, match",
    [
        (_make(platform_mass=-10.0), r"platform_mass.*-10"),
        (_make(platform_mass=0.0), r"platform_mass.*0\.0"),
        (_make(platform_inertia=-1.0), r"platform_inertia.*-1"),
        (_make(link_mass=[1.0, -0.5]), r"link_mass.*-0\.5"),
        (_make(link_mass=0.0), r"link_mass.*0\."),
        (_make(link_length=[1.0, 0.0]), r"link_length.*0\."),
        (_make(link_length=-1.0), r"link_length.*-1"),
        (_make(EI=-60.0), r"EI.*-60"),
        (_make(EI=0.0), r"EI.*0\."),
        (_make(payload_mass=-0.2), r"payload_mass.*-0\.2"),
        (_make(hub_mass=-0.1), r"hub_mass.*-0\.1"),
        (_make(platform_mass=float("nan")), r"platform_mass.*nan"),
        (_make(EI=[60.0, float("nan")]), r"EI.*nan"),
        (_make(shoulder=(0.5, float("nan"))), r"shoulder.*nan"),
        (_make(link_length=[float("nan"), 1.0]), r"link_length.*nan"),
        (_make(payload_mass=float("nan")), r"payload_mass.*nan"),
        (_make(actuators=[jf.Actuator(0, "point", end=float("nan"))]), r"actuator_\w+ = .*nan"),
        (_make(link_mass=[1.0, 1.0, 1.0]), r"link_mass.*shape"),
        (_make(actuators=[jf.Actuator(0, "point", end=1.5)]), _STATION + r"1\.5"),
        (_make(actuators=[jf.Actuator(1, "point", end=-0.1)]), _STATION + r"-0\.1"),
        (_make(actuators=[jf.Actuator(0, "patch", start=0.2, end=1.7)]), r"actuator_end.*1\.7"),
    ],
)
def test_bad_parameters_raise(build, match):
    with pytest.raises(ValueError, match=match):
        build()


def test_bad_state_raises():
    robot = jf.Robot.paper(2, 2)
    n, m = robot.n, robot.m
    z, zd, u = np.zeros(n), np.zeros(n), np.zeros(m)
    nan_z = z.copy()
    nan_z[4] = np.nan
    with pytest.raises(ValueError, match=rf"z has shape \({n + 1},\)"):
        jf.mass_matrix(robot, np.zeros(n + 1))
    with pytest.raises(ValueError, match=rf"zd has shape \({n - 1},\)"):
        jf.bias_forces(robot, z, np.zeros(n - 1))
    with pytest.raises(ValueError, match=rf"u has shape \({m + 1},\)"):
        jf.forward_dynamics(robot, z, zd, np.zeros(m + 1))
    with pytest.raises(ValueError, match=r"z = .*nan"):
        jf.forward_dynamics(robot, nan_z, zd, u)
    with pytest.raises(ValueError, match=r"u = .*nan"):
        jf.forward_dynamics(robot, z, zd, np.full(m, np.nan))


def test_bad_simulation_input_raises_before_integration():
    robot = jf.Robot.paper(2, 2)
    n, m = robot.n, robot.m
    traced = []

    def law(t, z, zd):
        traced.append(t)
        return jnp.zeros(m)

    nan_zd = np.zeros(n)
    nan_zd[0] = np.nan
    cases = [
        ((np.zeros(n + 2), np.zeros(n)), 1.0, r"z0 has shape \(" + str(n + 2)),
        ((np.zeros(n), np.zeros(n - 1)), 1.0, r"zd0 has shape \(" + str(n - 1)),
        ((np.zeros(n), nan_zd), 1.0, r"zd0.*nan"),
        ((np.zeros(n), np.zeros(n)), -1.0, r"t_final.*-1"),
    ]
    for state, t_final, match in cases:
        with pytest.raises(ValueError, match=match):
            jf.simulate(robot, state, law, t_final)
    bad_robot = lambda: jf.simulate(
        jf.Robot.paper(2, 2, EI=-1.0), (np.zeros(n), np.zeros(n)), law, 1.0
    )
    with pytest.raises(ValueError, match=r"EI.*-1"):
        bad_robot()
    assert not traced  # nothing was traced, let alone integrated
