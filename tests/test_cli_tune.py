"""``jaxflex tune`` end to end (tiny but real), its resume, and ``montecarlo --gains``.

One short run of the paper robot: 8 Adam steps on a 6 s horizon, a held-out set of 2
maneuvers; then ``--resume`` to 10 steps, and a Monte Carlo study of the tuned gains.
(Adam's first steps cross the actuator limits, which the untuned design touches; the
penalty brings the run back inside them within a few steps, and the result is the best
iterate inside: 8 steps leave room for that.)
"""

import json

import numpy as np
import pytest

import tuning as tn
from jaxflex.cli import main

TUNE = ["tune", "--t-final", "6", "--t-switch", "3", "--n-save", "11", "--holdout", "2",
        "--checkpoint-every", "1", "--quiet"]
STEPS = 8


@pytest.fixture(scope="module")
def tuned(tmp_path_factory):
    out = tmp_path_factory.mktemp("tune")
    assert main([*TUNE, "--steps", str(STEPS), "--out", str(out)]) == 0
    first = (out / "history.csv").read_text().splitlines()
    assert main([*TUNE, "--steps", str(STEPS + 2), "--resume", "--out", str(out)]) == 0
    return out, first


@pytest.mark.slow
def test_tune_writes_its_outputs_and_lowers_the_loss(tuned):
    out, _ = tuned
    for name in ("tuned.json", "history.csv", "holdout.json", "holdout.csv",
                 "loss_history.png", "maneuver_before_after.png", "holdout_histograms.png"):
        assert (out / name).is_file(), name
    data = json.loads((out / "tuned.json").read_text())
    # The default objective: the untuned design scores its number of terms (4: tracking,
    # elastic, effort, terminal; the limit term is 0), each term a ratio to it.
    np.testing.assert_allclose(data["loss_before"]["loss"], 4.0, rtol=1e-12)
    assert data["loss_after"]["loss"] < data["loss_before"]["loss"]
    assert data["objective"]["scored_window_s"] == [5.0, 6.0]
    assert "lambda_e" in data["not_tuned"] and "zero" in data["not_tuned"]["lambda_e"]
    assert max(data["peak_u_after_over_limit"]) <= 1 + tn.LIMIT_TOLERANCE
    holdout = json.loads((out / "holdout.json").read_text())
    assert holdout["n"] == 2 and set(holdout["designs"]) == {"untuned", "tuned"}
    assert set(holdout["designs"]["tuned"]) >= {"loss", "settling_time", "tip_settling_time",
                                               "peak_tip", "peak_u"}


@pytest.mark.slow
def test_resume_computes_only_the_remaining_steps(tuned):
    out, first = tuned
    rows = (out / "history.csv").read_text().splitlines()
    assert len(rows) == 1 + STEPS + 2
    assert rows[: 1 + STEPS] == first  # the rows before the interruption are kept unchanged
    data = json.loads((out / "tuned.json").read_text())
    assert data["steps"] == STEPS + 2


@pytest.mark.slow
def test_montecarlo_runs_the_tuned_gains(tuned, tmp_path, capsys):
    out, _ = tuned
    mc = tmp_path / "mc"
    assert main(["montecarlo", "--gains", str(out / "tuned.json"), "--n", "2", "--chunk", "2",
                 "--t-final", "6", "--n-save", "11", "--no-progress", "--out", str(mc)]) == 0
    summary = json.loads((mc / "summary.json").read_text())
    tuned_ts = json.loads((out / "tuned.json").read_text())["t_s"]
    assert summary["options"]["t_switch"] == pytest.approx(tuned_ts, rel=1e-15)
    assert summary["n"] == 2
    bad = tmp_path / "bad.json"
    bad.write_text('{"stabilizer": "composite", "t_s": 3.0}')
    assert main(["montecarlo", "--gains", str(bad), "--n", "2", "--out", str(mc)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "lambda_e" in err[0] and str(bad) in err[0]
