"""Closed-loop losses for gain tuning: weights, the running cost, the single-sample loss.

The loss of one maneuver is

    L = w_track ∫ |y - y_r|² dt                      (tracking error; m², rad²)
      + w_elastic ∫ ½ qᵀ K1 q dt                      (elastic energy of the links; J)
      + w_effort ∫ |u|² dt                            (control effort; N², (N m)²)
      + w_limit ∫ Σ_k P(|u_k| / L_k - 1 - δ) dt       (soft actuator limits)
      + w_terminal |x(t_f) - x*|²                     (final state error, x = (z, zd))
      + w_tip ∫ (t - t_from) Σ_i w_i(l_i)² dt          (time-weighted tip deflection; m² s²)

The tracking, elastic, effort and tip integrals run over the scored window
``[t_from, t_final]``; the limit penalty runs over the whole horizon ``[0, t_final]``,
because a peak anywhere in the maneuver breaks a limit. All integrals are computed
inside the ODE (the running cost of :func:`jaxflex.simulate`), so ``L`` is a smooth
function of every gain and of the switching time ``t_s``. A weight of 0 leaves its
term out.

The actuator-limit term replaces the peak ``max_t |u_k|`` (not smooth in the gains,
and only seen at save points) by a penalty of the RELATIVE excess integrated in time.
By default it is the squared hinge ``P(x) = max(x, 0)²``: exactly zero inside the
limits, continuously differentiable, growing like the squared excess above them. The
tolerance ``δ = 1e-4`` (:data:`LIMIT_TOLERANCE`) absorbs the error of a measured peak
used as a limit and most of the overshoot of the Runge-Kutta stages. The term is 0
only if no evaluation of the right-hand side (tens of thousands per maneuver, denser
than any save grid) saw an input above its limit plus ``δ``. The tuner's feasibility
test is a check integral of the same hinge over the limits themselves (no margin:
``LossWeights.limit_margin``), read off the gradient (:func:`limit_excess`), against
:data:`FEASIBILITY_TOLERANCE`: a stage can overshoot by more than ``δ`` where an input
jumps (the switch), while the solution itself stays inside. With a softness ``s > 0``
it is the smooth ``P(x) = (s softplus(x / s))²``, which tends to the hinge as
``s -> 0`` but charges ``(0.69 s)²`` at the limit itself.

The tip term is the ITSE criterion (integral of time-weighted squared error) of the
tip deflections ``w_i(l_i)``: a smooth surrogate of the tip settling time, which is a
last exit time from a band and has no useful gradient. Weighting by the time since
``t_from`` charges the vibration that is left late in the window more than the first
swing, so that the term falls with a faster decay and not only with a smaller
amplitude. It is off (weight 0) unless asked for: the paper's design does not score it.

The default objective (:func:`normalized_weights`, which :class:`tuning.Tuner` uses
unless given weights) divides each term by the untuned design's own value, so that
the untuned design scores exactly the number of its scored terms and every term of
the breakdown reads as a ratio to it.

Every term is linear in its weight, so ``∂L/∂w_x`` is the unweighted term itself: the
tuner reads the exact breakdown of the loss off the gradient it computes anyway
(:func:`loss_terms`).
"""

from __future__ import annotations

import dataclasses

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

import jaxflex as jf

#: Names of the loss terms, in the order of history.csv.
#: ``tip`` is last, so that the columns of older history files keep their places.
TERMS = ("tracking", "elastic", "effort", "limit", "terminal", "tip")
#: The fields of :class:`LossWeights` besides the weights of :data:`TERMS`.
_SETTINGS = ("u_limit", "limit_softness", "t_from", "limit_margin", "limit_probe")

#: Adjoints the tuner can use (see benchmarks/bench_gradients.py for the measurements).
ADJOINTS = ("recursive", "direct")


def _f64(x):
    return jnp.asarray(x, dtype=jnp.float64)


def _is_concrete(x) -> bool:
    return not isinstance(x, jax.core.Tracer)


class LossWeights(eqx.Module):
    """Weights of the closed-loop loss (module docstring), the scored window and the
    actuator limits.

    The raw defaults weigh every term by 1 in SI units (effort by 1e-3). They mix
    quantities of very different sizes: for the paper's composite design on the paper
    maneuver (20 s, ``t_s = 5`` s) the unweighted integrals over [5, 20] s are tracking
    2.9e-3, elastic 8.6e-5, effort 1.3e-2 and terminal 6e-7. The tuner's default
    objective is therefore :func:`normalized_weights`, not these.

    Attributes:
        tracking: weight of ``∫ |y - y_r|² dt``, 1/(m² s) (rad for angles). Default 1.
        elastic: weight of ``∫ ½ qᵀ K1 q dt``, 1/(J s). Default 1.
        effort: weight of ``∫ |u|² dt``, 1/(N² s). Default 1e-3.
        limit: weight of the actuator-limit penalty ``∫ Σ_k P(|u_k| / L_k - 1) dt``,
            1/s. Default :data:`DEFAULT_LIMIT_WEIGHT`. The stabilizer's input jump at
            ``t_s`` lasts a few milliseconds, so the weight must be large for such a
            peak to count: 1e6 charges a 1% excess held for 2 ms with 0.2.
        terminal: weight of ``|x(t_f) - x*|²`` (positions and velocities), 1/m².
            Default 1.
        tip: weight of the time-weighted tip deflection
            ``∫ (t - t_from) Σ_i w_i(l_i)² dt`` over the scored window, 1/(m² s²)
            (module docstring). Default 0 (not scored).
        u_limit: actuator limits ``L_k`` on ``|u_k|``, N or N m, shape (m,) or scalar;
            ``inf`` (the default) switches the penalty off for that input.
        limit_softness: ``0`` (default) for the squared hinge, or the softness ``s`` in
            (0, 1] of the softplus penalty, in units of the relative excess.
        t_from: the tracking, elastic and effort integrals start at this time, s
            (default 0). The limit penalty always covers the whole horizon.
        limit_margin: relative back-off of the penalty, in [0, 1): from the switch
            on, or from ``t_from`` if that is earlier (where the tuned gains act), the
            penalty holds
            ``|u_k|`` to ``(1 - limit_margin) L_k``, so that a design which sits on
            the penalty's boundary keeps a margin to the limits themselves (which the
            feasibility check, :data:`FEASIBILITY_TOLERANCE`, measures). Before that it
            holds the limits themselves: there the peaks are the
            inverse controller's tracking of the reference, which the untuned
            design sets the limits by and no gain but ``lambda_e`` moves, so a margin
            there would charge what the tuning cannot remove. Default 0.
        limit_probe: weight of the check integral ``∫ Σ_k max(|u_k| / L_k - 1 - δ, 0)²
            dt`` over the limits themselves (no margin). It is 0 in every objective: the
            check adds nothing to the loss, and its value is the loss's derivative with
            respect to this weight, which the tuner reads off the gradient it computes
            anyway (:func:`limit_excess`).

    ``u_limit`` may also have shape (B, m): one row of limits per sample of a batch
    (:func:`tuning.batch_loss` pairs row ``i`` with sample ``i``).

    A weight of 0 leaves its term out of the loss.

    Raises:
        ValueError: a weight that is not finite and >= 0, a limit that is not > 0, a
            softness outside [0, 1], or a negative ``t_from``.
    """

    tracking: Float[Array, ""] = eqx.field(converter=_f64, default=1.0)
    elastic: Float[Array, ""] = eqx.field(converter=_f64, default=1.0)
    effort: Float[Array, ""] = eqx.field(converter=_f64, default=1e-3)
    limit: Float[Array, ""] = eqx.field(converter=_f64, default=1e6)
    terminal: Float[Array, ""] = eqx.field(converter=_f64, default=1.0)
    tip: Float[Array, ""] = eqx.field(converter=_f64, default=0.0)
    u_limit: Float[Array, "*m"] = eqx.field(converter=_f64, default=np.inf)
    limit_softness: Float[Array, ""] = eqx.field(converter=_f64, default=0.0)
    t_from: Float[Array, ""] = eqx.field(converter=_f64, default=0.0)
    limit_margin: Float[Array, ""] = eqx.field(converter=_f64, default=0.0)
    limit_probe: Float[Array, ""] = eqx.field(converter=_f64, default=0.0)

    def __check_init__(self):
        for name in TERMS:
            value = getattr(self, name)
            if np.ndim(value) != 0:
                raise ValueError(f"LossWeights.{name} has shape {np.shape(value)}; expected ()")
            if _is_concrete(value) and not (np.isfinite(value) and float(value) >= 0):
                raise ValueError(
                    f"LossWeights.{name} = {float(value)!r}; expected a finite weight >= 0 "
                    "(0 leaves the term out)"
                )
        if np.ndim(self.u_limit) > 2:
            raise ValueError(
                f"LossWeights.u_limit has shape {np.shape(self.u_limit)}; expected a scalar, "
                "one limit per input, shape (m,), or one row per sample, shape (B, m)"
            )
        if _is_concrete(self.u_limit):
            lim = np.asarray(self.u_limit)
            if np.any(np.isnan(lim)) or np.any(lim <= 0):
                raise ValueError(
                    f"LossWeights.u_limit = {lim}; expected limits > 0 (N, N m) or inf (none)"
                )
        if _is_concrete(self.limit_softness):
            s = float(self.limit_softness)
            if not (np.isfinite(s) and 0 <= s <= 1):
                raise ValueError(
                    f"LossWeights.limit_softness = {s!r}; expected 0 (squared hinge) or a "
                    "relative softness in (0, 1]"
                )
        if _is_concrete(self.t_from):
            t = float(self.t_from)
            if not (np.isfinite(t) and t >= 0):
                raise ValueError(f"LossWeights.t_from = {t!r} s; expected a time >= 0")
        if _is_concrete(self.limit_margin):
            m = float(self.limit_margin)
            if not (np.isfinite(m) and 0 <= m < 1):
                raise ValueError(
                    f"LossWeights.limit_margin = {m!r}; expected a relative back-off in [0, 1)"
                )
        if _is_concrete(self.limit_probe) and not np.isfinite(float(self.limit_probe)):
            raise ValueError(
                f"LossWeights.limit_probe = {float(self.limit_probe)!r}; expected a finite "
                "weight (0 in an objective)"
            )

    def check(self, robot: jf.Robot) -> None:
        """Raise ``ValueError`` if ``u_limit`` does not fit ``robot``'s ``m`` inputs."""
        if np.ndim(self.u_limit) >= 1 and np.shape(self.u_limit)[-1] != robot.m:
            raise ValueError(
                f"LossWeights.u_limit has shape {np.shape(self.u_limit)}; expected a scalar, "
                f"({robot.m},), one limit per input of the robot, or (B, {robot.m})"
            )

    def replace(self, **changes) -> LossWeights:
        """A copy with some fields changed (validated), e.g. ``u_limit=peaks``."""
        fields = {k: getattr(self, k) for k in (*TERMS, *_SETTINGS)}
        fields.update(changes)
        return LossWeights(**fields)

    def with_limits(self, u_limit) -> LossWeights:
        """A copy with actuator limits ``u_limit`` (N, N m; scalar or (m,))."""
        return self.replace(u_limit=u_limit)

    def as_dict(self) -> dict:
        """Plain-Python view (for JSON and fingerprints)."""
        return {
            **{name: float(getattr(self, name)) for name in TERMS},
            "u_limit": np.asarray(self.u_limit).tolist(),
            "limit_softness": float(self.limit_softness),
            "t_from": float(self.t_from),
            "limit_margin": float(self.limit_margin),
        }

    def sample_limits(self, i: int) -> LossWeights:
        """The weights of sample ``i`` of a batch: row ``i`` of a (B, m) ``u_limit``
        (the weights themselves for any other shape)."""
        if np.ndim(self.u_limit) < 2:
            return self
        return self.replace(u_limit=np.asarray(self.u_limit)[i])


#: Default weight of the limit penalty, 1/s (see :class:`LossWeights`).
DEFAULT_LIMIT_WEIGHT = 1e6

#: A term whose untuned value is at most this (in its SI units) is not scored by
#: :func:`normalized_weights`: exact tracking leaves round-off near 1e-28 m² s, which
#: no gain can lower and which would make its ratio noise.
ACTIVE_FLOOR = 1e-16

#: The terminal error the integration itself leaves, per state component, as a
#: multiple of the solver's tolerance ``atol + rtol`` (states of order 1 m and 1 rad at
#: the target): see :func:`resolution_floors`.
TERMINAL_RESOLUTION = 100.0


def resolution_floors(options: SimOptions, n_state: int) -> dict[str, float]:
    """The smallest untuned term values that the solver's tolerances resolve.

    The terminal error ``|x(t_f) - x*|²`` of a design that settles is the solver's own
    error once it is below about ``n_state (TERMINAL_RESOLUTION (atol + rtol))²``: the
    step controller holds each component's local error to about ``atol + rtol |x|``, and
    a long run of lightly damped dynamics accumulates more. Velocity feedback on the
    paper robot reads 2.7e-16 m² at rtol 1e-7 and 1.1e-18 at rtol 1e-11, so its ratio
    to the untuned value would score the solver's error
    (benchmarks/README.md, "What stops the tuner on decoupled and velocity feedback").
    The integrals (tracking, elastic, effort, tip) are left to :data:`ACTIVE_FLOOR`.
    """
    return {"terminal": float(n_state) * (TERMINAL_RESOLUTION * (options.atol + options.rtol))**2}


def term_floor(name: str, floors: dict[str, float] | None = None) -> float:
    """The untuned value at or below which :func:`normalized_weights` leaves the term
    ``name`` out: :data:`ACTIVE_FLOOR`, or its entry of ``floors`` where that is
    higher."""
    return max(ACTIVE_FLOOR, float((floors or {}).get(name, 0.0)))


def normalized_weights(untuned_terms: dict, *, u_limit, t_from: float,
                       limit_weight: float = DEFAULT_LIMIT_WEIGHT,
                       limit_margin: float = 0.0, tip: bool = False,
                       floors: dict[str, float] | None = None) -> LossWeights:
    """The default objective: each term divided by the untuned design's own value.

    Args:
        untuned_terms: the untuned design's UNWEIGHTED terms ``tracking``, ``elastic``,
            ``effort`` and ``terminal`` (and ``tip`` with ``tip=True``; the breakdown
            of a loss with unit weights, e.g. :func:`loss_terms`), in SI units.
        u_limit: actuator limits, N and N m (the untuned design's own peaks).
        t_from: start of the scored window, s.
        limit_weight: weight of the limit penalty, 1/s (not normalized: the untuned
            design, held to its own peaks, pays 0).
        limit_margin: the penalty's back-off from the limits (:class:`LossWeights`).
        tip: also score the time-weighted tip deflection (:class:`LossWeights`
            ``tip``), normalized like the others; default False (weight 0).
        floors: per term, a value at or below which the term is not scored (the
            solver's resolution, :func:`resolution_floors`); default none.

    Returns:
        :class:`LossWeights` with ``w_x = 1 / untuned_x`` for every term above
        :data:`ACTIVE_FLOOR` (or above its entry of ``floors``, e.g.
        :func:`resolution_floors`) and ``w_x = 0`` (not scored) for the others. The untuned
        design's loss is then the number of scored terms, and each term of any other
        design is its ratio to the untuned one.
    """
    weights = {}
    for name in TERMS:
        if name == "limit" or (name == "tip" and not tip):
            continue
        value = float(untuned_terms[name])
        if not np.isfinite(value) or value < 0:
            raise ValueError(
                f"untuned {name} term = {value!r}; expected a finite value >= 0 (did the "
                "untuned design fail to simulate?)"
            )
        weights[name] = 1.0 / value if value > term_floor(name, floors) else 0.0
    return LossWeights(**weights, limit=limit_weight, u_limit=u_limit, t_from=t_from,
                       limit_margin=limit_margin)


def active_terms(weights: LossWeights) -> tuple[str, ...]:
    """The terms that ``weights`` scores (non-zero weight; ``limit`` only with a finite
    limit)."""
    out = []
    for name in TERMS:
        w = float(getattr(weights, name))
        if name == "limit":
            w = w if np.any(np.isfinite(np.asarray(weights.u_limit))) else 0.0
        if w > 0:
            out.append(name)
    return tuple(out)


#: Relative excess over a limit that the penalty ignores. The penalty is integrated at
#: every stage of every Runge-Kutta step, and a stage's state is an intermediate
#: approximation that can overshoot the solution: measured on the composite design,
#: the inputs at the stages pass the solution's own peak by a few 1e-5 of it. With
#: this tolerance the design whose peaks set the limits (:func:`peak_inputs`,
#: accurate to ~1e-7 of the peak) pays 0 or a negative round-off (module docstring).
LIMIT_TOLERANCE = 1e-4


def _limit_penalty(u, u_limit, softness):
    """``Σ_k P(|u_k| / L_k - 1 - LIMIT_TOLERANCE)`` (module docstring); 0 for an
    infinite limit."""
    u_limit = jnp.broadcast_to(u_limit, u.shape)
    finite = jnp.isfinite(u_limit)
    L = jnp.where(finite, u_limit, 1.0)  # placeholders keep the masked branches finite
    x = jnp.abs(u) / L - 1.0 - LIMIT_TOLERANCE
    soft = softness > 0
    w = jnp.where(soft, softness, 1.0)
    excess = jnp.where(soft, w * jax.nn.softplus(x / w), jnp.maximum(x, 0.0))
    return jnp.sum(jnp.where(finite, excess**2, 0.0))


class RunningCost(eqx.Module):
    """``c(t, z, zd, u, y_ref)``, the integrand of the loss (a pytree, so ``jit`` traces
    the weights instead of recompiling for each value).

    Attributes:
        weights: the :class:`LossWeights`.
        k1: the modal stiffnesses ``diag K1``, N/m, shape (nq,).
        tip_map: the tip deflections' map ``w = tip_map q``, (N, nq) (block diagonal:
            link ``i``'s mode shapes at its tip).
        margin_from: the time from which the penalty holds the backed-off limits
            (``LossWeights.limit_margin``), s.
        p: the number of outputs (static).
    """

    weights: LossWeights
    k1: Float[Array, " nq"]
    tip_map: Float[Array, "N nq"]
    margin_from: Float[Array, ""]
    p: int = eqx.field(static=True)

    def rates(self, t, z, zd, u, y_ref) -> Float[Array, " 6"]:
        """The unweighted integrands at time ``t``: tracking, elastic, effort, limit
        (with the margin from ``margin_from`` on), the check (without it) and the
        time-weighted tip deflection."""
        q = z[self.p :]
        e = z[: self.p] - y_ref
        w = self.weights
        margin = jnp.where(t >= self.margin_from, w.limit_margin, 0.0)
        tips = self.tip_map @ q
        return jnp.stack([
            jnp.sum(e**2),
            0.5 * jnp.sum(self.k1 * q**2),
            jnp.sum(u**2),
            _limit_penalty(u, w.u_limit * (1.0 - margin), w.limit_softness),
            _limit_penalty(u, w.u_limit, 0.0),
            (t - w.t_from) * jnp.sum(tips**2),
        ])

    @property
    def breakpoints(self) -> Float[Array, " 2"]:
        """The times at which a term switches on (``t_from``, ``margin_from``), s:
        :func:`jaxflex.simulate` lands a step on each, so that the integral of a
        switched term has no step across its switch."""
        return jnp.stack([self.weights.t_from, self.margin_from])

    def __call__(self, t, z, zd, u, y_ref):
        w = self.weights
        r = self.rates(t, z, zd, u, y_ref)
        scored = w.tracking * r[0] + w.elastic * r[1] + w.effort * r[2] + w.tip * r[5]
        return jnp.where(t >= w.t_from, scored, 0.0) + w.limit * r[3] + w.limit_probe * r[4]


def running_cost(weights: LossWeights, robot: jf.Robot, t_switch=None) -> RunningCost:
    """The running cost of ``weights`` for ``robot`` (elastic energy from its ``K1``).

    Works with a traced (perturbed) robot: ``K1`` is read off
    :func:`jaxflex.stiffness_matrix`. ``t_switch`` (s; ``None`` for a design without
    a switch) moves the start of the limit margin forward to the switch where it comes
    before ``t_from``.
    """
    K = jf.stiffness_matrix(robot)
    start = weights.t_from if t_switch is None else jnp.minimum(weights.t_from, t_switch)
    # Link i's tip deflection is its mode shapes at x = l_i times its modal coordinates.
    n, N = robot.n_modes, robot.n_links
    tip_map = jnp.zeros((N, N * n))
    for i in range(N):
        length = robot.link_length[i]
        tip_map = tip_map.at[i, i * n : (i + 1) * n].set(jf.mode_shape(length, length, n))
    return RunningCost(weights=weights, k1=jnp.diagonal(K)[robot.p :], tip_map=tip_map,
                       margin_from=jnp.asarray(start, dtype=float), p=robot.p)


def make_adjoint(name: str, checkpoints: int | None = None) -> diffrax.AbstractAdjoint:
    """The diffrax adjoint called ``name`` (one of :data:`ADJOINTS`).

    ``"recursive"``: ``RecursiveCheckpointAdjoint(checkpoints)`` (reverse mode through
    the solver's steps with binomial checkpointing; ``checkpoints=None`` uses
    ``log2(max_steps)`` of them). ``"direct"``: ``DirectAdjoint()``.
    ``BacksolveAdjoint`` is not offered: jaxflex's solve uses a diffrax ``Event`` (its
    divergence stop) and a right-hand side that closes over the gains, and
    ``BacksolveAdjoint`` supports neither (see benchmarks/bench_gradients.py).
    """
    if name == "recursive":
        return diffrax.RecursiveCheckpointAdjoint(checkpoints=checkpoints)
    if name == "direct":
        return diffrax.DirectAdjoint()
    raise ValueError(f"adjoint = {name!r}; expected one of {ADJOINTS}")


@dataclasses.dataclass(frozen=True)
class SimOptions:
    """How each closed-loop simulation of the loss is run (all static; hashable).

    Attributes:
        t_final: horizon, s.
        n_save: save points (the terminal state and the peak inputs are read there).
        rtol, atol: step-size tolerances of the adaptive solver.
        max_steps: step limit per phase.
        adjoint: one of :data:`ADJOINTS`.
        checkpoints: checkpoints of the recursive adjoint (``None``: diffrax's default).
        solver: one of :data:`LOSS_SOLVERS`: ``"tsit5"`` (default) in both phases, or
            ``"per_phase"``, :func:`jaxflex.simulate`'s own choice (StiffSwitch after
            the composite switch), whose gradient programs compile for far longer.
    """

    t_final: float = 20.0
    n_save: int = 101
    rtol: float = 1e-7
    atol: float = 1e-9
    max_steps: int = 100_000
    adjoint: str = "recursive"
    checkpoints: int | None = None
    solver: str = "tsit5"

    def __post_init__(self):
        if not (isinstance(self.t_final, (int, float)) and np.isfinite(self.t_final)
                and self.t_final > 0):
            raise ValueError(f"t_final = {self.t_final!r}; expected a positive number of s")
        if not isinstance(self.n_save, (int, np.integer)) or self.n_save < 2:
            raise ValueError(f"n_save = {self.n_save!r}; expected an integer >= 2")
        for name in ("rtol", "atol"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and np.isfinite(v) and v > 0):
                raise ValueError(f"{name} = {v!r}; expected a positive tolerance")
        if not isinstance(self.max_steps, (int, np.integer)) or self.max_steps < 1:
            raise ValueError(f"max_steps = {self.max_steps!r}; expected a positive integer")
        if self.adjoint not in ADJOINTS:
            raise ValueError(f"adjoint = {self.adjoint!r}; expected one of {ADJOINTS}")
        if self.checkpoints is not None and (
            not isinstance(self.checkpoints, (int, np.integer)) or self.checkpoints < 1
        ):
            raise ValueError(f"checkpoints = {self.checkpoints!r}; expected None or an int >= 1")
        if self.solver not in LOSS_SOLVERS:
            raise ValueError(f"solver = {self.solver!r}; expected one of {LOSS_SOLVERS}")


#: The solver of every simulation of the loss by default (see :func:`simulate_with_loss`).
_SOLVER = diffrax.Tsit5()
#: ``SimOptions.solver``: the ``solver=`` of :func:`jaxflex.simulate` each name stands for.
_LOSS_SOLVERS = {"tsit5": _SOLVER, "per_phase": "per_phase"}
LOSS_SOLVERS = tuple(_LOSS_SOLVERS)


def simulate_with_loss(controller, robot, maneuver, weights, options: SimOptions, ts=None):
    """``(trajectory, loss, terminal_term)`` of one closed-loop run (pure; jit/vmap/grad).

    ``ts``: save times (a concrete array ending at ``options.t_final``) instead of
    ``options.n_save`` equally spaced ones."""
    cost = running_cost(weights, robot, controller.switch_time())
    # Tsit5 in both phases by default: a reverse pass through jaxflex.StiffSwitch's
    # implicit stages compiles for far longer than the explicit solve's, and the
    # tuner's figures and gradient checks are those of the explicit solve.
    traj = jf.simulate(
        robot, maneuver, controller, options.t_final,
        n_save=options.n_save, ts=ts,
        solver=_LOSS_SOLVERS[options.solver],
        rtol=options.rtol, atol=options.atol, max_steps=options.max_steps,
        adjoint=make_adjoint(options.adjoint, options.checkpoints), running_cost=cost,
        throw=False,
    )
    x_err = jnp.concatenate([traj.z[-1] - maneuver.target_state(robot), traj.zd[-1]])
    terminal = jnp.sum(x_err**2)
    loss = traj.cost + weights.terminal * terminal
    # A failed run (step limit, divergence) has no meaningful loss: NaN, so that the
    # tuner skips the update and says so.
    loss = jnp.where(traj.status == jf.Status.OK, loss, jnp.nan)
    return traj, loss, terminal


def closed_loop_loss(params, robot: jf.Robot, maneuver: jf.Maneuver, weights: LossWeights,
                     stabilizer: str, options: SimOptions = SimOptions(), prepared=None):
    """The loss of one maneuver under the controller that ``params`` describes.

    Pure and single-sample: ``jax.vmap`` it over maneuvers and robots, ``jax.grad`` it
    with respect to ``params`` (and ``weights``).

    Args:
        params: a :class:`tuning.TunableParams` (unconstrained gains).
        robot: the robot (may be a perturbed, traced one).
        maneuver: the maneuver.
        weights: the :class:`LossWeights`.
        stabilizer: ``"composite"``, ``"decoupled"`` or ``"velocity"``; must be the
            stabilizer of ``params``.
        options: how the simulation is run (:class:`SimOptions`).
        prepared: the controller's gains computed beforehand, i.e.
            ``params.to_controller(robot).prepare(robot, maneuver)`` (default: computed
            here). :func:`tuning.batch_loss` solves them one sample at a time and
            passes them in, so that no LQR is vmapped.

    Returns:
        ``(loss, terms)``: the scalar loss (NaN if the simulation failed) and a dict
        with ``"running"`` (the weighted running part), ``"terminal"`` (the unweighted
        terminal error ``|x(t_f) - x*|²``), ``"peak_u"`` (max over save points of
        ``|u_k|``, shape (m,)) and ``"status"`` (a :class:`jaxflex.Status` code).
        The exact per-term breakdown is :func:`loss_terms`.

    Raises:
        ValueError: ``stabilizer`` differs from the one ``params`` was built for.
    """
    if stabilizer != params.stabilizer:
        raise ValueError(
            f"stabilizer = {stabilizer!r}, but params were built for "
            f"{params.stabilizer!r}"
        )
    controller = params.to_controller(robot)
    if prepared is not None:
        controller = jf.Prepared(controller, prepared)
    traj, loss, terminal = simulate_with_loss(controller, robot, maneuver, weights, options)
    terms = {
        "running": traj.cost,
        "terminal": terminal,
        "peak_u": jnp.max(jnp.abs(traj.u), axis=0),
        "status": traj.status,
    }
    return loss, terms


def terms_from_weight_gradient(weights: LossWeights, grad_weights: LossWeights) -> dict:
    """The weighted loss terms ``w_x ∂L/∂w_x`` (each term is linear in its weight)."""
    return {name: getattr(weights, name) * getattr(grad_weights, name) for name in TERMS}


#: Largest check integral (:func:`limit_excess`, s) of a design that keeps its inputs
#: within the limits. The check runs at every stage of every Runge-Kutta step, and
#: where an input jumps (the switch) a stage can overshoot the solution by more than
#: :data:`LIMIT_TOLERANCE`: measured on perturbed samples, the untuned design (whose
#: peaks are the limits) pays up to ~1e-13 s. 1e-12 s is, e.g., a relative excess of
#: 1e-4 over the tolerance held for 0.1 ms.
FEASIBILITY_TOLERANCE = 1e-12


def limit_excess(grad_weights: LossWeights) -> Array:
    """The check integral ``∫ Σ_k max(|u_k| / L_k - 1 - δ, 0)² dt`` (s; batch mean) over
    the limits themselves, read off the loss's gradient with respect to
    ``LossWeights.limit_probe``. A design is within its limits when it is at most
    :data:`FEASIBILITY_TOLERANCE`."""
    return grad_weights.limit_probe


def loss_terms(params, robot, maneuver, weights: LossWeights, stabilizer: str,
               options: SimOptions = SimOptions()) -> dict:
    """The exact breakdown of :func:`closed_loop_loss` into its weighted terms.

    Each term is ``w_x ∂L/∂w_x`` (the loss is linear in each weight), so this costs one
    gradient. Returns a dict over :data:`TERMS` plus ``"loss"`` (their sum).
    """
    def f(w):
        return closed_loop_loss(params, robot, maneuver, w, stabilizer, options)

    (loss, _), g = eqx.filter_value_and_grad(f, has_aux=True)(weights)
    out = terms_from_weight_gradient(weights, g)
    out["loss"] = loss
    return out


def peak_inputs(robot: jf.Robot, maneuver: jf.Maneuver, controller, t_final: float, *,
                n_save: int = 20001, refine: int = 1000, **simulate_kwargs):
    """Peak ``|u_k|`` of one run, located on a dense grid and refined around each peak.

    The stabilizer's inputs jump at ``t_s`` (the LQR's kick) and can peak within a few
    ms of it: the paper robot's composite loop has a mode near 190 Hz, and the peak of
    its first link actuator is 0.2035 N m at ``t_s + 2.5`` ms, against 0.126 on a 5 ms
    grid. The first pass saves ``n_save`` equally spaced points (default 20001: 1 ms
    over 20 s) plus ``t_s + 1e-9`` s. The second pass, with the same number of save
    times (so the same compiled program), puts ``refine`` points in the two grid
    intervals around each input's peak, which brings the peak to ~1e-7 of its value:
    the untuned design, held to its own peaks, then pays a limit penalty below 1e-13.

    Use it to set :class:`LossWeights` limits from a reference design. The run uses
    the loss's own solver (:func:`simulate_with_loss`) unless ``solver=`` is given.

    Returns:
        ``(peaks, trajectory)``: peaks (m,) in N and N m, and the first pass's
        :class:`jaxflex.Trajectory`.
    """
    simulate_kwargs.setdefault("solver", _SOLVER)
    tf = float(t_final)
    t_s = controller.switch_time() if hasattr(controller, "switch_time") else None
    extra = tf if t_s is None else min(float(t_s) + 1e-9, tf)
    ts = np.sort(np.append(np.linspace(0.0, tf, int(n_save)), extra))
    traj = jf.simulate(robot, maneuver, controller, t_final, ts=ts, **simulate_kwargs)
    u = np.abs(np.asarray(traj.u))
    peaks = u.max(axis=0)
    m = u.shape[1]
    n_uniform = ts.size - m * int(refine) - 1
    if refine > 0 and n_uniform >= 2:
        windows = []
        for k in range(m):
            i = int(np.argmax(u[:, k]))
            lo, hi = ts[max(i - 1, 0)], ts[min(i + 1, ts.size - 1)]
            windows.append(np.linspace(lo, hi, int(refine)))
        ts2 = np.sort(np.concatenate([np.linspace(0.0, tf, n_uniform), [extra], *windows]))
        fine = jf.simulate(robot, maneuver, controller, t_final, ts=ts2, **simulate_kwargs)
        peaks = np.maximum(peaks, np.abs(np.asarray(fine.u)).max(axis=0))
    return peaks, traj
