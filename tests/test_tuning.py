"""The tuner: a short run lowers the loss, resume is exact, bad inputs are refused.

The runs use tests/test_gradients.py's problem (one link, one mode, 5 s) with the same
sizes and options, so the compiled gradient is shared with the gradient checks.
"""

import json
import logging

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_gradients import BATCH_COMPOSITE, OPTIONS, T_BOUNDS, T_SWITCH, tiny_problem

import jaxflex as jf
import tuning as tn

STEPS = 3  # uninterrupted run; the interrupted one stops after INTERRUPT and resumes
INTERRUPT = 2
LEARNING_RATE = 0.1


def config(**kw):
    base = dict(stabilizer="composite", options=OPTIONS, t_switch=T_SWITCH, t_bounds=T_BOUNDS,
                batch_size=BATCH_COMPOSITE, seed=3, learning_rate=LEARNING_RATE,
                checkpoint_every=1)
    base.update(kw)
    return tn.TuneConfig(**base)


def make_tuner(**kw):
    robot, maneuver, weights = tiny_problem()
    return tn.Tuner(robot, maneuver, config(**kw), weights=weights)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """The uninterrupted run, and the same run interrupted after INTERRUPT steps and
    resumed from its checkpoint by a new Tuner."""
    d_full = tmp_path_factory.mktemp("full")
    d_cut = tmp_path_factory.mktemp("cut")
    full = make_tuner().run(STEPS, checkpoint_dir=d_full)
    make_tuner().run(INTERRUPT, checkpoint_dir=d_cut)
    resumed_tuner = make_tuner()
    resumed = resumed_tuner.run(STEPS, checkpoint_dir=d_cut, resume=True)
    return {"full": full, "resumed": resumed, "dir_full": d_full, "dir_cut": d_cut}


def test_short_run_lowers_the_loss(runs):
    hist = runs["full"].history
    assert [r["step"] for r in hist] == list(range(1, STEPS + 1))
    assert runs["full"].n_skipped == 0
    # Sample 0 is always the nominal maneuver: its loss is a function of the params alone.
    nominal = [r["loss_nominal"] for r in hist]
    assert nominal[-1] < nominal[0], nominal
    assert all(np.isfinite(r["grad_norm"]) and r["grad_norm"] > 0 for r in hist)
    for r in hist:  # the terms add up to the loss
        np.testing.assert_allclose(sum(r[k] for k in tn.TERMS), r["loss"], rtol=1e-10)


def test_resume_continues_exactly(runs):
    full, resumed = runs["full"], runs["resumed"]
    assert resumed.step == STEPS
    for a, b in zip(jax.tree.leaves(full.params), jax.tree.leaves(resumed.params)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    keys = ("step", "loss", "loss_nominal", *tn.TERMS, "grad_norm", "t_switch")
    assert [[r[k] for k in keys] for r in full.history] == \
        [[r[k] for k in keys] for r in resumed.history]


def test_checkpoint_from_another_configuration_is_refused(runs):
    other = make_tuner(seed=4)
    with pytest.raises(tn.CheckpointError, match="another configuration"):
        other.run(STEPS + 1, checkpoint_dir=runs["dir_full"], resume=True)
    robot, maneuver, weights = tiny_problem()
    heavier = tn.Tuner(robot, maneuver, config(), weights=weights.replace(effort=2e-3))
    with pytest.raises(tn.CheckpointError, match="another configuration"):
        heavier.restore(runs["dir_full"])


def test_resume_without_a_checkpoint_is_refused(tmp_path):
    with pytest.raises(tn.CheckpointError, match="no checkpoint"):
        make_tuner().run(1, checkpoint_dir=tmp_path, resume=True)
    with pytest.raises(ValueError, match="checkpoint_dir"):
        make_tuner().run(1, resume=True)


def test_tuned_gains_in_paper_terms_round_trip(runs, tmp_path):
    robot = tiny_problem()[0]
    params = runs["full"].params
    path = tmp_path / "tuned.json"
    tn.save_tuned(path, params, note="test")
    data = json.loads(path.read_text())
    assert set(data) >= {"stabilizer", "lambda_e", "t_s", "Q_diag", "R_diag", "note"}
    assert len(data["Q_diag"]) == 2 * robot.n and len(data["R_diag"]) == robot.m
    ctrl = tn.load_tuned(path, robot)
    ref = runs["full"].controller
    for name in ("lambda_e", "t_switch", "Q", "R"):
        np.testing.assert_allclose(getattr(ctrl, name), getattr(ref, name), rtol=1e-14)
    back = tn.TunableParams.from_controller(ctrl, params.t_bounds)
    for a, b in zip(jax.tree.leaves(back), jax.tree.leaves(params)):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)


# ----------------------------------------------------------------------------- no compile
def test_non_finite_update_is_skipped_and_logged(caplog):
    tuner = make_tuner()
    before = tuner.params

    def bad(params, batch):
        terms = {k: jnp.nan for k in tn.TERMS}
        aux = {"losses": jnp.array([jnp.nan, 1.0]), "status": jnp.array([2, 0])}
        return jnp.nan, terms, jax.tree.map(jnp.zeros_like, params), aux

    tuner.value_and_grad = bad
    with caplog.at_level(logging.WARNING, logger="tuning"):
        row = tuner.step()
    assert row["skipped"] == 1 and tuner.n_skipped == 1 and row["n_failed"] == 1
    assert "update skipped" in caplog.text and "1 of 2 samples failed" in caplog.text
    assert tuner.params is before


@pytest.mark.parametrize("kwargs, match", [
    (dict(stabilizer="bogus"), "stabilizer"),
    (dict(stabilizer="none"), "stabilizer"),
    (dict(batch_size=0), "empty batch"),
    (dict(learning_rate=-1.0), "learning_rate"),
    (dict(checkpoint_every=0), "checkpoint_every"),
])
def test_bad_config_is_refused(kwargs, match):
    with pytest.raises(ValueError, match=match):
        config(**kwargs)


@pytest.mark.parametrize("kwargs, match", [
    (dict(effort=0.0), "effort"),
    (dict(tracking=-1.0), "tracking"),
    (dict(terminal=np.inf), "terminal"),
    (dict(u_limit=0.0), "u_limit"),
    (dict(limit_softness=-0.1), "limit_softness"),
    (dict(t_from=-1.0), "t_from"),
])
def test_non_positive_weights_are_refused(kwargs, match):
    with pytest.raises(ValueError, match=match):
        tn.LossWeights(**kwargs)


def test_bad_problem_is_refused():
    robot, maneuver, _ = tiny_problem()
    with pytest.raises(ValueError, match="u_limit"):
        tn.Tuner(robot, maneuver, config(), weights=tn.LossWeights(u_limit=np.ones(3)))
    with pytest.raises(ValueError, match="t_switch"):
        tn.Tuner(robot, maneuver, config(t_switch=4.9))
    with pytest.raises(ValueError, match="empty batch"):
        tn.sample_batch(jax.random.PRNGKey(0), robot, tn.Uncertainty(), 0)
    with pytest.raises(ValueError, match="stabilizer"):
        tn.TunableParams.paper(robot, "composite_only")
    with pytest.raises(ValueError, match="Uncertainty.mass"):
        tn.Uncertainty(mass=1.5)
    params = tn.TunableParams.paper(robot, "composite", T_SWITCH, T_BOUNDS)
    with pytest.raises(ValueError, match="params were built for"):
        tn.closed_loop_loss(params, robot, maneuver, tn.LossWeights(), "velocity", OPTIONS)
    with pytest.raises(ValueError, match="adjoint"):
        tn.SimOptions(adjoint="backsolve")


def test_random_search_improves_a_quadratic():
    target = {"a": jnp.array([1.0, -2.0]), "b": jnp.array(0.5)}
    start = jax.tree.map(jnp.zeros_like, target)

    def loss(p):
        return float(sum(jnp.sum((x - t) ** 2) for x, t in
                         zip(jax.tree.leaves(p), jax.tree.leaves(target))))

    res = tn.random_search(loss, start, 200, sigma=0.5, seed=0)
    assert res.loss < 1e-2 * loss(start)
    assert res.history[0] == loss(start) and len(res.history) == 200
    assert all(b <= a for a, b in zip(res.history, res.history[1:]))


def test_cli_refuses_bad_options_before_compiling(tmp_path, capsys):
    from jaxflex._cli import main

    with pytest.raises(SystemExit) as exc:
        main(["tune", "--stabilizer", "bogus"])
    assert exc.value.code == 2
    assert main(["tune", "--t-switch", "50", "--out", str(tmp_path)]) == 2
    assert "--t-switch" in capsys.readouterr().err
    assert main(["tune", "--resume", "--out", str(tmp_path / "new")]) == 2
    assert "no checkpoint" in capsys.readouterr().err


def test_plots_return_figures():
    from matplotlib.figure import Figure

    from jaxflex._plot_tuning import plot_loss_history, plot_maneuver_comparison

    hist = [{"step": k, "loss": 1.0 / k, "tracking": 0.5 / k, "elastic": 0.3 / k,
             "effort": 0.1 / k, "limit": 0.0, "terminal": 0.1 / k, "grad_norm": 1.0,
             "skipped": int(k == 2)} for k in range(1, 5)]
    assert isinstance(plot_loss_history(hist, baseline=[1.0, 0.9, 0.8]), Figure)

    class Traj:
        ts = np.linspace(0, 1, 5)
        y = np.zeros((5, 4))
        y_ref = np.full((5, 4), 1e-3)
        tip_deflection = np.zeros((5, 1))
        u = np.ones((5, 6))
        t_switch = 0.5

    assert isinstance(plot_maneuver_comparison(Traj(), Traj()), Figure)


def test_tuned_result_is_a_paper_controller(runs):
    """The tuned controller is an ordinary jaxflex controller, t_s inside its bounds."""
    robot, maneuver, _ = tiny_problem()
    ctrl = runs["full"].controller
    assert isinstance(ctrl, jf.PaperController) and ctrl.stabilizer == "composite"
    assert T_BOUNDS[0] < float(ctrl.t_switch) < T_BOUNDS[1]
