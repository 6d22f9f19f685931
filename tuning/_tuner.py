"""Gradient-based tuning of the paper controller's gains with optax.

Each step evaluates the mean closed-loop loss of a batch of maneuvers and its
gradient with one ``jax.vmap`` of the single-sample loss, and applies one optax
update. Sample 0 of every batch is the nominal robot and maneuver; samples 1..B-1
come from the same perturbation model as :func:`jaxflex.monte_carlo`
(:class:`jaxflex.Scatter`, initial errors, masses, EI and payload), drawn with the
same keys: the sample of index ``i`` is ``scatter.sample(fold_in(key(seed), i), ...)``,
exactly the ``i``-th sample of ``jaxflex.monte_carlo(..., seed=seed)``. Step ``t``
(from 0) uses the indices ``t (B - 1) .. (t + 1) (B - 1) - 1``, so a run walks
through one Monte Carlo stream and never sees the same perturbed sample twice; a
held-out set drawn with another seed (:func:`tuning.holdout`) is new to it.

With ``TuneConfig.backtrack = K > 0`` the limits act as a constraint as well as a
penalty. The tuner keeps the last feasible iterate as an anchor; a step that lands
outside the limits is not followed (its gradient is the penalty's, which points back
across a boundary that a squared hinge integrated in time cannot hold: its gradient
vanishes there). Instead the next iterate is the midpoint between the anchor and the
infeasible one, up to ``K`` halvings of the anchor's update, each costing one
evaluation (a step of the run). After ``K`` the penalty's gradient takes over as
without backtracking. The optimizer state stays that of the anchor's update while it
halves, so Adam's moments never see the penalty's gradient of a rejected point.

With ``TuneConfig.switch_starts`` the run does not start at the initial switching
time but at the best of several: before the first step the initial gains are scored
switched at ``t_switch`` and at each start, and the run begins from the feasible one
of lowest loss (the objective stays the untuned design's at ``t_switch``). The loss is
rough in ``t_s``, and a local method stays in the basin it starts in.

With ``TuneConfig.steering_margin = M > 0`` the optimizer steps on the gradient of the
loss whose limit penalty is backed off to ``(1 - M)`` times the limits from the switch
on, while every loss the tuner reports, its feasibility test and its selection are the
objective's (:meth:`Tuner.value_and_grad`). A penalty's minimum lies just outside its
boundary; with the margin the iterates that rest on the steered penalty's minimum lie
inside the limits. ``TuneConfig.lr_schedule = "cosine"`` brings them to rest: Adam on
the gradient's direction otherwise keeps its step size and orbits the minimum.

An update whose loss or gradient is not finite (a sample whose simulation failed, a
NaN) is skipped: the parameters and optimizer state stay as they were, the count goes
up and a log line says so.

The result of a run is the last iterate whose scored runs kept every input within
its limits (check integral at most :data:`tuning.FEASIBILITY_TOLERANCE`, see
:mod:`tuning._loss`; under a soft penalty, every iterate); with a deterministic loss
(a batch of 1, or a fixed batch: ``TuneConfig.resample=False``) it is the lowest-loss
such iterate.

The default objective's limits are the untuned design's own peaks. On a fixed batch
they are per sample: each maneuver of the batch holds the tuned design to the untuned
design's peaks on THAT maneuver (a (B, m) ``LossWeights.u_limit``), which is the
maneuver-by-maneuver version of "no peak above the untuned design's". A resampled
batch cannot know the untuned peaks of the maneuvers it has not drawn yet: its limits
are the largest untuned peaks over the first batch. ``limits="pooled"`` gives a fixed
batch the same pooled limits: every maneuver may reach, on each input, the largest
untuned peak of the batch, which holds the batch's worst case (the upper tail of the
peaks) rather than each maneuver's own peak.

Note on parameter uncertainty: jaxflex's controllers are computed from the robot
being simulated, so a perturbed sample perturbs the plant and the controller's model
together (the LQR gains are re-solved for it). Tuning over the batch therefore finds
gains that work well across the family of robots; it does not model a controller
that is wrong about its plant.

A checkpoint (:mod:`tuning._checkpoint`) is written every ``checkpoint_every``
steps and at the end; resuming from one continues bit for bit the run that wrote it.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import time
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

import jaxflex as jf

from ._checkpoint import load_checkpoint, save_checkpoint
from ._holdout import check_seed, draw_samples
from ._loss import (
    DEFAULT_LIMIT_WEIGHT,
    FEASIBILITY_TOLERANCE,
    TERMS,
    LossWeights,
    SimOptions,
    closed_loop_loss,
    limit_excess,
    normalized_weights,
    peak_inputs,
    resolution_floors,
    terms_from_weight_gradient,
)
from ._params import TunableParams, check_stabilizer

logger = logging.getLogger("tuning")

#: Columns of the history (history.csv), in order.
HISTORY_COLUMNS = ("step", "loss", "loss_nominal", *TERMS, "limit_excess", "feasible",
                   "grad_norm", "t_switch", "n_failed", "skipped", "backtrack", "time_s",
                   "steering_limit")


def draw_batch(robot: jf.Robot, maneuver: jf.Maneuver, size: int, *, seed: int = 0,
               first_index: int = 0, scatter: jf.Scatter | None = None) -> jf.Sample:
    """A batch of ``size`` samples: sample 0 nominal, then Monte Carlo samples.

    Sample ``j >= 1`` is the sample of index ``first_index + j - 1`` of
    ``jaxflex.monte_carlo(robot, ..., seed=seed, distribution=scatter)``: the same key
    ``fold_in(key(seed), index)`` and the same :class:`jaxflex.Scatter`.

    Returns:
        a :class:`jaxflex.Sample` whose leaves carry a leading axis (size,).

    Raises:
        ValueError: ``size`` < 1, a negative ``first_index`` or a bad seed.
    """
    if not isinstance(size, (int, np.integer)) or size < 1:
        raise ValueError(f"batch size = {size!r}; expected an integer >= 1 (an empty batch "
                         "has no loss)")
    if not isinstance(first_index, (int, np.integer)) or first_index < 0:
        raise ValueError(f"first_index = {first_index!r}; expected an integer >= 0")
    check_seed(seed)
    nominal = jf.Scatter.none().sample(jax.random.key(0), robot, maneuver)
    stack = jax.tree.map(lambda x: x[None], nominal)
    if size > 1:
        drawn = draw_samples(robot, maneuver, first_index + np.arange(size - 1), seed=seed,
                             scatter=scatter)
        stack = jax.tree.map(lambda a, b: jnp.concatenate([a, b]), stack, drawn)
    return stack


def has_initial_errors(robot: jf.Robot, maneuver: jf.Maneuver, scatter: jf.Scatter | None,
                       batch_size: int) -> bool:
    """Whether some sample starts off its reference, so that ``lambda_e`` matters.

    The inverse controller tracks exactly from a start on the reference, whatever
    ``lambda_e``: its gradient is then exactly zero. A start is off the reference when
    the rigid initial velocities are not the reference's (zero): the nominal
    maneuver's ``zd0``, or a scatter of the initial rates. (A scattered ``y0`` moves the
    reference's start with it, and the modal coordinates are not outputs.)
    """
    zd0 = np.zeros(robot.n) if maneuver.zd0 is None else np.asarray(maneuver.zd0)
    if np.any(zd0[: robot.p] != 0):
        return True
    if batch_size < 2:
        return False
    scatter = jf.Scatter() if scatter is None else scatter
    return float(scatter.rate_position) > 0 or float(scatter.rate_angle) > 0


def batch_loss(params_and_weights, batch: jf.Sample, options: SimOptions):
    """Mean closed-loop loss over a batch, ``jax.vmap`` of :func:`closed_loop_loss`.

    Args:
        params_and_weights: ``(params, weights)`` (both differentiated by the tuner:
            the weights' gradient is the breakdown of the loss into its terms).
        batch: a :class:`jaxflex.Sample` with a leading batch axis (:func:`draw_batch`).
        options: how each simulation runs.

    Returns:
        ``(loss, aux)``; ``aux`` has the per-sample ``losses`` (B,), ``peak_u`` (B, m)
        and ``status`` (B,).
    """
    params, weights = params_and_weights
    per_sample = jnp.ndim(weights.u_limit) == 2

    def one(sample, prepared=None, w=weights):
        return closed_loop_loss(params, sample.robot, sample.maneuver, w,
                                params.stabilizer, options, prepared)

    def gains(sample):
        return params.to_controller(sample.robot).prepare(sample.robot, sample.maneuver)

    if jax.tree.leaves(batch)[0].shape[0] == 1:
        # One sample (the nominal maneuver): no vmap. A vmapped adaptive solve carries
        # a batch axis through every while-loop iteration (masking, selects), which
        # costs about 2.5x the unbatched solve in the reverse pass.
        w = eqx.tree_at(lambda w: w.u_limit, weights, weights.u_limit[0]) if per_sample \
            else weights
        losses, terms = jax.tree.map(lambda x: x[None],
                                     one(jax.tree.map(lambda x: x[0], batch), None, w))
    else:
        # Per-sample limits (a (B, m) u_limit) travel with their samples.
        w_axes = eqx.tree_at(lambda w: w.u_limit, jax.tree.map(lambda _: None, weights),
                             0 if per_sample else None, is_leaf=lambda x: x is None)
        losses, terms = jf.gains_then_vmap(gains, one, batch, weights, in_axes=(w_axes,))
    aux = {"losses": losses, "peak_u": terms["peak_u"], "status": terms["status"]}
    return jnp.mean(losses), aux


#: The one compiled gradient of the tuner: value and gradient of :func:`batch_loss`
#: with respect to ``(params, weights)``. Shared by every tuner (and the tests) with
#: the same sizes and :class:`SimOptions`, so it compiles once per configuration.
batch_value_and_grad = eqx.filter_jit(eqx.filter_value_and_grad(batch_loss, has_aux=True))

#: The loss alone (forward simulations only), for derivative-free search and plots.
batch_value = eqx.filter_jit(batch_loss)


def scale_by_group(scales: dict[str, float]) -> optax.GradientTransformation:
    """An optax transformation that multiplies the updates of some fields of
    :class:`TunableParams` (e.g. ``{"switch_logit": 0.1}``) by fixed factors (0 holds
    a field at its value)."""
    for name, factor in scales.items():
        if name not in TunableParams.__dataclass_fields__ or name in ("stabilizer", "t_bounds"):
            raise ValueError(f"scale_by_group: {name!r} is not a parameter field")
        if not (np.isfinite(factor) and factor >= 0):
            raise ValueError(f"scale_by_group: factor of {name!r} = {factor!r}; expected >= 0")

    def init(params):
        return optax.EmptyState()

    def update(updates, state, params=None):
        names = tuple(k for k in scales if getattr(updates, k) is not None)
        if names:
            updates = eqx.tree_at(lambda u: tuple(getattr(u, k) for k in names), updates,
                                  tuple(getattr(updates, k) * scales[k] for k in names))
        return updates, state

    return optax.GradientTransformation(init, update)


def default_optimizer(learning_rate: float, switch_scale: float = 0.1, *,
                      schedule: str = "constant", steps: int = 100, lr_floor: float = 0.05):
    """Adam on the gradient's direction, with the switching time's steps scaled.

    The gradient is first divided by its norm. A step that crosses an actuator limit
    meets the penalty's gradient, orders of magnitude above the rest of the loss's;
    Adam would carry that spike in its second moment for hundreds of steps and all
    but stop. On the unit direction Adam's moments stay on one scale.

    Adam then moves every parameter by about ``learning_rate`` per step. For the
    log-gains that is a relative change of the gain; for the logit ``s`` of ``t_s`` it
    is ``0.25 (t_hi - t_lo) learning_rate`` s, e.g. 0.1 s per step at 0.05 and a 9 s
    range: too coarse for a loss whose inputs jump at ``t_s``, hence ``switch_scale``.

    With ``schedule="cosine"`` the step size falls from ``learning_rate`` to
    ``lr_floor * learning_rate`` along a half cosine over ``steps`` updates and stays
    there (``optax.cosine_decay_schedule``). Adam's steps on the unit direction keep
    their size wherever the loss is flat or its minimum lies on a limit, so with a
    constant step size the iterates orbit the optimum at a distance of about one
    step; the decay brings them to it.
    """
    if schedule == "cosine":
        rate = optax.cosine_decay_schedule(learning_rate, steps, alpha=lr_floor)
    elif schedule == "constant":
        rate = learning_rate
    else:
        raise ValueError(f"schedule = {schedule!r}; expected one of {LR_SCHEDULES}")
    return optax.chain(optax.normalize_by_update_norm(scale_factor=1.0),
                       optax.adam(rate),
                       scale_by_group({"switch_logit": switch_scale}))


#: Step-size schedules of the default optimizer (:func:`default_optimizer`).
LR_SCHEDULES = ("constant", "cosine")


#: optax's transformations mix their int32 step counts with float decay rates, which
#: JAX's strict dtype promotion refuses: the updates are traced under standard
#: promotion, whatever the host program set.
def _optax_promotion():
    return jax.numpy_dtype_promotion("standard")


@eqx.filter_jit
def _apply_update(optimizer, grads, opt_state, params):
    with _optax_promotion():
        updates, opt_state = optimizer.update(grads, opt_state, params)
    return eqx.apply_updates(params, updates), opt_state


@eqx.filter_jit
def _midpoint(a: TunableParams, b: TunableParams) -> TunableParams:
    """The parameters halfway between ``a`` and ``b`` (every inexact leaf)."""
    da, static = eqx.partition(a, eqx.is_inexact_array)
    db = eqx.filter(b, eqx.is_inexact_array)
    return eqx.combine(jax.tree.map(lambda x, y: 0.5 * (x + y), da, db), static)


def _freeze(params: TunableParams, frozen: tuple[str, ...]) -> TunableParams:
    """``params`` with the groups in ``frozen`` cut from the gradient (inside a
    differentiated function; see :func:`_zero_frozen` for a gradient taken with
    respect to ``params`` themselves)."""
    if "lambda_e" in frozen:
        params = eqx.tree_at(lambda p: p.log_lambda_e, params,
                             jax.lax.stop_gradient(params.log_lambda_e))
    return params


def _zero_frozen(grads: TunableParams, frozen: tuple[str, ...]) -> TunableParams:
    """``grads`` with the groups in ``frozen`` set to 0. On an exact-tracking batch the
    gradient of ``log lambda_e`` is round-off, not 0, and the default optimizer, which
    steps along the gradient's direction, would turn it into steps."""
    if "lambda_e" in frozen:
        grads = eqx.tree_at(lambda g: g.log_lambda_e, grads,
                            jnp.zeros_like(grads.log_lambda_e))
    return grads


@eqx.filter_jit
def _line_search_step(optimizer, params, opt_state, batch, weights, options, frozen):
    """One step of an optimizer with a line search (``optax.lbfgs``): the loss and its
    gradient come from the line search's state where it has them."""

    def f(p):
        return batch_loss((_freeze(p, frozen), weights), batch, options)[0]

    with _optax_promotion():
        value, grads = optax.value_and_grad_from_state(f)(params, state=opt_state)
        updates, opt_state = optimizer.update(grads, opt_state, params, value=value,
                                              grad=grads, value_fn=f)
    return eqx.apply_updates(params, updates), opt_state, value, grads


#: Optimizers :class:`TuneConfig` names (any other optax transformation can be passed
#: to :class:`Tuner` directly).
OPTIMIZERS = ("adam", "lbfgs")


@dataclasses.dataclass(frozen=True)
class TuneConfig:
    """What a tuning run does (everything that its checkpoints must agree on).

    Attributes:
        stabilizer: ``"composite"``, ``"decoupled"`` or ``"velocity"``.
        options: how each simulation runs (horizon, tolerances, adjoint), :class:`SimOptions`.
        t_switch: initial switching time, s (the paper: 5 s).
        t_bounds: the interval ``(t_lo, t_hi)`` of the switching time, s; default
            ``(0.05, 0.95) * t_final``.
        batch_size: samples per step (1 = the nominal maneuver only). A batch > 1
            runs as :func:`jaxflex.gains_then_vmap` does.
        scatter: the perturbation model of samples 1..B-1, the one
            :func:`jaxflex.monte_carlo` uses (default ``jaxflex.Scatter()``).
        resample: draw a new batch at every step (a stochastic gradient over the
            Monte Carlo stream), or (default) use the evaluation batch (step 0's) at
            every step: a fixed, deterministic batch loss (sample average
            approximation), which a line search (L-BFGS), the best-iterate selection
            and the per-sample limits of the default objective need.
        seed: seed of the Monte Carlo stream the batches are drawn from.
        learning_rate: Adam's step size (used when no optimizer is given), in units of
            the log-gains (0.05 = about 5% per step); with ``lr_schedule="cosine"``, its
            first step size.
        lr_schedule: ``"constant"`` (default) or ``"cosine"``: the default optimizer's
            step size falls along a half cosine to ``lr_floor * learning_rate`` over
            ``schedule_steps`` updates (:func:`default_optimizer`). ``jaxflex tune``
            uses ``"cosine"`` over its ``--decay-steps`` (100).
        schedule_steps: the updates over which the cosine decays (default 100).
        lr_floor: the cosine's last step size as a fraction of the first (default 0.05).
        switch_lr_scale: factor on the steps of the switching time's logit in the
            default optimizer (:func:`default_optimizer`). Default 0.1; 0 keeps
            ``t_s`` at ``t_switch`` (the gains alone are tuned).
        hold_lambda_e: keep ``lambda_e`` at its initial value even when the batch has
            initial errors (default False). With ``t_s`` held too, the inverse phase,
            and so every input's peak in it, is the untuned design's.
        checkpoint_every: write a checkpoint every this many steps (and at the end).
        backtrack: ``K >= 0``, the halvings toward the last feasible iterate that a step
            landing outside the limits gets before the penalty's gradient takes over
            (module docstring); 0 (default): the penalty alone. Needs a deterministic
            loss (``batch_size = 1`` or ``resample=False``) and a step-size optimizer
            (not ``"lbfgs"``).
        switch_starts: other switching times to start from, s (default: none). Before
            the first step the tuner scores the initial gains switched at ``t_switch``
            and at each of these (one value-and-gradient each, on the evaluation batch)
            and starts from the lowest feasible one; the objective stays that of the
            untuned design at ``t_switch``. The loss is rough in ``t_s`` (the kick at
            the switch rings in lightly damped modes), and a local method started at
            ``t_switch`` stays in its basin: the starts are a global search along the
            one parameter where that matters.
        steering_margin: relative back-off of the penalty that the optimizer steps on,
            in [0, 1) (default 0). The gradient is that of the objective with its limit
            penalty holding the inputs to ``(1 - steering_margin) L_k`` from the switch
            on (``LossWeights.limit_margin``), while the loss that is reported, the
            feasibility test and the selected iterate stay those of the objective and
            its limits ``L_k``. A penalty's minimum lies outside its limits (there its
            gradient balances the objective's), so iterates that ride the penalty's own
            boundary break it; with a margin they ride a boundary inside the limits,
            and the objective's value of the untuned design stays the count of its
            terms. Needs weights without a margin of their own and with the hinge
            (``limit_margin = 0``, ``limit_softness = 0``). ``jaxflex tune`` uses 0.005.
        optimizer_name: ``"adam"`` (the default optimizer) or ``"lbfgs"``
            (``optax.lbfgs`` with its zoom line search; for the deterministic loss of a
            batch of 1), used when :class:`Tuner` gets no optimizer; otherwise a label
            of the optimizer passed, part of the fingerprint.
    """

    stabilizer: str = "composite"
    options: SimOptions = SimOptions()
    t_switch: float = 5.0
    t_bounds: tuple[float, float] | None = None
    batch_size: int = 1
    scatter: jf.Scatter | None = None
    resample: bool = False
    seed: int = 0
    learning_rate: float = 0.05
    switch_lr_scale: float = 0.1
    hold_lambda_e: bool = False
    checkpoint_every: int = 10
    backtrack: int = 0
    switch_starts: tuple[float, ...] = ()
    lr_schedule: str = "constant"
    schedule_steps: int = 100
    lr_floor: float = 0.05
    steering_margin: float = 0.0
    optimizer_name: str = "adam"

    def __post_init__(self):
        check_stabilizer(self.stabilizer)
        if not isinstance(self.options, SimOptions):
            raise ValueError(f"options = {self.options!r}; expected a tuning.SimOptions")
        if not isinstance(self.batch_size, (int, np.integer)) or self.batch_size < 1:
            raise ValueError(
                f"batch_size = {self.batch_size!r}; expected an integer >= 1 (an empty batch "
                "has no loss)"
            )
        if not (np.isfinite(self.learning_rate) and self.learning_rate > 0):
            raise ValueError(f"learning_rate = {self.learning_rate!r}; expected > 0")
        if not (np.isfinite(self.switch_lr_scale) and self.switch_lr_scale >= 0):
            raise ValueError(f"switch_lr_scale = {self.switch_lr_scale!r}; expected >= 0 "
                             "(0 keeps t_s at t_switch)")
        if not isinstance(self.hold_lambda_e, bool):
            raise ValueError(f"hold_lambda_e = {self.hold_lambda_e!r}; expected True or False")
        if not isinstance(self.checkpoint_every, (int, np.integer)) or self.checkpoint_every < 1:
            raise ValueError(
                f"checkpoint_every = {self.checkpoint_every!r}; expected an integer >= 1"
            )
        check_seed(self.seed)
        if self.scatter is not None and not isinstance(self.scatter, jf.Scatter):
            raise ValueError(f"scatter = {self.scatter!r}; expected a jaxflex.Scatter or None")
        if not isinstance(self.optimizer_name, str) or not self.optimizer_name:
            raise ValueError(f"optimizer_name = {self.optimizer_name!r}; expected a label")
        if (not isinstance(self.backtrack, (int, np.integer)) or isinstance(self.backtrack, bool)
                or self.backtrack < 0):
            raise ValueError(f"backtrack = {self.backtrack!r}; expected an integer >= 0 "
                             "(halvings toward the last feasible iterate; 0: none)")
        if self.backtrack and self.resample and self.batch_size > 1:
            raise ValueError(
                f"backtrack = {self.backtrack} with resample=True; expected resample=False: "
                "a feasible anchor is only one on a batch that every step scores"
            )
        if self.backtrack and self.optimizer_name == "lbfgs":
            raise ValueError(
                f"backtrack = {self.backtrack} with optimizer_name='lbfgs'; expected 0: "
                "L-BFGS's line search chooses its own steps"
            )

        if self.lr_schedule not in LR_SCHEDULES:
            raise ValueError(f"lr_schedule = {self.lr_schedule!r}; expected one of "
                             f"{LR_SCHEDULES}")
        if (not isinstance(self.schedule_steps, (int, np.integer))
                or isinstance(self.schedule_steps, bool) or self.schedule_steps < 1):
            raise ValueError(f"schedule_steps = {self.schedule_steps!r}; expected an integer "
                             ">= 1 (the updates over which the step size decays)")
        if not (np.isfinite(self.lr_floor) and 0 < self.lr_floor <= 1):
            raise ValueError(f"lr_floor = {self.lr_floor!r}; expected a fraction of the first "
                             "step size in (0, 1]")
        if not (np.isfinite(self.steering_margin) and 0 <= self.steering_margin < 1):
            raise ValueError(f"steering_margin = {self.steering_margin!r}; expected a relative "
                             "back-off in [0, 1)")
        if self.steering_margin and self.optimizer_name == "lbfgs":
            raise ValueError(
                f"steering_margin = {self.steering_margin} with optimizer_name='lbfgs'; "
                "expected 0: L-BFGS's line search needs the loss it steps on, and it "
                "selects no iterate"
            )

        if not isinstance(self.switch_starts, tuple):
            raise ValueError(f"switch_starts = {self.switch_starts!r}; expected a tuple of "
                             "switching times, s")
        lo, hi = self.bounds
        for t in self.switch_starts:
            if (isinstance(t, bool) or not isinstance(t, (int, float, np.floating, np.integer))
                    or not (np.isfinite(t) and lo < t < hi)):
                raise ValueError(f"switch_starts contains {t!r}; expected switching times "
                                 f"strictly inside t_bounds = ({lo:g}, {hi:g}) s")

    @property
    def bounds(self) -> tuple[float, float]:
        if self.t_bounds is not None:
            return tuple(float(t) for t in self.t_bounds)
        tf = self.options.t_final
        return (0.05 * tf, 0.95 * tf)

    @property
    def distribution(self) -> jf.Scatter:
        """The scatter of the perturbed samples (``jaxflex.Scatter()`` by default)."""
        return jf.Scatter() if self.scatter is None else self.scatter

    def as_dict(self) -> dict:
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        d["options"] = dataclasses.asdict(self.options)
        d["switch_starts"] = [float(t) for t in self.switch_starts]
        d["t_bounds"] = list(self.bounds)
        d["scatter"] = {k: float(getattr(self.distribution, k))
                        for k in self.distribution.__dataclass_fields__}
        return d


@dataclasses.dataclass(frozen=True)
class TuneResult:
    """The outcome of :meth:`Tuner.run`.

    Attributes:
        params: the tuned :class:`TunableParams` (the selected iterate: module
            docstring).
        controller: the tuned :class:`jaxflex.PaperController` (nominal robot).
        history: one dict per step (columns :data:`HISTORY_COLUMNS`).
        n_skipped: updates skipped for a non-finite loss or gradient.
        step: steps done (including those before a resume).
        selected_step: the step whose parameters are ``params`` (0 = the start).
        final_params: the last iterate, feasible or not.
    """

    params: TunableParams
    controller: jf.PaperController
    history: list
    n_skipped: int
    step: int
    selected_step: int
    final_params: TunableParams


def _leaves_json(tree):
    return [np.asarray(x).tolist() for x in jax.tree.leaves(tree)]


class Tuner:
    """Tunes one stabilizer's gains on a robot and maneuver (see the module docstring).

    Args:
        robot: the nominal robot.
        maneuver: the nominal maneuver.
        config: a :class:`TuneConfig`.
        weights: the :class:`LossWeights`; default: the normalized objective
            (:meth:`default_weights`), which simulates the untuned design first.
        optimizer: any ``optax.GradientTransformation``; default Adam
            (:func:`default_optimizer`) or, with ``config.optimizer_name = "lbfgs"``,
            ``optax.lbfgs()``.
        init: the starting gains: a :class:`TunableParams`, a
            :class:`jaxflex.PaperController`, or ``None`` for the paper's gains with
            ``t_switch = config.t_switch``.
        t_from: start of the default objective's scored window, s (default: the end of
            the reference, ``maneuver.tau``). Only with ``weights=None``.
        limit_weight: weight of the default objective's limit penalty, 1/s. Only with
            ``weights=None``.
        limits: how the default objective holds the inputs to the untuned design's
            peaks: ``True`` (each maneuver of a fixed batch to its own peaks; a
            resampled batch to the largest over the first batch), ``"pooled"`` (every
            maneuver to the largest untuned peak of each input over the batch) or
            ``False`` (no limit). Only with ``weights=None``.
        limit_margin: the default objective's back-off from the limits
            (``LossWeights.limit_margin``; default 0). Only with ``weights=None``.
        tip: also score the time-weighted tip deflection (``LossWeights.tip``, a
            surrogate of the tip settling time), normalized like the other terms;
            default False. Only with ``weights=None``.
        line_search: whether ``optimizer`` is a line-search method whose ``update``
            takes ``value``, ``grad`` and ``value_fn`` (``optax.lbfgs``); default: when
            ``config.optimizer_name == "lbfgs"``.

    Attributes (besides the arguments):
        init_params: the initial gains (``init``), whose simulation sets the default
            objective.
        start_params: where the run starts: ``init_params``, or with
            ``config.switch_starts`` the same gains at the feasible switching time of
            lowest loss.
        start_scan: one dict (``t_s``, ``loss``, ``feasible``) per switching time
            scored for the start (empty without ``config.switch_starts``).

    Raises:
        ValueError: unknown stabilizer, negative weights, an empty batch, sizes that
            do not fit the robot, or ``t_switch`` outside ``t_bounds``.
    """

    def __init__(self, robot: jf.Robot, maneuver: jf.Maneuver, config: TuneConfig = TuneConfig(),
                 *, weights: LossWeights | None = None,
                 optimizer: optax.GradientTransformation | None = None, init=None,
                 t_from: float | None = None, limit_weight: float = DEFAULT_LIMIT_WEIGHT,
                 limits: bool | str = True, limit_margin: float = 0.0, tip: bool = False,
                 line_search: bool | None = None):
        if not isinstance(robot, jf.Robot):
            raise ValueError(f"robot = {robot!r}; expected a jaxflex.Robot")
        if not isinstance(maneuver, jf.Maneuver):
            raise ValueError(f"maneuver = {maneuver!r}; expected a jaxflex.Maneuver")
        if not isinstance(config, TuneConfig):
            raise ValueError(f"config = {config!r}; expected a tuning.TuneConfig")
        maneuver.check(robot)
        if weights is not None and not isinstance(weights, LossWeights):
            raise ValueError(f"weights = {weights!r}; expected a tuning.LossWeights or None")
        if weights is not None:
            weights.check(robot)
            if np.ndim(weights.u_limit) == 2 and np.shape(weights.u_limit)[0] != config.batch_size:
                raise ValueError(
                    f"weights.u_limit has shape {np.shape(weights.u_limit)}; expected one row "
                    f"per sample of the batch, ({config.batch_size}, {robot.m})"
                )
        t_from = float(maneuver.tau) if t_from is None else t_from
        if not (np.isfinite(t_from) and 0 <= t_from < config.options.t_final):
            raise ValueError(
                f"t_from = {t_from!r} s; expected 0 <= t_from < t_final = "
                f"{config.options.t_final} s"
            )
        if not (np.isfinite(limit_weight) and limit_weight >= 0):
            raise ValueError(f"limit_weight = {limit_weight!r}; expected a finite weight >= 0")
        if optimizer is None:
            if config.optimizer_name == "lbfgs":
                optimizer = optax.lbfgs()
            elif config.optimizer_name == "adam":
                optimizer = default_optimizer(
                    config.learning_rate, config.switch_lr_scale, schedule=config.lr_schedule,
                    steps=config.schedule_steps, lr_floor=config.lr_floor)
            else:
                raise ValueError(
                    f"config.optimizer_name = {config.optimizer_name!r} with no optimizer "
                    f"given; expected one of {OPTIMIZERS}, or pass optimizer="
                )
        if not isinstance(optimizer, optax.GradientTransformation):
            raise ValueError(f"optimizer = {optimizer!r}; expected an optax.GradientTransformation")
        if init is None:
            init = jf.paper_controller(robot, config.stabilizer, config.t_switch)
        if isinstance(init, jf.PaperController):
            init = TunableParams.from_controller(init, config.bounds)
        if not isinstance(init, TunableParams):
            raise ValueError(f"init = {init!r}; expected TunableParams, a PaperController or None")
        if init.stabilizer != config.stabilizer:
            raise ValueError(
                f"init is for stabilizer {init.stabilizer!r}; config.stabilizer = "
                f"{config.stabilizer!r}"
            )
        init.check(robot)
        self.robot, self.maneuver, self.config = robot, maneuver, config
        self.optimizer, self.init_params = optimizer, init
        self.options = config.options
        self.line_search = (config.optimizer_name == "lbfgs") if line_search is None else bool(
            line_search)
        if self.line_search and config.backtrack:
            raise ValueError(
                f"config.backtrack = {config.backtrack} with a line-search optimizer; "
                "expected 0: the line search chooses its own steps"
            )
        #: Parameter groups cut from the gradient: ``lambda_e`` when no sample starts
        #: off its reference (its gradient is then exactly zero).
        self.frozen = () if (has_initial_errors(robot, maneuver, config.scatter,
                                                config.batch_size)
                             and not config.hold_lambda_e) else ("lambda_e",)
        self.untuned = None  # the untuned design's peaks and terms (default objective)
        if weights is None:
            weights = self.default_weights(t_from=t_from, limit_weight=limit_weight,
                                           limits=limits, limit_margin=limit_margin, tip=tip)
        if config.backtrack and float(weights.limit_softness) > 0:
            raise ValueError(
                f"config.backtrack = {config.backtrack} with weights.limit_softness = "
                f"{float(weights.limit_softness)!r}; expected the hinge (softness 0): under "
                "a soft penalty every iterate counts as feasible, so none is halved"
            )
        if config.steering_margin and (float(weights.limit_margin) > 0
                                       or float(weights.limit_softness) > 0):
            raise ValueError(
                f"config.steering_margin = {config.steering_margin} with weights.limit_margin "
                f"= {float(weights.limit_margin)!r} and limit_softness = "
                f"{float(weights.limit_softness)!r}; expected both 0: the steering margin "
                "backs off the objective's own hinge at its limits (use one margin)"
            )
        self.weights = weights
        self.start_params, self.start_scan = self._choose_start()
        self.reset()

    # ------------------------------------------------------------ objective
    def evaluation_batch(self) -> jf.Sample:
        """The batch on which :meth:`evaluate` scores parameters and the default
        objective is normalized: step 0's batch (sample 0 nominal)."""
        return self.batch(0)

    @property
    def deterministic(self) -> bool:
        """Whether every step scores the same batch (a batch of 1, or no resampling)."""
        return self.config.batch_size == 1 or not self.config.resample

    def batch(self, step: int) -> jf.Sample:
        """The batch of step ``step`` (0-based; see the module docstring)."""
        if not self.config.resample:
            step = 0
        b = self.config.batch_size
        return draw_batch(self.robot, self.maneuver, b, seed=self.config.seed,
                          first_index=step * (b - 1), scatter=self.config.scatter)

    def default_weights(self, *, t_from: float, limit_weight: float = DEFAULT_LIMIT_WEIGHT,
                        limits: bool | str = True, limit_margin: float = 0.0,
                        tip: bool = False) -> LossWeights:
        """The default objective (:func:`tuning.normalized_weights`) of this problem.

        It simulates the untuned design (``init``) on every sample of
        :meth:`evaluation_batch`: its peak inputs (:func:`tuning.peak_inputs`) give the
        limits (per sample on a fixed batch, else, or with ``limits="pooled"``, the
        largest over the samples: module docstring), and its terms over
        ``[t_from, t_final]`` the normalization. The untuned design's loss on that
        batch is then the number of scored terms (its limit term is 0 without a
        margin). Stored in ``self.untuned``.
        With ``limits=False`` there is no limit (and no peak to measure).
        """
        if limits not in (True, False, "pooled"):
            raise ValueError(f"limits = {limits!r}; expected True (per sample), \"pooled\" "
                             "or False (none)")
        batch = self.evaluation_batch()
        opts = self.options
        peaks = [np.full(self.robot.m, np.inf)]
        for i in range(self.config.batch_size if limits else 0):
            sample = jax.tree.map(lambda x, i=i: x[i], batch)
            controller = self.init_params.to_controller(sample.robot)
            p, _ = peak_inputs(sample.robot, sample.maneuver, controller, opts.t_final,
                               rtol=opts.rtol, atol=opts.atol, max_steps=opts.max_steps)
            peaks.append(p)
        peaks = np.stack(peaks[1:] or peaks)
        per_sample = self.deterministic and self.config.batch_size > 1 and limits is True
        u_limit = peaks if per_sample else np.max(peaks, axis=0)
        if limits and not np.all(np.isfinite(u_limit)):
            raise ValueError("the untuned design fails to simulate on the evaluation batch; "
                             "its peaks cannot set the limits")
        unit = LossWeights(u_limit=u_limit, t_from=t_from).replace(
            tracking=1.0, elastic=1.0, effort=1.0, limit=1.0, terminal=1.0, tip=1.0)
        # The cost does not choose the solver's steps (jaxflex.simulate), so the weights
        # do not move the steps: normalized, each untuned term is 1 to round-off.
        terms = self._terms(unit, batch)
        floors = resolution_floors(self.options, 2 * self.robot.n)
        weights = normalized_weights(terms, u_limit=u_limit, t_from=t_from,
                                     limit_weight=limit_weight, limit_margin=limit_margin,
                                     tip=tip, floors=floors)
        self.untuned = {"peak_u": u_limit.tolist(), "terms": terms, "t_from": float(t_from),
                        "floors": floors}
        return weights

    def _terms(self, weights: LossWeights, batch: jf.Sample) -> dict:
        """The weighted terms of the untuned design under ``weights`` on ``batch``."""
        (_, _), (_, g_w) = batch_value_and_grad((self.init_params, weights), batch,
                                                self.options)
        return {k: float(v) for k, v in terms_from_weight_gradient(weights, g_w).items()}

    def _feasible(self, terms: dict) -> bool:
        """Whether the terms of a value-and-gradient come from runs within the limits:
        the check over the limits themselves (:func:`tuning.limit_excess`) at most
        :data:`tuning.FEASIBILITY_TOLERANCE`. A soft (softplus) penalty is never
        exactly 0: under it the penalty alone holds the limits, and every point counts."""
        return bool(float(terms["limit_excess"]) <= FEASIBILITY_TOLERANCE
                    or float(self.weights.limit_softness) > 0)

    def _choose_start(self) -> tuple[TunableParams, list[dict]]:
        """The start of the run: the initial gains at the feasible switching time of
        lowest loss among ``t_switch`` and ``config.switch_starts`` (the config's
        docstring), and the score of each candidate."""
        if not self.config.switch_starts:
            return self.init_params, []
        batch = self.evaluation_batch()
        scan, best = [], (self.init_params, np.inf)
        candidates = [self.init_params] + [self.init_params.with_t_switch(t)
                                           for t in self.config.switch_starts]
        for params in candidates:
            t_s = float(params.t_switch())
            loss, terms, _, aux = self.value_and_grad(params, batch)
            loss = float(loss)
            failed = int(np.sum(np.asarray(aux["status"]) != 0))
            ok = bool(self._feasible(terms) and failed == 0 and np.isfinite(loss))
            scan.append({"t_s": t_s, "loss": loss, "feasible": ok})
            if ok and loss < best[1]:
                best = (params, loss)
        if not np.isfinite(best[1]):
            return self.init_params, scan  # no candidate is feasible: the initial design
        return best[0], scan

    # ------------------------------------------------------------ state
    def reset(self) -> None:
        """Back to the start (:attr:`start_params`), a fresh optimizer state and step 0."""
        self.params = self.start_params
        with _optax_promotion():
            self.opt_state = self.optimizer.init(eqx.filter(self.params, eqx.is_inexact_array))
        self.step_count = 0
        self.n_skipped = 0
        self.history: list[dict] = []
        self.best = (self.start_params, 0, np.inf)  # (params, step, loss) of the selection
        #: The last feasible iterate (None before the first) and the halvings of its
        #: update done so far (``TuneConfig.backtrack``).
        self.anchor: TunableParams | None = None
        self.halvings = 0

    def fingerprint(self) -> str:
        """SHA-256 of the configuration: robot, maneuver, config, weights, start, optimizer."""
        opt_struct = jax.tree.structure(self.opt_state)
        data = {
            "robot": _leaves_json(self.robot) + [self.robot.n_modes, list(self.robot.actuator_link),
                                                  list(self.robot.actuator_kind)],
            "maneuver": _leaves_json(self.maneuver),
            "config": self.config.as_dict(),
            "weights": self.weights.as_dict(),
            "init": _leaves_json(self.init_params),
            "start": _leaves_json(self.start_params),
            "frozen": list(self.frozen),
            "optimizer": [str(opt_struct),
                          [list(np.shape(x)) for x in jax.tree.leaves(self.opt_state)]],
        }
        text = json.dumps(data, sort_keys=True, default=str)
        return hashlib.sha256(text.encode()).hexdigest()

    def controller(self, params: TunableParams | None = None) -> jf.PaperController:
        """The controller of ``params`` (default: the current ones) for the nominal robot."""
        return (self.params if params is None else params).to_controller(self.robot)

    # ------------------------------------------------------------ evaluation
    @property
    def steering_weights(self) -> LossWeights:
        """The weights whose gradient the optimizer steps on: the objective's, with the
        limit penalty backed off by ``config.steering_margin`` (the config's docstring)."""
        margin = self.config.steering_margin
        return self.weights.replace(limit_margin=margin) if margin else self.weights

    def value_and_grad(self, params: TunableParams, batch: jf.Sample):
        """``(loss, terms, grad_params, aux)`` of the batch (one compiled gradient).

        The gradient is the steering loss's (:attr:`steering_weights`); the loss and
        its terms are the objective's. Under a steering margin the two differ only in
        the limit penalty: the objective's, at the limits themselves with the hinge,
        is ``weights.limit`` times the check integral, which the same gradient gives
        (:func:`tuning.limit_excess`). The loss is then the sum of the objective's
        terms: subtracting the steered penalty from the steered loss would leave its
        round-off, large where the penalty is (the untuned design's kick above the
        backed-off limits). ``terms["steering_limit"]`` is the penalty stepped on, and
        ``aux["losses"]`` are the per-sample steering losses."""
        steering = self.steering_weights
        (loss, aux), (g_params, g_weights) = batch_value_and_grad(
            (params, steering), batch, self.options
        )
        g_params = _zero_frozen(g_params, self.frozen)
        terms = terms_from_weight_gradient(steering, g_weights)
        terms["limit_excess"] = limit_excess(g_weights)
        terms["steering_limit"] = terms["limit"]
        if steering is not self.weights:
            terms["limit"] = self.weights.limit * terms["limit_excess"]
            loss = sum(terms[name] for name in TERMS)
        return loss, terms, g_params, aux

    def evaluate(self, params: TunableParams | None = None) -> dict:
        """Loss and weighted terms of ``params`` on :meth:`evaluation_batch` (floats)."""
        params = self.params if params is None else params
        loss, terms, _, aux = self.value_and_grad(params, self.evaluation_batch())
        out = {"loss": float(loss), **{k: float(v) for k, v in terms.items()}}
        out["peak_u"] = np.asarray(aux["peak_u"][0]).tolist()  # nominal sample
        out["n_failed"] = int(np.sum(np.asarray(aux["status"]) != 0))
        return out

    def loss_value(self, params: TunableParams | None = None) -> float:
        """The loss of ``params`` on :meth:`evaluation_batch`, forward simulations only."""
        params = self.params if params is None else params
        loss, _ = batch_value((params, self.weights), self.evaluation_batch(), self.options)
        return float(loss)

    # ------------------------------------------------------------ stepping
    def step(self) -> dict:
        """One optimizer step; returns its history row.

        The row's losses and terms are those of the parameters before the update: the
        batch mean of the objective (``loss``, the terms) and the nominal sample's loss
        (``loss_nominal``; in a batch of several under a steering margin, its steering
        loss); ``limit_excess`` is the check integral over the limits themselves
        (:func:`tuning.limit_excess`) and ``feasible`` whether it is at most
        :data:`tuning.FEASIBILITY_TOLERANCE` (every iterate is feasible under a soft
        penalty); ``steering_limit`` is the penalty the optimizer steps on (the
        ``limit`` term without a steering margin); ``t_switch`` is after the update.
        With a line-search optimizer the terms are not computed (NaN).
        """
        t0 = time.perf_counter()
        batch = self.batch(self.step_count)
        before = self.params
        if self.line_search:
            params, opt_state, loss, grads = _line_search_step(
                self.optimizer, self.params, self.opt_state, batch, self.steering_weights,
                self.options, self.frozen)
            losses = None
            terms = {k: np.nan for k in (*TERMS, "limit_excess", "steering_limit")}
            n_failed = 0
            feasible = False
        else:
            loss, terms, grads, aux = self.value_and_grad(self.params, batch)
            losses = np.asarray(aux["losses"])
            n_failed = int(np.sum(np.asarray(aux["status"]) != 0))
            feasible = self._feasible(terms)
        gnorm = float(np.sqrt(sum(np.sum(np.asarray(g) ** 2) for g in jax.tree.leaves(grads))))
        loss_f = float(loss)
        finite = np.isfinite(loss_f) and np.isfinite(gnorm)
        backtrack = False
        if finite:
            if self.line_search:
                self.params, self.opt_state = params, opt_state
            elif feasible or self.anchor is None or self.halvings >= self.config.backtrack:
                if feasible:
                    self.anchor, self.halvings = self.params, 0
                elif self.anchor is not None:
                    self.halvings = 0  # out of halvings: the penalty's gradient leads
                self.params, self.opt_state = _apply_update(
                    self.optimizer, grads, self.opt_state, self.params
                )
            else:
                backtrack = True
                self.halvings += 1
                self.params = _midpoint(self.anchor, self.params)
        else:
            self.n_skipped += 1
            logger.warning(
                "tuning step %d: non-finite %s (%d of %d samples failed); update skipped "
                "(%d skipped so far)", self.step_count + 1,
                "loss" if not np.isfinite(loss_f) else "gradient", n_failed,
                self.config.batch_size, self.n_skipped,
            )
        self._select(before, loss_f, feasible and finite)
        self.step_count += 1
        row = {"step": self.step_count, "loss": loss_f,
               "loss_nominal": loss_f if losses is None or losses.size == 1
               else float(losses[0]),
               **{k: float(v) for k, v in terms.items()}, "feasible": int(feasible),
               "grad_norm": gnorm, "t_switch": float(self.params.t_switch()),
               "n_failed": n_failed, "skipped": int(not finite), "backtrack": int(backtrack),
               "time_s": time.perf_counter() - t0}
        self.history.append(row)
        return row

    def _select(self, params, loss: float, feasible: bool) -> None:
        """Keep the selected iterate (module docstring) up to date."""
        if not feasible:
            return
        if not self.deterministic or loss < self.best[2]:
            self.best = (params, self.step_count, loss)

    def selected(self) -> tuple[TunableParams, int]:
        """The selected iterate and its step (0 = the start; see the module docstring).

        With a line-search optimizer, which reports no breakdown, it is the last one.
        """
        if self.line_search:
            return self.params, self.step_count
        return self.best[0], self.best[1]

    def save(self, directory) -> None:
        """Write a checkpoint of the current state into ``directory``."""
        save_checkpoint(
            directory, fingerprint=self.fingerprint(), step=self.step_count,
            params=(self.params, self.best[0],
                    self.init_params if self.anchor is None else self.anchor),
            opt_state=self.opt_state,
            key=np.asarray([self.best[1], self.config.seed, self.halvings,
                            self.anchor is not None], dtype=np.int64),
            n_skipped=self.n_skipped,
            history=self.history + [{"selected_loss": self.best[2]}],
            config=self.config.as_dict(),
        )

    def restore(self, directory) -> None:
        """Load the checkpoint in ``directory`` (same configuration only).

        Raises:
            tuning.CheckpointError: none there, damaged, or another configuration's.
        """
        ck = load_checkpoint(directory, fingerprint=self.fingerprint(),
                             params_template=(self.init_params,) * 3,
                             opt_template=self.opt_state)
        self.params, best, anchor = ck["params"]
        key = np.asarray(ck["key"])
        self.halvings = int(key[2])
        self.anchor = anchor if key[3] else None
        self.opt_state = ck["opt_state"]
        self.step_count, self.n_skipped = ck["step"], ck["n_skipped"]
        history = list(ck["history"])
        best_loss = float(history.pop()["selected_loss"])
        self.best = (best, int(key[0]), best_loss)
        self.history = history

    def run(self, steps: int, *, checkpoint_dir=None, resume: bool = False,
            progress: bool = False, callback: Callable[[dict], None] | None = None
            ) -> TuneResult:
        """Step until ``steps`` steps are done in all (counting those before a resume).

        Args:
            steps: the total number of steps.
            checkpoint_dir: where checkpoints go (every ``config.checkpoint_every`` steps
                and at the end); ``None``: no checkpoints.
            resume: first load the checkpoint in ``checkpoint_dir``.
            progress: show a tqdm bar with the loss, the rate and the ETA.
            callback: called with each history row.

        Raises:
            ValueError: ``steps`` < 0, or ``resume`` without ``checkpoint_dir``.
            tuning.CheckpointError: a missing or foreign checkpoint on resume.
        """
        if not isinstance(steps, (int, np.integer)) or steps < 0:
            raise ValueError(f"steps = {steps!r}; expected an integer >= 0")
        if resume:
            if checkpoint_dir is None:
                raise ValueError("resume=True needs checkpoint_dir")
            self.restore(checkpoint_dir)
        bar = None
        if progress:
            from tqdm.auto import tqdm

            bar = tqdm(total=steps, initial=min(self.step_count, steps), desc="tuning",
                       unit="step", dynamic_ncols=True)
        try:
            while self.step_count < steps:
                row = self.step()
                if bar is not None:
                    bar.set_postfix(loss=f"{row['loss']:.5g}", gnorm=f"{row['grad_norm']:.2g}",
                                    skipped=self.n_skipped, refresh=False)
                    bar.update(1)
                if callback is not None:
                    callback(row)
                if checkpoint_dir is not None and (
                    self.step_count % self.config.checkpoint_every == 0
                ):
                    self.save(checkpoint_dir)
        finally:
            if bar is not None:
                bar.close()
        if checkpoint_dir is not None:
            self.save(checkpoint_dir)
        params, selected_step = self.selected()
        return TuneResult(params=params, controller=self.controller(params),
                          history=list(self.history), n_skipped=self.n_skipped,
                          step=self.step_count, selected_step=selected_step,
                          final_params=self.params)


def tune(robot: jf.Robot, maneuver: jf.Maneuver, steps: int, config: TuneConfig = TuneConfig(),
         **kwargs) -> TuneResult:
    """Tune and return the result: ``Tuner(robot, maneuver, config, **kwargs).run(steps)``.

    ``kwargs`` go to :class:`Tuner` (``weights``, ``optimizer``, ``init``, ``t_from``,
    ``limit_weight``) and to :meth:`Tuner.run` (``checkpoint_dir``, ``resume``,
    ``progress``, ``callback``).
    """
    run_keys = ("checkpoint_dir", "resume", "progress", "callback")
    run_kwargs = {k: kwargs.pop(k) for k in run_keys if k in kwargs}
    return Tuner(robot, maneuver, config, **kwargs).run(steps, **run_kwargs)
