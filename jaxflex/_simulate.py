"""The simulation driver: closed-loop (or open-loop) integration with diffrax.

The ODE state is ``(z, zd, xs, J)``: coordinates, velocities, the integral of the
tracking error ``xs' = y - y_r`` (the inverse controller's integral state) and the
running cost ``J' = running_cost(t, z, zd, u, y_r)`` integrated inside the ODE, so
that a loss built on it is a smooth function of the switching time.

A two-phase controller (switch at ``t_s``) is integrated as two solves joined at
``t_s``: the discontinuity is never stepped over and ``d/dt_s`` is exact. Save
times are clipped into each phase's interval and the two records merged, which
keeps every shape static when ``t_s`` is a traced (tuned) value.
"""

from __future__ import annotations

import enum
from collections.abc import Callable

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from ._batch import one_at_a_time
from ._checks import check_finite, check_instance, check_int, check_number, check_shape, is_concrete
from ._controllers import AbstractController, OpenLoop, Prepared
from ._custom_types import Array, Float, Int
from ._linalg import gauss_factor
from ._maneuver import Maneuver, reference
from ._mechanics import _tip_deflections
from ._plant import closed_loop, solve_plant
from ._robot import Robot, validate_robot
from ._solvers import StiffSwitch
from ._xla import FORWARD_COMPILER_OPTIONS, at_top_level


class Status(enum.IntEnum):
    """Outcome of one simulation (one sample of a batch)."""

    OK = 0
    MAX_STEPS = 1  # the step limit was reached before t_final
    NONFINITE = 2  # the state became NaN or inf
    SINGULAR = 3  # the inverse controller's decoupling matrix D became singular
    SOLVER_FAILED = 4  # any other diffrax failure (e.g. step size underflow)
    # Outcomes of a batch sample that was NOT simulated (jaxflex.monte_carlo reports
    # them with num_steps = -1): its inputs were refused before the integration.
    INVALID_INPUT = 5  # a drawn input (state, target or parameter) was NaN or inf
    NONPHYSICAL = 6  # a drawn parameter was out of its physical range (e.g. a mass <= 0)
    GAINS_FAILED = 7  # the controller's gains came out non-finite (Riccati solve failed)


_MESSAGES = {
    Status.OK: "ok",
    Status.MAX_STEPS: "step limit (max_steps) reached before t_final; raise max_steps or "
    "loosen rtol/atol",
    Status.NONFINITE: "the state became non-finite (NaN or inf): the closed loop diverged",
    Status.SINGULAR: "the decoupling matrix D = C0 M^-1 E1 of the inverse controller became "
    "singular (condition number > 1e12)",
    Status.SOLVER_FAILED: "the ODE solver failed (step size underflow or solver breakdown)",
    Status.INVALID_INPUT: "a drawn input was non-finite (NaN or inf): the sample was not "
    "simulated",
    Status.NONPHYSICAL: "a drawn parameter is not physical (a mass, inertia, size, length or "
    "stiffness EI <= 0, or a hub mass, payload mass or damping ratio < 0): the sample was "
    "not simulated",
    Status.GAINS_FAILED: "the controller's gains came out non-finite (the LQR's Riccati solve "
    "failed): the sample was not simulated",
}


def status_message(code) -> str:
    """Readable reason for a :class:`Status` code (an integer, a NumPy or JAX integer scalar).

    Raises:
        ValueError: ``code`` is not an integer, or no :class:`Status` has that value.
    """
    value = np.asarray(code) if not isinstance(code, (bool, str)) else None
    if value is None or value.ndim != 0 or not np.issubdtype(value.dtype, np.integer):
        raise ValueError(f"code = {code!r}; expected an integer Status code, one of "
                         f"{[int(s) for s in Status]}")
    if int(value) not in _MESSAGES:
        raise ValueError(f"code = {int(value)}; expected a Status code, one of "
                         f"{[int(s) for s in Status]}")
    return _MESSAGES[Status(int(value))]


class SimulationError(RuntimeError):
    """A single (unbatched) simulation did not reach ``t_final`` cleanly."""


class Trajectory(eqx.Module):
    """A simulated maneuver, sampled at ``ts``.

    Attributes:
        ts: save times, s, (T,).
        z, zd: coordinates and velocities, (T, n).
        xs: integral state of the inverse controller, (T, p).
        u: inputs applied, (T, m) (N, N m).
        y, y_ref: outputs and their reference, (T, p) (m, rad).
        tip_deflection: ``w_i(l_i)`` per link, (T, N), m.
        cost: the running cost integrated to ``t_final`` (0 without ``running_cost``).
        status: a :class:`Status` code (int); 0 = ok.
        num_steps: accepted + rejected solver steps, all phases.
        num_rejected: rejected steps.
        t_switch: the switching time used, s (NaN for single-phase laws).
        phase_steps: solver steps per phase, (P,): (before, after) the switch for a
            two-phase law, (all,) for a single phase; ``None`` where not simulated.
    """

    ts: Float[Array, " T"]
    z: Float[Array, "T n"]
    zd: Float[Array, "T n"]
    xs: Float[Array, "T p"]
    u: Float[Array, "T m"]
    y: Float[Array, "T p"]
    y_ref: Float[Array, "T p"]
    tip_deflection: Float[Array, "T N"]
    cost: Float[Array, ""]
    status: Int[Array, ""]
    num_steps: Int[Array, ""]
    num_rejected: Int[Array, ""]
    t_switch: Float[Array, ""]
    phase_steps: Int[Array, " P"] | None = None

    @property
    def ok(self):
        """True where the simulation succeeded."""
        return self.status == Status.OK

    @property
    def tracking_error(self) -> Float[Array, "T p"]:
        """``y - y_ref``, (T, p)."""
        return self.y - self.y_ref


def _status_of(result) -> Array:
    return jnp.where(
        result == diffrax.RESULTS.successful,
        Status.OK,
        jnp.where(
            result == diffrax.RESULTS.max_steps_reached,
            Status.MAX_STEPS,
            jnp.where(
                result == diffrax.RESULTS.event_occurred, Status.NONFINITE, Status.SOLVER_FAILED
            ),
        ),
    )


#: A state this large (m, rad, m/s, rad/s) counts as diverged: the solve stops there
#: (a diffrax ``Event``) instead of grinding through ``max_steps`` rejected steps,
#: which under ``vmap`` would stall every other sample of the batch.
DIVERGENCE_LIMIT = 1e6


def _diverged(t, state, args, **kwargs):
    z, zd, _, _ = state
    big = jnp.maximum(jnp.max(jnp.abs(z)), jnp.max(jnp.abs(zd)))
    return ~(big < DIVERGENCE_LIMIT)  # also True for NaN


#: Default step limit per phase of :func:`simulate`.
DEFAULT_MAX_STEPS = 100_000
#: Defaults of :func:`simulate` and :func:`simulate_batch` (one place, so they agree).
DEFAULT_N_SAVE = 201
DEFAULT_RTOL = 1e-7
DEFAULT_ATOL = 1e-9


#: Initial step of the adaptive controller, s. Given explicitly so diffrax does not
#: trace the right-hand side a second time to pick one; the PID controller grows it
#: by up to 10x per step, so a small value costs a handful of steps.
_DT0_ADAPTIVE = 1e-4


class _DetachedStepSizes(diffrax.AbstractAdaptiveStepSizeController):
    """A step-size controller whose step SIZES carry no derivative.

    diffrax stops the gradient of the PID controller's factor but not of the previous
    step, ``dt_next = (t1 - t0) * factor``. A step clipped to land on a jump time (the
    end of the reference at ``tau``, a term of the running cost switching on) has a size
    ``tau - t_k`` that moves with anything the earlier steps move with, the switching
    time ``t_s`` above all: from there ``d dt_j / d t_s = -dt_j / (tau - t_k)`` for
    every later step, a chain that grows as ``1 / (tau - t_k)`` when a step happens to
    end just before ``tau``. Each step's value then carries the vector field times that
    derivative, cancelled only up to the local truncation error, and the derivative of
    a loss with respect to ``t_s`` read through the solve is dominated by the
    derivative of the solver's error (``tests/test_gradients.py``,
    ``test_switching_time_gradient_before_the_end_of_the_reference``).

    Here the grid is a function of ``t_s`` only where it must be: every step starts
    where the last one ended (so a phase that starts at ``t_s`` is shifted with it, and
    the step that ends on a phase's ``t1`` or on a jump time takes the derivative of
    that end), and its size is a constant of the differentiation. The derivative is
    then that of a solve on fixed step sizes, which tends to the exact sensitivity as
    the tolerance shrinks.
    """

    inner: diffrax.PIDController

    @property
    def rtol(self):
        return self.inner.rtol

    @property
    def atol(self):
        return self.inner.atol

    @property
    def norm(self):
        return self.inner.norm

    def wrap(self, direction):
        return _DetachedStepSizes(self.inner.wrap(direction))

    def init(self, terms, t0, t1, y0, dt0, args, func, error_order):
        t_next, state = self.inner.init(terms, t0, t1, y0, dt0, args, func, error_order)
        return t0 + jax.lax.stop_gradient(t_next - t0), state

    def adapt_step_size(self, t0, t1, y0, y1_candidate, args, y_error, error_order,
                        controller_state):
        keep, next_t0, next_t1, made_jump, state, result = self.inner.adapt_step_size(
            t0, t1, y0, y1_candidate, args, y_error, error_order, controller_state)
        next_t1 = next_t0 + jax.lax.stop_gradient(next_t1 - next_t0)
        return keep, next_t0, next_t1, made_jump, state, result


def _state_norm(error) -> Array:
    """The step controller's error norm: RMS over the state (z, zd, the integral of the
    tracking error) with the running cost's error counted as 0.

    The cost is integrated alongside, but it does not choose the steps: within one
    compiled program a run's step sequence is then the same whatever the cost's
    weights (the tuner normalizes by them). Without a running cost the cost's
    error is 0 anyway, and the norm is diffrax's default (optimistix's ``rms_norm``) of
    the whole state."""
    z, zd, xs, cost = error
    return optx.rms_norm((z, zd, xs, jnp.zeros_like(cost)))


def _simulate(
    robot: Robot,
    maneuver: Maneuver,
    controller: AbstractController,
    t_final: float,
    ts,
    solvers,
    rtol,
    atol,
    dt,
    max_steps,
    adjoint,
    running_cost,
) -> Trajectory:
    """Pure single-sample simulation (jit/vmap/grad friendly)."""
    p = robot.p
    prepared = controller.prepare(robot, maneuver)
    z0, zd0 = maneuver.initial_state(robot)
    # A sample that cannot start (non-finite initial state or gains, e.g. one bad row
    # of a batch) is not integrated at all: its solve runs over an empty interval from
    # a zero state and it is reported NONFINITE. Nothing else in the batch waits on it.
    leaves = [x for x in jax.tree.leaves((z0, zd0, prepared)) if eqx.is_inexact_array(x)]
    startable = jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in leaves]))
    z0, zd0 = jnp.where(startable, z0, 0.0), jnp.where(startable, zd0, 0.0)
    state0 = (z0, zd0, jnp.zeros(p), jnp.zeros(()))
    t_s = controller.switch_time()

    def vector_field(t, state, args):
        phase, t_end = args
        z, zd, xs, _ = state
        zdd, u = closed_loop(controller, phase, t, z, zd, xs, robot, maneuver, prepared)
        y_r = reference(maneuver, t)[0]
        if running_cost is None:
            dJ = jnp.zeros(())
        else:
            # The cost sees a stage on its phase's last time as the float just below
            # it: the last step of the phase before a switch at t_s is charged from
            # its own side of t_s by a cost that switches on at t_s (`t >= t_s`).
            # The shift is one ulp and carries no derivative (nextafter has none).
            below = jnp.nextafter(jax.lax.stop_gradient(t_end), -jnp.inf)
            t_c = jnp.where(t >= t_end, t + jax.lax.stop_gradient(below - t), t)
            dJ = running_cost(t_c, z, zd, u, y_r)
        return zd, zdd, z[:p] - y_r, jnp.asarray(dJ, dtype=jnp.float64)

    term = diffrax.ODETerm(vector_field)
    if dt is None:
        # The reference's jerk jumps at t = tau, and a running cost may switch terms
        # on at its breakpoints: land a step exactly on each (diffrax steps to just
        # before a jump and on from just after it), so no step straddles one.
        jumps = jnp.atleast_1d(jnp.asarray(maneuver.tau, dtype=jnp.float64))
        breaks = getattr(running_cost, "breakpoints", None)
        if breaks is not None:
            breaks = jax.lax.stop_gradient(jnp.asarray(breaks, dtype=jnp.float64))
            jumps = jnp.concatenate([jumps, jnp.atleast_1d(breaks)])
        step_control = diffrax.ClipStepSizeController(
            _DetachedStepSizes(diffrax.PIDController(rtol=rtol, atol=atol, norm=_state_norm)),
            jump_ts=jumps,
        )
        dt0 = _DT0_ADAPTIVE
    else:
        step_control, dt0 = diffrax.ConstantStepSize(), dt

    def phase_solve(solver, state, bounds):
        t0, t1, phase = bounds
        t1 = jnp.where(startable, t1, t0)
        sol = diffrax.diffeqsolve(
            term, solver, t0, t1, dt0, state, args=(phase, t1),
            saveat=diffrax.SaveAt(ts=jnp.clip(ts, t0, t1), t1=True),
            stepsize_controller=step_control, max_steps=max_steps, adjoint=adjoint,
            event=diffrax.Event(_diverged), throw=False,
        )
        final = jax.tree.map(lambda x: x[-1], sol.ys)
        saved = jax.tree.map(lambda x: x[:-1], sol.ys)
        stats = (_status_of(sol.result), sol.stats["num_steps"], sol.stats["num_rejected_steps"])
        return final, (saved, stats)

    # The phases: [0, t_s] with phase 0, [t_s, t_final] with phase 1 (or a single
    # phase). With one solver for both, one traced solve is scanned over them and the
    # right-hand side is compiled once; with a solver per phase, the two solves follow
    # each other.
    if t_s is None:
        t_s_out = jnp.asarray(jnp.nan)
        bounds = (jnp.zeros(1), jnp.full(1, t_final), jnp.zeros(1))
        phase_of = jnp.zeros(ts.shape)
    else:
        t_s_out = jnp.asarray(t_s, dtype=jnp.float64)
        bounds = (jnp.stack([0.0, t_s_out]), jnp.stack([t_s_out, t_final]), jnp.array([0.0, 1.0]))
        phase_of = (ts > t_s_out).astype(jnp.float64)
    if len(solvers) == 1 or t_s is None:
        final, (saved, (codes, steps, rejected)) = jax.lax.scan(
            lambda state, b: phase_solve(solvers[0], state, b), state0, bounds
        )
    else:
        state, outs = state0, []
        for k, solver in enumerate(solvers):
            state, out = phase_solve(solver, state, jax.tree.map(lambda x: x[k], bounds))
            outs.append(out)
        final = state
        saved, (codes, steps, rejected) = jax.tree.map(lambda *x: jnp.stack(x), *outs)
    pick = phase_of.astype(jnp.int32)
    z, zd, xs, _ = jax.tree.map(
        lambda x: jnp.where(startable, x[pick, jnp.arange(ts.shape[0])], jnp.nan), saved
    )
    status = codes[jnp.argmax(codes != Status.OK)]  # the first failing phase, else OK
    J = final[3]

    def at_save(t, zi, zdi, xsi, ph):
        plant = solve_plant(robot, zi, zdi)
        u = controller.control(ph, t, zi, zdi, xsi, robot, maneuver, prepared, plant)
        D = plant.solve(plant.E[:, :p])[:p]  # decoupling matrix C0 M^-1 E1
        det = gauss_factor(D)[2]
        health = jnp.abs(det) / jnp.prod(jnp.linalg.norm(D, axis=0))
        return u, reference(maneuver, t)[0], health

    u, y_ref, health = jax.vmap(at_save)(ts, z, zd, xs, phase_of)
    finite = (
        startable & jnp.all(jnp.isfinite(z)) & jnp.all(jnp.isfinite(zd)) & jnp.isfinite(J)
    )
    singular = (
        jnp.any(~(health > 1e-12)) if controller.uses_inverse else jnp.array(False)
    )
    status = jnp.where(
        status != Status.OK,
        status,
        jnp.where(~finite, Status.NONFINITE, jnp.where(singular, Status.SINGULAR, Status.OK)),
    )
    return Trajectory(
        ts=ts,
        z=z,
        zd=zd,
        xs=xs,
        u=u,
        y=z[:, :p],
        y_ref=y_ref,
        tip_deflection=jax.vmap(lambda zi: _tip_deflections(robot, zi))(z),
        cost=J,
        status=status.astype(jnp.int32),
        num_steps=jnp.sum(steps),
        num_rejected=jnp.sum(rejected),
        phase_steps=steps,
        t_switch=t_s_out,
    )


_simulate_jit = eqx.filter_jit(_simulate)
# Called at top level, a forward program compiles with XLA:CPU's classic code
# generator (faster, jaxflex/_xla.py); nested in a caller's trace it takes the caller's.
_simulate_top = eqx.filter_jit(_simulate, compiler_options=FORWARD_COMPILER_OPTIONS)


def _prepare_inputs(robot, maneuver, controller, t_final, n_save, ts, rtol, atol, dt0,
                    max_steps):
    """Validate everything before any integration; return (maneuver, controller, ts)."""
    check_instance("robot", robot, Robot, "a jaxflex.Robot")
    validate_robot(robot)
    if isinstance(maneuver, tuple):
        if len(maneuver) != 2:
            raise ValueError("initial state must be a Maneuver or a tuple (z0, zd0)")
        z0, zd0 = (jnp.asarray(x, dtype=jnp.float64) for x in maneuver)
        check_shape("z0", z0, (robot.n,))
        maneuver = Maneuver.hold(z0[: robot.p], q0=z0[robot.p :], zd0=zd0)
    if not isinstance(maneuver, Maneuver):
        raise ValueError(f"maneuver = {maneuver!r}; expected a jaxflex.Maneuver or (z0, zd0)")
    maneuver.check(robot)
    if callable(controller) and not isinstance(controller, AbstractController):
        controller = OpenLoop(controller)
    if not isinstance(controller, AbstractController):
        raise ValueError(
            f"controller = {controller!r}; expected a jaxflex controller or a function "
            "u = f(t, z, zd)"
        )
    t_final = check_number("t_final", t_final, 0.0, low_open=True, note="s")
    controller.check(robot, maneuver, t_final)
    if ts is None:
        ts = jnp.linspace(0.0, t_final, check_int("n_save", n_save, 2))
    else:
        # Checked as NumPy values where they are concrete: save times given as a NumPy
        # array inside a jit (a grid fixed at trace time) are checked too.
        tn = np.asarray(ts, dtype=np.float64) if is_concrete(ts) else None
        ts = jnp.asarray(ts, dtype=jnp.float64)
        check_finite("ts", ts if tn is None else tn)
        if ts.ndim != 1 or ts.size < 1:
            raise ValueError(f"ts has shape {ts.shape}; expected a 1-D array of save times")
        if tn is not None and (tn.min() < 0 or tn.max() > t_final or np.any(np.diff(tn) < 0)):
            raise ValueError(
                f"ts must be non-decreasing within [0, t_final = {t_final}] s; "
                f"got min {tn.min()}, max {tn.max()}"
            )
    for name, value in (("rtol", rtol), ("atol", atol)):
        check_number(name, value, 0.0, low_open=True, note="a tolerance")
    if dt0 is not None:
        check_number("dt", dt0, 0.0, t_final, low_open=True, note="s: at most t_final")
    check_int("max_steps", max_steps, 1)
    return maneuver, controller, ts, t_final


def _check_solver(name, solver):
    if not isinstance(solver, diffrax.AbstractSolver):
        raise ValueError(f"{name} = {solver!r}; expected a diffrax solver (e.g. "
                         "diffrax.Tsit5()) or, for the whole run, \"per_phase\"")


def phase_solvers(controller, solver=None) -> tuple:
    """The solver of each phase of ``controller``'s run: a tuple, one per phase.

    ``solver`` ``None`` (the default, also spelled ``"per_phase"``) chooses by phase:
    ``diffrax.Tsit5()``, explicit, everywhere, except after the switch to the composite
    LQR (the paper's ``"composite"`` stabilizer), whose fast damped modes bound an
    explicit step long after they have decayed: there :class:`StiffSwitch` takes
    explicit steps while they are stable and implicit ones beyond
    (jaxflex/_solvers.py). It takes less than half the right-hand-side work of Tsit5
    on the paper maneuver at the same accuracy, with gradients checked against finite
    differences and, under ``vmap``, steps of a sample that do not depend on its
    batch. Its programs compile for longer than Tsit5's (benchmarks/README.md), which
    the persistent compilation cache (:func:`jaxflex.configure`) pays once per
    machine. The decoupled and velocity stabilizers keep the inverse controller on
    and their lightly damped modes set the step for accuracy: they keep Tsit5, as
    does every single-phase law.

    One diffrax solver (e.g. ``diffrax.Tsit5()``) overrides the choice in every
    phase; a pair ``(before, after)`` gives each phase of a switched law its own (a
    single-phase law uses ``before``).

    Raises:
        ValueError: ``solver`` is neither ``None``, ``"per_phase"``, a diffrax solver
            nor a pair of them.
    """
    two_phase = controller.switch_time() is not None
    if solver is None or (isinstance(solver, str) and solver == "per_phase"):
        inner = controller.inner if isinstance(controller, Prepared) else controller
        if two_phase and getattr(inner, "stabilizer", None) == "composite":
            return diffrax.Tsit5(), StiffSwitch()
        return (diffrax.Tsit5(),)
    if isinstance(solver, (tuple, list)):
        if len(solver) != 2:
            raise ValueError(f"solver = {solver!r}; expected a diffrax solver or a pair "
                             "(before the switch, after the switch) of them")
        for name, one in zip(("solver[0]", "solver[1]"), solver):
            _check_solver(name, one)
        return tuple(solver) if two_phase else (solver[0],)
    _check_solver("solver", solver)
    return (solver,)


def simulate(
    robot: Robot,
    maneuver: Maneuver | tuple,
    controller: AbstractController | Callable,
    t_final: float,
    *,
    n_save: int = DEFAULT_N_SAVE,
    ts=None,
    solver: diffrax.AbstractSolver | tuple | None = None,
    rtol: float = DEFAULT_RTOL,
    atol: float = DEFAULT_ATOL,
    dt: float | None = None,
    max_steps: int = DEFAULT_MAX_STEPS,
    adjoint: diffrax.AbstractAdjoint | None = None,
    running_cost: Callable | None = None,
    throw: bool = True,
) -> Trajectory:
    """Simulate one maneuver of ``robot`` under ``controller`` from 0 to ``t_final`` s.

    Args:
        robot: the robot.
        maneuver: a :class:`Maneuver` (initial state, target, reference duration) or a
            tuple ``(z0, zd0)`` of initial coordinates and velocities (held target).
        controller: a controller (e.g. :func:`paper_controller`) or a pure function
            ``u = f(t, z, zd)`` returning the (m,) inputs (open loop / state feedback).
        t_final: end time, s.
        n_save: number of equally spaced save times in ``[0, t_final]``.
        ts: explicit save times (overrides ``n_save``), non-decreasing, in ``[0, t_final]``.
        solver: ``None`` (default, or ``"per_phase"``: an explicit and a stiff solver
            chosen by phase, :func:`phase_solvers`), a diffrax solver for every phase,
            or a pair ``(before, after)`` of them, one per phase of a switched law.
        rtol, atol: tolerances of the adaptive step-size controller.
        dt: a fixed step, s (uses ``diffrax.ConstantStepSize``; ``rtol``/``atol`` unused).
        max_steps: step limit per phase.
        adjoint: a diffrax adjoint for gradients; default ``RecursiveCheckpointAdjoint``.
        running_cost: optional ``c(t, z, zd, u, y_ref) -> scalar`` integrated as an extra
            state; its integral is ``Trajectory.cost``. A cost that switches a term
            on or off at given times lists them in a ``breakpoints`` attribute (an
            array of times, s): the adaptive step control lands a step on each, as on
            ``tau``, so that no step straddles one. On the last time of a phase (the
            switch, ``t_final``) it is evaluated just below that time, so a term
            switched on at ``t_s`` (``t >= t_s``) is charged from ``t_s`` on only.
        throw: raise :class:`SimulationError` if the solve fails (ignored inside a
            caller's ``jit``/``vmap``; use ``Trajectory.status`` there).

    Returns:
        A :class:`Trajectory`.

    Raises:
        ValueError: any malformed input (before integration starts).
        SimulationError: the solve failed and ``throw`` is set.
    """
    maneuver, controller, ts, t_final = _prepare_inputs(
        robot, maneuver, controller, t_final, n_save, ts, rtol, atol, dt, max_steps
    )
    solvers = phase_solvers(controller, solver)
    adjoint = diffrax.RecursiveCheckpointAdjoint() if adjoint is None else adjoint
    traj = (_simulate_top if at_top_level() else _simulate_jit)(
        robot, maneuver, controller, t_final, ts, solvers, rtol, atol, dt, int(max_steps),
        adjoint, running_cost,
    )
    if throw and is_concrete(traj.status) and int(traj.status) != Status.OK:
        raise SimulationError(f"simulation failed: {status_message(traj.status)}")
    return traj


def simulate_batch(
    robot: Robot,
    maneuvers: Maneuver,
    controller: AbstractController | Callable,
    t_final: float,
    *,
    robot_axis: int | None = None,
    controller_axis: int | None = None,
    n_save: int = DEFAULT_N_SAVE,
    ts=None,
    rtol: float = DEFAULT_RTOL,
    atol: float = DEFAULT_ATOL,
    solver: diffrax.AbstractSolver | tuple | None = None,
    max_steps: int = DEFAULT_MAX_STEPS,
    dt: float | None = None,
    running_cost: Callable | None = None,
    adjoint: diffrax.AbstractAdjoint | None = None,
    devices=None,
) -> Trajectory:
    """Simulate a batch of maneuvers with ``jax.vmap``; never raises for one sample.

    Called at top level, the batch is spread over ``devices`` (default: every device
    JAX sees; on a CPU :func:`jaxflex.configure` makes one device per core): each device
    simulates its slice with its own solver loop. Called inside a caller's ``jit``,
    ``vmap`` or ``grad`` it runs where the caller's program runs.

    Args:
        robot: one robot, or a batch of robots (leaves with a leading batch axis)
            when ``robot_axis=0``.
        maneuvers: a :class:`Maneuver` whose leaves carry a leading batch axis (B,).
        controller: one controller, or batched when ``controller_axis=0``.
        t_final: end time, s.
        n_save, ts, solver, rtol, atol, dt, max_steps, adjoint, running_cost: as for
            :func:`simulate`.
        devices: the devices to spread the batch over (top level only); default
            ``jax.devices()``.

    Returns:
        A :class:`Trajectory` whose leaves have a leading axis (B,); look at
        ``status`` per sample (:func:`status_message` explains each code).
    """
    for name, axis in (("robot_axis", robot_axis), ("controller_axis", controller_axis)):
        if axis not in (None, 0):
            raise ValueError(f"{name} = {axis!r}; expected None (shared) or 0 (batched)")
    # Validate the shapes and values of one sample before compiling the batch.
    first = jax.tree.map(lambda x: x[0], maneuvers)
    sample_robot = robot if robot_axis is None else jax.tree.map(lambda x: x[0], robot)
    sample_ctrl = controller if controller_axis is None else jax.tree.map(
        lambda x: x[0], controller
    )
    _, sample_ctrl, ts, t_final = _prepare_inputs(
        sample_robot, first, sample_ctrl, t_final, n_save, ts, rtol, atol, dt, max_steps
    )
    if controller_axis is None or not isinstance(controller, AbstractController):
        controller = sample_ctrl  # (a plain function is wrapped as OpenLoop)
    solvers = phase_solvers(sample_ctrl, solver)
    adjoint = diffrax.RecursiveCheckpointAdjoint() if adjoint is None else adjoint
    options = (t_final, ts, solvers, rtol, atol, dt, int(max_steps), adjoint, running_cost)
    if not at_top_level():
        return _batch_jit(robot, maneuvers, controller, options, robot_axis, controller_axis)
    devices = list(jax.devices() if devices is None else devices)
    if not devices:
        raise ValueError("devices is empty; expected at least one jax device")
    if len(devices) == 1:
        return _batch_top(robot, maneuvers, controller, options, robot_axis, controller_axis)
    return _spread_batch(robot, maneuvers, controller, options, robot_axis, controller_axis,
                         devices)


def _split(robot, maneuvers, controller, robot_axis, controller_axis):
    """``(batched, shared)``: the batched ones of (robot, maneuvers, controller) in the
    first, the shared ones in the second, ``None`` in the other's place."""
    trio, axes = (robot, maneuvers, controller), (robot_axis, 0, controller_axis)
    return (tuple(x if a == 0 else None for x, a in zip(trio, axes)),
            tuple(None if a == 0 else x for x, a in zip(trio, axes)))


def _join(batched, shared):
    return tuple(s if b is None else b for b, s in zip(batched, shared))


def _solve_gains(robot, maneuvers, controller, robot_axis, controller_axis):
    """The controller's gains per sample, one sample at a time (``jaxflex/_batch.py``)."""
    batched, shared = _split(robot, maneuvers, controller, robot_axis, controller_axis)

    def gains(sample):
        r, m, c = _join(sample, shared)
        return c.prepare(r, m)

    return one_at_a_time(gains, batched)


def _vmap_prepared(one, robot, maneuvers, controller, prepared, robot_axis, controller_axis):
    """``vmap`` of ``one(robot, maneuver, Prepared(controller, gains))`` over the batch."""
    batched, shared = _split(robot, maneuvers, controller, robot_axis, controller_axis)

    def sample(b, g):
        r, m, c = _join(b, shared)
        return one(r, m, Prepared(c, g))

    return eqx.filter_vmap(sample)(batched, prepared)


def _simulator(options):
    t_final, ts, solvers, rtol, atol, dt, max_steps, adjoint, running_cost = options

    def one(r, m, c):
        return _simulate(r, m, c, t_final, ts, solvers, rtol, atol, dt, max_steps, adjoint,
                         running_cost)

    return one


def _batch(robot, maneuvers, controller, options, robot_axis, controller_axis):
    prepared = _solve_gains(robot, maneuvers, controller, robot_axis, controller_axis)
    return _vmap_prepared(_simulator(options), robot, maneuvers, controller, prepared,
                          robot_axis, controller_axis)


_batch_jit = eqx.filter_jit(_batch)
_batch_top = eqx.filter_jit(_batch, compiler_options=FORWARD_COMPILER_OPTIONS)  # see _simulate_top
_gains_top = eqx.filter_jit(_solve_gains, compiler_options=FORWARD_COMPILER_OPTIONS)


def _spread_batch(robot, maneuvers, controller, options, robot_axis, controller_axis,
                  devices):
    """The batch over several devices: the gains on the default device (one program,
    no LAPACK call spread over the devices), then one vmapped simulation per device
    (``shard_map``: each device runs its own solver loop, no per-step exchange). A
    batch that does not divide by the device count is padded with its last sample."""
    from jax.sharding import Mesh, NamedSharding

    size = jax.tree.leaves(maneuvers)[0].shape[0]
    prepared = _gains_top(robot, maneuvers, controller, robot_axis, controller_axis)
    pad = -size % len(devices)

    def padded(tree, axis):
        if axis is None or pad == 0:
            return tree
        return jax.tree.map(
            lambda x: jnp.concatenate([x, jnp.repeat(x[-1:], pad, axis=0)])
            if eqx.is_array(x) else x, tree)

    mesh = Mesh(np.asarray(devices), ("batch",))
    args = (padded(robot, robot_axis), padded(maneuvers, 0), padded(controller, controller_axis),
            padded(prepared, 0))
    specs = _batch_specs(args, (robot_axis, 0, controller_axis, 0))
    params, static = eqx.partition(args, eqx.is_array)
    params = jax.tree.map(lambda x, spec: jax.device_put(x, NamedSharding(mesh, spec)),
                          params, specs)
    traj = _spread_top(eqx.combine(params, static), options, robot_axis, controller_axis, mesh)
    return traj if pad == 0 else jax.tree.map(lambda x: x[:size], traj)


def _batch_specs(args, axes):
    """Per array leaf of ``args``: split over the batch (axis 0) or shared."""
    from jax.sharding import PartitionSpec

    params = eqx.filter(args, eqx.is_array)
    return tuple(jax.tree.map(lambda _: PartitionSpec("batch") if ax == 0 else PartitionSpec(),
                              p) for p, ax in zip(params, axes))


def _spread(args, options, robot_axis, controller_axis, mesh):
    from jax.sharding import PartitionSpec

    params, static = eqx.partition(args, eqx.is_array)

    def local(params):
        robot, maneuvers, controller, prepared = eqx.combine(params, static)
        return _vmap_prepared(_simulator(options), robot, maneuvers, controller, prepared,
                              robot_axis, controller_axis)

    specs = _batch_specs(args, (robot_axis, 0, controller_axis, 0))
    return jax.shard_map(local, mesh=mesh, in_specs=(specs,),
                         out_specs=PartitionSpec("batch"), check_vma=False)(params)


_spread_top = eqx.filter_jit(_spread, compiler_options=FORWARD_COMPILER_OPTIONS)
