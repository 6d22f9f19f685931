"""Controllers of docs/model.md §6 as pure JAX: inverse control, three stabilizers, the switch.

A controller is an immutable ``equinox.Module``. Every gain a user may tune is an
array leaf (``lambda_e``, ``Q``, ``R``, ``Q_f``, ``R_f``, ``velocity_gain``,
``t_switch``); only the stabilizer kind is static. Before integrating, the driver
calls :meth:`AbstractController.prepare` once (the LQR gains are solved there, in
JAX, so gradients flow from the closed loop into ``Q`` and ``R``), then
:meth:`AbstractController.control` at every right-hand-side evaluation.

The right-hand side assembles the plant once per evaluation (``Plant``: ``M``, the
unforced force ``f0`` and ``E``), and each law makes ONE solve with ``M`` (one
Cholesky factorization) of only the columns it needs. The inverse controller solves
``M^-1 [f0 + E2 u_f, E1]`` (``1 + p`` columns) for ``a`` and ``D``, and its
closed-loop acceleration ``zdd = S_a + S_E1 u_r`` comes out of the same solve; a
state feedback such as the composite LQR solves one column,
``zdd = M^-1 (f0 + E u)``.

The phase (0 before the switch, 1 after) is a traced 0/1 flag, not a Python
branch: the right-hand side is traced and compiled once for both phases, which
halves the compile time of a switched run. Where the two phases run different laws
(the composite stabilizer) the flag selects one with ``lax.cond``: only the active
law is evaluated (the phase is the same for every sample of a batch, so the cond
stays a branch under ``vmap``).
"""

import abc
from collections.abc import Callable
from typing import ClassVar, Literal, NamedTuple, get_args

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from equinox import AbstractVar

from ._checks import (
    check_definite,
    check_finite,
    check_in_range,
    check_positive,
    check_semidefinite,
    check_shape,
    check_symmetric,
    is_concrete,
)
from ._custom_types import Array, Float, PyTree, f64
from ._linalg import lu_solve, matvec
from ._linearize import _decoupled_model, _linearize
from ._maneuver import Maneuver, reference
from ._plant import Plant
from ._robot import Robot

#: The stabilizers of :class:`PaperController` (docs/model.md §6).
Stabilizer = Literal["none", "composite", "composite_only", "decoupled", "velocity"]

#: The values of :data:`Stabilizer`, in the order the paper's experiments run.
STABILIZERS: tuple[Stabilizer, ...] = get_args(Stabilizer)


class _Design(NamedTuple):
    """What a stabilizer is made of: the one place its name is read."""

    switched: bool  # a second law takes over at t_switch
    uses_inverse: bool  # the inverse controller runs (in phase 0 at least)
    # The stabilizing law: "F", the composite LQR on all inputs; "K_f", the decoupled
    # LQR on the link actuators; "velocity", velocity feedback on them; None: none.
    law: Literal["F", "K_f", "velocity"] | None


_DESIGNS: dict[str, _Design] = {
    "none": _Design(switched=False, uses_inverse=True, law=None),
    "composite": _Design(switched=True, uses_inverse=True, law="F"),
    "composite_only": _Design(switched=False, uses_inverse=False, law="F"),
    "decoupled": _Design(switched=True, uses_inverse=True, law="K_f"),
    "velocity": _Design(switched=True, uses_inverse=True, law="velocity"),
}


def check_stabilizer(stabilizer) -> None:
    """Raise ``ValueError`` unless ``stabilizer`` is one of :data:`STABILIZERS`."""
    if stabilizer not in _DESIGNS:
        raise ValueError(f"stabilizer = {stabilizer!r}; expected one of {STABILIZERS}")



class AbstractController(eqx.Module):
    """Interface of a control law usable by :func:`jaxflex.simulate`.

    A controller may have one or two phases: ``switch_time()`` returns ``None`` for a
    single law over the whole run, or the time ``t_s`` (s) at which phase 0 hands
    over to phase 1. The driver integrates the phases as separate solves joined at
    ``t_s``, so the discontinuity is never stepped over and ``d/dt_s`` is exact.

    A subclass implements :meth:`control`, the one abstract law method, and says
    whether the law inverts the decoupling matrix ``D = C0 M^-1 E1``: ``uses_inverse``
    (a field, a property or a ``ClassVar[bool]``). The simulation checks D's health
    only for a law that inverts it, so a state feedback is never stopped for a
    singular D. Concrete controllers are final (not subclassed), as in equinox.

    Attributes:
        uses_inverse: whether the law inverts D (then its health is checked).
    """

    uses_inverse: AbstractVar[bool]

    def prepare(self, robot: Robot, maneuver: Maneuver) -> PyTree:
        """Gains computed once per simulation (differentiable); any pytree. Default: none."""
        return None

    @abc.abstractmethod
    def control(self, phase, t, z, zd, xs, robot: Robot, maneuver: Maneuver, prepared,
                plant: Plant):
        """The inputs ``u`` (m,) at one state.

        Args:
            phase: 0.0 before the switch, 1.0 after (a traced scalar).
            t: time, s. z, zd: state. xs: integral of ``y - y_r``, (p,).
            robot, maneuver: the problem. prepared: what :meth:`prepare` returned.
            plant: the plant solved at this state (:class:`Plant`).
        """

    def control_and_acceleration(self, phase, t, z, zd, xs, robot: Robot,
                                 maneuver: Maneuver, prepared, plant: Plant):
        """``(u, zdd)``: the inputs and the closed-loop acceleration at one state.

        The default solves ``M zdd = f0 + E u`` for the :meth:`control` inputs. A law
        that already solved the plant for ``u`` (the inverse controller) overrides it
        to return its own ``zdd`` and save the solve.
        """
        u = self.control(phase, t, z, zd, xs, robot, maneuver, prepared, plant)
        return u, plant.acceleration(u)

    def switch_time(self):
        """``t_s`` in s, or ``None`` for a single-phase law."""
        return None

    def check(self, robot: Robot, maneuver: Maneuver, t_final: float) -> None:
        """Raise ``ValueError`` for gains or sizes that do not fit ``robot``."""


class Prepared(AbstractController):
    """``inner`` with its :meth:`~AbstractController.prepare` result computed beforehand.

    ``Prepared(c, c.prepare(robot, maneuver))`` simulates exactly like ``c``. It lets a
    batch solve its per-sample LQR gains one sample at a time and vmap only the
    simulation (:func:`jaxflex.gains_then_vmap`, which every batch of jaxflex uses);
    the gains are differentiable leaves like any other.
    """

    inner: AbstractController
    prepared: PyTree

    @property
    def uses_inverse(self) -> bool:
        return self.inner.uses_inverse

    def prepare(self, robot, maneuver):
        return self.prepared

    def control(self, phase, t, z, zd, xs, robot, maneuver, prepared, plant):
        return self.inner.control(phase, t, z, zd, xs, robot, maneuver, prepared, plant)

    def control_and_acceleration(self, phase, t, z, zd, xs, robot, maneuver, prepared, plant):
        return self.inner.control_and_acceleration(phase, t, z, zd, xs, robot, maneuver,
                                                   prepared, plant)

    def switch_time(self):
        return self.inner.switch_time()

    def check(self, robot, maneuver, t_final):
        self.inner.check(robot, maneuver, t_final)


class OpenLoop(AbstractController):
    """An input law ``u = fn(t, z, zd)`` (open loop or any state feedback), one phase.

    ``fn`` must be a pure JAX function returning shape (m,) (N, N m).
    """

    fn: Callable
    uses_inverse: ClassVar[bool] = False

    def control(self, phase, t, z, zd, xs, robot, maneuver, prepared, plant):
        u = jnp.asarray(self.fn(t, z, zd), dtype=jnp.float64)
        if u.shape != (robot.m,):
            raise ValueError(f"the input law returned shape {u.shape}; expected ({robot.m},)")
        return u


def inverse_control(robot, maneuver, lambda_e, t, z, zd, xs, u_f, plant: Plant):
    """Inverse (feedback-linearizing) controller, docs/model.md eq. 4–6: ``(u, zdd)``.

    ``u = (u_r, u_f)`` with ``u_r = D^-1 (v - a)``, ``a = C0 M^-1 (f0 + E2 u_f)``,
    ``D = C0 M^-1 E1`` and ``v = y_r'' - 3 lam e' - 3 lam² e - lam³ xs`` (triple pole
    at ``-lam_e``). One solve of ``1 + p`` columns, ``[S_a, S_E1] = M^-1 [f0 + E2 u_f,
    E1]``, gives ``a``, ``D`` and the closed-loop acceleration ``zdd = S_a + S_E1 u_r``.
    """
    p = robot.p
    S = plant.solve(jnp.concatenate([(plant.f0 + matvec(plant.E[:, p:], u_f))[:, None],
                                     plant.E[:, :p]], axis=1))
    a, D = S[:p, 0], S[:p, 1:]
    y_r, yd_r, ydd_r = reference(maneuver, t)
    e, ed = z[:p] - y_r, zd[:p] - yd_r
    lam = lambda_e
    v = ydd_r - 3.0 * lam * ed - 3.0 * lam**2 * e - lam**3 * xs
    u_r = lu_solve(D, v - a)  # elementwise, no LAPACK call (see _linalg)
    return jnp.concatenate([u_r, u_f]), S[:, 0] + matvec(S[:, 1:], u_r)


def paper_composite_weights(robot: Robot) -> tuple[np.ndarray, np.ndarray]:
    """Diagonals of the composite LQR's ``Q`` (2n) and ``R`` (m) used for the paper.

    Positions: 1 for the ``3 + N`` rigid coordinates and 0.8 for the modal ones, as
    printed (paper eq. 12, ``Q = diag(1 x5, 0.8 x4, ...)``). The printed ``Q`` is cut
    after nine entries; the velocity weights are this project's documented choice,
    0.3 for rigid and 0.2 for modal velocities, the same velocity-to-position ratio
    as the paper's decoupled ``Q_f = diag(1, 1, .8, .8, .3, .3, .2, .2)``. ``R = I``.
    """
    p, nq = robot.p, robot.nq
    q = np.concatenate([np.ones(p), np.full(nq, 0.8), np.full(p, 0.3), np.full(nq, 0.2)])
    return q, np.ones(robot.m)


def paper_decoupled_weights(robot: Robot) -> tuple[np.ndarray, np.ndarray]:
    """Diagonals of the decoupled LQR's ``Q_f`` (2 N n_e) and ``R_f`` (s).

    The paper's ``Q_f = diag(1, 1, .8, .8, .3, .3, .2, .2)`` with ``x_f = (q, q')`` in
    docs/model.md's order: the modal positions ``(q11, q12, q21, q22)`` weigh
    ``(1, 1, .8, .8)`` and the modal velocities ``(.3, .3, .2, .2)``, i.e. 1 / 0.3 for
    the first link and 0.8 / 0.2 for the second. For other sizes the pattern is
    extended per link: the first link 1 / 0.3, every later link 0.8 / 0.2. ``R_f = I``.
    """
    ne, N = robot.n_modes, robot.n_links
    pos = np.concatenate([np.full(ne, 1.0 if i == 0 else 0.8) for i in range(N)])
    vel = np.concatenate([np.full(ne, 0.3 if i == 0 else 0.2) for i in range(N)])
    return np.concatenate([pos, vel]), np.ones(robot.n_actuators)


def _check_matrix(name, X, size, *, definite: bool):
    check_shape(name, X, (size, size))
    check_finite(name, X)
    if not is_concrete(X) or size == 0:
        return
    check_symmetric(name, X)
    (check_definite if definite else check_semidefinite)(name, X)


def _as_weight_matrix(x):
    x = jnp.asarray(x, dtype=jnp.float64)
    return jnp.diag(x) if x.ndim == 1 else x


class PaperController(AbstractController):
    """The paper's design: inverse control, then a stabilizer switched in at ``t_switch``.

    ``stabilizer``:
      - ``"none"``: the inverse controller alone (``u_f = 0``) for the whole run;
      - ``"composite"``: inverse control until ``t_switch``, then the composite LQR
        ``u = -F (x - x*)`` on all inputs (inverse controller off);
      - ``"composite_only"``: the composite LQR from ``t = 0`` (``t_switch`` unused);
      - ``"decoupled"``: inverse control throughout; from ``t_switch`` the link
        actuators apply ``u_f = -K_f (q, q')`` (decoupled flexible-mode LQR);
      - ``"velocity"``: inverse control throughout; from ``t_switch``
        ``u_f = -velocity_gain E22^T q'``.

    Attributes:
        stabilizer: a :data:`Stabilizer`, one of :data:`STABILIZERS` (static).
        lambda_e: triple pole of the tracking error dynamics, 1/s (> 0).
        t_switch: switching time, s.
        Q, R: composite LQR weights, (2n, 2n) and (m, m).
        Q_f, R_f: decoupled LQR weights, (2 N n_e, 2 N n_e) and (s, s).
        velocity_gain: ``lambda`` of the velocity feedback, N m s (per unit modal rate).
    """

    stabilizer: Stabilizer = eqx.field(static=True)
    lambda_e: Float[Array, ""] = eqx.field(converter=f64)
    t_switch: Float[Array, ""] = eqx.field(converter=f64)
    Q: Float[Array, "2n 2n"] = eqx.field(converter=_as_weight_matrix)
    R: Float[Array, "m m"] = eqx.field(converter=_as_weight_matrix)
    Q_f: Float[Array, "2nq 2nq"] = eqx.field(converter=_as_weight_matrix)
    R_f: Float[Array, "s s"] = eqx.field(converter=_as_weight_matrix)
    velocity_gain: Float[Array, ""] = eqx.field(converter=f64)

    def __check_init__(self):
        check_stabilizer(self.stabilizer)

    # --------------------------------------------------------------- interface
    @property
    def _design(self) -> _Design:
        return _DESIGNS[self.stabilizer]

    @property
    def uses_inverse(self) -> bool:
        return self._design.uses_inverse

    def switch_time(self):
        return self.t_switch if self._design.switched else None

    def check(self, robot, maneuver, t_final):
        check_positive("lambda_e", self.lambda_e, note="1/s")
        if self.switch_time() is not None:
            check_in_range("t_switch", self.t_switch, 0.0, t_final, note="s, at most t_final")
        law = self._design.law
        if law == "F":
            _check_matrix("Q", self.Q, 2 * robot.n, definite=False)
            _check_matrix("R", self.R, robot.m, definite=True)
        if law == "K_f":
            if robot.nq == 0 or robot.n_actuators == 0:
                raise ValueError(
                    "stabilizer 'decoupled' needs flexible links with link actuators; robot has "
                    f"n_modes = {robot.n_modes}, n_actuators = {robot.n_actuators}"
                )
            _check_matrix("Q_f", self.Q_f, 2 * robot.nq, definite=False)
            _check_matrix("R_f", self.R_f, robot.n_actuators, definite=True)
        if law == "velocity":
            check_positive("velocity_gain", self.velocity_gain, allow_zero=True)

    def prepare(self, robot, maneuver):
        from ._riccati import lqr

        gains = {}
        if self._design.law == "F":
            A, B = _linearize(robot, maneuver.y_target)
            gains["F"] = lqr(A, B, self.Q, self.R, eigenvalues=False).K
        if self._design.law == "K_f":
            model = _decoupled_model(robot, maneuver.y_target)
            gains["K_f"] = lqr(model.A_f, model.B_f, self.Q_f, self.R_f, eigenvalues=False).K
        return gains

    def control(self, phase, t, z, zd, xs, robot, maneuver, prepared, plant):
        # The acceleration is dead code here: XLA drops it.
        return self.control_and_acceleration(phase, t, z, zd, xs, robot, maneuver, prepared,
                                             plant)[0]

    def control_and_acceleration(self, phase, t, z, zd, xs, robot, maneuver, prepared, plant):
        p = robot.p
        law = self._design.law
        if law == "F":

            def lqr_law():
                x_err = jnp.concatenate([z - maneuver.target_state(robot), zd])
                u = -matvec(prepared["F"], x_err)
                return u, plant.acceleration(u)

            if not self._design.uses_inverse:  # composite_only
                return lqr_law()

            def inverse_law():
                return inverse_control(robot, maneuver, self.lambda_e, t, z, zd, xs,
                                       jnp.zeros(robot.n_actuators), plant)

            # Only the active law runs (a where would evaluate both at every step).
            return jax.lax.cond(phase > 0.5, lqr_law, inverse_law)
        if law is None:
            u_f = jnp.zeros(robot.n_actuators)
        elif law == "K_f":
            u_f = phase * (-matvec(prepared["K_f"], jnp.concatenate([z[p:], zd[p:]])))
        else:  # velocity feedback, u_f = -lambda E22^T q'
            u_f = phase * (-self.velocity_gain * matvec(plant.E[p:, p:].T, zd[p:]))
        return inverse_control(robot, maneuver, self.lambda_e, t, z, zd, xs, u_f, plant)


def paper_controller(
    robot: Robot,
    stabilizer: Stabilizer = "composite",
    t_switch: float = 5.0,
    *,
    lambda_e: float = 1.0,
    Q=None,
    R=None,
    Q_f=None,
    R_f=None,
    velocity_gain: float = 1.0,
) -> PaperController:
    """The paper's controller for ``robot`` with the paper's gains (docs/model.md §6).

    Args:
        robot: the robot the gains are sized for.
        stabilizer: ``"none"``, ``"composite"``, ``"composite_only"``, ``"decoupled"``
            or ``"velocity"`` (see :class:`PaperController`).
        t_switch: switching time, s (paper: 5 s).
        lambda_e: triple pole of the inverse controller's error dynamics, 1/s.
        Q, R: composite weights (diagonal vectors or matrices); default
            :func:`paper_composite_weights`.
        Q_f, R_f: decoupled weights; default the paper's.
        velocity_gain: velocity-feedback gain ``lambda`` (paper: 1).

    Raises:
        ValueError: unknown stabilizer, or gains of the wrong size or sign.
    """
    check_stabilizer(stabilizer)
    q_def, r_def = paper_composite_weights(robot)
    qf_def, rf_def = paper_decoupled_weights(robot)
    ctrl = PaperController(
        stabilizer=stabilizer,
        lambda_e=lambda_e,
        t_switch=t_switch,
        Q=q_def if Q is None else Q,
        R=r_def if R is None else R,
        Q_f=qf_def if Q_f is None else Q_f,
        R_f=rf_def if R_f is None else R_f,
        velocity_gain=velocity_gain,
    )
    ctrl.check(robot, Maneuver.hold(np.zeros(robot.p)), float("inf"))
    return ctrl


def closed_loop_eigenvalues(robot: Robot, controller: PaperController, y_star):
    """Closed-loop eigenvalues of the paper's LQR designs linearized at ``y_star``.

    Returns:
        ``{"composite": (2n,) complex, "decoupled": (2 N n_e,) complex}`` (the second
        only for a robot with modes and link actuators), in 1/s.

    Raises:
        ValueError: ``y_star`` is not of shape (p,), or a weight is invalid.
    """
    from ._linearize import decoupled_model, linearize
    from ._riccati import lqr

    out = {}
    A, B = linearize(robot, y_star)
    out["composite"] = lqr(A, B, controller.Q, controller.R).E
    if robot.nq and robot.n_actuators:
        model = decoupled_model(robot, y_star)
        out["decoupled"] = lqr(model.A_f, model.B_f, controller.Q_f, controller.R_f).E
    return out
