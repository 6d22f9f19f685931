"""Drawn geometry of the robot (NumPy): the platform outline and the magnified links.

One convention for every drawing (:func:`jaxflex.plot.plot_snapshots`,
:func:`jaxflex.animate`, :func:`jaxflex.plot.draw_robot`): the platform is its
rectangle, half-sides ``robot.platform_size``, turned by ``th_0``; link ``i`` is drawn
as ``b_i' + xi e(th_i) + k w_i(xi) nrm(th_i)``, the rigid chord from its drawn root
plus the deflection ``w_i`` magnified ``k`` times, where ``b_1'`` is the shoulder and
``b_{i+1}'`` the drawn tip of link ``i`` (a connected chain; with ``k = 1`` it is
exactly :func:`jaxflex.arm_points`, which ``tests/test_animate.py`` checks).

Computed from the public :func:`jaxflex.mode_shape`; nothing is compiled. Positions
in m.
"""

from __future__ import annotations

import math

import numpy as np

from .._checks import check_in_range, check_int

#: Points drawn along each link.
POINTS_PER_LINK = 25


def _np(x) -> np.ndarray:
    return np.asarray(x, dtype=float)


def nice_factor(x: float) -> float:
    """The largest of 1, 2, 5 x 10^k not above ``x`` (and at least 1)."""
    if not np.isfinite(x) or x <= 1.0:
        return 1.0
    e = math.floor(math.log10(x))
    for m in (5.0, 2.0, 1.0):
        if m * 10**e <= x:
            return m * 10**e
    return 10.0**e


def check_z(robot, Z, name="z") -> np.ndarray:
    Z = _np(Z)
    if Z.ndim == 1:
        Z = Z[None]
    if Z.ndim != 2 or Z.shape[1] != robot.n:
        raise ValueError(
            f"{name} has shape {Z.shape}; expected (T, {robot.n}) or ({robot.n},) for robot "
            f"{robot.label!r} (n = {robot.n})"
        )
    return Z


def robot_geometry(robot, z, magnification: float = 1.0, points: int = POINTS_PER_LINK):
    """Platform outline and drawn links for one or many configurations (NumPy).

    Args:
        robot: a :class:`~jaxflex.Robot`.
        z: coordinates ``(x0, y0, th_0, th_1 .. th_N, q)``, shape ``(n,)`` or ``(T, n)``
            (m, rad; modal coordinates in m).
        magnification: factor ``k >= 0`` applied to the deflections ``w_i`` about each
            link's rigid chord (1: the true shape, 0: rigid chords).
        points: points per link, >= 2.

    Returns:
        ``(platform, links, deflection)``: the platform corners ``(T, 4, 2)``, m; the
        drawn links ``(T, N, points, 2)``, m, root to tip, chained; and the true
        largest ``|w_i(xi)|`` over each configuration's links ``(T,)``, m.

    Raises:
        ValueError: ``z`` of the wrong shape, ``magnification`` negative or not finite,
            ``points`` < 2.
    """
    from .._modes import mode_shape

    Z = check_z(robot, z)
    check_in_range("magnification", magnification, 0.0)
    check_int("points", points, 2)
    T, N, ne = Z.shape[0], robot.n_links, robot.n_modes
    a, b = _np(robot.platform_size)
    corners = np.array([[a, b], [-a, b], [-a, -b], [a, -b]])
    c0, s0 = np.cos(Z[:, 2]), np.sin(Z[:, 2])
    rot = np.stack([np.stack([c0, -s0], -1), np.stack([s0, c0], -1)], -2)  # (T, 2, 2)
    platform = Z[:, None, :2] + np.einsum("tij,kj->tki", rot, corners)
    root = Z[:, :2] + rot @ _np(robot.shoulder)
    lengths = _np(robot.link_length)
    links = np.empty((T, N, points, 2))
    worst = np.zeros(T)
    for i in range(N):
        th = Z[:, 3 + i]
        e = np.stack([np.cos(th), np.sin(th)], -1)
        nrm = np.stack([-np.sin(th), np.cos(th)], -1)
        xi = np.linspace(0.0, lengths[i], points)
        if ne:
            phi = _np(mode_shape(xi, lengths[i], ne))  # (points, ne)
            w = Z[:, robot.p + i * ne: robot.p + (i + 1) * ne] @ phi.T  # (T, points)
        else:
            w = np.zeros((T, points))
        worst = np.maximum(worst, np.abs(w).max(axis=1))
        links[:, i] = (
            root[:, None] + xi[None, :, None] * e[:, None]
            + magnification * w[..., None] * nrm[:, None]
        )
        root = links[:, i, -1]
    return platform, links, worst
