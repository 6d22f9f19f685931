"""Tests of the paper's controllers (docs/model.md §6) in closed loop on the paper robot.

Claims checked, each against something independent of the controller code:

- inverse control alone tracks the paper maneuver exactly (zero initial error) while
  the links visibly vibrate;
- the decoupled LQR and the velocity feedback switched in at 5 s keep the tracking
  exact and damp the tip deflections by at least 10x within 10 s;
- the closed loops (inverse control alone, decoupled, velocity) agree with the
  independent SciPy baseline (benchmarks/scipy_baseline.py) over the whole trajectory
  up to 2 s past the switch: tips, outputs and inputs at every save time;
- the composite LQR's closed loop is stable (eigenvalues, and SciPy's CARE), and the
  composite LQR alone from t = 0 converges;
- the velocity feedback's Lyapunov function ``W = q'^T M22 q' + q^T K1 q`` never
  increases after the switch, where docs/model.md's argument applies (``E21 = 0``);
- the LQR gains agree with ``scipy.linalg.solve_continuous_are``;
- malformed gains or sizes raise ``ValueError`` before any integration.

Compile budget: every stabilizer kind (static) and every ``t_final`` / ``n_save``
compiles separately (~15-25 s of CPU each on this machine), so the module runs five
closed-loop configurations: none, decoupled, velocity (paper robot, shared
``T_FINAL``/``N_SAVE``), composite_only (longer horizon), velocity on a one-link robot.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg as sl
from helpers import RTOL_SCIPY, TRACK_TOL, assert_matches_baseline

import jaxflex as jf
import jaxflex._simulate as _sim

# ----------------------------------------------------------------- named tolerances
VISIBLE_TIP = 1e-3  # "visibly non-zero" tip deflection, m
DAMPING_FACTOR = 10.0  # required envelope reduction within 10 s of the switch
W_RTOL = 1e-6  # allowed increase of W between samples, relative to W(t_s)

T_SWITCH = 5.0
T_FINAL = 15.0  # shared by the none / decoupled / velocity runs (one horizon, fewer compiles)
N_SAVE = 301  # 0.05 s spacing
# The SciPy baseline runs to here: 2 s past the switch, ~2 s of SciPy per closed loop.
T_BASELINE = T_SWITCH + 2.0
T_FINAL_COMPOSITE_ONLY = 40.0  # the composite LQR alone converges in tens of seconds


@pytest.fixture(scope="module")
def robot():
    return jf.Robot.paper()


@pytest.fixture(scope="module")
def maneuver():
    return jf.Maneuver.paper()


@pytest.fixture(scope="module")
def runs(robot, maneuver):
    """Closed-loop runs of the paper maneuver, simulated on first use."""
    cache = {}

    def get(stabilizer):
        if stabilizer not in cache:
            ctrl = jf.paper_controller(robot, stabilizer, T_SWITCH)
            t_final = T_FINAL_COMPOSITE_ONLY if stabilizer == "composite_only" else T_FINAL
            n_save = 401 if stabilizer == "composite_only" else N_SAVE
            traj = jf.simulate(robot, maneuver, ctrl, t_final, n_save=n_save)
            cache[stabilizer] = jax.tree.map(np.asarray, traj)
        return cache[stabilizer]

    return get


def _envelope(ts, w, t0, t1):
    """max over links and over t in [t0, t1] of |w|."""
    sel = (ts >= t0 - 1e-9) & (ts <= t1 + 1e-9)
    return float(np.abs(w[sel]).max())


# --------------------------------------------------------------- inverse control alone
@pytest.mark.slow
def test_inverse_control_alone_tracks_exactly_while_links_vibrate(runs):
    traj = runs("none")
    assert int(traj.status) == jf.Status.OK
    ts = traj.ts
    first = ts <= 10.0 + 1e-9
    err = np.abs(traj.y - traj.y_ref)[first]
    assert err.max() < TRACK_TOL, f"max |y - y_ref| over 10 s = {err.max():.3g}"
    peak = np.abs(traj.tip_deflection[first]).max(axis=0)
    assert peak.max() > VISIBLE_TIP, f"peak tip deflections {peak} m"
    # Bounded persistent vibration: no damping of the envelope without a stabilizer.
    late = _envelope(ts, traj.tip_deflection, 9.0, 10.0)
    assert late > 0.5 * _envelope(ts, traj.tip_deflection, 5.0, 6.0)
    # The whole trajectory against the independent SciPy baseline.
    ref = assert_matches_baseline(traj, "none", T_BASELINE)
    assert np.abs(ref["tip"]).max() > VISIBLE_TIP


# ------------------------------------------------------------------- the stabilizers
@pytest.mark.slow
@pytest.mark.parametrize("stabilizer", ["decoupled", "velocity"])
def test_stabilizer_keeps_exact_tracking_and_damps_vibration(runs, stabilizer):
    traj = runs(stabilizer)
    assert int(traj.status) == jf.Status.OK
    ts = traj.ts
    err = np.abs(traj.y - traj.y_ref)
    after = ts >= T_SWITCH
    assert err[after].max() < TRACK_TOL, f"max |y - y_ref| after the switch {err[after].max()}"
    assert err.max() < TRACK_TOL
    # Envelope over one slow period (~0.56 s) at the switch, against 9-10 s later.
    at_switch = _envelope(ts, traj.tip_deflection, T_SWITCH, T_SWITCH + 1.0)
    later = _envelope(ts, traj.tip_deflection, T_SWITCH + 9.0, T_SWITCH + 10.0)
    assert at_switch > VISIBLE_TIP
    assert later * DAMPING_FACTOR < at_switch, (
        f"{stabilizer}: envelope {at_switch:.3g} m at the switch, {later:.3g} m 10 s later"
    )
    # The link actuators are off before the switch and act after it.
    s = jf.Robot.paper().n_actuators
    u_f = traj.u[:, -s:]
    assert np.abs(u_f[ts < T_SWITCH - 1e-9]).max() == 0.0
    assert np.abs(u_f[after]).max() > 0.0
    # The whole trajectory, both phases, against the independent SciPy baseline.
    assert_matches_baseline(traj, stabilizer, T_BASELINE)


@pytest.mark.slow
def test_stabilizers_leave_the_inverse_phase_unchanged(runs):
    """Before t_s every stabilizer runs the same inverse controller: same trajectory."""
    a, b = runs("none"), runs("decoupled")
    before = a.ts <= T_SWITCH
    np.testing.assert_allclose(a.z[before], b.z[before], rtol=0, atol=1e-9)


# -------------------------------------------------------------------- composite LQR
def test_composite_closed_loop_eigenvalues_in_open_left_half_plane(robot, maneuver):
    ctrl = jf.paper_controller(robot, "composite")
    eigs = jf.closed_loop_eigenvalues(robot, ctrl, maneuver.y_target)
    assert set(eigs) == {"composite", "decoupled"}
    E = np.asarray(eigs["composite"])
    assert E.shape == (2 * robot.n,)
    assert np.all(E.real < 0), f"max real part {E.real.max()}"
    Ed = np.asarray(eigs["decoupled"])
    assert Ed.shape == (2 * robot.nq,)
    assert np.all(Ed.real < 0)
    # Independent: eigenvalues of A - B K with K from SciPy's CARE.
    A, B = (np.asarray(x) for x in jf.linearize(robot, maneuver.y_target))
    Q, R = (np.diag(d) for d in jf.paper_composite_weights(robot))
    S = sl.solve_continuous_are(A, B, Q, R)
    K = np.linalg.solve(R, B.T @ S)
    E_ref = np.linalg.eigvals(A - B @ K)
    np.testing.assert_allclose(np.sort_complex(E), np.sort_complex(E_ref), rtol=1e-7, atol=1e-9)


@pytest.mark.slow
def test_composite_alone_converges(runs, maneuver):
    traj = runs("composite_only")
    assert int(traj.status) == jf.Status.OK
    ts = traj.ts
    err = np.linalg.norm(traj.y - np.asarray(maneuver.y_target)[None, :], axis=1)
    # Envelope of the distance to the target over 10 s windows: strictly decreasing.
    windows = [err[(ts >= t0) & (ts <= t0 + 10.0)].max() for t0 in (0.0, 10.0, 20.0, 30.0)]
    assert all(b < a for a, b in zip(windows, windows[1:])), windows
    assert err[-1] < 1e-2 * err[0], f"distance to target {err[0]:.3g} -> {err[-1]:.3g}"
    assert np.abs(traj.tip_deflection[-1]).max() < 1e-4


# ---------------------------------------------------------------- LQR against SciPy
def _rel(a, b):
    return float(np.linalg.norm(np.asarray(a) - b) / np.linalg.norm(b))


def test_composite_lqr_matches_scipy(robot, maneuver):
    A, B = (np.asarray(x) for x in jf.linearize(robot, maneuver.y_target))
    q, r = jf.paper_composite_weights(robot)
    K, S, E = jf.lqr(A, B, np.diag(q), np.diag(r))
    S_ref = sl.solve_continuous_are(A, B, np.diag(q), np.diag(r))
    K_ref = np.diag(1.0 / r) @ B.T @ S_ref
    assert _rel(S, S_ref) < RTOL_SCIPY
    assert _rel(K, K_ref) < RTOL_SCIPY


def test_decoupled_lqr_matches_scipy(robot, maneuver):
    model = jf.decoupled_model(robot, maneuver.y_target)
    A, B = np.asarray(model.A_f), np.asarray(model.B_f)
    assert A.shape == (2 * robot.nq, 2 * robot.nq) and B.shape == (2 * robot.nq, robot.n_actuators)
    q, r = jf.paper_decoupled_weights(robot)
    np.testing.assert_array_equal(q, [1, 1, 0.8, 0.8, 0.3, 0.3, 0.2, 0.2])
    K, S, E = jf.lqr(A, B, np.diag(q), np.diag(r))
    S_ref = sl.solve_continuous_are(A, B, np.diag(q), np.diag(r))
    K_ref = np.diag(1.0 / r) @ B.T @ S_ref
    assert _rel(S, S_ref) < RTOL_SCIPY
    assert _rel(K, K_ref) < RTOL_SCIPY
    # The decoupled flexible dynamics, assembled here from the blocks of M and E.
    z_star = np.asarray(maneuver.target_state(robot))
    M = np.asarray(jf.mass_matrix(robot, z_star))
    Emat = np.asarray(jf.input_matrix(robot, z_star))
    p = robot.p
    M12, M22 = M[:p, p:], M[p:, p:]
    E11, E12, E21, E22 = Emat[:p, :p], Emat[:p, p:], Emat[p:, :p], Emat[p:, p:]
    Mh = M22 - E21 @ np.linalg.solve(E11, M12)
    Ef = E22 - E21 @ np.linalg.solve(E11, E12)
    np.testing.assert_allclose(model.Mh, Mh, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(model.Ef, Ef, rtol=1e-10, atol=1e-12)


# ------------------------------------------------- velocity feedback: Lyapunov function
def _lyapunov_terms(robot, traj):
    """``W``, ``dW/dt`` (from the forward dynamics) and the input powers at each sample.

    ``W = q'^T M22 q' + q^T K1 q``; ``dW/dt = 2 q'^T M22 q'' + 2 q^T K1 q'`` (``M22`` is
    constant while the rigid coordinates are at rest). Returns ``(W, dW, P21, P22)``
    with ``P21 = 2 q'^T E21 u_r`` and ``P22 = 2 q'^T E22 u_f``.
    """
    p = robot.p
    z, zd, u = (jnp.asarray(x) for x in (traj.z, traj.zd, traj.u))
    M = np.asarray(jax.vmap(lambda zi: jf.mass_matrix(robot, zi))(z))
    E = np.asarray(jax.vmap(lambda zi: jf.input_matrix(robot, zi))(z))
    zdd = np.asarray(jax.vmap(lambda a, b, c: jf.forward_dynamics(robot, a, b, c))(z, zd, u))
    K1 = np.asarray(jf.stiffness_matrix(robot))[p:, p:]
    q, qd, qdd, u = traj.z[:, p:], traj.zd[:, p:], zdd[:, p:], traj.u
    M22 = M[:, p:, p:]
    W = np.einsum("ti,tij,tj->t", qd, M22, qd) + np.einsum("ti,ij,tj->t", q, K1, q)
    dW = 2 * np.einsum("ti,tij,tj->t", qd, M22, qdd) + 2 * np.einsum("ti,ij,tj->t", q, K1, qd)
    P21 = 2 * np.einsum("ti,tij,tj->t", qd, E[:, p:, :p], u[:, :p])
    P22 = 2 * np.einsum("ti,tij,tj->t", qd, E[:, p:, p:], u[:, p:])
    return W, dW, P21, P22


@pytest.mark.slow
def test_velocity_feedback_lyapunov_function_never_increases_with_E21_zero():
    """One flexible link: no joint torque acts on a deflected tip slope, so ``E21 = 0``.

    After the switch the reference is at rest (``tau = 5 s = t_s``) and the tracking
    is exact, so ``y' = y'' = 0`` and the flexible rows read ``M22 q'' + K1 q =
    E22 u_f = -lam E22 E22^T q'``: ``dW/dt = -2 lam |E22^T q'|^2 <= 0``.
    """
    robot = jf.Robot.paper(n_links=1)
    deg = np.pi / 180
    man = jf.Maneuver(y0=[5.0, -10.0, 60 * deg, 45 * deg], y_target=[0.0, 0.0, 90 * deg, 90 * deg])
    p = robot.p
    E = np.asarray(jf.input_matrix(robot, jnp.concatenate([man.y0, jnp.zeros(robot.nq)])))
    assert np.abs(E[p:, :p]).max() == 0.0  # E21 = 0 for one link
    ctrl = jf.paper_controller(robot, "velocity", T_SWITCH)
    traj = jax.tree.map(np.asarray, jf.simulate(robot, man, ctrl, 12.0, n_save=241))
    assert int(traj.status) == jf.Status.OK
    W, dW, P21, P22 = _lyapunov_terms(robot, traj)
    after = traj.ts >= T_SWITCH - 1e-9
    Wa = W[after]
    assert Wa[0] > 0
    increase = np.diff(Wa).max()
    assert increase <= W_RTOL * Wa[0], f"W increased by {increase:.3g} (W(t_s) = {Wa[0]:.3g})"
    assert Wa[-1] < 1e-3 * Wa[0]  # and it really decreases
    # Pointwise: dW/dt = -2 lam |E22^T q'|^2 (lam = 1), with no E21 power at all.
    late = traj.ts > T_SWITCH + 1e-9
    qd = traj.zd[late, p:]
    E = np.asarray(jax.vmap(lambda zi: jf.input_matrix(robot, zi))(jnp.asarray(traj.z[late])))
    v = np.einsum("tji,tj->ti", E[:, p:, p:], qd)  # E22^T q'
    np.testing.assert_allclose(dW[late], -2.0 * (v**2).sum(1), rtol=1e-6,
                               atol=1e-9 * np.abs(dW).max())
    assert np.abs(P21).max() == 0.0
    # Before the switch (reference moving, no damping) W is not monotone.
    assert np.diff(W[~after]).max() > 0


@pytest.mark.slow
def test_velocity_feedback_energy_balance_on_the_paper_robot(runs, robot):
    """With ``E21 != 0`` (two links) docs/model.md's argument does not apply as such.

    What holds exactly after the switch: ``dW/dt = 2 q'^T (E21 u_r + E22 u_f)``, the
    input power, with ``2 q'^T E22 u_f = -2 lam |E22^T q'|^2 <= 0`` but a joint-torque
    term ``2 q'^T E21 u_r`` of either sign. (On the paper maneuver W still decreases
    at every saved sample; that is observed, not implied.)
    """
    traj = runs("velocity")
    W, dW, P21, P22 = _lyapunov_terms(robot, traj)
    late = traj.ts > T_SWITCH + 1e-9
    scale = np.abs(dW[late]).max()
    np.testing.assert_allclose(dW[late], (P21 + P22)[late], rtol=0, atol=1e-9 * scale)
    assert np.all(P22[late] <= 1e-12 * scale)
    assert P21[late].max() > 0 and P21[late].min() < 0  # the E21 power is indefinite
    assert W[late][-1] < 1e-3 * W[late][0]


# ------------------------------------------------------------------- bad input
@pytest.fixture
def no_integration(monkeypatch):
    """Make any integration fail loudly: errors must come before it."""

    def boom(*args, **kwargs):
        raise AssertionError("integration started before the input was rejected")

    monkeypatch.setattr(_sim, "_simulate_jit", boom)
    monkeypatch.setattr(_sim, "_simulate_top", boom)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(stabilizer="decoupled", lambda_e=0.0), "lambda_e"),
        (dict(stabilizer="velocity", lambda_e=-1.0), "lambda_e"),
        (dict(stabilizer="none", lambda_e=float("nan")), "lambda_e"),
        (dict(stabilizer="decoupled", t_switch=-1.0), "t_switch"),
        (dict(stabilizer="composite", Q=np.triu(np.ones((18, 18)))),
         r"^Q has max \|Q - Q\^T\| = .*; expected a symmetric matrix"),
        (dict(stabilizer="composite", Q=-np.ones(18)),
         "^Q has smallest eigenvalue .*; expected a positive semidefinite"),
        (dict(stabilizer="composite", R=np.zeros(9)),
         "^R has eigenvalues .*; expected a positive definite"),
        (dict(stabilizer="composite", R=np.ones((9, 9))),
         "^R has eigenvalues .*; expected a positive definite"),
        (dict(stabilizer="composite", Q=np.ones(17)), r"^Q has shape \(17, 17\)"),
        (dict(stabilizer="decoupled", Q_f=-np.ones(8)),
         "^Q_f has smallest eigenvalue .*; expected a positive semidefinite"),
        (dict(stabilizer="decoupled", R_f=np.zeros(4)),
         "^R_f has eigenvalues .*; expected a positive definite"),
        (dict(stabilizer="velocity", velocity_gain=-1.0), "velocity_gain"),
        (dict(stabilizer="bogus"), "stabilizer"),
    ],
)
def test_bad_controller_arguments_raise(robot, kwargs, match):
    with pytest.raises(ValueError, match=match):
        jf.paper_controller(robot, **kwargs)


def test_unknown_stabilizer_in_controller_raises():
    with pytest.raises(ValueError, match="stabilizer"):
        jf.PaperController(stabilizer="lqg", lambda_e=1.0, t_switch=5.0, Q=np.ones(18),
                           R=np.ones(9), Q_f=np.ones(8), R_f=np.ones(4), velocity_gain=1.0)


def test_switch_beyond_t_final_raises_before_integration(robot, maneuver, no_integration):
    ctrl = jf.paper_controller(robot, "decoupled", t_switch=12.0)
    with pytest.raises(ValueError, match="t_switch"):
        jf.simulate(robot, maneuver, ctrl, 10.0)


def test_gains_set_after_construction_are_checked_before_integration(
    robot, maneuver, no_integration
):
    ctrl = jf.paper_controller(robot, "composite")
    bad = eqx.tree_at(lambda c: c.R, ctrl, -jnp.eye(robot.m))
    with pytest.raises(ValueError, match="^R has eigenvalues .*; expected a positive definite"):
        jf.simulate(robot, maneuver, bad, 10.0)
    bad = eqx.tree_at(lambda c: c.lambda_e, ctrl, jnp.asarray(0.0))
    with pytest.raises(ValueError, match="lambda_e"):
        jf.simulate(robot, maneuver, bad, 10.0)
    bad = eqx.tree_at(lambda c: c.t_switch, ctrl, jnp.asarray(-0.5))
    with pytest.raises(ValueError, match="t_switch"):
        jf.simulate(robot, maneuver, bad, 10.0)


def test_target_of_wrong_size_raises(robot, maneuver, no_integration):
    with pytest.raises(ValueError, match="y_target"):
        jf.Maneuver(y0=np.zeros(5), y_target=np.zeros(4))
    short = jf.Maneuver(y0=np.zeros(4), y_target=np.zeros(4))
    ctrl = jf.paper_controller(robot, "decoupled")
    with pytest.raises(ValueError, match="y0"):
        jf.simulate(robot, short, ctrl, 10.0)
    with pytest.raises(ValueError, match="y_star"):
        jf.linearize(robot, np.zeros(4))
    with pytest.raises(ValueError, match="y_star"):
        jf.decoupled_model(robot, np.zeros(6))


def test_closed_loop_eigenvalues_target_of_wrong_size_raises(robot):
    ctrl = jf.paper_controller(robot, "composite")
    with pytest.raises(ValueError, match="y_star"):
        jf.closed_loop_eigenvalues(robot, ctrl, np.zeros(4))


@pytest.mark.parametrize("stabilizer", ["composite", "decoupled", "velocity"])
def test_each_law_returns_the_plant_acceleration_of_its_inputs(robot, maneuver, stabilizer):
    # A law returns (u, zdd) from its own solve (the inverse law reuses the columns it
    # solved for u; the LQR law solves one column). Check zdd against the public
    # forward dynamics M^-1 (E u - h - K q), which solves the plant its own way, and u
    # against control(), in both phases at a generic state.
    from jaxflex._plant import solve_plant

    ctrl = jf.paper_controller(robot, stabilizer)
    prepared = eqx.filter_jit(lambda c: c.prepare(robot, maneuver))(ctrl)
    rng = np.random.default_rng(3)
    z = jnp.asarray(np.r_[np.asarray(maneuver.y0) + 0.1 * rng.standard_normal(robot.p),
                          1e-2 * rng.standard_normal(robot.nq)])
    zd = jnp.asarray(0.3 * rng.standard_normal(robot.n))
    xs = jnp.asarray(1e-3 * rng.standard_normal(robot.p))

    @jax.jit
    def both(phase):
        plant = solve_plant(robot, z, zd)
        args = (phase, 6.0, z, zd, xs, robot, maneuver, prepared, plant)
        return ctrl.control_and_acceleration(*args), ctrl.control(*args)

    for phase in (0.0, 1.0):
        (u, zdd), u_alone = both(phase)
        np.testing.assert_allclose(u, u_alone, rtol=1e-12, atol=1e-12)
        expected = jf.forward_dynamics(robot, z, zd, u)
        np.testing.assert_allclose(zdd, expected, rtol=1e-9,
                                   atol=1e-10 * float(jnp.abs(expected).max()))
