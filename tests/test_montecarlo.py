"""Monte Carlo runner, plots and CLI (lean: 4 compiled programs in all).

One compiled chunk program in this process (n = 40 in one chunk of 40, with a step
budget per sample of ``BATCH_CAP`` that sends some samples to the one-sample re-run
program) and two in a subprocess with two host CPU devices (chunk 8 on one device;
chunk 8 over two devices; no budget), started first so the compilations overlap. A
chunk of 40 is past the batch size (about 32) from which XLA:CPU would hand the
right-hand side's reductions to YNNPACK, so the bitwise agreement of the two
one-device runs (statuses, step counts) shows that neither the chunk size nor the
re-runs change the solve; the
two-device run agrees to the solver's tolerance (the guarantee of monte_carlo's
"Determinism" section). A distribution that poisons some samples (NaN stiffness,
negative stiffness, a stiff arm whose solve never finishes) checks that failures are
reported per sample, truthfully, and never abort the batch.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxflex as jf
from jaxflex._montecarlo import (
    AbstractScatter,
    MonteCarloResult,
    Scatter,
    monte_carlo,
    perturbations,
    save_npz,
)
from jaxflex.cli import main as cli_main

HERE = Path(__file__).resolve().parent

# One configuration for every run (each distinct configuration compiles separately).
# Tsit5 in both phases, explicitly: this module checks the runner (chunks, devices,
# re-runs, failures), and an explicit solver compiles its four programs in a
# fraction of the per-phase default's time. The default under monte_carlo runs in
# tests/test_cli_end_to_end.py and notebook 03; tests/test_solvers.py checks that a
# StiffSwitch sample's steps do not depend on its batch.
N, SEED, T_FINAL = 40, 1, 0.5
KW = dict(n_save=11, rtol=1e-6, atol=1e-9, max_steps=1000, solver=diffrax.Tsit5())
STABILIZER, T_SWITCH = "composite", 0.25
TOL = dict(rtol=1e-9, atol=1e-12)  # same samples computed in differently shaped batches
# Step budget inside a chunk (per phase) of this process's runs: the good samples take
# 170-200 steps per phase, so some of them (and the stiff ones) are re-run alone.
BATCH_CAP = 190


class PoisonedScatter(AbstractScatter):
    """The default scatter, but some samples are poisoned.

    A draw ``v ~ U(0, 1)`` per sample: ``v < 0.1`` gets EI = NaN (an invalid input:
    INVALID_INPUT, not simulated); ``0.1 <= v < 0.2`` gets a negative EI (NONPHYSICAL,
    not simulated); ``0.2 <= v < 0.4`` gets a 400 times stiffer arm (20 times higher
    frequencies: its adaptive solve runs out of steps, MAX_STEPS, while the others
    finish).
    """

    base: Scatter

    def sample(self, key, robot, maneuver):
        drawn = self.base.sample(key, robot, maneuver)
        v = jax.random.uniform(jax.random.fold_in(key, 7919))
        factor = jnp.where(v < 0.1, jnp.nan, jnp.where(v < 0.2, -1.0,
                                                       jnp.where(v < 0.4, 400.0, 1.0)))
        return eqx.tree_at(lambda s: s.robot.EI, drawn, factor * drawn.robot.EI)


def problem():
    robot = jf.Robot.paper()
    controller = jf.paper_controller(robot, STABILIZER, t_switch=T_SWITCH)
    return robot, controller, PoisonedScatter(Scatter())


def run(chunk, devices=None, seed=SEED, **extra):
    robot, controller, dist = problem()
    return monte_carlo(robot, controller, N, seed=seed, t_final=T_FINAL, chunk=chunk,
                       distribution=dist, devices=devices, progress=False, **KW, **extra)


_SUBPROCESS = textwrap.dedent(
    """
    import sys
    import numpy as np
    import jax
    sys.path.insert(0, {tests!r})
    import test_montecarlo as t
    assert len(jax.devices()) == 2, jax.devices()
    out = {{}}
    for name, devices in (("one", jax.devices()[:1]), ("two", jax.devices())):
        r = t.run(chunk=8, devices=devices)
        out[name + "_sharding"] = np.asarray(r.summary["sharding"])
        out[name + "_status"] = r.status
        out[name + "_steps"] = r.num_steps
        out[name + "_tip"] = r.metrics.peak_tip_deflection
        out[name + "_energy"] = r.metrics.residual_energy
        out[name + "_y0"] = r.samples.maneuver.y0
        out[name + "_EI"] = r.samples.robot.EI
        out[name + "_chunk"] = np.asarray(r.summary["chunk"])
    np.savez({path!r}, **out)
    """
)


@pytest.fixture(scope="module")
def two_devices(tmp_path_factory):
    """Start the 2-device subprocess first (it compiles while this process does)."""
    path = tmp_path_factory.mktemp("mc") / "two_devices.npz"
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2",
               JAX_PLATFORMS="cpu")
    proc = subprocess.Popen(
        [sys.executable, "-c", _SUBPROCESS.format(tests=str(HERE), path=str(path))],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )
    yield proc, path
    if proc.poll() is None:
        proc.kill()


@pytest.fixture(scope="module")
def result(two_devices) -> MonteCarloResult:
    return run(chunk=N, batch_max_steps=BATCH_CAP)


# ------------------------------------------------------------------------- validation
def test_bad_arguments_raise_before_compiling():
    robot, controller, _ = problem()
    with pytest.raises(ValueError, match="EI"):
        Scatter(EI=1.0)
    with pytest.raises(ValueError, match="modal"):
        Scatter(modal=-1e-3)
    for kwargs, match in (
        (dict(n=0), "n = 0"),
        (dict(n=4, chunk=0), "chunk"),
        (dict(n=4, seed=-1), "seed"),
        (dict(n=4, t_final=-1.0), "t_final"),
        (dict(n=4, distribution="uniform"), "distribution"),
        (dict(n=4, throw=True), "throw"),
        (dict(n=4, devices=[]), "devices"),
        (dict(n=4, batch_max_steps=0), "batch_max_steps = 0"),
        (dict(n=4, max_steps=2.5), "max_steps = 2.5"),
    ):
        with pytest.raises(ValueError, match=match):
            monte_carlo(robot, controller, progress=False, **kwargs)
    with pytest.raises(ValueError, match="paper maneuver"):
        monte_carlo(jf.Robot.paper(n_links=3), controller, 4, progress=False)


# ---------------------------------------------------------------------------- results
@pytest.mark.slow
def test_statuses_failures_and_summary(result):
    assert result.n == N
    bad = ~result.ok
    EI = np.asarray(result.samples.robot.EI)[:, 0]
    invalid = np.isnan(EI)
    negative = EI < 0
    stiff = EI > 1000.0
    assert invalid.any() and negative.any() and stiff.any() and result.ok.any(), \
        "choose a SEED with all four"
    np.testing.assert_array_equal(bad, invalid | negative | stiff)
    assert np.all(result.status[invalid] == jf.Status.INVALID_INPUT)
    assert np.all(result.status[negative] == jf.Status.NONPHYSICAL)
    assert np.all(result.status[stiff] == jf.Status.MAX_STEPS)
    # A sample that was not simulated reports no step count; the others their own.
    not_simulated = invalid | negative
    assert np.all(result.num_steps[not_simulated] == -1)
    assert np.all(result.num_steps[~not_simulated] > 0)
    for leaf in jax.tree.leaves(result.metrics):  # NaN metrics for the failures only
        leaf = np.asarray(leaf)
        assert np.all(np.isnan(leaf[bad]))
        assert not np.any(np.isnan(leaf[~bad]))
    for i in range(N):
        assert result.reasons[i] == jf.status_message(result.status[i])
        assert ("not simulated" in result.reasons[i]) == not_simulated[i]
        assert "diverged" not in result.reasons[i]
    assert [i for i, _ in result.failures] == list(np.flatnonzero(bad))
    s = result.summary
    assert sum(s["counts"].values()) == N
    assert s["counts"]["OK"] == int(result.ok.sum())
    assert s["counts"]["MAX_STEPS"] == int(stiff.sum())
    assert s["counts"]["INVALID_INPUT"] == int(invalid.sum())
    assert s["counts"]["NONPHYSICAL"] == int(negative.sum())
    assert s["counts"]["NONFINITE"] == 0
    # The stiff samples and some good ones ran out of the chunk's step budget and were
    # finished alone (the good ones OK: the agreement with the subprocess's unbudgeted
    # runs is checked below).
    assert s["timing"]["batch_max_steps"] == BATCH_CAP
    assert int(stiff.sum()) < s["timing"]["n_rerun"] < int((~not_simulated).sum())
    assert [f["index"] for f in s["failures"]] == list(np.flatnonzero(bad))
    tip = s["metrics"]["peak_tip_deflection[link1]"]
    assert tip["n_finite"] == int(result.ok.sum())
    assert tip["p5"] <= tip["p50"] <= tip["p95"] <= tip["max"]
    json.dumps(s, allow_nan=False)  # JSON-ready


@pytest.mark.slow
def test_samples_lie_in_the_scatter(result):
    nominal = jf.Maneuver.paper()
    dy0 = np.asarray(result.samples.maneuver.y0) - np.asarray(nominal.y0)
    assert np.all(np.abs(dy0[:, :2]) <= 0.5) and np.all(np.abs(dy0[:, 2:]) <= np.deg2rad(5))
    assert np.ptp(dy0[:, 0]) > 0  # the samples differ
    ok = result.ok
    rel = np.asarray(result.samples.robot.EI)[ok] / 60.0 - 1.0
    assert np.all(np.abs(rel) <= 0.2)
    rel_mass = np.asarray(result.samples.robot.link_mass) - 1.0
    assert np.all(np.abs(rel_mass) <= 0.2) and np.ptp(rel_mass) > 0
    pert = perturbations(result)
    assert "EI[link1]" in pert and "y0[x0]" in pert and "zd0[q1]" in pert
    # the tip deflection record is consistent with its peak metric
    peak = np.max(np.abs(result.tip_deflection), axis=1)
    np.testing.assert_allclose(peak[ok], result.metrics.peak_tip_deflection[ok])
    assert np.all(np.isnan(result.tip_deflection[~np.isfinite(result.samples.robot.EI[:, 0])]))


@pytest.mark.slow
def test_same_seed_same_results_whatever_chunk_and_devices(result, two_devices):
    """monte_carlo's "Determinism" guarantee, exactly: the samples are bitwise the same
    everywhere; on one device the statuses and step counts are bitwise the same whatever
    the chunk size and the step budget, the metrics to 1e-10; on two devices the
    statuses are the same and the metrics agree to the solver's tolerance."""
    proc, path = two_devices
    log, _ = proc.communicate(timeout=900)
    assert proc.returncode == 0, log[-3000:]
    sub = np.load(path)
    assert result.summary["chunk"] == N and result.summary["timing"]["n_rerun"] > 0
    assert int(sub["one_chunk"]) == 8 and int(sub["two_chunk"]) == 8
    # The work was split: each chunk's inputs were laid out over both devices, one
    # half each, and the one-device run kept all of it on its one device.
    assert sub["two_sharding"].tolist() == [[0, 4], [1, 4]]
    assert sub["one_sharding"].tolist() == [[0, 8]]
    for name in ("one", "two"):
        np.testing.assert_array_equal(sub[f"{name}_y0"], result.samples.maneuver.y0)
        np.testing.assert_array_equal(sub[f"{name}_EI"], result.samples.robot.EI)
        np.testing.assert_array_equal(sub[f"{name}_status"], result.status)
    # one device, chunk 8 and no budget against chunk 40 with re-runs: the same solver
    # steps, bit for bit; the metrics, computed from the save times, to 1e-10
    # (measured 3e-12: the tip deflections' contraction rounds by batch shape)
    np.testing.assert_array_equal(sub["one_steps"], result.num_steps)
    np.testing.assert_allclose(sub["one_tip"], result.metrics.peak_tip_deflection, rtol=1e-10)
    np.testing.assert_allclose(sub["one_energy"], result.metrics.residual_energy, rtol=1e-10)
    # two devices: the solver's tolerance (rtol 1e-6 here; measured gaps ~1e-8)
    ok = result.ok
    np.testing.assert_allclose(sub["two_tip"][ok], result.metrics.peak_tip_deflection[ok],
                               rtol=1e-6)
    np.testing.assert_allclose(sub["two_energy"][ok], result.metrics.residual_energy[ok],
                               rtol=1e-6)
    steps, two = result.num_steps[ok], sub["two_steps"][ok]
    assert np.all(np.abs(two - steps) <= 0.02 * steps)


@pytest.mark.slow
def test_another_seed_reuses_the_compiled_program(result):
    again = run(chunk=N, seed=SEED + 1, batch_max_steps=BATCH_CAP)
    assert again.summary["timing"]["compile_s"] < 1.0  # cache hit: nothing recompiled
    assert not np.allclose(again.samples.maneuver.y0, result.samples.maneuver.y0)


# ------------------------------------------------------------------------ plots, files
@pytest.mark.slow
def test_plots(result):
    from matplotlib.figure import Figure

    from jaxflex.plot._montecarlo import (
        plot_metric_histograms,
        plot_metric_scatter,
        plot_tip_envelope,
    )

    assert isinstance(plot_metric_histograms(result), Figure)
    assert isinstance(plot_tip_envelope(result), Figure)
    assert isinstance(plot_metric_scatter(result, "settling_time"), Figure)
    with pytest.raises(ValueError, match="unknown"):
        plot_metric_histograms(result, ["no_such_metric"])


@pytest.mark.slow
def test_save_npz(result, tmp_path):
    save_npz(result, tmp_path / "r.npz")
    data = np.load(tmp_path / "r.npz")
    assert data["status"].shape == (N,)
    assert data["metric/peak_tip_deflection[link2]"].shape == (N,)
    assert data["robot/EI"].shape == (N, 2)
    assert data["tip_deflection"].shape == (N, KW["n_save"], 2)
    assert list(data["reasons"]) == list(result.reasons)


@pytest.mark.slow
def test_cli(result, tmp_path, monkeypatch, capsys):
    from jaxflex import _montecarlo

    # user mistakes: one line, exit status 2, nothing compiled
    assert cli_main(["montecarlo", "--n", "0"]) == 2
    assert capsys.readouterr().err.count("\n") == 1
    blocker = tmp_path / "file"
    blocker.write_text("")
    assert cli_main(["montecarlo", "--n", "4", "--out", str(blocker / "x")]) == 2
    assert "--out" in capsys.readouterr().err
    assert cli_main(["montecarlo", "--n", "4", "--t-final", "2", "--out", str(tmp_path)]) == 2
    assert "--t-switch" in capsys.readouterr().err  # 5 s default switch after t_final
    assert cli_main(["montecarlo", "--n", "4", "--batch-max-steps", "0"]) == 2
    assert "--batch-max-steps 0: expected" in capsys.readouterr().err
    # the writing path, with the simulation replaced by the fixture's result
    seen = {}

    def fake(robot, controller, n, **kwargs):
        seen.update(kwargs, n=n, stabilizer=controller.stabilizer)
        return result

    monkeypatch.setattr(_montecarlo, "monte_carlo", fake)
    out = tmp_path / "out"
    argv = ["montecarlo", "--n", str(N), "--stabilizer", "velocity", "--seed", "5",
            "--chunk", "4", "--t-final", "8", "--out", str(out), "--no-progress"]
    assert cli_main(argv) == 0
    assert seen["n"] == N and seen["seed"] == 5 and seen["chunk"] == 4
    assert seen["t_final"] == 8.0 and seen["stabilizer"] == "velocity"
    assert seen["max_steps"] == 100_000 and seen["batch_max_steps"] is None
    for name in ("results.npz", "summary.json", "histograms.png", "tip_envelope.png",
                 "scatter.png"):
        assert (out / name).stat().st_size > 0, name
    summary = json.loads((out / "summary.json").read_text())
    assert summary["options"]["seed"] == 5
    assert summary["options"]["batch_max_steps"] == BATCH_CAP  # the fixture's, as run
    printed = capsys.readouterr().out
    assert "MAX_STEPS" in printed and "INVALID_INPUT" in printed
