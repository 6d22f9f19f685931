"""Tests of ``jaxflex reproduce``: files, summary content, the experiment controller, CLI.

One short reproduction (``T_FINAL`` = 8 s, 161 save points) runs once for the module:
one closed-loop compile serves all five experiments (and the re-runs of two of them
that are compared with the independent SciPy baseline, 3 s past the switch).
"""

from __future__ import annotations

import json

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import (
    SCIPY_OUTPUT_ATOL,
    SCIPY_TIP_ATOL,
    TRACK_TOL,
    assert_matches_baseline,
    baseline_run,
)

import jaxflex as jf
from jaxflex import cli as _cli
from jaxflex._reproduce import (
    EXPERIMENTS,
    _lqr_designs,
    _paper_gains,
    _PaperExperiments,
    _settle_time,
    run_experiments,
)
from jaxflex.plot._reproduce import reproduce

T_FINAL = 8.0
N_SAVE = 161

EXPERIMENT_KEYS = {
    "title", "status", "status_code", "max_abs_error_before_switch",
    "max_abs_error_after_switch", "peak_tip_deflection_m", "peak_tip_deflection_time_s",
    "peak_tip_deflection_after_switch_m", "final_tip_deflection_m", "tip_settle_time_s",
    "output_settle_time_s", "final_output_error", "peak_abs_input", "solver_steps",
    "wall_time_s",
}
OUTPUTS = ["x0", "y0", "th_0", "th_1", "th_2"]
INPUTS = ["Fx", "Fy", "T1", "T2", "T3", "u1", "u2", "u3", "u4"]


@pytest.fixture(scope="module")
def reproduction(tmp_path_factory):
    out = tmp_path_factory.mktemp("reproduction")
    summary = reproduce(out, t_final=T_FINAL, n_save=N_SAVE, progress=False)
    return out, summary


@pytest.fixture(scope="module")
def baseline():
    """The SciPy baseline's runs of two experiments at the reproduction's save times."""
    ts = np.linspace(0.0, T_FINAL, N_SAVE)
    return {name: baseline_run(name, ts) for name in ("none", "composite")}


@pytest.mark.slow
@pytest.mark.parametrize("name", ["none", "composite"])
def test_experiment_trajectories_match_the_scipy_baseline(reproduction, baseline, name):
    """The experiment's whole trajectory (run again: the reproduction's compiled program)
    against the independent SciPy baseline: tips, outputs, inputs at every save time."""
    trajs, _ = run_experiments(jf.Robot.paper(), jf.Maneuver.paper(), t_final=T_FINAL,
                               n_save=N_SAVE, experiments=(name,), progress=False)
    traj = jax.tree.map(np.asarray, trajs[name])
    assert_matches_baseline(traj, name, T_FINAL)
    # The summary reports this trajectory.
    entry = reproduction[1]["experiments"][name]
    np.testing.assert_allclose(list(entry["peak_tip_deflection_m"].values()),
                               np.abs(traj.tip_deflection).max(0), rtol=1e-12)
    np.testing.assert_allclose(list(entry["max_abs_error_after_switch"].values()),
                               np.abs(traj.y - traj.y_ref)[traj.ts > 5.0].max(0), rtol=1e-12)


@pytest.mark.slow
def test_files_written(reproduction):
    out, summary = reproduction
    assert (out / "summary.json").is_file() and (out / "summary.md").is_file()
    figures = summary["figures"]
    for name in EXPERIMENTS:
        for kind in ("outputs", "inputs", "tip_deflections", "snapshots"):
            assert f"{name}_{kind}.png" in figures
    for name in ("tip_deflection_comparison.png", "eigenvalues.png"):
        assert name in figures
    for name in figures:
        data = (out / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000, name
    assert not list(out.glob(".jaxflex-write-test-*"))  # the write probe is cleaned up


@pytest.mark.slow
def test_summary_json_matches_return_value_and_has_the_keys(reproduction):
    out, summary = reproduction
    loaded = json.loads((out / "summary.json").read_text())
    assert loaded == json.loads(json.dumps(summary))
    assert list(loaded["experiments"]) == list(EXPERIMENTS)
    for name, entry in loaded["experiments"].items():
        assert set(entry) == EXPERIMENT_KEYS, name
        assert entry["status"] == "ok" and entry["status_code"] == 0
        assert list(entry["max_abs_error_before_switch"]) == OUTPUTS
        assert list(entry["max_abs_error_after_switch"]) == OUTPUTS
        assert list(entry["peak_tip_deflection_m"]) == ["link1", "link2"]
        assert list(entry["peak_abs_input"]) == INPUTS
    assert loaded["robot"]["EI_N_m2"] == [60.0, 60.0]
    assert "EI = 60" in loaded["robot"]["label"]
    assert loaded["t_final_s"] == T_FINAL and loaded["t_switch_s"] == 5.0
    assert loaded["n_save"] == N_SAVE


@pytest.mark.slow
def test_summary_values_are_the_papers_findings(reproduction, baseline):
    _, s = reproduction
    e = s["experiments"]
    # Inverse control: exact tracking, persistent vibration; its peak tip deflections
    # are the SciPy baseline's over the same save times (0.0357 m and 0.0079 m).
    for name in ("none", "composite", "decoupled", "velocity"):
        assert max(e[name]["max_abs_error_before_switch"].values()) < TRACK_TOL, name
    np.testing.assert_allclose(list(e["none"]["peak_tip_deflection_m"].values()),
                               np.abs(baseline["none"]["tip"]).max(0), rtol=0,
                               atol=SCIPY_TIP_ATOL)
    assert max(e["none"]["max_abs_error_after_switch"].values()) < TRACK_TOL
    assert e["none"]["tip_settle_time_s"] is None  # never below 1 mm
    assert e["none"]["peak_tip_deflection_after_switch_m"]["link1"] > 5e-3
    assert all(v == 0.0 for k, v in e["none"]["peak_abs_input"].items() if k.startswith("u"))
    # Decoupled LQR / velocity feedback: tracking stays exact after the switch.
    for name in ("decoupled", "velocity"):
        assert max(e[name]["max_abs_error_after_switch"].values()) < TRACK_TOL, name
        assert e[name]["peak_abs_input"]["u1"] > 0.0
    # Composite switched: a small tracking error after the switch (0.022 rad on th_1),
    # the SciPy baseline's at every output; vibration below 1 mm soon after the switch.
    err = e["composite"]["max_abs_error_after_switch"]
    assert 1e-4 < max(err.values()) < 0.05
    ref = baseline["composite"]
    np.testing.assert_allclose(list(err.values()), np.abs(ref["err"][ref["ts"] > 5.0]).max(0),
                               rtol=0, atol=SCIPY_OUTPUT_ATOL)
    assert e["composite"]["tip_settle_time_s"] is not None
    assert 5.0 <= e["composite"]["tip_settle_time_s"] < 7.0
    # Composite alone: far from the reference while the inverse controller would track.
    assert e["composite_only"]["max_abs_error_before_switch"]["x0"] > 1.0
    far = max(e["composite_only"]["final_output_error"].values())
    near = max(e["composite"]["final_output_error"].values())
    assert far > 10 * near
    # Closed-loop eigenvalues: all in the open left half-plane.
    eig = s["eigenvalues"]
    assert len(eig["composite"]) == 18 and len(eig["decoupled"]) == 8
    assert all(re < 0 for re, _ in eig["composite"] + eig["decoupled"])
    robot = jf.Robot.paper()
    ref = jf.closed_loop_eigenvalues(robot, jf.paper_controller(robot, "composite"),
                                     jf.Maneuver.paper().y_target)
    for key in ("composite", "decoupled"):
        got = np.array([complex(re, im) for re, im in eig[key]])
        np.testing.assert_allclose(np.sort_complex(got), np.sort_complex(np.asarray(ref[key])),
                                   rtol=1e-9)


@pytest.mark.slow
def test_summary_md_is_readable(reproduction):
    out, _ = reproduction
    md = (out / "summary.md").read_text()
    assert md.startswith("# jaxflex reproduction")
    for name in EXPERIMENTS:
        assert f"| {name} |" in md
    assert "never" in md  # inverse control alone never settles below 1 mm
    assert "calibrated EI = 60" in md


def test_settle_time():
    ts = np.arange(6.0)
    assert _settle_time(ts, np.array([3, 2, 0.5, 0.2, 0.1, 0.1])) == pytest.approx(1 + 1 / 1.5)
    assert _settle_time(ts, np.full(6, 0.5)) == 0.0
    assert _settle_time(ts, np.array([0.5, 0.5, 0.5, 0.5, 0.5, 2.0])) is None


@pytest.mark.slow
def test_experiment_controller_is_the_paper_controller():
    """The five-in-one controller gives each experiment's library law, both phases."""
    robot, man = jf.Robot.paper(), jf.Maneuver.paper()
    laws = tuple(jf.paper_controller(robot, name) for name in EXPERIMENTS)
    F, K_f = _paper_gains(robot, man, laws)
    rng = np.random.default_rng(0)
    z = jnp.asarray(np.r_[np.asarray(man.y0) + 0.1 * rng.standard_normal(5),
                          1e-2 * rng.standard_normal(4)])
    zd = jnp.asarray(0.3 * rng.standard_normal(9))
    xs = jnp.asarray(1e-3 * rng.standard_normal(5))

    @jax.jit
    def both(t, phase, z, zd, xs):
        from jaxflex._plant import solve_plant

        plant = solve_plant(robot, z, zd)
        mine, lib = [], []
        for k, law in enumerate(laws):
            multi = _PaperExperiments(laws=laws, index=jnp.asarray(k), t_switch=jnp.asarray(5.0),
                                      F=F, K_f=K_f)
            prepared = multi.prepare(robot, man)  # {"F": F, "K_f": K_f}, as law.prepare
            mine.append(multi.control(phase, t, z, zd, xs, robot, man, prepared, plant))
            lib.append(law.control(phase, t, z, zd, xs, robot, man, prepared, plant))
        return jnp.stack(mine), jnp.stack(lib)

    # The gains the library's laws would solve for themselves (inside their simulation).
    lib_gains = eqx.filter_jit(
        lambda: (laws[1].prepare(robot, man)["F"], laws[3].prepare(robot, man)["K_f"])
    )()
    np.testing.assert_allclose(F, lib_gains[0], rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(K_f, lib_gains[1], rtol=1e-10, atol=1e-12)
    for t, phase in ((2.0, 0.0), (6.0, 1.0)):
        mine, lib = both(t, phase, z, zd, xs)
        np.testing.assert_allclose(mine, lib, rtol=1e-9, atol=1e-11)
        if phase:  # the stabilizers do act after the switch
            assert not np.allclose(lib[EXPERIMENTS.index("none")],
                                   lib[EXPERIMENTS.index("decoupled")])


def test_printed_stiffness_designs_are_stable_and_match_scipy():
    """``--printed-stiffness``: the composite problem is well posed (SciPy solves it to a
    stable loop) although ``jf.lqr``'s eager PBH test calls it unstabilizable."""
    import scipy.linalg as sl

    robot, man = jf.Robot.paper_printed(), jf.Maneuver.paper()
    laws = tuple(jf.paper_controller(robot, name) for name in EXPERIMENTS)
    composite, decoupled = _lqr_designs(robot, man, laws)
    A, B = (np.asarray(x) for x in jf.linearize(robot, man.y_target))
    q, r = jf.paper_composite_weights(robot)
    S = sl.solve_continuous_are(A, B, np.diag(q), np.diag(r))
    np.testing.assert_allclose(composite.S, S, rtol=1e-8, atol=1e-8 * np.abs(S).max())
    assert np.asarray(composite.E).real.max() < 0
    assert np.asarray(decoupled.E).real.max() < 0


def test_bad_arguments_raise_before_simulating(tmp_path):
    with pytest.raises(ValueError, match="t_final"):
        reproduce(tmp_path / "a", t_final=5.0, progress=False)
    with pytest.raises(ValueError, match="n_save"):
        reproduce(tmp_path / "b", n_save=1, progress=False)
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    with pytest.raises(ValueError, match="out_dir"):
        reproduce(blocker / "sub", progress=False)


def test_cli_unwritable_folder_exits_2_with_one_line(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    code = _cli.main(["reproduce", "--out", str(blocker / "sub")])
    err = capsys.readouterr().err
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("jaxflex reproduce: error: out_dir"), err


def test_cli_bad_horizon_exits_2(tmp_path, capsys):
    code = _cli.main(["reproduce", "--out", str(tmp_path / "r"), "--t-final", "3", "--quiet"])
    err = capsys.readouterr().err
    assert code == 2 and len(err.strip().splitlines()) == 1 and "t_final" in err


def test_cli_help_states_defaults_and_units(capsys):
    assert _cli.main(["reproduce", "--help"]) == 0  # --help exits 0, as a return code
    text = " ".join(capsys.readouterr().out.split())  # undo argparse's line wrapping
    assert "--printed-stiffness" in text and "EI = 120 N m^2" in text
    assert "(default: reproduction)" in text and "horizon, s" in text
    assert "(default: 20.0)" in text and "(default: 401)" in text
