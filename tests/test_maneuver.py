"""The reference trajectory (docs/model.md §6) against the closed-form quintic S-curve.

``S(s) = 10 s³ - 15 s⁴ + 6 s⁵`` on ``[0, 1]``, 0 before and 1 after, and
``y_r(t) = y0 + (y* - y0) S(t / tau)``. The closed form here is NumPy's polynomial
of those three coefficients and its derivatives, independent of ``jaxflex``: the
controller tests measure tracking against ``traj.y_ref``, which comes from the same
``reference`` the controller follows, so only this module pins the curve itself.
No closed loop is compiled.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxflex as jf

# Evaluating a degree-5 polynomial with O(1) coefficients on [0, 1] two ways: both
# round at ~1e-15, so the difference is a few ulp of the largest term (15).
TOL_POLY = 1e-13

QUINTIC = np.polynomial.Polynomial([0.0, 0.0, 0.0, 10.0, -15.0, 6.0])


def _closed_form(s):
    """``(S, S', S'')`` of the quintic at normalized times ``s``, clamped outside [0, 1]."""
    s = np.asarray(s, dtype=float)
    inside = (s >= 0.0) & (s <= 1.0)
    S = np.where(s < 0.0, 0.0, np.where(s > 1.0, 1.0, QUINTIC(s)))
    dS = np.where(inside, QUINTIC.deriv(1)(s), 0.0)
    ddS = np.where(inside, QUINTIC.deriv(2)(s), 0.0)
    return S, dS, ddS


def test_s_curve_is_the_closed_form_quintic():
    s = np.concatenate([[-0.5, -1e-3, 0.0], np.linspace(0.0, 1.0, 101)[1:-1], [1.0, 1.2, 7.0]])
    got = [np.asarray(a) for a in jf.s_curve(jnp.asarray(s))]
    for name, a, b in zip(("S", "S'", "S''"), got, _closed_form(s)):
        np.testing.assert_allclose(a, b, rtol=0, atol=TOL_POLY, err_msg=name)
    # At rest, with zero acceleration, at both ends; the middle is the half-way point.
    S, dS, ddS = (np.asarray(a) for a in jf.s_curve(jnp.asarray([0.0, 0.5, 1.0])))
    np.testing.assert_allclose(S, [0.0, 0.5, 1.0], atol=TOL_POLY)
    np.testing.assert_allclose(dS, [0.0, 1.875, 0.0], atol=TOL_POLY)  # S'(1/2) = 15/8
    np.testing.assert_allclose(ddS, 0.0, atol=TOL_POLY)


@pytest.mark.parametrize("tau", [5.0, 2.5])
def test_reference_is_the_quintic_over_tau(tau):
    base = jf.Maneuver.paper()
    maneuver = jf.Maneuver(base.y0, base.y_target, tau=tau)
    y0, delta = np.asarray(base.y0), np.asarray(base.y_target - base.y0)
    ts = np.concatenate([[-1.0, 0.0], np.linspace(0.0, tau, 41)[1:], [tau + 0.3, 3 * tau]])
    y_r, yd_r, ydd_r = (np.asarray(a) for a in
                        jax.jit(jax.vmap(lambda t: jf.reference(maneuver, t)))(jnp.asarray(ts)))
    S, dS, ddS = _closed_form(ts / tau)
    scale = np.abs(delta).max()  # 10 m: the same rounding, in m
    np.testing.assert_allclose(y_r, y0 + S[:, None] * delta, rtol=0, atol=TOL_POLY * scale)
    np.testing.assert_allclose(yd_r, dS[:, None] * delta / tau, rtol=0, atol=TOL_POLY * scale)
    np.testing.assert_allclose(ydd_r, ddS[:, None] * delta / tau**2, rtol=0,
                               atol=TOL_POLY * scale)
    np.testing.assert_allclose(y_r[-1], base.y_target, rtol=0, atol=TOL_POLY * scale)


@pytest.mark.parametrize("bad", [float("nan"), [0.2, float("inf")], "half", None])
def test_s_curve_rejects_bad_input(bad):
    with pytest.raises(ValueError, match=r"^s = .*; expected a finite real number"):
        jf.s_curve(bad)


def test_s_curve_under_jit_skips_the_value_check():
    # A traced s cannot be inspected: no error, the same values.
    np.testing.assert_allclose(jax.jit(jf.s_curve)(0.25), jf.s_curve(0.25), rtol=0, atol=0)
