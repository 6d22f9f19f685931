"""The tuner: a short run lowers the loss, resume is exact, bad inputs are refused, the
default objective is normalized, batches are monte_carlo's samples.

The runs use tests/test_gradients.py's problem (one link, one mode, 5 s) with the same
sizes and options, so the compiled gradient is shared with the gradient checks.
"""

import dataclasses
import json
import logging

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_gradients import BATCH_COMPOSITE, OPTIONS, SCATTER, T_BOUNDS, T_SWITCH, tiny_problem

import jaxflex as jf
import tuning as tn

STEPS = 3  # uninterrupted run; the interrupted one stops after INTERRUPT and resumes
INTERRUPT = 2
LEARNING_RATE = 0.1


def config(**kw):
    base = dict(stabilizer="composite", options=OPTIONS, t_switch=T_SWITCH, t_bounds=T_BOUNDS,
                batch_size=BATCH_COMPOSITE, scatter=SCATTER, seed=3,
                learning_rate=LEARNING_RATE, checkpoint_every=1)
    base.update(kw)
    return tn.TuneConfig(**base)


def make_tuner(**kw):
    robot, maneuver, weights = tiny_problem()
    return tn.Tuner(robot, maneuver, config(**kw), weights=weights)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """The uninterrupted run, and the same run interrupted after INTERRUPT steps and
    resumed from its checkpoint by a new Tuner (whose computed steps are counted)."""
    d_full = tmp_path_factory.mktemp("full")
    d_cut = tmp_path_factory.mktemp("cut")
    full = make_tuner().run(STEPS, checkpoint_dir=d_full)
    cut = make_tuner().run(INTERRUPT, checkpoint_dir=d_cut)
    resumed_tuner = make_tuner()
    computed = []
    resumed = resumed_tuner.run(STEPS, checkpoint_dir=d_cut, resume=True,
                                callback=lambda row: computed.append(row["step"]))
    return {"full": full, "cut": cut, "resumed": resumed, "computed": computed,
            "dir_full": d_full, "dir_cut": d_cut}


@pytest.mark.slow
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


@pytest.mark.slow
def test_resume_continues_exactly(runs):
    full, resumed = runs["full"], runs["resumed"]
    assert resumed.step == STEPS
    # The resumed run computes only the remaining steps ...
    assert runs["computed"] == list(range(INTERRUPT + 1, STEPS + 1))
    # ... and keeps the history rows written before the interruption unchanged.
    assert resumed.history[:INTERRUPT] == runs["cut"].history
    for a, b in zip(jax.tree.leaves(full.params), jax.tree.leaves(resumed.params)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    keys = ("step", "loss", "loss_nominal", *tn.TERMS, "grad_norm", "t_switch")
    assert [[r[k] for k in keys] for r in full.history] == \
        [[r[k] for k in keys] for r in resumed.history]


@pytest.mark.slow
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


@pytest.mark.slow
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
        terms = {k: jnp.nan for k in (*tn.TERMS, "limit_excess")}
        aux = {"losses": jnp.array([jnp.nan, 1.0]), "status": jnp.array([2, 0])}
        return jnp.nan, terms, jax.tree.map(jnp.zeros_like, params), aux

    tuner.value_and_grad = bad
    with caplog.at_level(logging.WARNING, logger="tuning"):
        row = tuner.step()
    assert row["skipped"] == 1 and tuner.n_skipped == 1 and row["n_failed"] == 1
    assert "update skipped" in caplog.text and "1 of 2 samples failed" in caplog.text
    assert tuner.params is before


def _fake_evaluation(feasible):
    """A stand-in for ``Tuner.value_and_grad``: a loss that falls with every call
    (1/2, 1/3, ...), a unit gradient on every parameter, and a check integral of 0
    where ``feasible(params)`` else 1."""
    calls = []

    def value_and_grad(params, batch):
        calls.append(1)
        loss = 1.0 / (1 + len(calls))
        terms = {k: jnp.asarray(loss / len(tn.TERMS)) for k in tn.TERMS}
        terms["limit_excess"] = jnp.asarray(0.0 if feasible(params) else 1.0)
        aux = {"losses": jnp.full(BATCH_COMPOSITE, loss), "status": jnp.zeros(BATCH_COMPOSITE)}
        return jnp.asarray(loss), terms, jax.tree.map(jnp.ones_like, params), aux

    return value_and_grad


def _offset(params, origin):
    return np.concatenate([np.ravel(np.asarray(a) - np.asarray(b)) for a, b in
                           zip(jax.tree.leaves(params), jax.tree.leaves(origin))])


def hinge_tuner(**kw):
    """A tuner of the tests' problem with the hinge penalty (whose check decides)."""
    robot, maneuver, weights = tiny_problem()
    return tn.Tuner(robot, maneuver, config(**kw), weights=weights.replace(limit_softness=0.0))


def test_backtracking_halves_toward_the_last_feasible_iterate(tmp_path):
    """Only the start is feasible: step 1 moves by Δ, steps 2 and 3 halve it (Δ/2, Δ/4)
    without touching the optimizer state, step 4 (out of halvings) follows the
    gradient; a checkpoint keeps the anchor and the halving count."""
    tuner = hinge_tuner(backtrack=2)
    start = tuner.params
    tuner.value_and_grad = _fake_evaluation(lambda p: np.all(_offset(p, start) == 0))
    rows = [tuner.step()]
    delta = _offset(tuner.params, start)
    assert np.all(delta != 0) and rows[0]["feasible"] == 1 and rows[0]["backtrack"] == 0
    state = tuner.opt_state
    for k in (1, 2):
        rows.append(tuner.step())
        assert rows[-1]["feasible"] == 0 and rows[-1]["backtrack"] == 1 and tuner.halvings == k
        np.testing.assert_allclose(_offset(tuner.params, start), delta / 2**k, rtol=1e-12)
        assert tuner.opt_state is state
    tuner.save(tmp_path)
    resumed = hinge_tuner(backtrack=2)
    resumed.restore(tmp_path)
    assert resumed.halvings == 2
    np.testing.assert_array_equal(_offset(resumed.anchor, start), 0)
    np.testing.assert_array_equal(_offset(resumed.params, tuner.params), 0)
    rows.append(tuner.step())
    assert rows[-1]["backtrack"] == 0 and tuner.halvings == 0 and tuner.opt_state is not state
    assert not np.allclose(_offset(tuner.params, start), delta / 4)
    assert tuner.selected()[1] == 0  # the start: the one feasible iterate


def test_backtracking_resumes_from_a_feasible_midpoint():
    """Iterates within half of the first step of the start are feasible: one halving
    lands inside, and the next update starts from that midpoint, which is selected."""
    tuner = hinge_tuner(backtrack=3)
    start = tuner.params
    tuner.value_and_grad = _fake_evaluation(lambda p: True)
    tuner.step()
    reach = 0.75 * np.max(np.abs(_offset(tuner.params, start)))
    tuner.reset()
    tuner.value_and_grad = _fake_evaluation(
        lambda p: np.max(np.abs(_offset(p, start))) <= reach)
    first, second, third = tuner.step(), tuner.step(), tuner.step()
    assert (first["backtrack"], second["backtrack"], third["backtrack"]) == (0, 1, 0)
    assert third["feasible"] == 1 and tuner.halvings == 0
    assert tuner.selected()[1] == 2  # the midpoint, scored at step 3


@pytest.mark.parametrize("kwargs, match", [
    (dict(backtrack=-1), "backtrack"),
    (dict(backtrack=True), "backtrack"),
    (dict(backtrack=2, resample=True), "resample"),
    (dict(backtrack=2, optimizer_name="lbfgs"), "lbfgs"),
])
def test_bad_backtracking_is_refused(kwargs, match):
    with pytest.raises(ValueError, match=match):
        config(**kwargs)


def test_backtracking_under_a_soft_penalty_is_refused():
    with pytest.raises(ValueError, match="limit_softness"):
        make_tuner(backtrack=2)  # the tests' weights: softness 0.05


@pytest.mark.parametrize("kwargs, match", [
    (dict(stabilizer="bogus"), "stabilizer"),
    (dict(stabilizer="none"), "stabilizer"),
    (dict(batch_size=0), "empty batch"),
    (dict(learning_rate=-1.0), "learning_rate"),
    (dict(checkpoint_every=0), "checkpoint_every"),
    (dict(switch_lr_scale=-0.1), "switch_lr_scale = -0.1; expected >= 0"),
    (dict(hold_lambda_e=1), "hold_lambda_e = 1; expected True or False"),
])
def test_bad_config_is_refused(kwargs, match):
    with pytest.raises(ValueError, match=match):
        config(**kwargs)


@pytest.mark.parametrize("kwargs, match", [
    (dict(effort=-1e-3), "effort"),
    (dict(tracking=-1.0), "tracking"),
    (dict(terminal=np.inf), "terminal"),
    (dict(u_limit=0.0), "u_limit"),
    (dict(limit_softness=-0.1), "limit_softness"),
    (dict(t_from=-1.0), "t_from"),
    (dict(limit_margin=1.0), "limit_margin"),
    (dict(u_limit=np.ones((2, 3, 4))), "u_limit"),
])
def test_negative_weights_are_refused(kwargs, match):
    with pytest.raises(ValueError, match=match):
        tn.LossWeights(**kwargs)


def test_bad_problem_is_refused():
    robot, maneuver, _ = tiny_problem()
    with pytest.raises(ValueError, match="u_limit"):
        tn.Tuner(robot, maneuver, config(), weights=tn.LossWeights(u_limit=np.ones(3)))
    with pytest.raises(ValueError, match="one row per sample of the batch"):
        tn.Tuner(robot, maneuver, config(), weights=tn.LossWeights(
            u_limit=np.ones((BATCH_COMPOSITE + 1, robot.m))))
    with pytest.raises(ValueError, match="t_switch"):
        tn.Tuner(robot, maneuver, config(t_switch=4.9))
    with pytest.raises(ValueError, match="empty batch"):
        tn.draw_batch(robot, maneuver, 0)
    with pytest.raises(ValueError, match="seed"):
        tn.draw_batch(robot, maneuver, 2, seed=2**32)
    with pytest.raises(ValueError, match="stabilizer"):
        tn.TunableParams.paper(robot, "composite_only")
    with pytest.raises(ValueError, match="scatter"):
        config(scatter="wide")
    with pytest.raises(ValueError, match="t_from"):
        tn.Tuner(robot, maneuver, config(), t_from=OPTIONS.t_final)
    with pytest.raises(ValueError, match="limits = 'max'; expected True"):
        tn.Tuner(robot, maneuver, config(), limits="max")
    params = tn.TunableParams.paper(robot, "composite", T_SWITCH, T_BOUNDS)
    with pytest.raises(ValueError, match="params were built for"):
        tn.closed_loop_loss(params, robot, maneuver, tn.LossWeights(), "velocity", OPTIONS)
    with pytest.raises(ValueError, match="adjoint"):
        tn.SimOptions(adjoint="backsolve")
    with pytest.raises(ValueError, match="solver = 'kvaerno5'; expected one of"):
        tn.SimOptions(solver="kvaerno5")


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
    from jaxflex.cli import main

    assert main(["tune", "--stabilizer", "bogus"]) == 2
    assert "--stabilizer" in capsys.readouterr().err
    for flag, value in (("--seed", "99999999999999999999"), ("--n-save", "1000000000000"),
                        ("--lr", "inf"), ("--holdout", "-1"), ("--limit-weight", "nan")):
        assert main(["tune", flag, value, "--out", str(tmp_path)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and flag in err[0] and value in err[0], err
    assert main(["tune", "--t-switch", "50", "--out", str(tmp_path)]) == 2
    assert "--t-switch" in capsys.readouterr().err
    for extra in (["--resample", "--batch", "3"], ["--optimizer", "lbfgs"]):
        assert main(["tune", "--backtrack", "2", *extra, "--out", str(tmp_path)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "--backtrack 2" in err[0] and extra[0] in err[0], err
    assert main(["tune", "--resume", "--out", str(tmp_path / "new")]) == 2
    assert "no checkpoint" in capsys.readouterr().err


def test_cli_passes_the_tip_term_and_the_held_lambda_e_to_the_tuner(tmp_path, monkeypatch):
    """``--tip-term`` and ``--hold-lambda-e`` reach the Tuner (stopped there, before it
    simulates anything)."""
    from jaxflex.cli import main

    seen = {}

    class Stop(Exception):
        pass

    def capture(robot, maneuver, config, **kwargs):
        seen.update(kwargs, config=config)
        raise Stop

    monkeypatch.setattr(tn, "Tuner", capture)
    with pytest.raises(Stop):
        main(["tune", "--tip-term", "--hold-lambda-e", "--quiet", "--out", str(tmp_path)])
    assert seen["tip"] is True and seen["config"].hold_lambda_e is True
    seen.clear()
    with pytest.raises(Stop):
        main(["tune", "--quiet", "--out", str(tmp_path)])
    assert seen["tip"] is False and seen["config"].hold_lambda_e is False


def test_the_cli_passes_its_switching_starts_to_the_tuner(tmp_path, monkeypatch, capsys):
    """``--switch-starts``: 'auto' is every 0.1 s from 1 s before --t-switch to 0.5 s
    after it, none when t_s is held; a list passes as given; a time outside the bounds
    is refused with one line, before anything is simulated."""
    from jaxflex.cli import main

    seen = {}

    class Stop(Exception):
        pass

    def capture(robot, maneuver, config, **kwargs):
        seen["config"] = config
        raise Stop

    monkeypatch.setattr(tn, "Tuner", capture)
    for extra, want in (([], tuple(np.round(np.r_[np.arange(4.0, 4.95, 0.1),
                                                  np.arange(5.1, 5.55, 0.1)], 10))),
                        (["--switch-lr-scale", "0"], ()),
                        (["--switch-starts", "none"], ()),
                        (["--switch-starts", "4.4,4.6"], (4.4, 4.6))):
        with pytest.raises(Stop):
            main(["tune", "--quiet", "--out", str(tmp_path), *extra])
        np.testing.assert_allclose(seen["config"].switch_starts, want, rtol=0, atol=1e-12)
        assert len(seen["config"].switch_starts) == len(want)
    for spec in ("50", "4.4,x"):
        assert main(["tune", "--switch-starts", spec, "--out", str(tmp_path)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "--switch-starts" in err[0] and spec in err[0], err


@pytest.mark.parametrize("starts, match", [
    ((0.1,), "switch_starts contains 0.1"),
    ((np.nan,), "switch_starts contains nan"),
    ([2.0], "expected a tuple"),
])
def test_bad_switching_starts_are_refused(starts, match):
    with pytest.raises(ValueError, match=match):
        config(switch_starts=starts)


def test_with_t_switch_is_the_paper_parametrization_and_checks_its_bounds():
    robot, _, _ = tiny_problem()
    moved = tn.TunableParams.paper(robot, "velocity", T_SWITCH, T_BOUNDS).with_t_switch(2.0)
    direct = tn.TunableParams.paper(robot, "velocity", 2.0, T_BOUNDS)
    assert float(moved.switch_logit) == float(direct.switch_logit)
    assert float(moved.log_velocity_gain) == float(direct.log_velocity_gain)
    with pytest.raises(ValueError, match="t_switch = 4.5 s; expected strictly inside"):
        moved.with_t_switch(4.5)


@pytest.mark.slow
def test_the_run_starts_from_the_lowest_switching_start():
    """With ``switch_starts`` the run starts from the initial gains at the scored
    switching time of lowest loss (every one feasible under the tests' soft penalty),
    on the objective of the untuned design; the first step's row scores that start."""
    robot, maneuver, weights = tiny_problem()
    tuner = tn.Tuner(robot, maneuver, config(switch_starts=(2.0, 3.0)), weights=weights)
    scan = tuner.start_scan
    np.testing.assert_allclose([r["t_s"] for r in scan], [T_SWITCH, 2.0, 3.0], rtol=1e-12)
    assert all(r["feasible"] for r in scan)
    best = min(scan, key=lambda r: r["loss"])
    assert len({r["loss"] for r in scan}) == 3  # the switching time matters here
    np.testing.assert_allclose(float(tuner.start_params.t_switch()), best["t_s"], rtol=1e-12)
    assert tuner.weights is weights and tuner.params is tuner.start_params
    for group in ("log_q", "log_r", "log_lambda_e"):
        np.testing.assert_array_equal(getattr(tuner.start_params, group),
                                      getattr(tuner.init_params, group))
    row = tuner.step()
    np.testing.assert_allclose(row["loss"], best["loss"], rtol=1e-12)


def test_a_steering_margin_steps_on_the_backed_off_penalty_and_reports_the_objective():
    """Under ``steering_margin`` the gradient is the loss's with the penalty backed off
    (``LossWeights.limit_margin``), while the loss and its terms are the objective's:
    the same, to round-off, as a tuner without the margin."""
    robot, maneuver, weights = tiny_problem()
    hinge = weights.replace(limit_softness=0.0)
    plain = tn.Tuner(robot, maneuver, config(), weights=hinge)
    steered = tn.Tuner(robot, maneuver, config(steering_margin=0.05), weights=hinge)
    assert steered.weights is hinge
    batch, params = plain.evaluation_batch(), plain.init_params
    loss0, terms0, g0, _ = plain.value_and_grad(params, batch)
    loss1, terms1, g1, _ = steered.value_and_grad(params, batch)
    assert float(terms0["limit"]) > 0  # the tiny problem's limits clip the link actuators
    np.testing.assert_allclose(float(loss1), float(loss0), rtol=1e-9)
    for name in (*tn.TERMS, "limit_excess"):
        np.testing.assert_allclose(float(terms1[name]), float(terms0[name]), rtol=1e-9,
                                   atol=1e-14, err_msg=name)
    assert float(terms0["steering_limit"]) == float(terms0["limit"])
    assert float(terms1["steering_limit"]) > 1.1 * float(terms0["limit"])
    (_, _), (g_ref, _) = tn.batch_value_and_grad((params, hinge.replace(limit_margin=0.05)),
                                                 batch, OPTIONS)
    for a, b, c in zip(jax.tree.leaves(g1), jax.tree.leaves(g_ref), jax.tree.leaves(g0)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-12, atol=0)
    assert not all(np.allclose(a, c) for a, c in zip(jax.tree.leaves(g1), jax.tree.leaves(g0)))
    with pytest.raises(ValueError, match="limit_softness = 0.05"):
        tn.Tuner(robot, maneuver, config(steering_margin=0.05), weights=weights)
    with pytest.raises(ValueError, match="limit_margin = 0.01"):
        tn.Tuner(robot, maneuver, config(steering_margin=0.05),
                 weights=hinge.replace(limit_margin=0.01))


def test_the_cosine_schedule_takes_adams_steps_down_to_its_floor():
    """On a constant gradient Adam's step on the unit direction is its step size: it
    falls along the half cosine from ``learning_rate`` to ``lr_floor`` times it over
    ``steps`` updates and stays there (the switching logit's at a tenth of it)."""
    robot, _, _ = tiny_problem()
    params = tn.TunableParams.paper(robot, "velocity", T_SWITCH, T_BOUNDS)
    grads = jax.tree.map(jnp.ones_like, params)
    lr, steps, floor = 0.1, 10, 0.05
    opt = tn.default_optimizer(lr, 0.1, schedule="cosine", steps=steps, lr_floor=floor)
    with jax.numpy_dtype_promotion("standard"):
        state = opt.init(params)
        seen = []
        for _ in range(steps + 3):
            updates, state = opt.update(grads, state, params)
            seen.append((float(updates.log_velocity_gain), float(updates.switch_logit)))
    k = np.arange(steps + 3)
    want = lr * ((1 - floor) * 0.5 * (1 + np.cos(np.pi * np.minimum(k, steps) / steps)) + floor)
    np.testing.assert_allclose([-a for a, _ in seen], want, rtol=1e-6)
    np.testing.assert_allclose([-b for _, b in seen], 0.1 * want, rtol=1e-6)
    with pytest.raises(ValueError, match="schedule = 'linear'"):
        tn.default_optimizer(lr, schedule="linear")


@pytest.mark.parametrize("field, value, match", [
    ("lr_schedule", "linear", "lr_schedule = 'linear'"),
    ("schedule_steps", 0, "schedule_steps = 0"),
    ("lr_floor", 0.0, "lr_floor = 0.0"),
    ("lr_floor", 1.5, "lr_floor = 1.5"),
    ("steering_margin", 1.0, "steering_margin = 1.0"),
    ("steering_margin", -0.1, "steering_margin = -0.1"),
])
def test_bad_schedules_and_steering_margins_are_refused(field, value, match):
    with pytest.raises(ValueError, match=match):
        config(**{field: value})
    with pytest.raises(ValueError, match="steering_margin = 0.01 with optimizer_name='lbfgs'"):
        config(steering_margin=0.01, optimizer_name="lbfgs")


def test_the_cli_steers_inside_the_limits_on_a_cosine_schedule(tmp_path, monkeypatch, capsys):
    """``jaxflex tune``'s defaults: a cosine over --decay-steps and a steering margin
    of 0.005, which gives way to --limit-margin and to L-BFGS; two margins at once
    are refused with one line, before anything is simulated."""
    from jaxflex.cli import main
    from tuning._cli import DEFAULT_STEERING_MARGIN

    seen = {}

    class Stop(Exception):
        pass

    def capture(robot, maneuver, config, **kwargs):
        seen["config"], seen["kwargs"] = config, kwargs
        raise Stop

    monkeypatch.setattr(tn, "Tuner", capture)
    for extra, want in (([], ("cosine", 100, DEFAULT_STEERING_MARGIN)),
                        (["--lr-schedule", "constant", "--decay-steps", "7"],
                         ("constant", 7, DEFAULT_STEERING_MARGIN)),
                        (["--limit-margin", "0.02"], ("cosine", 100, 0.0)),
                        (["--optimizer", "lbfgs"], ("cosine", 100, 0.0)),
                        (["--steering-margin", "0.01"], ("cosine", 100, 0.01))):
        with pytest.raises(Stop):
            main(["tune", "--quiet", "--out", str(tmp_path), *extra])
        c = seen["config"]
        assert (c.lr_schedule, c.schedule_steps, c.steering_margin) == want, extra
    assert seen["kwargs"]["limit_margin"] == 0.0
    for extra in (["--steering-margin", "0.01", "--limit-margin", "0.02"],
                  ["--steering-margin", "1"]):
        assert main(["tune", *extra, "--out", str(tmp_path)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "--steering-margin" in err[0], err


def test_the_cli_says_why_each_held_parameter_is_not_tuned():
    from types import SimpleNamespace

    from tuning._cli import not_tuned_notes

    args = SimpleNamespace(hold_lambda_e=True, switch_lr_scale=0.0, t_switch=5.0)
    notes = not_tuned_notes(args, ("lambda_e",))
    assert "--hold-lambda-e" in notes["lambda_e"] and "5.0 s" in notes["t_s"]
    args = SimpleNamespace(hold_lambda_e=False, switch_lr_scale=0.1, t_switch=5.0)
    assert set(not_tuned_notes(args, ("lambda_e",))) == {"lambda_e"}
    assert "zero" in not_tuned_notes(args, ("lambda_e",))["lambda_e"]
    assert not_tuned_notes(args, ()) == {}


def test_plots_return_figures():
    from matplotlib.figure import Figure

    from jaxflex.plot._tuning import plot_loss_history, plot_maneuver_comparison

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


@pytest.mark.slow
def test_tuned_result_is_a_paper_controller(runs):
    """The tuned controller is an ordinary jaxflex controller, t_s inside its bounds."""
    robot, maneuver, _ = tiny_problem()
    ctrl = runs["full"].controller
    assert isinstance(ctrl, jf.PaperController) and ctrl.stabilizer == "composite"
    assert T_BOUNDS[0] < float(ctrl.t_switch) < T_BOUNDS[1]


# ----------------------------------------------------------------------------- objective
@pytest.mark.slow
def test_default_objective_scores_the_untuned_design_as_its_term_count():
    """The normalized objective: every scored term of the untuned design is 1, the limit
    term (held to its own peaks) exactly 0, so its loss is the number of scored terms."""
    robot, maneuver, _ = tiny_problem()
    tuner = tn.Tuner(robot, maneuver, config())  # scored from tau, the end of the reference
    scored = tn.active_terms(tuner.weights)
    assert set(scored) == {"tracking", "elastic", "effort", "limit", "terminal"}
    out = tuner.evaluate(tuner.init_params)
    assert out["limit"] == 0.0
    for name in ("tracking", "elastic", "effort", "terminal"):
        np.testing.assert_allclose(out[name], 1.0, rtol=1e-12)
    np.testing.assert_allclose(out["loss"], len(scored) - 1, rtol=1e-12)  # limit scores 0
    raw = tuner.untuned["terms"]
    np.testing.assert_allclose(float(tuner.weights.elastic), 1 / raw["elastic"], rtol=1e-10)
    # On a fixed batch each sample's limits are the untuned design's peaks on it.
    u_limit = np.asarray(tuner.weights.u_limit)
    assert u_limit.shape == (BATCH_COMPOSITE, robot.m)
    assert np.all(u_limit == np.asarray(tuner.untuned["peak_u"]))
    assert np.all(u_limit[0] == np.asarray(tuner.weights.sample_limits(0).u_limit))
    # Pooled, every sample is held to the largest untuned peak of each input: the same
    # normalization, and the untuned design, within every sample's own peaks, pays 0.
    pooled = tn.Tuner(robot, maneuver, config(), limits="pooled")
    np.testing.assert_array_equal(np.asarray(pooled.weights.u_limit), u_limit.max(axis=0))
    assert np.any(u_limit < u_limit.max(axis=0))  # the two limits differ on this batch
    pooled_out = pooled.evaluate(pooled.init_params)
    assert pooled_out["limit"] == 0.0
    np.testing.assert_allclose(pooled_out["loss"], out["loss"], rtol=1e-12)
    # The check over the limits themselves is within FEASIBILITY_TOLERANCE (the stages'
    # overshoot at the switch); with a margin the penalty charges the untuned design
    # while the check, which ignores the margin, does not change.
    assert out["limit_excess"] <= tn.FEASIBILITY_TOLERANCE
    tuner.weights = tuner.weights.replace(limit_margin=0.2)
    backed_off = tuner.evaluate(tuner.init_params)
    assert backed_off["limit"] > 1.0
    assert backed_off["limit_excess"] == out["limit_excess"]
    for name in ("tracking", "elastic", "effort", "terminal"):
        assert backed_off[name] == out[name]
    # With the tip term asked for, it is normalized like the others: one more term.
    tipped = tn.Tuner(robot, maneuver, config(), tip=True)
    assert set(tn.active_terms(tipped.weights)) == set(scored) | {"tip"}
    tipped_out = tipped.evaluate(tipped.init_params)
    np.testing.assert_allclose(tipped_out["tip"], 1.0, rtol=1e-12)
    np.testing.assert_allclose(tipped_out["loss"], len(scored), rtol=1e-12)
    assert tipped.untuned["terms"]["tip"] == tuner.untuned["terms"]["tip"] > 0


def test_limit_margin_backs_off_the_penalty_in_the_scored_window_only():
    """Before t_from the penalty holds the limits themselves, from t_from on
    (1 - margin) times them; the check always holds the limits themselves."""
    robot = jf.Robot.paper(n_links=1, n_modes=1)
    L = jnp.arange(1.0, robot.m + 1)
    w = tn.LossWeights(u_limit=L, limit_margin=0.05, t_from=5.0, limit=1.0, limit_probe=1.0,
                       tracking=0.0, elastic=0.0, effort=0.0, terminal=0.0)
    cost = tn.running_cost(w, robot)
    z = zd = jnp.zeros(robot.n)
    y_ref = jnp.zeros(robot.p)
    inside = 0.97 * L  # inside the limits, above the backed-off ones
    assert float(cost(4.9, z, zd, inside, y_ref)) == 0.0
    late = cost.rates(5.0, z, zd, inside, y_ref)
    assert float(late[3]) > 0.0 and float(late[4]) == 0.0
    over = 1.01 * L
    early = cost.rates(4.9, z, zd, over, y_ref)
    assert float(early[3]) == pytest.approx(float(early[4]), rel=1e-12) and early[4] > 0
    # A switch before t_from starts the margin at the switch (the gains act from there).
    switched = tn.running_cost(w, robot, t_switch=4.0)
    assert float(switched.rates(4.5, z, zd, inside, y_ref)[3]) > 0.0
    assert float(switched.rates(3.9, z, zd, inside, y_ref)[3]) == 0.0
    assert float(tn.running_cost(w, robot, t_switch=6.0).margin_from) == 5.0


def _window_integral(t_switch, t_from, t_final=OPTIONS.t_final, **terms):
    """The forward loss of the paper design on the tiny problem with only ``terms``
    weighted (the rest 0), scored from ``t_from``, run to ``t_final``."""
    robot, maneuver, _ = tiny_problem()
    w = dict(tracking=0.0, elastic=0.0, effort=0.0, terminal=0.0, limit=0.0, tip=0.0)
    w.update(terms)
    weights = tn.LossWeights(**w, t_from=t_from)
    params = tn.TunableParams.paper(robot, "composite", t_switch, T_BOUNDS)
    options = dataclasses.replace(OPTIONS, t_final=t_final)
    loss, _ = tn.closed_loop_loss(params, robot, maneuver, weights, "composite", options)
    return float(loss)


@pytest.mark.parametrize("term", ["effort", "tracking"])
def test_a_window_that_starts_on_the_switch_charges_nothing_before_it(term):
    """The paper's default: the scored window starts at the end of the reference, where
    the switch is. The last step of the inverse phase ends on that time, and the cost
    counts none of it: the integral is continuous in t_s there (the inverse
    controller's input at tau is not charged to the window)."""
    tau = float(tiny_problem()[1].tau)
    on = _window_integral(tau, tau, **{term: 1.0})
    for dt in (-1e-9, 1e-9):
        np.testing.assert_allclose(on, _window_integral(tau + dt, tau, **{term: 1.0}),
                                   rtol=1e-6)


def test_a_window_inside_a_phase_matches_the_difference_of_two_runs():
    """A window start strictly inside the stabilizer phase (a breakpoint of the cost,
    stepped on, not over) gives the integral that two runs give with the window's start
    as an end time instead: J[t_from, T] = J[0, T] - J[0, t_from]."""
    t_from = 3.7
    gated = _window_integral(T_SWITCH, t_from, effort=1.0, tracking=1.0)
    whole = _window_integral(T_SWITCH, 0.0, effort=1.0, tracking=1.0)
    head = _window_integral(T_SWITCH, 0.0, t_final=t_from, effort=1.0, tracking=1.0)
    np.testing.assert_allclose(gated, whole - head, rtol=1e-8)
    robot = tiny_problem()[0]
    cost = tn.running_cost(tn.LossWeights(t_from=t_from), robot, t_switch=T_SWITCH)
    np.testing.assert_array_equal(np.asarray(cost.breakpoints), [t_from, T_SWITCH])


def test_the_tip_term_is_the_time_weighted_tip_deflection_of_the_trajectory():
    """The tip term integrated inside the ODE (from mode shapes at the tips) equals the
    trapezoid rule of ``(t - t_from) sum_i w_i(l_i)^2`` on a dense save grid of the
    same run, whose tips jaxflex.simulate computes by its own route."""
    t_from = 1.3  # inside the inverse phase: the window spans the switch
    value = _window_integral(T_SWITCH, t_from, tip=1.0)
    robot, maneuver, _ = tiny_problem()
    controller = tn.TunableParams.paper(robot, "composite", T_SWITCH, T_BOUNDS).to_controller(
        robot)
    ts = np.linspace(t_from, OPTIONS.t_final, 40001)
    traj = jf.simulate(robot, maneuver, controller, OPTIONS.t_final, ts=ts,
                       solver=diffrax.Tsit5(), rtol=OPTIONS.rtol, atol=OPTIONS.atol)
    w = np.asarray(traj.tip_deflection)
    integrand = (ts - t_from) * np.sum(w**2, axis=1)
    reference = float(np.sum(0.5 * (integrand[1:] + integrand[:-1]) * np.diff(ts)))
    assert value > 0
    np.testing.assert_allclose(value, reference, rtol=1e-6)
    # Scored from the switch, the term is its part of the same integral (the weight
    # moves with t_from: (t - t_s) instead of (t - t_from)).
    late = _window_integral(T_SWITCH, T_SWITCH, tip=1.0)
    mask = ts >= T_SWITCH
    tail = (ts[mask] - T_SWITCH) * np.sum(w[mask] ** 2, axis=1)
    np.testing.assert_allclose(
        late, float(np.sum(0.5 * (tail[1:] + tail[:-1]) * np.diff(ts[mask]))), rtol=1e-5)


@pytest.mark.slow
def test_held_out_peaks_read_the_kick_after_the_switch():
    """The held-out comparison's peak inputs match tuning.peak_inputs (a dense grid
    refined around each peak) on the same samples, the link actuators' kick after the
    switch included: the held-out grid is dense there (tuning._holdout.save_times)."""
    from tuning._holdout import HOLDOUT_KICK_WINDOW, save_times

    robot, maneuver, weights = tiny_problem()
    params = tn.TunableParams.paper(robot, "composite", T_SWITCH, T_BOUNDS)
    ts = save_times(OPTIONS.t_final, [T_SWITCH, T_SWITCH])
    assert np.all(np.diff(ts) > 0) and ts[0] == 0.0 and ts[-1] == OPTIONS.t_final
    assert np.sum((ts > T_SWITCH) & (ts < T_SWITCH + HOLDOUT_KICK_WINDOW)) > 1000
    result = tn.holdout(robot, maneuver, {"paper": params}, weights, OPTIONS, n=2, seed=0,
                        scatter=SCATTER, progress=False)
    samples = tn.draw_samples(robot, maneuver, [0, 1], seed=0, scatter=SCATTER)
    for i in range(2):
        sample = jax.tree.map(lambda x, i=i: x[i], samples)
        peaks, traj = tn.peak_inputs(sample.robot, sample.maneuver,
                                     params.to_controller(sample.robot), OPTIONS.t_final,
                                     rtol=OPTIONS.rtol, atol=OPTIONS.atol)
        kick = np.abs(np.asarray(traj.u))[:, -1].argmax()
        assert float(traj.ts[kick]) > T_SWITCH  # the link actuators peak after the switch
        np.testing.assert_allclose(result.per_sample["paper"]["peak_u"][i], peaks, rtol=1e-3)


def test_a_terminal_error_at_the_solvers_resolution_is_not_scored():
    """The tuner's floors (``tuning.resolution_floors``): at rtol 1e-7, atol 1e-9 and 14
    states the terminal floor is 14 (100 x 1.01e-7)^2 = 1.43e-9 m^2. Velocity feedback's
    untuned terminal error on the paper robot (2.2e-16, the integration's own: 1.1e-18 at
    rtol 1e-11) is below it and is left out; decoupled feedback's (5.0e-8, converged) is
    scored."""
    floors = tn.resolution_floors(tn.SimOptions(rtol=1e-7, atol=1e-9), 14)
    np.testing.assert_allclose(floors["terminal"], 14 * (100 * 1.01e-7) ** 2, rtol=1e-12)
    terms = {"tracking": 1e-27, "elastic": 2e-3, "effort": 3.3, "terminal": 2.2e-16}
    w = tn.normalized_weights(terms, u_limit=1.0, t_from=5.0, floors=floors)
    assert float(w.terminal) == 0.0 and float(w.tracking) == 0.0
    assert tn.active_terms(w) == ("elastic", "effort", "limit")
    w = tn.normalized_weights(dict(terms, terminal=5.0e-8), u_limit=1.0, t_from=5.0,
                              floors=floors)
    np.testing.assert_allclose(float(w.terminal), 1 / 5.0e-8, rtol=1e-12)
    # Without floors only the fixed ACTIVE_FLOOR applies.
    w = tn.normalized_weights(terms, u_limit=1.0, t_from=5.0)
    assert float(w.terminal) == 1 / 2.2e-16


def test_normalized_weights_leave_out_exact_terms():
    w = tn.normalized_weights({"tracking": 1e-28, "elastic": 2.0, "effort": 4.0,
                               "terminal": 0.5}, u_limit=1.0, t_from=5.0)
    assert float(w.tracking) == 0.0 and float(w.elastic) == 0.5 and float(w.terminal) == 2.0
    assert tn.active_terms(w) == ("elastic", "effort", "limit", "terminal")
    assert float(w.tip) == 0.0  # scored only when asked for
    tipped = tn.normalized_weights({"tracking": 1.0, "elastic": 2.0, "effort": 4.0,
                                    "terminal": 0.5, "tip": 0.25}, u_limit=1.0, t_from=5.0,
                                   tip=True)
    assert float(tipped.tip) == 4.0 and "tip" in tn.active_terms(tipped)
    with pytest.raises(ValueError, match="untuned elastic"):
        tn.normalized_weights({"tracking": 1.0, "elastic": np.nan, "effort": 1.0,
                               "terminal": 1.0}, u_limit=1.0, t_from=0.0)


@pytest.mark.slow
def test_lambda_e_is_tuned_only_with_initial_errors(runs):
    robot, maneuver, _ = tiny_problem()
    assert tn.has_initial_errors(robot, maneuver, SCATTER, 1)  # its zd0 is off the reference
    on_ref = jf.Maneuver(maneuver.y0, maneuver.y_target, maneuver.tau)
    assert not tn.has_initial_errors(robot, on_ref, SCATTER, 1)
    assert tn.has_initial_errors(robot, on_ref, SCATTER, 2)  # scattered initial rates
    assert not tn.has_initial_errors(robot, on_ref, jf.Scatter(rate_position=0.0,
                                                              rate_angle=0.0), 8)
    # The runs start off the reference: lambda_e is tuned and moves.
    assert make_tuner().frozen == ()
    assert float(runs["full"].params.log_lambda_e) != float(
        make_tuner().init_params.log_lambda_e)


@pytest.mark.slow
def test_a_frozen_lambda_e_does_not_move(runs):
    """A frozen group keeps its value bit for bit while the others move: its gradient
    is set to 0, not left to the round-off that the optimizer's normalized steps
    would scale up (same shapes as the runs: no new compile)."""
    tuner = make_tuner()
    tuner.frozen = ("lambda_e",)
    start = tuner.params
    tuner.step()
    assert float(tuner.params.log_lambda_e) == float(start.log_lambda_e)
    assert not np.array_equal(np.asarray(tuner.params.log_q), np.asarray(start.log_q))


@pytest.mark.slow
def test_a_held_lambda_e_does_not_move_with_initial_errors(runs):
    """``hold_lambda_e`` freezes ``lambda_e`` on a batch that starts off its reference
    (where it is otherwise tuned)."""
    assert make_tuner().frozen == ()
    tuner = make_tuner(hold_lambda_e=True)
    assert tuner.frozen == ("lambda_e",)
    start = tuner.params
    tuner.step()
    assert float(tuner.params.log_lambda_e) == float(start.log_lambda_e)
    assert not np.array_equal(np.asarray(tuner.params.log_q), np.asarray(start.log_q))


@pytest.mark.slow
def test_a_zero_switch_scale_keeps_t_s(runs):
    """``switch_lr_scale = 0`` tunes the gains alone: ``t_s`` keeps its value bit for
    bit (same shapes as the runs: no new compile)."""
    tuner = make_tuner(switch_lr_scale=0.0)
    start = tuner.params
    tuner.step()
    assert float(tuner.params.switch_logit) == float(start.switch_logit)
    assert not np.array_equal(np.asarray(tuner.params.log_q), np.asarray(start.log_q))


@pytest.mark.slow
def test_the_loss_on_the_per_phase_solver_matches_tsit5():
    """``SimOptions(solver="per_phase")`` runs the loss on jaxflex.simulate's own choice
    (StiffSwitch after the composite switch: other steps) and gives the same loss to
    the tolerance of the two solves."""
    robot, maneuver, weights = tiny_problem()
    controller = tn.TunableParams.paper(robot, "composite", T_SWITCH, T_BOUNDS).to_controller(
        robot)
    per_phase = dataclasses.replace(OPTIONS, solver="per_phase")
    traj_e, loss_e, _ = tn.simulate_with_loss(controller, robot, maneuver, weights, OPTIONS)
    traj_s, loss_s, _ = tn.simulate_with_loss(controller, robot, maneuver, weights, per_phase)
    assert int(traj_e.status) == int(traj_s.status) == 0
    assert int(traj_s.num_steps) != int(traj_e.num_steps)
    np.testing.assert_allclose(float(loss_s), float(loss_e), rtol=1e-6)


@pytest.mark.slow
def test_batches_are_the_monte_carlo_samples():
    """Sample j >= 1 of the batch of step t is monte_carlo's sample t (B - 1) + j - 1."""
    robot, maneuver, _ = tiny_problem()
    ctrl = jf.paper_controller(robot, "composite", 0.1)  # the draw is checked, not the run
    mc = jf.monte_carlo(robot, ctrl, 6, maneuver=maneuver, seed=9, t_final=0.2, chunk=6,
                        distribution=SCATTER, progress=False, save_tips=False, n_save=2,
                        solver=diffrax.Tsit5())  # the quickest program to compile
    tuner = make_tuner(seed=9, batch_size=3, resample=True)
    for step in (0, 1, 2):
        batch = tuner.batch(step)
        for j in (1, 2):
            index = step * 2 + j - 1
            for a, b in zip(jax.tree.leaves(jax.tree.map(lambda x, j=j: x[j], batch)),
                            jax.tree.leaves(jax.tree.map(lambda x, i=index: x[i],
                                                         mc.samples))):
                # The same keys and model; the two draws are different compiled
                # programs, and XLA contracts some multiply-adds in one and not in the
                # other (up to 6 ulp seen, 2e-16 relative).
                np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-14, atol=0)
    nominal = jax.tree.map(lambda x: x[0], tuner.batch(1))
    assert np.all(np.asarray(nominal.maneuver.y0) == np.asarray(maneuver.y0))
    assert float(nominal.robot.EI[0]) == float(robot.EI[0])


# ----------------------------------------------------------------------------- gains files
@pytest.mark.slow
def test_malformed_or_mismatched_gains_files_are_refused(runs, tmp_path):
    robot = tiny_problem()[0]
    good = tmp_path / "good.json"
    tn.save_tuned(good, runs["full"].params)
    data = json.loads(good.read_text())
    cases = {
        "not json": ("{", "not valid JSON"),
        "list": ("[1, 2]", "JSON object"),
        "stabilizer": (json.dumps({**data, "stabilizer": "pid"}), "stabilizer"),
        "missing": (json.dumps({k: v for k, v in data.items() if k != "R_diag"}), "R_diag"),
        "size": (json.dumps({**data, "Q_diag": data["Q_diag"][:-1]}), "Q_diag has shape"),
        "negative": (json.dumps({**data, "lambda_e": -1.0}), "lambda_e"),
    }
    for name, (text, match) in cases.items():
        path = tmp_path / f"{name.replace(' ', '_')}.json"
        path.write_text(text)
        with pytest.raises(ValueError, match=match) as err:
            tn.load_tuned(path, robot)
        assert "\n" not in str(err.value) and str(path) in str(err.value)
    with pytest.raises(ValueError, match="is for the 'composite' stabilizer"):
        tn.load_tuned(good, robot, stabilizer="velocity")
    with pytest.raises(ValueError, match="cannot read"):
        tn.load_tuned(tmp_path / "absent.json", robot)
    with pytest.raises(ValueError, match="Q_diag has shape"):
        tn.load_tuned(good, jf.Robot.paper())  # another robot's sizes
