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
