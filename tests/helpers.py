"""Shared test helpers: named tolerances and the independent SciPy baseline.

Each tolerance says what it bounds and why it is that size. Modules keep their own
tolerances where only they use them; the ones here are shared by several modules.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]

# ------------------------------------------------------------------ named tolerances
# jaxflex (Tsit5, simulate's default rtol 1e-7, atol 1e-9) against the SciPy baseline
# (RK45 at SCIPY_RTOL / SCIPY_ATOL) at common save times. benchmarks/README.md (solver accuracy)
# measures the two solutions within 1.1e-8 m (tips) and 4.8e-8 (outputs) of a tight
# reference over the 20 s maneuver; 1e-6 leaves a 20-100x margin and still catches a
# 1e-4 relative model error (the tips are ~3e-2 m, the outputs ~10 m).
SCIPY_TIP_ATOL = 1e-6  # m
SCIPY_OUTPUT_ATOL = 1e-6  # m for x0, y0; rad for the angles
# The inputs carry the elastic forces K1 q, with K1 up to 2.9e4 N/m (second modes):
# a 1e-8 m modal solution error is ~3e-4 N m of input (measured: 2.4e-4 against the
# largest input 27 N of inverse control alone, 9e-6 of it). Relative to the largest
# input of the run.
SCIPY_INPUT_RTOL = 1e-4
SCIPY_RTOL, SCIPY_ATOL = 1e-6, 1e-9  # the baseline's benchmark tolerances (benchmarks/README.md)

# jaxflex against the quadrature Lagrangian of tests/_reference.py (max-norm relative):
# both are closed forms or exact quadratures, measured at 1e-13 to 1e-12.
RTOL_MODEL = 1e-10

# The LQR's Riccati and Lyapunov solutions (and its gain) against SciPy's
# (scipy.linalg.solve_continuous_are / solve_continuous_lyapunov), relative in the
# Frobenius norm: two backward-stable solvers of the same equation, measured at 1e-12
# and below on the paper robot's well-conditioned designs.
RTOL_SCIPY = 1e-9

# Exact tracking under inverse control from a zero initial error: the error is the
# integration error of a state that stays on the reference, 1e-9 or below at the
# default tolerances.
TRACK_TOL = 1e-6  # m, rad


def scipy_baseline():
    """``benchmarks/scipy_baseline.py``, the NumPy/SciPy implementation written from
    docs/model.md alone (its own tests: tests/test_scipy_baseline_selfcheck.py)."""
    bench = str(ROOT / "benchmarks")
    if bench not in sys.path:
        sys.path.insert(0, bench)
    import scipy_baseline

    return scipy_baseline


def baseline_run(stabilizer, ts):
    """The SciPy baseline's paper maneuver sampled at ``ts`` (switch at 5 s)."""
    sb = scipy_baseline()
    return sb.run_paper(stabilizer, t_final=float(ts[-1]), rtol=SCIPY_RTOL, atol=SCIPY_ATOL,
                        t_eval=np.asarray(ts))


def assert_matches_baseline(traj, stabilizer, t_max):
    """The whole trajectory ``traj`` on ``ts <= t_max`` against the SciPy baseline.

    Compares the tip deflections, the outputs and the inputs at every save time (the
    save time at the switch excepted for the inputs: each side may report either
    phase's input there). Returns the baseline's run.
    """
    ts = np.asarray(traj.ts)
    keep = ts <= t_max + 1e-12
    ref = baseline_run(stabilizer, ts[keep])
    np.testing.assert_allclose(ref["ts"], ts[keep], rtol=0, atol=1e-12)
    tip = np.asarray(traj.tip_deflection)[keep]
    np.testing.assert_allclose(tip, ref["tip"], rtol=0, atol=SCIPY_TIP_ATOL,
                               err_msg=f"{stabilizer}: tip deflections, m")
    np.testing.assert_allclose(np.asarray(traj.y)[keep], ref["y"], rtol=0,
                               atol=SCIPY_OUTPUT_ATOL, err_msg=f"{stabilizer}: outputs")
    u, u_ref = np.asarray(traj.u)[keep], ref["u"]
    not_at_switch = np.abs(ts[keep] - ref["t_switch"]) > 1e-9
    np.testing.assert_allclose(u[not_at_switch], u_ref[not_at_switch], rtol=0,
                               atol=SCIPY_INPUT_RTOL * np.abs(u_ref).max(),
                               err_msg=f"{stabilizer}: inputs")
    return ref
