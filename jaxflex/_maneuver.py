"""Maneuvers and the quintic S-curve reference, docs/model.md §6.

Each output goes from ``y0`` to ``y*`` along ``y_r = y0 + (y* - y0) S(t / tau)`` with
``S(s) = 10 s³ - 15 s⁴ + 6 s⁵`` on ``[0, 1]`` and ``S = 1`` afterwards: it starts and
ends at rest with zero acceleration. (The paper's own S-curve formula is lost;
this is docs/model.md's pinned choice.)
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from ._checks import check_finite, check_positive, check_shape, fail, is_concrete
from ._custom_types import Array, Float, f64_or_none


def s_curve(s):
    """``(S, S', S'')`` of the quintic S-curve at normalized time ``s`` (clamped to [0, 1]).

    ``S(s) = 10 s³ - 15 s⁴ + 6 s⁵`` on ``[0, 1]``, 0 before and 1 after; the
    derivatives are with respect to ``s`` (divide by ``tau``, ``tau²`` for time).

    Raises:
        ValueError: a concrete ``s`` is not a real number or not finite.
    """
    if is_concrete(s):
        try:
            finite = bool(np.all(np.isfinite(np.asarray(s, dtype=np.float64))))
        except (TypeError, ValueError):
            finite = False
        if not finite or s is None:
            fail("s", s, "a finite real number or array (normalized time t / tau)")
    inside = (s > 0.0) & (s < 1.0)
    sc = jnp.clip(s, 0.0, 1.0)
    S = sc**3 * (10.0 - 15.0 * sc + 6.0 * sc**2)
    dS = jnp.where(inside, 30.0 * sc**2 * (1.0 - sc) ** 2, 0.0)
    ddS = jnp.where(inside, 60.0 * sc * (1.0 - sc) * (1.0 - 2.0 * sc), 0.0)
    return S, dS, ddS


class Maneuver(eqx.Module):
    """A point-to-point maneuver: initial state, target outputs and reference duration.

    Attributes:
        y0: initial outputs ``(x0, y0, th_0, th_1 .. th_N)``, m and rad, shape (p,).
        y_target: target outputs ``y*``, shape (p,).
        tau: duration of the S-curve reference, s.
        q0: initial modal coordinates, m, shape (N n_e,); ``None`` = zero deflection.
        zd0: initial velocities, shape (n,); ``None`` = at rest.
    """

    y0: Float[Array, " p"] = eqx.field(converter=f64_or_none)
    y_target: Float[Array, " p"] = eqx.field(converter=f64_or_none)
    tau: Float[Array, ""] = eqx.field(converter=f64_or_none, default=5.0)
    q0: Float[Array, " nq"] | None = eqx.field(converter=f64_or_none, default=None)
    zd0: Float[Array, " n"] | None = eqx.field(converter=f64_or_none, default=None)

    def __check_init__(self):
        check_finite("y0", self.y0)
        check_finite("y_target", self.y_target)
        if np.ndim(self.y0) != 1 or np.shape(self.y0) != np.shape(self.y_target):
            raise ValueError(
                f"y0 has shape {np.shape(self.y0)} and y_target {np.shape(self.y_target)}; "
                "expected two vectors of the same length p = 3 + N"
            )
        check_positive("tau", self.tau, note="s")
        if self.q0 is not None:
            check_finite("q0", self.q0)
        if self.zd0 is not None:
            check_finite("zd0", self.zd0)

    @classmethod
    def paper(cls) -> Maneuver:
        """The paper's maneuver (N = 2): x0 5→0 m, y0 −10→0 m, th_0 60→90°, th_1 45→90°,
        th_2 90→0°, tau = 5 s, zero initial deflections and velocities."""
        deg = np.pi / 180.0
        return cls(
            y0=np.array([5.0, -10.0, 60 * deg, 45 * deg, 90 * deg]),
            y_target=np.array([0.0, 0.0, 90 * deg, 90 * deg, 0.0]),
            tau=5.0,
        )

    @classmethod
    def hold(cls, y, tau=5.0, q0=None, zd0=None) -> Maneuver:
        """Stay at ``y`` (target = start), e.g. to regulate an initial deflection ``q0``."""
        return cls(y0=y, y_target=y, tau=tau, q0=q0, zd0=zd0)

    def initial_state(self, robot) -> tuple[Float[Array, " n"], Float[Array, " n"]]:
        """``(z0, zd0)`` for ``robot``; raises ``ValueError`` if sizes do not match it."""
        self.check(robot)
        q0 = jnp.zeros(robot.nq) if self.q0 is None else self.q0
        zd0 = jnp.zeros(robot.n) if self.zd0 is None else self.zd0
        return jnp.concatenate([self.y0, q0]), zd0

    def target_state(self, robot) -> Float[Array, " n"]:
        """``z* = (y*, q = 0)``."""
        return jnp.concatenate([self.y_target, jnp.zeros(robot.nq)])

    def check(self, robot) -> None:
        """Raise ``ValueError`` if this maneuver's sizes do not fit ``robot``."""
        check_shape("maneuver.y0", self.y0, (robot.p,))
        check_shape("maneuver.y_target", self.y_target, (robot.p,))
        if self.q0 is not None:
            check_shape("maneuver.q0", self.q0, (robot.nq,))
        if self.zd0 is not None:
            check_shape("maneuver.zd0", self.zd0, (robot.n,))


def reference(maneuver: Maneuver, t) -> tuple[Array, Array, Array]:
    """Reference outputs and their first two time derivatives at time ``t`` (s).

    Returns:
        ``(y_r, y_r', y_r'')``, each shape (p,), in m, m/s, m/s² (rad for angles).
    """
    S, dS, ddS = s_curve(t / maneuver.tau)
    delta = maneuver.y_target - maneuver.y0
    return (
        maneuver.y0 + delta * S,
        delta * dS / maneuver.tau,
        delta * ddS / maneuver.tau**2,
    )
