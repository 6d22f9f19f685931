"""Per-trajectory performance metrics: pure functions of one :class:`Trajectory`.

Every metric is computed from the SAVED points of the trajectory (``traj.ts``), so
its resolution is the save spacing (``t_final / (n_save - 1)``): a peak between two
save points is missed and a settling time is rounded up to the next save time.
:func:`trajectory_metrics` is a pure JAX function of one sample; batch it with
``jax.vmap`` (the Monte Carlo runner does, inside its jitted chunk).

A failed simulation (``traj.status != Status.OK``) gets NaN in every metric.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._checks import check_instance, check_shape
from ._custom_types import Array, Float
from ._maneuver import Maneuver
from ._mechanics import energy, mass_matrix
from ._robot import Robot
from ._simulate import Status, Trajectory

#: Settling band of the position outputs ``x0, y0`` around their target, m.
SETTLE_POSITION = 1e-3
#: Settling band of the angle outputs ``th_0 .. th_N`` around their target, rad (0.1°).
SETTLE_ANGLE = float(np.deg2rad(0.1))
#: Settling band of every tip deflection ``|w_i(l_i)|``, m.
SETTLE_TIP = 1e-3


class Metrics(eqx.Module):
    """Performance of one maneuver (or, with a leading axis, of a batch of them).

    Attributes:
        max_tracking_error: ``max_t |y - y_ref|`` per output over the whole run,
            (p,) (m for ``x0, y0``; rad for the angles).
        final_error: ``y(t_final) - y*`` per output, (p,) (m, rad).
        settling_time: first save time after which every output stays within
            :data:`SETTLE_POSITION` / :data:`SETTLE_ANGLE` of its TARGET ``y*`` and
            every tip deflection below :data:`SETTLE_TIP` until ``t_final``, s;
            ``inf`` if the run never settles (including "still outside at
            ``t_final``").
        tip_settling_time: first save time after which every tip deflection stays
            below :data:`SETTLE_TIP` until ``t_final``, s (``inf`` if never): the
            vibration alone, whatever the rigid outputs do.
        peak_tip_deflection: ``max_t |w_i(l_i)|`` per link, (N,), m.
        residual_energy: vibration energy left at ``t_final``, J: the elastic energy
            ``V = 1/2 q^T K1 q`` (the ``V`` of :func:`jaxflex.energy`) plus the modal
            kinetic energy ``1/2 q'^T M_qq q'`` (``M_qq``: the modal block of the mass
            matrix, i.e. the kinetic energy of the modal velocities with the rigid
            velocities frozen; the rigid-body drift of a free-flyer is excluded).
        peak_input: ``max_t |u_k|`` per input, (m,) (N for thrusts, N m for torques).
        control_energy: ``int_0^t_final |u|^2 dt`` by the trapezoid rule on the
            saved points, N² s (mixed units: thrusts and torques summed as numbers).
    """

    max_tracking_error: Float[Array, "*B p"]
    final_error: Float[Array, "*B p"]
    settling_time: Float[Array, "*B"]
    tip_settling_time: Float[Array, "*B"]
    peak_tip_deflection: Float[Array, "*B N"]
    residual_energy: Float[Array, "*B"]
    peak_input: Float[Array, "*B m"]
    control_energy: Float[Array, "*B"]


def _settle_band(robot: Robot) -> Array:
    """Per-output settling half-width, (p,): 1 mm for x0, y0 and 0.1° for the angles."""
    return jnp.asarray(
        np.concatenate([np.full(2, SETTLE_POSITION), np.full(robot.p - 2, SETTLE_ANGLE)])
    )


def _first_settled(inside, ts) -> Float[Array, ""]:
    """The first save time from which ``inside`` (T,) holds to the end (``inf`` if none)."""
    # stays[k]: inside at every save time from k to the end (reverse running AND).
    stays = jnp.flip(jax.lax.cummin(jnp.flip(inside.astype(jnp.int32)))) > 0
    return jnp.where(stays[-1], ts[jnp.argmax(stays)], jnp.inf)


def _tips_inside(traj: Trajectory) -> Array:
    return jnp.all(jnp.abs(traj.tip_deflection) <= SETTLE_TIP, axis=-1)


def settling_time(robot: Robot, y_target, traj: Trajectory) -> Float[Array, ""]:
    """Settling time of one trajectory on its save grid, s (``inf`` if never settled)."""
    inside = jnp.all(jnp.abs(traj.y - y_target) <= _settle_band(robot), axis=-1)
    return _first_settled(inside & _tips_inside(traj), traj.ts)


def tip_settling_time(traj: Trajectory) -> Float[Array, ""]:
    """Tip settling time of one trajectory on its save grid, s (``inf`` if never)."""
    return _first_settled(_tips_inside(traj), traj.ts)


def residual_energy(robot: Robot, z, zd) -> Float[Array, ""]:
    """Elastic energy plus modal kinetic energy at one state, J (see :class:`Metrics`)."""
    p = robot.p
    _, V = energy(robot, z, zd)
    M_qq = mass_matrix(robot, z)[p:, p:]
    qd = zd[p:]
    return V + 0.5 * qd @ M_qq @ qd


def _check_metrics_input(robot, maneuver, traj) -> None:
    for name, value, kind in (("robot", robot, Robot), ("maneuver", maneuver, Maneuver),
                              ("traj", traj, Trajectory)):
        check_instance(name, value, kind, f"a jaxflex.{kind.__name__}")
    if np.ndim(traj.ts) != 1:
        raise ValueError(
            f"traj.ts has shape {np.shape(traj.ts)}; expected (T,): trajectory_metrics "
            "takes one trajectory (jax.vmap it over a batch)"
        )
    T = np.shape(traj.ts)[0]
    for name, width in (("z", robot.n), ("zd", robot.n), ("u", robot.m), ("y", robot.p),
                        ("y_ref", robot.p), ("tip_deflection", robot.n_links)):
        check_shape(f"traj.{name}", getattr(traj, name), (T, width))
    maneuver.check(robot)


def trajectory_metrics(robot: Robot, maneuver: Maneuver, traj: Trajectory) -> Metrics:
    """The :class:`Metrics` of one simulated maneuver (pure; ``jax.vmap`` it for a batch).

    Args:
        robot: the robot that was simulated (the perturbed one in a Monte Carlo run).
        maneuver: the maneuver that was simulated (its ``y_target`` is the settling
            target).
        traj: the :class:`Trajectory` returned by :func:`jaxflex.simulate`.

    Returns:
        A :class:`Metrics`; every entry NaN when ``traj.status`` is not OK.

    Raises:
        ValueError: an argument is not a Robot / Maneuver / Trajectory, ``traj`` is a
            batch (``ts`` not 1-D), or a size does not fit ``robot``.
    """
    _check_metrics_input(robot, maneuver, traj)
    err = jnp.abs(traj.y - traj.y_ref)
    u2 = jnp.sum(traj.u**2, axis=-1)
    out = Metrics(
        max_tracking_error=jnp.max(err, axis=0),
        final_error=traj.y[-1] - maneuver.y_target,
        settling_time=settling_time(robot, maneuver.y_target, traj),
        tip_settling_time=tip_settling_time(traj),
        peak_tip_deflection=jnp.max(jnp.abs(traj.tip_deflection), axis=0),
        residual_energy=residual_energy(robot, traj.z[-1], traj.zd[-1]),
        peak_input=jnp.max(jnp.abs(traj.u), axis=0),
        control_energy=jnp.trapezoid(u2, traj.ts),
    )
    ok = traj.status == Status.OK
    return jax.tree.map(lambda x: jnp.where(ok, x, jnp.nan), out)


def metric_names(metrics: Metrics, robot: Robot | None = None) -> dict[str, np.ndarray]:
    """Flatten a batched :class:`Metrics` into ``{"name[k]": (B,) array}`` (NumPy).

    Component names follow the output / link / input order: ``max_tracking_error[x0]``,
    ``peak_tip_deflection[link1]``, ``peak_input[T2]``, ...
    """
    out = {}
    for field in Metrics.__dataclass_fields__:
        value = np.asarray(getattr(metrics, field))
        if value.ndim <= 1:
            out[field] = value
            continue
        labels = component_labels(field, value.shape[-1], robot)
        for k in range(value.shape[-1]):
            out[f"{field}[{labels[k]}]"] = value[:, k]
    return out


def output_names(n_links: int) -> list[str]:
    """Names of the outputs ``y = (x0, y0, th_0, th_1 .. th_N)`` (docs/model.md §1).

    The one label scheme of the outputs: the figures, ``summary.json`` of
    ``reproduce`` and the metric columns of ``monte_carlo`` all use it.
    """
    return ["x0", "y0"] + [f"th_{i}" for i in range(n_links + 1)]


def input_names(n_links: int, n_actuators: int) -> list[str]:
    """Names of the inputs ``u = (Fx, Fy, T1, T2 .. T_{N+1}, u1 .. us)`` (docs/model.md §4).

    The one label scheme of the inputs, used wherever :func:`output_names` is.
    """
    return (
        ["Fx", "Fy"]
        + [f"T{i}" for i in range(1, n_links + 2)]
        + [f"u{k}" for k in range(1, n_actuators + 1)]
    )


def component_labels(field: str, size: int, robot: Robot | None = None) -> list[str]:
    """Readable labels of the components of a vector metric."""
    if field in ("max_tracking_error", "final_error"):
        return output_names(size - 3)
    if field == "peak_tip_deflection":
        return [f"link{i + 1}" for i in range(size)]
    if field == "peak_input":
        n_links = robot.n_links if robot is not None else None
        if n_links is None:
            return [f"u{k}" for k in range(size)]
        return input_names(n_links, size - n_links - 3)
    return [str(k) for k in range(size)]
