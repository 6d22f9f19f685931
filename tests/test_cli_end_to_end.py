"""The command line end to end: real runs of the installed ``jaxflex`` command.

Each command runs in a subprocess, as a user types it, tiny but with nothing faked:

- ``jaxflex reproduce --printed-stiffness``: the five experiments on the printed
  EI = 120 N m² robot, over 8 s with 161 save points. That is the horizon of
  tests/test_reproduce.py, so the compiled program is the same (the stiffness is an
  array leaf) and comes from the persistent compilation cache when that module ran
  first;
- ``jaxflex montecarlo``: four scattered samples in one chunk over 1 s, switching at
  0.5 s, with its plots.

The outputs are checked for content: the printed stiffness really used (its decoupled
eigenvalues against SciPy's CARE), every experiment integrated, the Monte Carlo
counts, metrics and options consistent with the command line.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import scipy.linalg as sl

import jaxflex as jf

JAXFLEX = str(Path(sys.executable).with_name("jaxflex"))
TIMEOUT = 900  # s per command: a cold compile on a loaded 2-core machine
PNG = b"\x89PNG\r\n\x1a\n"


def _jaxflex(*args, cwd):
    """Run the installed ``jaxflex`` command; returns the completed process."""
    if not os.path.exists(JAXFLEX):
        pytest.skip(f"no jaxflex command next to {sys.executable}")
    env = {k: v for k, v in os.environ.items() if k != "JAXFLEX_NOTEBOOK_SMALL"}
    done = subprocess.run([JAXFLEX, *args], cwd=cwd, env=env, capture_output=True, text=True,
                          timeout=TIMEOUT)
    assert done.returncode == 0, f"jaxflex {' '.join(args)}\n{done.stdout}\n{done.stderr}"
    return done


def _assert_pngs(folder, names):
    for name in names:
        data = (folder / name).read_bytes()
        assert data[:8] == PNG and len(data) > 10_000, name


@pytest.mark.slow  # ~90 s of CPU: the five-experiment compile and 22 figures
def test_reproduce_with_the_printed_stiffness(tmp_path):
    out = tmp_path / "printed"
    done = _jaxflex("reproduce", "--printed-stiffness", "--out", str(out), "--t-final", "8",
                    "--n-save", "161", "--quiet", cwd=tmp_path)
    assert f"summary.json and summary.md to {out}" in done.stdout
    summary = json.loads((out / "summary.json").read_text())
    assert summary["robot"]["EI_N_m2"] == [120.0, 120.0]
    assert "printed" in summary["robot"]["label"]
    assert summary["t_final_s"] == 8.0 and summary["n_save"] == 161
    assert "printed EI = 120" in (out / "summary.md").read_text()
    for name, entry in summary["experiments"].items():
        assert entry["status_code"] == 0, (name, entry["status"])
    _assert_pngs(out, summary["figures"])
    # The decoupled design of the printed-stiffness robot, solved here by SciPy.
    robot = jf.Robot.paper_printed()
    A_f, B_f = (np.asarray(x) for x in jf.decoupled_model(robot, jf.Maneuver.paper().y_target)[2:])
    q, r = jf.paper_decoupled_weights(robot)
    S = sl.solve_continuous_are(A_f, B_f, np.diag(q), np.diag(r))
    E = np.linalg.eigvals(A_f - B_f @ np.diag(1.0 / r) @ B_f.T @ S)
    got = np.array([complex(re, im) for re, im in summary["eigenvalues"]["decoupled"]])
    np.testing.assert_allclose(np.sort_complex(got), np.sort_complex(E), rtol=1e-8)
    # The inverse phase tracks exactly with either stiffness; the links vibrate.
    none = summary["experiments"]["none"]
    assert max(none["max_abs_error_before_switch"].values()) < 1e-6
    assert none["peak_tip_deflection_m"]["link1"] > 1e-3


@pytest.mark.slow  # ~55 s of CPU: the chunk and draw compiles
def test_montecarlo_run(tmp_path):
    out = tmp_path / "mc"
    args = ["montecarlo", "--n", "4", "--chunk", "4", "--seed", "3", "--t-final", "1",
            "--t-switch", "0.5", "--n-save", "11", "--no-progress", "--out", str(out)]
    done = _jaxflex(*args, cwd=tmp_path)
    assert "4 samples (composite, seed 3)" in done.stdout
    summary = json.loads((out / "summary.json").read_text())
    assert sum(summary["counts"].values()) == 4
    options = summary["options"]
    assert (options["n"], options["seed"], options["t_final"], options["t_switch"],
            options["n_save"]) == (4, 3, 1.0, 0.5, 11)
    _assert_pngs(out, [name for name in ("histograms.png", "tip_envelope.png", "scatter.png")
                       if (out / name).exists()])
    assert (out / "histograms.png").exists() and (out / "tip_envelope.png").exists()
    with np.load(out / "results.npz") as npz:
        np.testing.assert_allclose(npz["ts"], np.linspace(0.0, 1.0, 11), rtol=0, atol=1e-12)
        status = npz["status"]
        assert status.shape == (4,)
        ok = status == 0
        assert ok.any(), status
        peak = npz["metric/peak_tip_deflection[link1]"]
        assert peak.shape == (4,) and np.all(np.isfinite(peak[ok])) and np.all(peak[ok] > 0)
        # The samples are scattered (+-20% stiffness by default), each really simulated.
        EI = npz["robot/EI"]
        assert EI.shape == (4, 2) and np.ptp(EI[:, 0]) > 0
        if "tip_deflection" in npz:
            tips = npz["tip_deflection"]
            np.testing.assert_allclose(np.abs(tips[ok, :, 0]).max(axis=1), peak[ok], rtol=1e-12)
