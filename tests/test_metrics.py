"""Per-trajectory metrics (jaxflex.trajectory_metrics) on synthetic trajectories whose
metrics are known in closed form, and the checks of its arguments."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxflex as jf
from jaxflex._metrics import SETTLE_TIP, Metrics, trajectory_metrics


def _synthetic_trajectory(robot, status=jf.Status.OK, settle=True):
    T, p, n, m = 11, robot.p, robot.n, robot.m
    ts = jnp.linspace(0.0, 1.0, T)
    target = jnp.arange(p, dtype=float)
    decay = jnp.where(ts >= 0.6, 0.0, 1.0)[:, None] if settle else jnp.ones((T, 1))
    y = target + 0.01 * decay * jnp.ones(p)
    z = jnp.concatenate([y, 1e-4 * decay * jnp.arange(1.0, robot.nq + 1)], axis=1)
    zd = 0.01 * jnp.ones((T, n))
    u = jnp.tile(jnp.arange(m, dtype=float), (T, 1)) * (1.0 + ts[:, None])
    tips = z[:, robot.p:].reshape(T, robot.n_links, robot.n_modes) @ jnp.array([2.0, -2.0])
    traj = jf.Trajectory(
        ts=ts, z=z, zd=zd, xs=jnp.zeros((T, p)), u=u, y=y, y_ref=jnp.broadcast_to(target, y.shape),
        tip_deflection=tips, cost=jnp.zeros(()), status=jnp.asarray(int(status), jnp.int32),
        num_steps=jnp.asarray(10), num_rejected=jnp.asarray(0), t_switch=jnp.asarray(0.5),
    )
    return traj, jf.Maneuver.hold(target)


def test_metrics_of_a_synthetic_trajectory():
    robot = jf.Robot.paper()
    metrics = eqx.filter_jit(trajectory_metrics)  # one compile serves the three calls
    traj, man = _synthetic_trajectory(robot)
    met = metrics(robot, man, traj)
    assert isinstance(met, Metrics)
    np.testing.assert_allclose(met.max_tracking_error, 0.01, rtol=1e-12)
    np.testing.assert_allclose(met.final_error, 0.0, atol=1e-15)
    assert float(met.settling_time) == pytest.approx(0.6)  # first save time inside for good
    np.testing.assert_allclose(met.peak_tip_deflection, np.max(np.abs(traj.tip_deflection), 0))
    u2 = np.sum(np.asarray(traj.u) ** 2, axis=1)
    np.testing.assert_allclose(met.control_energy, np.trapezoid(u2, np.asarray(traj.ts)))
    np.testing.assert_allclose(met.peak_input, np.arange(robot.m) * 2.0)
    z, zd = traj.z[-1], traj.zd[-1]
    M = np.asarray(jf.mass_matrix(robot, z))
    qd = np.asarray(zd[robot.p:])
    expected = float(jf.energy(robot, z, zd)[1]) + 0.5 * qd @ M[robot.p:, robot.p:] @ qd
    assert float(met.residual_energy) == pytest.approx(expected, rel=1e-12)
    assert SETTLE_TIP == 1e-3

    never, _ = _synthetic_trajectory(robot, settle=False)
    assert np.isinf(metrics(robot, man, never).settling_time)
    failed, _ = _synthetic_trajectory(robot, status=jf.Status.NONFINITE)
    for leaf in jax.tree.leaves(metrics(robot, man, failed)):
        assert np.all(np.isnan(leaf))


def test_tip_settling_time_counts_the_tips_alone():
    """The tip settling time follows the tip deflections only; the settling time waits
    for the tips and the outputs both."""
    robot = jf.Robot.paper()
    metrics = eqx.filter_jit(trajectory_metrics)
    traj, man = _synthetic_trajectory(robot)  # outputs inside from 0.6 s, tips always
    assert float(metrics(robot, man, traj).tip_settling_time) == 0.0
    ringing = jnp.where(traj.ts[:, None] < 0.3, 5 * SETTLE_TIP, 0.0) * jnp.ones(robot.n_links)
    met = metrics(robot, man, eqx.tree_at(lambda t: t.tip_deflection, traj, ringing))
    assert float(met.tip_settling_time) == pytest.approx(0.3)
    assert float(met.settling_time) == pytest.approx(0.6)
    late = jnp.where(traj.ts[:, None] < 0.8, -2 * SETTLE_TIP, 0.0) * jnp.ones(robot.n_links)
    met = metrics(robot, man, eqx.tree_at(lambda t: t.tip_deflection, traj, late))
    assert float(met.tip_settling_time) == pytest.approx(0.8)
    assert float(met.settling_time) == pytest.approx(0.8)
    never = traj.tip_deflection.at[-1, 0].set(2 * SETTLE_TIP)
    met = metrics(robot, man, eqx.tree_at(lambda t: t.tip_deflection, traj, never))
    assert np.isinf(float(met.tip_settling_time)) and np.isinf(float(met.settling_time))


def test_trajectory_metrics_rejects_bad_input():
    robot = jf.Robot.paper()
    traj, maneuver = _synthetic_trajectory(robot)
    metrics = jf.trajectory_metrics(robot, maneuver, traj)  # the good call works
    assert np.all(np.isfinite(np.asarray(metrics.peak_tip_deflection)))
    batch = jax.tree.map(lambda x: jnp.stack([x, x]), traj)
    one_link = jf.Robot.paper(n_links=1)
    cases = [
        ((maneuver, maneuver, traj), r"^robot is a Maneuver; expected a jaxflex\.Robot"),
        ((robot, traj, traj), r"^maneuver is a Trajectory; expected a jaxflex\.Maneuver"),
        ((robot, maneuver, traj.z), r"^traj is an? \w*Array\w*; expected a jaxflex\.Trajectory"),
        ((robot, maneuver, batch), r"^traj\.ts has shape \(2, 11\); expected \(T,\).*vmap"),
        ((one_link, maneuver, traj), r"^traj\.z has shape \(11, 9\); expected \(11, 6\)"),
        ((robot, jf.Maneuver(np.zeros(4), np.zeros(4)), traj),
         r"^maneuver\.y0 has shape \(4,\); expected \(5,\)"),
    ]
    for args, match in cases:
        with pytest.raises(ValueError, match=match):
            jf.trajectory_metrics(*args)
