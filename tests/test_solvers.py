"""jaxflex._solvers.StiffSwitch and the per-phase solver choice of jaxflex.simulate.

The solver is checked on a small stiff system with a known solution (a damped fast
pair, a slow mode and a forcing term): accuracy, step counts against Tsit5, ``vmap``
and ``grad`` against central finite differences. The paper robot's figures (steps
per phase, tip deflections against a Dopri8 reference) are benchmarks/README.md's.
"""

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxflex as jf
from jaxflex._simulate import phase_solvers
from jaxflex._solvers import StiffSwitch, _dominant_eigenvalue, stability_boundary

FAST = jnp.array([[-200.0, 480.0], [-480.0, -200.0]])


def _field(t, y, args):
    """The test system; ``args = (stiffness, damping)``, the fast pair scaled by the
    stiffness (at 1e-2, eigenvalues -2 +- 4.8j: explicit steps are never
    stability-bound)."""
    stiffness, damping = args
    fast, slow = y
    return (stiffness * (FAST @ fast) + jnp.array([jnp.cos(t), 0.0]),
            jnp.array([slow[1], -4.0 * slow[0] - damping * slow[1] + 0.1 * jnp.sin(slow[0])]))


def _solve(solver, damping, t1=5.0, stiffness=1.0):
    y0 = (jnp.array([1.0, 0.0]), jnp.array([1.0, 0.0]))
    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(_field), solver, 0.0, t1, 1e-4, y0, args=(stiffness, damping),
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
    for default in (None, "per_phase"):  # the automatic choice, under either name
        solvers = phase_solvers(composite, default)
        assert isinstance(solvers[0], diffrax.Tsit5) and isinstance(solvers[1], StiffSwitch)
        assert [type(s) for s in phase_solvers(decoupled, default)] == [diffrax.Tsit5]
        assert [type(s) for s in phase_solvers(jf.paper_controller(robot, "none"),
                                               default)] == [diffrax.Tsit5]
    assert [type(s) for s in phase_solvers(composite, diffrax.Tsit5())] == [diffrax.Tsit5]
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
        diffrax.ODETerm(_field), StiffSwitch(), t0, t1, 1e-4, y0, args=(1.0, damping),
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


def test_a_sample_s_steps_do_not_depend_on_its_batch():
    """StiffSwitch chooses explicit or implicit steps per sample: under ``vmap`` (with
    the compiler options of monte_carlo's chunk program) a non-stiff sample gives the
    same bits beside stiff samples as beside non-stiff ones only, and a stiff one the
    same beside non-stiff samples as beside stiff ones only. A choice made for the whole
    batch (implicit where any sample needs it, or only where all do) changes them."""
    from jaxflex._montecarlo import _CHUNK_COMPILER_OPTIONS

    solve = jax.jit(jax.vmap(lambda s, c: _solve(StiffSwitch(), c, 3.0, s)))
    stiff, mild = 1.0, 1e-2
    dampings = jnp.linspace(0.2, 0.9, 8)
    program = solve.lower(jnp.ones(8), dampings).compile(
        compiler_options=_CHUNK_COMPILER_OPTIONS)

    def run(scales, order):
        ys, steps = program(jnp.asarray(scales), dampings[np.asarray(order)])
        return jax.tree.map(np.asarray, ys), np.asarray(steps)

    order = [0, 1, 2, 3, 4, 5, 6, 7]
    mixed = run([mild, stiff] * 4, order)  # samples 0, 2 mild; 1, 3 stiff
    all_mild = run([mild] * 8, [2, 3, 0, 1, 4, 5, 6, 7])  # samples 0 and 2 at 2 and 0
    all_stiff = run([stiff] * 8, [3, 2, 1, 0, 4, 5, 6, 7])  # samples 1 and 3 at 2 and 0
    # The two kinds take different paths: the stiff samples take implicit steps, fewer
    # than Tsit5's stability-bound ones (547 against 842); the mild ones, as many.
    tsit5 = np.asarray(jax.jit(jax.vmap(lambda s, c: _solve(diffrax.Tsit5(), c, 3.0, s)[1]))(
        jnp.asarray([mild, stiff] * 4), dampings))
    assert np.all(mixed[1][1::2] < 0.75 * tsit5[1::2]), (mixed[1], tsit5)
    assert np.all(np.abs(mixed[1][0::2] - tsit5[0::2]) <= 0.1 * tsit5[0::2]), (mixed[1], tsit5)
    for i, j in ((0, 2), (2, 0)):  # mild sample i of the mixed batch sits at j
        assert mixed[1][i] == all_mild[1][j]
        for a, b in zip(mixed[0], all_mild[0]):
            assert np.array_equal(a[i], b[j])
    for i, j in ((1, 2), (3, 0)):  # stiff sample i sits at j
        assert mixed[1][i] == all_stiff[1][j]
        for a, b in zip(mixed[0], all_stiff[0]):
            assert np.array_equal(a[i], b[j])
