"""jaxflex._solvers.StiffSwitch and the per-phase solver choice of jaxflex.simulate.

The solver is checked on a small stiff system with a known solution (a damped fast
pair, a slow mode and a forcing term): accuracy, step counts against Tsit5, ``vmap``
and ``grad`` against central finite differences. The paper robot's figures (steps
per phase, tip deflections against a Dopri8 reference) are benchmarks/README.md's.
"""

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxflex as jf
from jaxflex._simulate import phase_solvers
from jaxflex._solvers import StiffSwitch, _dominant_eigenvalue, stability_boundary

FAST = jnp.array([[-200.0, 480.0], [-480.0, -200.0]])


def _field(t, y, damping):
    fast, slow = y
    return (FAST @ fast + jnp.array([jnp.cos(t), 0.0]),
            jnp.array([slow[1], -4.0 * slow[0] - damping * slow[1] + 0.1 * jnp.sin(slow[0])]))


def _solve(solver, damping, t1=5.0):
    y0 = (jnp.array([1.0, 0.0]), jnp.array([1.0, 0.0]))
    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(_field), solver, 0.0, t1, 1e-4, y0, args=damping,
        saveat=diffrax.SaveAt(ts=jnp.linspace(0.0, t1, 11)),
        stepsize_controller=diffrax.PIDController(rtol=1e-8, atol=1e-10), max_steps=100_000,
    )
    return sol.ys, sol.stats["num_steps"]


def test_stiff_switch_is_accurate_in_far_fewer_steps_than_tsit5():
    ref, _ = _solve(diffrax.Dopri8(), 0.5)
    ys, steps = _solve(StiffSwitch(), 0.5)
    _, tsit5_steps = _solve(diffrax.Tsit5(), 0.5)
    for a, b in zip(ys, ref):
        np.testing.assert_allclose(a, b, atol=5e-7)  # the cubic dense output at rtol 1e-8
    assert int(steps) < 0.6 * int(tsit5_steps)


def test_stiff_switch_under_vmap_and_grad_matches_finite_differences():
    def loss(damping):
        ys, _ = _solve(StiffSwitch(), damping, t1=3.0)
        return jnp.sum(ys[1][-1] ** 2) + jnp.sum(ys[0][-1])

    dampings = jnp.array([0.3, 0.7])
    grads = jax.vmap(jax.grad(loss))(dampings)
    eps = 1e-5
    for d, g in zip(dampings, grads):
        fd = (loss(d + eps) - loss(d - eps)) / (2 * eps)
        np.testing.assert_allclose(g, fd, rtol=1e-4)
    values = jax.vmap(loss)(dampings)
    np.testing.assert_allclose(values, [loss(d) for d in dampings], rtol=1e-12)


def test_dominant_eigenvalue_and_the_stability_boundary():
    lam = _dominant_eigenvalue(FAST)
    assert abs(abs(complex(lam)) - abs(-200 + 480j)) < 1e-6
    # Tsit5's stability interval on the negative real axis is about [-3.5, 0].
    (radius,) = stability_boundary(diffrax.Tsit5.tableau, [np.pi])
    assert 3.0 < radius < 4.0


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(explicit="euler"), "explicit = 'euler'"),
        (dict(implicit="radau"), "implicit = 'radau'"),
        (dict(chord_iterations=1), "chord_iterations = 1"),
        (dict(safety=1.5), "safety = 1.5"),
        (dict(contraction=1.0), "contraction = 1.0"),
    ],
)
def test_stiff_switch_rejects_bad_settings(kwargs, match):
    with pytest.raises(ValueError, match=match):
        StiffSwitch(**kwargs)


def test_phase_solvers_default_and_override():
    robot = jf.Robot.paper()
    composite = jf.paper_controller(robot, "composite")
    decoupled = jf.paper_controller(robot, "decoupled")
    assert [type(s) for s in phase_solvers(composite)] == [diffrax.Tsit5]  # the default
    solvers = phase_solvers(composite, "per_phase")
    assert isinstance(solvers[0], diffrax.Tsit5) and isinstance(solvers[1], StiffSwitch)
    assert [type(s) for s in phase_solvers(decoupled, "per_phase")] == [diffrax.Tsit5]
    assert [type(s) for s in phase_solvers(jf.paper_controller(robot, "none"),
                                           "per_phase")] == [diffrax.Tsit5]
    pair = (diffrax.Dopri5(), diffrax.Kvaerno5())
    assert phase_solvers(composite, pair) == pair
    assert phase_solvers(composite, diffrax.Dopri5()) == (diffrax.Dopri5(),)
    with pytest.raises(ValueError, match="solver\\[1\\] = 'tsit5'"):
        phase_solvers(composite, (diffrax.Tsit5(), "tsit5"))
    with pytest.raises(ValueError, match="expected a diffrax solver or a pair"):
        phase_solvers(composite, (diffrax.Tsit5(),))
    with pytest.raises(ValueError, match="solver = 3"):
        phase_solvers(composite, 3)
    with pytest.raises(ValueError, match="solver = 'stiff'"):
        phase_solvers(composite, "stiff")


def _solve_to_end(t0, t1, damping):
    y0 = (jnp.array([1.0, 0.0]), jnp.array([1.0, 0.0]))
    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(_field), StiffSwitch(), t0, t1, 1e-4, y0, args=damping,
        saveat=diffrax.SaveAt(t1=True),
        stepsize_controller=diffrax.PIDController(rtol=1e-8, atol=1e-10), max_steps=10_000,
    )
    return jnp.sum(sol.ys[1][-1] ** 2) + jnp.sum(sol.ys[0][-1]), sol.stats["num_steps"]


@pytest.mark.slow
def test_stiff_switch_gradient_of_a_batch_whose_samples_end_apart_is_finite():
    """Under vmap the sample that reaches its end first keeps stepping with zero steps
    while the other takes implicit ones; the gradient with respect to the start time
    (as the switching time moves the stabilizer phase's start) and to each sample's
    parameter is finite and matches central differences."""
    t1 = jnp.array([1.0, 3.0])

    @jax.jit
    def total(t0, dampings):
        values, steps = jax.vmap(_solve_to_end, in_axes=(None, 0, 0))(t0, t1, dampings)
        return jnp.sum(values), steps

    t0, dampings = 0.0, jnp.array([0.3, 0.7])
    (_, steps), grads = jax.jit(jax.value_and_grad(total, argnums=(0, 1), has_aux=True))(
        t0, dampings)
    assert steps[0] < steps[1]
    assert np.isfinite(float(grads[0])) and np.all(np.isfinite(grads[1]))
    eps = 1e-5
    fd_t0 = (total(t0 + eps, dampings)[0] - total(t0 - eps, dampings)[0]) / (2 * eps)
    np.testing.assert_allclose(grads[0], fd_t0, rtol=1e-4)
    for i in range(2):
        step = jnp.zeros(2).at[i].set(eps)
        fd = (total(t0, dampings + step)[0] - total(t0, dampings - step)[0]) / (2 * eps)
        np.testing.assert_allclose(grads[1][i], fd, rtol=1e-4)


@pytest.mark.slow
def test_per_phase_steps_of_a_sample_do_not_depend_on_its_batch():
    """The same maneuvers simulated (composite, solver="per_phase") in two batches of
    different composition, with the compiler options of monte_carlo's chunk program:
    bitwise the same trajectories and step counts."""
    from jaxflex._montecarlo import _CHUNK_COMPILER_OPTIONS

    robot = jf.Robot.paper()
    nominal = jf.Maneuver.paper()
    controller = jf.paper_controller(robot, "composite", t_switch=0.25)
    prepared = jf.Prepared(controller, controller.prepare(robot, nominal))
    rng = np.random.default_rng(3)
    y0 = np.asarray(nominal.y0) + rng.uniform(-1, 1, (12, nominal.y0.shape[0])) * [
        0.5, 0.5, 0.1, 0.1, 0.1]

    @jax.jit
    def simulate_all(y0s):
        def one(y0):
            maneuver = eqx.tree_at(lambda m: m.y0, nominal, y0)
            traj = jf.simulate(robot, maneuver, prepared, 0.5, n_save=11, solver="per_phase",
                               rtol=1e-6, atol=1e-9, max_steps=1000, throw=False)
            return traj.z, traj.phase_steps, traj.status

        return jax.vmap(one)(y0s)

    program = simulate_all.lower(jnp.asarray(y0[:8])).compile(
        compiler_options=_CHUNK_COMPILER_OPTIONS)
    first = program(jnp.asarray(y0[:8]))
    # Samples 3, 2, 1, 0 (reversed) beside four others.
    second = program(jnp.asarray(np.concatenate([y0[3::-1], y0[8:]])))
    assert np.all(np.asarray(first[2]) == 0) and np.all(np.asarray(second[2]) == 0)
    for a, b in zip(first, second):
        assert np.array_equal(np.asarray(a)[:4], np.asarray(b)[3::-1])
