"""The simulation driver: switching edge cases, failure statuses, batching, bad input."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxflex as jf

T_FINAL = 2.0
N_SAVE = 11
EXACT_TRACKING = 1e-9  # m, rad: inverse control from zero initial error


@pytest.fixture(scope="module")
def setup():
    robot = jf.Robot.paper()
    maneuver = jf.Maneuver.paper()
    ctrl = jf.paper_controller(robot, "velocity", t_switch=1.0)
    return robot, maneuver, ctrl


def run(robot, maneuver, ctrl, **kw):
    return jf.simulate(robot, maneuver, ctrl, T_FINAL, n_save=N_SAVE, **kw)


@pytest.mark.parametrize("t_switch", [0.0, 1.0, T_FINAL])
def test_switch_anywhere_in_range(setup, t_switch):
    robot, maneuver, ctrl = setup
    ctrl = eqx.tree_at(lambda c: c.t_switch, ctrl, jnp.asarray(t_switch))
    traj = run(robot, maneuver, ctrl)
    assert int(traj.status) == jf.Status.OK
    assert float(traj.t_switch) == t_switch
    assert np.max(np.abs(traj.tracking_error)) < EXACT_TRACKING
    np.testing.assert_allclose(traj.ts, np.linspace(0, T_FINAL, N_SAVE))
    assert traj.z.shape == (N_SAVE, robot.n) and traj.u.shape == (N_SAVE, robot.m)


def test_batch_reports_a_bad_sample_and_keeps_the_others(setup):
    robot, maneuver, ctrl = setup
    one = jf.Maneuver(maneuver.y0, maneuver.y_target, maneuver.tau, jnp.zeros(robot.nq),
                      jnp.zeros(robot.n))
    batch = jax.tree.map(lambda x: jnp.stack([x, x, x]), one)
    batch = eqx.tree_at(lambda m: m.zd0, batch, batch.zd0.at[1, 5].set(jnp.nan))
    out = jf.simulate_batch(robot, batch, ctrl, T_FINAL, n_save=N_SAVE)
    single = run(robot, one, ctrl)
    assert list(np.asarray(out.status)) == [jf.Status.OK, jf.Status.NONFINITE, jf.Status.OK]
    assert "non-finite" in jf.status_message(out.status[1])
    assert int(out.num_steps[1]) == 0  # the bad sample did not hold up the batch
    assert np.all(np.isnan(out.z[1]))
    for k in (0, 2):
        np.testing.assert_allclose(out.z[k], single.z, rtol=0, atol=1e-12)


def test_step_limit_raises_alone(setup):
    robot, maneuver, ctrl = setup
    with pytest.raises(jf.SimulationError, match="max_steps"):
        run(robot, maneuver, ctrl, max_steps=5)
    traj = run(robot, maneuver, ctrl, max_steps=5, throw=False)
    assert int(traj.status) == jf.Status.MAX_STEPS


def test_open_loop_law_and_state_tuple():
    robot = jf.Robot.paper(n_links=1, n_modes=1)
    z0 = jnp.zeros(robot.n)
    zd0 = jnp.zeros(robot.n)

    def thrust(t, z, zd):
        # 1 N along the INERTIAL x axis, expressed in platform axes: Rot(-th_0) (1, 0).
        fx, fy = jnp.cos(z[2]), -jnp.sin(z[2])
        return jnp.concatenate([jnp.stack([fx, fy]), jnp.zeros(robot.m - 2)])

    traj = jf.simulate(robot, (z0, zd0), thrust, 1.0, n_save=5, rtol=1e-10, atol=1e-12)
    total = float(robot.platform_mass + robot.link_mass.sum() + robot.payload_mass)
    com = np.array([jf.center_of_mass(robot, z) for z in traj.z])
    # A constant 1 N inertial force from rest: the system's centre of mass moves as
    # x = t^2 / (2 m_total), y = const, whatever the arm does.
    np.testing.assert_allclose(com[:, 0] - com[0, 0], np.asarray(traj.ts) ** 2 / (2 * total),
                               rtol=1e-8, atol=1e-12)
    np.testing.assert_allclose(com[:, 1], com[0, 1], atol=1e-10)
    with pytest.raises(ValueError, match="input law returned shape"):
        jf.simulate(robot, (z0, zd0), lambda t, z, zd: jnp.zeros(3), 1.0)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(t_final=0.0), "t_final"),
        (dict(n_save=1), "n_save"),
        (dict(ts=[0.0, 3.0]), "ts must be"),
        (dict(rtol=-1.0), "rtol"),
        (dict(max_steps=0), "max_steps"),
        (dict(dt=-0.1), "dt"),
    ],
)
def test_bad_driver_arguments(setup, kwargs, match):
    robot, maneuver, ctrl = setup
    args = dict(t_final=T_FINAL)
    args.update(kwargs)
    t_final = args.pop("t_final")
    with pytest.raises(ValueError, match=match):
        jf.simulate(robot, maneuver, ctrl, t_final, **args)


def test_maneuver_of_the_wrong_size(setup):
    robot, _, ctrl = setup
    wrong = jf.Maneuver(np.zeros(4), np.zeros(4))
    with pytest.raises(ValueError, match="maneuver.y0"):
        jf.simulate(robot, wrong, ctrl, T_FINAL)
    with pytest.raises(ValueError, match="z0"):
        jf.simulate(robot, (np.zeros(3), np.zeros(3)), ctrl, T_FINAL)


def test_import_sets_the_xla_settings_unless_told_otherwise():
    """``import jaxflex`` adds its XLA:CPU flag and picks the forward programs' compiler
    options for a jaxlib it knows them in; a user's own setting of a flag wins, and
    JAXFLEX_XLA_FLAGS=0 leaves everything at XLA's defaults."""
    import os
    import subprocess
    import sys

    from jaxflex import _xla

    probe = ("import os, jaxflex; from jaxflex import _xla; "
             "print(os.environ.get('XLA_FLAGS', '<unset>'), '|', _xla.FORWARD_COMPILER_OPTIONS)")

    def after_import(**env):
        base = {k: v for k, v in os.environ.items()
                if k not in ("XLA_FLAGS", "JAXFLEX_XLA_FLAGS")}
        out = subprocess.run([sys.executable, "-c", probe], env={**base, **env},
                             capture_output=True, text=True, check=True)
        flags, options = out.stdout.strip().splitlines()[-1].split(" | ")
        return flags.split(), options

    # The classic code generator was verified on jaxlib 0.10 only; elsewhere it is off.
    classic = ("{'xla_cpu_use_fusion_emitters': False}"
               if (0, 10) <= _xla.jaxlib_version() < (0, 11) else "None")
    scheduler = "--xla_cpu_enable_concurrency_optimized_scheduler=false"
    assert after_import() == ([scheduler], classic)
    mine = "--xla_cpu_use_fusion_emitters=true"
    assert after_import(XLA_FLAGS=mine) == ([mine, scheduler], "None")
    assert after_import(XLA_FLAGS="--xla_cpu_enable_concurrency_optimized_scheduler=true") == (
        ["--xla_cpu_enable_concurrency_optimized_scheduler=true"], classic)
    assert after_import(JAXFLEX_XLA_FLAGS="0") == (["<unset>"], "None")
