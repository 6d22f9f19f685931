"""The simulation driver: the switch, the fixed step, failure statuses, batching, bad input.

Compile budget: the velocity design on the paper robot over 2 s, adaptive (every
switching time: ``t_s`` is a leaf) and fixed-step, plus the batch and open-loop runs.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxflex as jf

T_FINAL = 2.0
N_SAVE = 11
EXACT_TRACKING = 1e-9  # m, rad: inverse control from zero initial error


# The fixed step: 1 ms is accurate (benchmarks/README.md, solver accuracy: 4.9e-10 m in
# the tips over the 20 s maneuver); a step that lands on the switch at 1 s and on T_FINAL.
DT = 1e-3
# Fixed step against adaptive (rtol 1e-7, atol 1e-9) over 2 s: the adaptive run's own
# error, measured 1.4e-9 in z and 1.7e-7 in zd against a tight solution (rtol 1e-11),
# which the 1 ms step matches to 2e-11; six times that.
TOL_FIXED_Z, TOL_FIXED_ZD = 1e-8, 1e-6
# Two runs with the same law up to t_s but different step sequences (one phase ends at
# t_s, the other steps across it): apart by their integration errors, measured 1.6e-11.
TOL_SAME_LAW = 1e-9


@pytest.fixture(scope="module")
def setup():
    robot = jf.Robot.paper()
    maneuver = jf.Maneuver.paper()
    ctrl = jf.paper_controller(robot, "velocity", t_switch=1.0)
    return robot, maneuver, ctrl


def run(robot, maneuver, ctrl, **kw):
    return jf.simulate(robot, maneuver, ctrl, T_FINAL, n_save=N_SAVE, **kw)


@pytest.fixture(scope="module")
def switched(setup):
    """Runs of the velocity design switched at ``t_s`` (one compile: t_s is a leaf)."""
    robot, maneuver, ctrl = setup
    cache = {}

    def get(t_switch):
        if t_switch not in cache:
            c = eqx.tree_at(lambda c: c.t_switch, ctrl, jnp.asarray(t_switch))
            cache[t_switch] = jax.tree.map(np.asarray, run(robot, maneuver, c))
        return cache[t_switch]

    return get


@pytest.mark.slow
@pytest.mark.parametrize("t_switch", [0.0, 1.0, T_FINAL])
def test_switch_anywhere_in_range(setup, switched, t_switch):
    robot = setup[0]
    traj = switched(t_switch)
    assert int(traj.status) == jf.Status.OK
    assert float(traj.t_switch) == t_switch
    assert np.max(np.abs(traj.tracking_error)) < EXACT_TRACKING
    np.testing.assert_allclose(traj.ts, np.linspace(0, T_FINAL, N_SAVE))
    assert traj.z.shape == (N_SAVE, robot.n) and traj.u.shape == (N_SAVE, robot.m)
    # The link actuators are off before t_s and act after it (velocity feedback
    # -E22^T q' is non-zero as soon as the links move). At t_s itself either phase.
    u_f = np.abs(traj.u[:, robot.p:]).max(axis=1)
    assert np.all(u_f[traj.ts < t_switch - 1e-9] == 0.0)
    assert np.all(u_f[traj.ts > t_switch + 1e-9] > 1e-6)
    # Another switching time gives the same run up to the earlier switch, and a
    # different one after it.
    other = switched(1.0 if t_switch != 1.0 else T_FINAL)
    first = min(t_switch, float(other.t_switch))
    same = traj.ts <= first + 1e-9
    np.testing.assert_allclose(traj.z[same], other.z[same], rtol=0, atol=TOL_SAME_LAW)
    gap = np.abs(traj.z[~same] - other.z[~same]).max(axis=1)
    assert np.all(gap > 1e3 * TOL_SAME_LAW), gap  # measured 1.7e-4 m or more


@pytest.mark.slow
def test_fixed_step_matches_the_adaptive_solution(setup, switched):
    robot, maneuver, ctrl = setup
    adaptive = switched(1.0)
    fixed = jax.tree.map(np.asarray, run(robot, maneuver, ctrl, dt=DT))
    assert int(fixed.status) == jf.Status.OK
    # Exactly T_FINAL / DT steps, none rejected: the constant step really ran.
    assert int(fixed.num_steps) == round(T_FINAL / DT) and int(fixed.num_rejected) == 0
    assert int(adaptive.num_steps) != int(fixed.num_steps)
    np.testing.assert_allclose(fixed.ts, adaptive.ts, rtol=0, atol=0)
    np.testing.assert_allclose(fixed.z, adaptive.z, rtol=0, atol=TOL_FIXED_Z)
    np.testing.assert_allclose(fixed.zd, adaptive.zd, rtol=0, atol=TOL_FIXED_ZD)
    np.testing.assert_allclose(fixed.u, adaptive.u, rtol=0,
                               atol=1e-5 * np.abs(adaptive.u).max())


@pytest.mark.slow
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


@pytest.mark.slow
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


def test_status_message_of_every_status():
    for status in jf.Status:
        text = jf.status_message(status)
        assert text and text == jf.status_message(np.int32(status)) == jf.status_message(
            jnp.asarray(int(status)))
    assert jf.status_message(0) == "ok"
    assert len({jf.status_message(s) for s in jf.Status}) == len(jf.Status)


@pytest.mark.parametrize("bad", [99, -1, 2.5, float("nan"), "ok", True, np.arange(2)])
def test_status_message_rejects_an_unknown_code(bad):
    with pytest.raises(ValueError, match=r"^code = .*; expected .*Status code, one of \[0, 1"):
        jf.status_message(bad)


@pytest.mark.slow
def test_import_sets_the_xla_settings_unless_told_otherwise():
    """``jaxflex.configure()`` adds jaxflex's XLA:CPU flag, and ``import jaxflex`` picks the
    forward programs' compiler options for a jaxlib it knows them in; a user's own
    setting of a flag wins, and JAXFLEX_XLA_FLAGS=0 leaves everything at XLA's
    defaults."""
    import os
    import subprocess
    import sys

    from jaxflex import _xla

    probe = ("import os, jaxflex; jaxflex.configure(); from jaxflex import _xla; "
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


def test_simulate_batch_defaults_are_simulates():
    """simulate_batch takes every keyword of simulate (but ``throw``) with the same
    default, so a changed default cannot diverge between them."""
    import inspect

    one = inspect.signature(jf.simulate).parameters
    batch = inspect.signature(jf.simulate_batch).parameters
    keywords = [k for k, p in one.items() if p.kind is p.KEYWORD_ONLY and k != "throw"]
    assert keywords, "simulate has no keyword-only arguments"
    for k in keywords:
        assert k in batch, k
        assert batch[k].default is one[k].default or batch[k].default == one[k].default, k
