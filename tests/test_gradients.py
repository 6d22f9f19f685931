"""Gradients against central finite differences: the LQR, and the closed-loop loss.

1. ``jaxflex.lqr`` (implicit differentiation of the CARE): the gradient of a scalar of
   ``K`` and ``S`` with respect to ``A``, ``B``, ``diag Q`` and ``diag R``, for the paper's
   composite and decoupled LQR problems (paper robot, paper target).
2. The tuner's closed-loop loss (``tuning.batch_loss``: simulation, running cost
   integrated in the ODE, two phases joined at ``t_s``): the gradient with respect to
   each parameter group (``lambda_e``, ``t_s``, ``diag Q``, ``diag R`` for the composite
   stabilizer; ``diag Q_f``, ``diag R_f`` and ``t_s`` for the decoupled one; ``lambda``
   and ``t_s`` for velocity feedback), as a directional derivative along a random
   direction per group.

Cost: each closed-loop configuration compiles once (its value-and-gradient function,
also used for the finite differences), so the problem is small: one link with one
mode, a 5 s horizon, tight tolerances (rtol 1e-10). The composite configuration is the
one tests/test_tuning.py tunes, so its compiled gradient is shared.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxflex as jf
import tuning as tn

# ----------------------------------------------------------------------------- tolerances
RTOL_LQR_FD = 1e-6  # LQR gradient vs central differences
RTOL_LOSS_FD = 1e-4  # closed-loop loss gradient vs central differences
# Entrywise relative FD steps of the LQR inputs. The paper's composite problem is stiff
# (entries of A up to 1.5e6, six zero eigenvalues, cond S ~ 2e7): K and S are strongly
# nonlinear in A, and the fourth-order central stencil is needed for 1e-6 with a step
# large enough to stay above the solver's rounding (~1e-11 relative).
H_LQR = {"A": 1e-6, "B": 1e-5, "Q": 1e-3, "R": 1e-3}
# FD steps per parameter group, in the unconstrained coordinates (log-gains, logit t_s).
H_LOSS = {"log_lambda_e": 1e-4, "switch_logit": 1e-4, "log_q": 1e-4, "log_r": 1e-4,
          "log_qf": 1e-4, "log_rf": 1e-4, "log_velocity_gain": 1e-4}

# ----------------------------------------------------------------------------- the problem
# tests/test_tuning.py imports these: the same sizes and options share one compile.
DEG = np.pi / 180
T_FINAL, T_SWITCH, T_BOUNDS = 5.0, 2.5, (0.5, 4.5)
OPTIONS = tn.SimOptions(t_final=T_FINAL, n_save=6, rtol=1e-10, atol=1e-12)
BATCH_COMPOSITE = 2  # nominal + one perturbed sample


def tiny_problem():
    """One link, one mode, two link actuators; a short maneuver with an initial velocity
    error (so that ``lambda_e`` matters). The paper design's peaks on it are about
    (8, 13, 4.6, 1.9) N, N m for the rigid inputs (inverse phase) and 0.04-0.05 N m for
    the link actuators (after the switch): the limits clear the former and clip the
    latter, so that the limit penalty depends on the stabilizer's gains."""
    robot = jf.Robot.paper(n_links=1, n_modes=1)
    maneuver = jf.Maneuver(
        np.array([0.5, -0.5, 60 * DEG, 45 * DEG]), np.array([0.0, 0.0, 90 * DEG, 90 * DEG]),
        tau=2.0, zd0=np.array([0.05, -0.05, 0.02, 0.03, 0.0]),
    )
    # The smooth (softplus) limit penalty: the default squared hinge is only C¹, and a
    # central difference across its kink errs by O(h) (~1e-3 relative here).
    # The tip term's weight makes it of the size of the elastic term here.
    weights = tn.LossWeights(u_limit=np.array([12.0, 18.0, 7.0, 3.0, 0.04, 0.04]),
                             limit_softness=0.05, tip=100.0)
    return robot, maneuver, weights


# The perturbation model of the batches: jaxflex.Scatter's defaults, with the start and
# the target scattered by a tenth of their default half-widths (the tiny maneuver moves
# 0.5 m in 2 s).
SCATTER = jf.Scatter(y0_position=0.05, y0_angle=0.01, target_position=0.05,
                     target_angle=0.01)


def make_batch(robot, maneuver, size, seed=0):
    """The batch of the gradient checks: sample 0 nominal, the others perturbed."""
    return tn.draw_batch(robot, maneuver, size, seed=seed, scatter=SCATTER)


# ----------------------------------------------------------------------------- LQR
def _directions(tree, seed):
    rng = np.random.default_rng(seed)
    return [rng.standard_normal(np.shape(x)) for x in tree]


@pytest.fixture(scope="module", params=["composite", "decoupled"])
def lqr_problem(request):
    robot = jf.Robot.paper()
    y_star = jf.Maneuver.paper().y_target
    if request.param == "composite":
        A, B = jf.linearize(robot, y_star)
        q, r = jf.paper_composite_weights(robot)
    else:
        _, _, A, B = jf.decoupled_model(robot, y_star)
        q, r = jf.paper_decoupled_weights(robot)
    args = [np.asarray(A), np.asarray(B), np.asarray(q, float), np.asarray(r, float)]
    rng = np.random.default_rng(7)
    WK = rng.standard_normal((B.shape[1], A.shape[0]))
    WS = rng.standard_normal(A.shape)

    def f(A, B, q, r):
        K, S, _ = jf.lqr(A, B, jnp.diag(q), jnp.diag(r), eigenvalues=False)
        return jnp.sum(WK * K) + jnp.sum(WS * S) / jnp.linalg.norm(S)

    # One compiled function for the value (finite differences) and the gradient.
    return jax.jit(jax.value_and_grad(f, argnums=(0, 1, 2, 3))), args


@pytest.mark.parametrize("which", ["A", "B", "Q", "R"])
def test_lqr_gradient_matches_finite_differences(lqr_problem, which):
    value_and_grad, args = lqr_problem
    i = "ABQR".index(which)
    x = args[i]
    # An entrywise relative step: the structure of A and B (zero blocks, the identity)
    # is kept, and every entry moves by a fraction h of itself.
    d = _directions([x], seed=i)[0] * x
    g = np.asarray(value_and_grad(*args)[1][i])
    analytic = float(np.sum(g * d))

    def at(s):
        a = list(args)
        a[i] = x + s * d
        return float(value_and_grad(*a)[0])

    h = H_LQR[which]
    fd = (8 * (at(h) - at(-h)) - (at(2 * h) - at(-2 * h))) / (12 * h)  # O(h^4) central
    assert abs(analytic - fd) <= RTOL_LQR_FD * abs(fd), (which, analytic, fd)


# ----------------------------------------------------------------------------- closed loop
# Groups checked per stabilizer (lambda_e once, with the composite one). The switching
# time t_s with each design: its gradient goes through the join of the two phases,
# where each design changes the law differently (all inputs; the link inputs only).
CHECKS = [
    ("composite", "log_lambda_e"),
    ("composite", "switch_logit"),
    ("composite", "log_q"),
    ("composite", "log_r"),
    ("decoupled", "log_qf"),
    ("decoupled", "log_rf"),
    ("decoupled", "switch_logit"),
    ("velocity", "log_velocity_gain"),
    ("velocity", "switch_logit"),
]


@pytest.fixture(scope="module")
def closed_loop():
    """Per stabilizer (lazily): params, batch, loss(params) and the gradient at params."""
    robot, maneuver, weights = tiny_problem()
    cache = {}

    def get(stabilizer):
        if stabilizer not in cache:
            params = tn.TunableParams.paper(robot, stabilizer, T_SWITCH, T_BOUNDS)
            size = BATCH_COMPOSITE if stabilizer == "composite" else 1
            batch = make_batch(robot, maneuver, size)

            def value_and_grad(p):
                (loss, aux), (g, _) = tn.batch_value_and_grad((p, weights), batch, OPTIONS)
                return loss, aux, g

            loss, aux, g = value_and_grad(params)
            assert np.all(np.asarray(aux["status"]) == 0)
            cache[stabilizer] = (params, value_and_grad, float(loss), g)
        return cache[stabilizer]

    return get


def _directional_derivatives(params, group, grad, loss):
    """``(analytic, central difference)`` of ``loss`` along a fixed unit direction of
    ``group``, the analytic one from ``grad``."""
    x = getattr(params, group)
    d = np.asarray(_directions([x], seed=len(group))[0])
    d = d / np.linalg.norm(d) if d.ndim else np.asarray(1.0)
    analytic = float(np.sum(np.asarray(getattr(grad, group)) * d))
    h = H_LOSS[group]

    def at(s):
        return loss(eqx.tree_at(lambda p: getattr(p, group), params, jnp.asarray(x + s * d)))

    return analytic, (at(h) - at(-h)) / (2 * h)


@pytest.mark.slow
@pytest.mark.parametrize("stabilizer, group", CHECKS)
def test_loss_gradient_matches_finite_differences(closed_loop, stabilizer, group):
    params, value_and_grad, loss0, g = closed_loop(stabilizer)
    analytic, fd = _directional_derivatives(params, group, g,
                                            lambda p: float(value_and_grad(p)[0]))
    assert np.isfinite(loss0) and loss0 > 0
    assert abs(analytic) > 1e-8 * loss0, "the loss must depend on this group"
    assert abs(analytic - fd) <= RTOL_LOSS_FD * abs(fd), (stabilizer, group, analytic, fd)


@pytest.mark.slow
@pytest.mark.parametrize("group", ["log_q", "switch_logit"])
def test_tip_term_gradient_matches_finite_differences(closed_loop, group):
    """The time-weighted tip deflection alone (every other weight 0; the same weights'
    structure, so the compiled gradient of the composite checks is reused): its
    gradient against central differences, in the gains and in the switching time."""
    robot, maneuver, weights = tiny_problem()
    weights = weights.replace(tracking=0.0, elastic=0.0, effort=0.0, limit=0.0,
                              terminal=0.0, tip=1.0)
    params = closed_loop("composite")[0]
    batch = make_batch(robot, maneuver, BATCH_COMPOSITE)

    def value_and_grad(p):
        (loss, _), (g, _) = tn.batch_value_and_grad((p, weights), batch, OPTIONS)
        return float(loss), g

    loss0, g = value_and_grad(params)
    analytic, fd = _directional_derivatives(params, group, g,
                                            lambda p: value_and_grad(p)[0])
    assert loss0 > 0 and abs(analytic) > 1e-6 * loss0, "the term must depend on this group"
    assert abs(analytic - fd) <= RTOL_LOSS_FD * abs(fd), (group, analytic, fd)


@pytest.mark.slow
def test_terms_from_the_weight_gradient_sum_to_the_loss(closed_loop):
    """The breakdown read off ``d loss / d weights`` adds up to the loss."""
    robot, maneuver, weights = tiny_problem()
    params = closed_loop("composite")[0]
    batch = make_batch(robot, maneuver, BATCH_COMPOSITE)
    (loss, _), (_, gw) = tn.batch_value_and_grad((params, weights), batch, OPTIONS)
    terms = tn.terms_from_weight_gradient(weights, gw)
    assert all(float(v) > 0 for v in terms.values()), terms
    np.testing.assert_allclose(sum(float(v) for v in terms.values()), float(loss), rtol=1e-12)


@pytest.mark.slow
def test_batch_loss_is_the_mean_of_self_contained_single_losses(closed_loop):
    """A batch solves its LQR gains one sample at a time and passes them in
    (``jaxflex.Prepared``); each sample alone, solving its own gains inside
    ``closed_loop_loss``, gives the same loss, and the batch loss is their mean."""
    robot, maneuver, weights = tiny_problem()
    params, _, loss0, _ = closed_loop("composite")
    batch = make_batch(robot, maneuver, BATCH_COMPOSITE)

    @jax.jit
    def single(p, sample):
        return tn.closed_loop_loss(p, sample.robot, sample.maneuver, weights, "composite",
                                   OPTIONS)[0]

    losses = [float(single(params, jax.tree.map(lambda x, i=i: x[i], batch)))
              for i in range(BATCH_COMPOSITE)]
    assert losses[0] != losses[1]  # the perturbed sample is a different problem
    np.testing.assert_allclose(np.mean(losses), loss0, rtol=1e-9)


@pytest.mark.slow
def test_switching_time_gradient_before_the_end_of_the_reference(closed_loop):
    """A switch before the reference ends (``t_s < tau``, where the tuner takes the
    paper design): the stabilizer's phase starts at ``t_s`` and its adaptive steps are
    clipped to land on ``tau``. The gradient in ``t_s`` of decoupled feedback's loss at
    the tuner's tolerance (rtol 1e-7) against central differences at rtol 1e-10.

    It fails if the step sizes carry a derivative (diffrax's own controller): the step
    clipped onto ``tau`` then hands ``-1 / (tau - t_k)`` times every later step's size
    to the gradient, which multiplies the solver's local error. Measured here: 4.7e-3
    and 1.2e-2 relative at t_s = 1.8 and 1.9 s with the sizes differentiated, 4.5e-6
    and 3.0e-5 with them detached (the paper robot: benchmarks/bench_switch_gradient.py)."""
    robot, maneuver, weights = tiny_problem()
    _, value_and_grad, _, _ = closed_loop("decoupled")
    batch = make_batch(robot, maneuver, 1)
    loose = tn.SimOptions(t_final=T_FINAL, n_save=6, rtol=1e-7, atol=1e-9)
    h = H_LOSS["switch_logit"]
    for t_s in (1.8, 1.9):
        params = tn.TunableParams.paper(robot, "decoupled", t_s, T_BOUNDS)
        (_, aux), (g, _) = tn.batch_value_and_grad((params, weights), batch, loose)
        assert np.all(np.asarray(aux["status"]) == 0)

        def at(s, params=params):
            p = eqx.tree_at(lambda p: p.switch_logit, params, params.switch_logit + s)
            return float(value_and_grad(p)[0])

        fd = (at(h) - at(-h)) / (2 * h)
        analytic = float(g.switch_logit)
        assert abs(analytic - fd) <= 1e-3 * abs(fd), (t_s, analytic, fd)
