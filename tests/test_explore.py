"""The explorer (``jaxflex.explore``), headless: its controls set from Python as clicks.

Every change must give the trajectory ``jaxflex.simulate`` gives for the same settings,
and no change of value may compile anything (the programs traced are counted with
``jax.monitoring``). Bad combinations come back as a message, never as an exception;
a change that arrives while a run is on replaces the pending one; "export" writes a
gains file that ``tuning.load_tuned`` reads back; "animate" shows an animation.

One small robot (1 link, 1 mode), a 3 s horizon and 31 save points keep it cheap: the
composite and the decoupled programs compile once each for the whole module.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading

import numpy as np
import pytest

import jaxflex as jf  # before equinox: it picks equinox's error mode (see its docstring)

pytest.importorskip("ipywidgets")
pytest.importorskip("matplotlib")

import equinox as eqx  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import matplotlib  # noqa: E402

matplotlib.use("Agg")

DEG = np.pi / 180
HORIZONS = (3.0, 4.0)  # the explorer starts at 3 s; 4 s is never simulated here
N_SAVE = 31
MAX_STEPS = 2000  # the nominal run takes a few hundred


class _Traces:
    """Counts the programs JAX traces (a jitted function's cache miss traces first)."""

    def __init__(self):
        self.count = 0
        jax.monitoring.register_event_duration_secs_listener(self._on_event)

    def _on_event(self, name, secs, **kwargs):
        if name.endswith("jaxpr_trace_duration"):
            self.count += 1


TRACES = _Traces()


def tiny():
    robot = jf.Robot.paper(n_links=1, n_modes=1)
    maneuver = jf.Maneuver(np.array([0.5, -0.5, 60 * DEG, 45 * DEG]),
                           np.array([0.0, 0.0, 90 * DEG, 90 * DEG]), tau=1.5)
    return robot, maneuver


def make(**kwargs):
    robot, maneuver = tiny()
    return jf.explore(robot, maneuver, horizons=HORIZONS,
                      **{"n_save": N_SAVE, "max_steps": MAX_STEPS, "sync": True, **kwargs})


@pytest.fixture(scope="module")
def explorer():
    return make()


def expected(settings):
    """The trajectory of ``settings`` computed here, independently of the explorer."""
    robot, maneuver = tiny()
    robot = eqx.tree_at(
        lambda r: (r.platform_mass, r.platform_inertia, r.link_mass, r.EI, r.payload_mass),
        robot,
        (robot.platform_mass * settings.mass, robot.platform_inertia * settings.mass,
         robot.link_mass * settings.mass, robot.EI * settings.EI,
         robot.payload_mass * settings.payload),
    )
    maneuver = jf.Maneuver(maneuver.y0, maneuver.y_target, tau=settings.tau)
    q_diag, r_diag = jf.paper_composite_weights(robot)
    qf_diag, rf_diag = jf.paper_decoupled_weights(robot)
    q, r = 10.0**settings.log_q, 10.0**settings.log_r
    composite, decoupled = settings.stabilizer == "composite", settings.stabilizer == "decoupled"
    controller = jf.paper_controller(
        robot, settings.stabilizer, settings.t_switch, lambda_e=settings.lambda_e,
        Q=q_diag * (q if composite else 1.0), R=r_diag * (r if composite else 1.0),
        Q_f=qf_diag * (q if decoupled else 1.0), R_f=rf_diag * (r if decoupled else 1.0),
        velocity_gain=settings.velocity_gain,
    )
    return jf.simulate(robot, maneuver, controller, settings.horizon, n_save=N_SAVE,
                       max_steps=MAX_STEPS, throw=False, solver="per_phase")


def change(explorer, name, value):
    """Set one control as a click would; the number of programs traced meanwhile."""
    before = TRACES.count
    explorer.controls[name].value = value
    return TRACES.count - before


def assert_matches_simulate(explorer):
    run = explorer.result
    assert run.ok, run.message
    assert run.settings == explorer.settings
    want = expected(run.settings)
    assert int(want.status) == 0
    for field in ("ts", "z", "zd", "u", "y_ref", "tip_deflection"):
        got, ref = np.asarray(getattr(run.trajectory, field)), np.asarray(getattr(want, field))
        np.testing.assert_allclose(got, ref, rtol=0, atol=1e-12, err_msg=field)


CHANGES = [("t_switch", 2.0), ("lambda_e", 1.6), ("log_q", 0.5), ("log_r", -0.5),
           ("mass", 1.3), ("EI", 0.7), ("payload", 2.0), ("tau", 1.2)]


def test_import_jaxflex_loads_no_widgets_and_no_matplotlib():
    code = ("import sys, jaxflex; bad = [m for m in ('ipywidgets', 'matplotlib') "
            "if m in sys.modules]; assert not bad, bad; assert callable(jaxflex.explore)")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          env={**os.environ, "JAXFLEX_COMPILATION_CACHE": "0"})
    assert done.returncode == 0, done.stderr


def test_first_run_and_its_interface(explorer):
    assert explorer.result is not None and explorer.runs == 1
    assert_matches_simulate(explorer)
    assert explorer.image.value[:8] == b"\x89PNG\r\n\x1a\n"
    assert "settling time" in explorer.summary.value and "simulated in" in explorer.status.value
    assert explorer.result.eigenvalues.real.max() < 0  # the composite LQR at the target


def test_each_change_of_value_resimulates_without_compiling(explorer):
    previous, image, runs = explorer.result.trajectory, explorer.png(), explorer.runs
    for name, value in CHANGES:
        assert change(explorer, name, value) == 0, f"changing {name} traced a program"
        assert explorer.runs == runs + 1
        assert_matches_simulate(explorer)
        moved = np.abs(np.asarray(explorer.result.trajectory.z) - np.asarray(previous.z)).max()
        assert moved > 0, name
        # (lambda_e moves nothing visible: the maneuver starts on its reference, which
        # the inverse controller then tracks exactly.)
        assert moved < 1e-6 or explorer.png() != image, name
        previous, image, runs = explorer.result.trajectory, explorer.png(), explorer.runs


def test_a_redraw_on_the_drawn_background_equals_a_full_draw(explorer, monkeypatch):
    canvas = explorer._figure.canvas
    full_draws, draw = [], canvas.draw
    monkeypatch.setattr(canvas, "draw", lambda: (full_draws.append(1), draw())[1])
    value = explorer.controls["lambda_e"].value
    explorer.controls["lambda_e"].value = value + 0.05  # nothing moves off the reference
    assert explorer.result.ok and not full_draws  # the limits held: background reused
    kept = explorer.png()
    explorer._background_key = None  # forget the background: the next redraw is full
    explorer._draw(explorer.result)
    assert len(full_draws) == 1 and explorer.png() == kept
    explorer.controls["lambda_e"].value = value
    # Limits that change: the axes concerned are drawn anew on the background, and the
    # picture is again the one a full draw makes.
    drawn = explorer._background_key
    explorer.controls["payload"].value = 4.0
    assert explorer.result.ok and explorer._background_key != drawn and len(full_draws) == 1
    kept = explorer.png()
    explorer._background_key = None
    explorer._draw(explorer.result)
    assert len(full_draws) == 2 and explorer.png() == kept
    explorer.controls["payload"].value = 1.0


def test_a_new_stabilizer_compiles_once_and_then_only_values_change(explorer):
    assert change(explorer, "stabilizer", "decoupled") > 0  # its own program
    assert_matches_simulate(explorer)
    for name, value in (("log_q", 1.0), ("t_switch", 1.8), ("lambda_e", 1.2)):
        assert change(explorer, name, value) == 0, name
        assert_matches_simulate(explorer)
    assert explorer.result.eigenvalues.size == 2  # the flexible-mode loop, (q, q')
    assert change(explorer, "stabilizer", "composite") == 0  # compiled already
    assert_matches_simulate(explorer)
    assert explorer.controls["velocity_gain"].disabled
    assert not explorer.controls["log_q"].disabled


def test_bad_combinations_are_messages(explorer):
    with explorer.hold():
        explorer.controls["horizon"].value = 3.0
        explorer.controls["t_switch"].value = 3.5
    run = explorer.result
    assert "beyond the horizon" in run.message and run.trajectory is None
    assert "beyond the horizon" in explorer.message.value

    # A run that stops early shows the solver's status: a step limit below what the
    # nominal run takes (its own compiled program: max_steps is static).
    short = make(max_steps=50)
    run = short.result
    assert int(run.trajectory.status) == jf.Status.MAX_STEPS
    assert jf.status_message(jf.Status.MAX_STEPS) in run.message
    assert "step limit" in short.message.value

    with explorer.hold():
        explorer.controls["t_switch"].value = 1.5
    assert explorer.result.ok and explorer.message.value == ""

    # Q = 0 leaves the undamped modes and the free-flying drift out of the cost: the
    # Riccati equation has no stabilizing solution. Same shapes: nothing compiles.
    robot, _ = tiny()
    before = TRACES.count
    failing = make(base=jf.paper_controller(robot, "composite", 1.5, Q=np.zeros(2 * robot.n)))
    assert TRACES.count == before
    assert "Riccati" in failing.result.message and failing.result.trajectory is None
    assert "Riccati" in failing.message.value


def test_changes_during_a_run_replace_the_pending_one():
    ex = make(sync=False)
    assert ex.wait(600)
    done, gate, started = [], threading.Event(), threading.Event()
    compute = ex.compute

    def gated(settings):
        started.set()
        gate.wait(60)
        done.append(settings)
        return compute(settings)

    ex.compute = gated
    statuses = []
    ex.status.observe(lambda change: statuses.append(change["new"]), names="value")
    ex.controls["lambda_e"].value = 1.1  # starts a run, held at the gate
    assert started.wait(60)
    ex.controls["lambda_e"].value = 1.2  # pending
    ex.controls["lambda_e"].value = 1.3  # replaces it
    ex.controls["EI"].value = 0.9  # replaces it again
    assert any("simulating" in s for s in statuses)
    assert any("newer change is waiting" in s for s in statuses)
    gate.set()
    assert ex.wait(600)
    assert [s.lambda_e for s in done] == [1.1, 1.3] and done[-1].EI == 0.9
    assert ex.result.settings == ex.settings
    assert_matches_simulate(ex)
    assert ex.process() is False  # nothing left pending


def test_hold_runs_once_for_several_controls(explorer):
    runs = explorer.runs
    with explorer.hold():
        explorer.controls["lambda_e"].value = 1.4
        explorer.controls["mass"].value = 0.9
        explorer.controls["tau"].value = 1.0
    assert explorer.runs == runs + 1
    assert_matches_simulate(explorer)


def test_export_round_trips_through_load_tuned(explorer, tmp_path):
    import tuning

    with explorer.hold():
        explorer.controls["log_q"].value = 0.7
        explorer.controls["log_r"].value = -0.4
        explorer.controls["t_switch"].value = 1.7
    path = tmp_path / "gains.json"
    explorer.gains_path.value = str(path)
    explorer.export_button.click()
    assert str(path) in explorer.message.value
    data = json.loads(path.read_text())
    assert data["stabilizer"] == "composite" and data["source"] == "jaxflex.explore"
    robot, _ = tiny()
    loaded = tuning.load_tuned(path, robot, stabilizer="composite")
    current = explorer.problem(explorer.settings)[2]
    for field in ("lambda_e", "t_switch", "Q", "R"):
        np.testing.assert_allclose(np.asarray(getattr(loaded, field)),
                                   np.asarray(getattr(current, field)), rtol=1e-12,
                                   err_msg=field)
    with pytest.raises(ValueError, match="gains file"):  # sized for the tiny robot only
        tuning.load_tuned(path, jf.Robot.paper())

    # A design the tuner's parametrization cannot hold is refused as a message.
    explorer.controls["t_switch"].value = 0.0
    assert explorer.export(str(tmp_path / "refused.json")) is None
    assert "export refused" in explorer.message.value
    explorer.controls["t_switch"].value = 1.5


def test_export_runs_in_jaxflex_montecarlo(tmp_path, monkeypatch):
    """The paper robot's export, read by ``jaxflex montecarlo --gains``. The run takes
    Tsit5 in both phases (``--solver tsit5``), whose program compiles in a fraction of
    the per-phase default's time: the test is about the file. The explorer is built
    without its first run: the export needs the settings only."""
    from jaxflex.cli import main
    from jaxflex.plot._explore import Explorer

    monkeypatch.setattr(Explorer, "_request", lambda self: None)
    ex = jf.explore(horizons=(6.0,), sync=True)
    assert ex.result is None
    ex.controls["t_switch"].value = 3.0
    ex.controls["log_q"].value = 0.5
    path = ex.export(str(tmp_path / "gains.json"))
    assert path is not None, ex.message.value
    out = tmp_path / "mc"
    assert main(["montecarlo", "--gains", path, "--n", "2", "--chunk", "2", "--t-final", "6",
                 "--n-save", "11", "--solver", "tsit5", "--no-progress", "--no-plots",
                 "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["n"] == 2 and summary["options"]["t_switch"] == pytest.approx(3.0)
    assert summary["options"]["stabilizer"] == "composite"
    assert summary["options"]["solver"] == "tsit5"


def test_animate_shows_an_inline_animation(explorer):
    explorer.animate_button.click()
    (output,) = explorer.animation.outputs
    page = output["data"]["text/html"]
    assert "<script" in page and "animation" in page.lower()


def test_explore_refuses_bad_arguments():
    robot, maneuver = tiny()
    with pytest.raises(ValueError, match="Maneuver.paper"):
        jf.explore(robot)
    with pytest.raises(ValueError, match="horizons"):
        jf.explore(robot, maneuver, horizons=(0.0,))
    with pytest.raises(ValueError, match="n_save"):
        jf.explore(robot, maneuver, n_save=1)
    with pytest.raises(ValueError, match="base"):
        jf.explore(robot, maneuver, base=jf.paper_controller(robot, "none"))
    assert jnp.isfinite(robot.EI).all()
