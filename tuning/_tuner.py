"""Gradient-based tuning of the paper controller's gains with optax.

Each step samples a batch of maneuvers (sample 0 is always the nominal robot and
maneuver; samples 1..B-1 perturb the masses and EI, the start of the maneuver and
the initial deflections and velocities), evaluates the mean closed-loop loss of the
batch and its gradient with one ``jax.vmap`` of the single-sample loss, and applies
one optax update. An update whose loss or gradient is not finite (a sample whose
simulation failed, a NaN) is skipped: the parameters and optimizer state stay as
they were, the count goes up and a log line says so.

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
from jaxtyping import Array, Float

import jaxflex as jf

from ._checkpoint import load_checkpoint, save_checkpoint
from ._loss import TERMS, LossWeights, SimOptions, closed_loop_loss, terms_from_weight_gradient
from ._params import TunableParams, check_stabilizer

__all__ = [
    "Batch",
    "TuneConfig",
    "TuneResult",
    "Tuner",
    "Uncertainty",
    "batch_loss",
    "batch_value",
    "batch_value_and_grad",
    "default_optimizer",
    "perturb",
    "sample_batch",
    "scale_by_group",
    "tune",
]

logger = logging.getLogger("tuning")

#: Columns of the history (history.csv), in order.
HISTORY_COLUMNS = ("step", "loss", "loss_nominal", *TERMS, "grad_norm", "t_switch", "n_failed",
                   "skipped", "time_s")


@dataclasses.dataclass(frozen=True)
class Uncertainty:
    """How the perturbed samples (1..B-1) of a batch are drawn.

    Attributes:
        mass: relative half-range of the masses: platform mass (its inertia scales with
            it), each link mass and the payload are multiplied by independent factors
            uniform in ``[1 - mass, 1 + mass]``. Default 0.2 (±20%).
        EI: relative half-range of each link's bending stiffness. Default 0.2.
        y0: standard deviation of an offset added to the maneuver's initial outputs
            (m, rad): the maneuver starts elsewhere and the reference with it.
            Default 0.
        q0: standard deviation of the initial modal coordinates, m. Default 2e-3
            (tip deflections of about 4 mm).
        zd0: standard deviation of the initial velocities of the rigid coordinates
            (m/s, rad/s). Default 1e-2.
    """

    mass: float = 0.2
    EI: float = 0.2
    y0: float = 0.0
    q0: float = 2e-3
    zd0: float = 1e-2

    def __post_init__(self):
        for name in ("mass", "EI"):
            v = getattr(self, name)
            if not (np.isfinite(v) and 0 <= v < 1):
                raise ValueError(f"Uncertainty.{name} = {v!r}; expected 0 <= {name} < 1")
        for name in ("y0", "q0", "zd0"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"Uncertainty.{name} = {v!r}; expected a standard deviation >= 0")


class Batch(eqx.Module):
    """Perturbations of a batch of B samples (leading axis B; sample 0 is nominal).

    Attributes:
        platform_mass, link_mass, payload_mass, EI: multiplicative factors, (B,),
            (B, N), (B,), (B, N).
        dy0: offsets of the initial outputs, (B, p). q0: initial modal coordinates
            added to the maneuver's, (B, nq). zd0: initial velocities added, (B, n).
    """

    platform_mass: Float[Array, " B"]
    link_mass: Float[Array, "B N"]
    payload_mass: Float[Array, " B"]
    EI: Float[Array, "B N"]
    dy0: Float[Array, "B p"]
    q0: Float[Array, "B nq"]
    zd0: Float[Array, "B n"]

    @property
    def size(self) -> int:
        return int(np.shape(self.platform_mass)[0])


def sample_batch(key, robot: jf.Robot, uncertainty: Uncertainty, size: int) -> Batch:
    """Draw a :class:`Batch` of ``size`` samples; sample 0 is the nominal one."""
    if not isinstance(size, (int, np.integer)) or size < 1:
        raise ValueError(f"batch size = {size!r}; expected an integer >= 1 (an empty batch "
                         "has no loss)")
    N, p, n, nq = robot.n_links, robot.p, robot.n, robot.nq
    k = jax.random.split(key, 7)
    u = uncertainty

    def factor(kk, shape, half):
        return 1.0 + half * jax.random.uniform(kk, shape, jnp.float64, -1.0, 1.0)

    def normal(kk, shape, std):
        return std * jax.random.normal(kk, shape, jnp.float64)

    nominal = jnp.arange(size) == 0

    def fix(x, value):
        mask = nominal.reshape((size,) + (1,) * (x.ndim - 1))
        return jnp.where(mask, value, x)

    zd0 = normal(k[6], (size, n), u.zd0) * (jnp.arange(n) < p)  # rigid velocities only
    return Batch(
        platform_mass=fix(factor(k[0], (size,), u.mass), 1.0),
        link_mass=fix(factor(k[1], (size, N), u.mass), 1.0),
        payload_mass=fix(factor(k[2], (size,), u.mass), 1.0),
        EI=fix(factor(k[3], (size, N), u.EI), 1.0),
        dy0=fix(normal(k[4], (size, p), u.y0), 0.0),
        q0=fix(normal(k[5], (size, nq), u.q0), 0.0),
        zd0=fix(zd0, 0.0),
    )


def perturb(robot: jf.Robot, maneuver: jf.Maneuver, sample: Batch):
    """The robot and maneuver of one sample (unbatched leaves) of a :class:`Batch`."""
    f = sample.platform_mass
    robot = eqx.tree_at(
        lambda r: (r.platform_mass, r.platform_inertia, r.link_mass, r.payload_mass, r.EI),
        robot,
        (robot.platform_mass * f, robot.platform_inertia * f, robot.link_mass * sample.link_mass,
         robot.payload_mass * sample.payload_mass, robot.EI * sample.EI),
    )
    q0 = sample.q0 if maneuver.q0 is None else maneuver.q0 + sample.q0
    zd0 = sample.zd0 if maneuver.zd0 is None else maneuver.zd0 + sample.zd0
    maneuver = jf.Maneuver(maneuver.y0 + sample.dy0, maneuver.y_target, maneuver.tau, q0, zd0)
    return robot, maneuver


def batch_loss(params_and_weights, batch: Batch, robot: jf.Robot, maneuver: jf.Maneuver,
               options: SimOptions):
    """Mean closed-loop loss over a batch, ``jax.vmap`` of :func:`closed_loop_loss`.

    Args:
        params_and_weights: ``(params, weights)`` (both differentiated by the tuner:
            the weights' gradient is the breakdown of the loss into its terms).

    Returns:
        ``(loss, aux)``; ``aux`` has the per-sample ``losses`` (B,), ``peak_u`` (B, m)
        and ``status`` (B,).
    """
    params, weights = params_and_weights

    def one(sample, prepared=None):
        r, m = perturb(robot, maneuver, sample)
        return closed_loop_loss(params, r, m, weights, params.stabilizer, options, prepared)

    def gains(sample):
        r, m = perturb(robot, maneuver, sample)
        return params.to_controller(r).prepare(r, m)

    if jax.tree.leaves(batch)[0].shape[0] == 1:
        # One sample (the nominal maneuver): no vmap. A vmapped adaptive solve carries
        # a batch axis through every while-loop iteration (masking, selects), which
        # measured about 2.5x the cost of the unbatched solve in the reverse pass.
        losses, terms = jax.tree.map(lambda x: x[None],
                                     one(jax.tree.map(lambda x: x[0], batch)))
    else:
        # The LQR gains one sample at a time, then the vmapped simulations: a vmapped
        # LQR makes batched LAPACK calls, which jaxlib 0.10 can deadlock on a small
        # CPU (jaxflex/_linalg.py). lax.map is differentiated like any scan.
        losses, terms = jax.vmap(one)(batch, jax.lax.map(gains, batch))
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
    :class:`TunableParams` (e.g. ``{"switch_logit": 0.1}``) by fixed factors."""
    for name, factor in scales.items():
        if name not in TunableParams.__dataclass_fields__ or name in ("stabilizer", "t_bounds"):
            raise ValueError(f"scale_by_group: {name!r} is not a parameter field")
        if not (np.isfinite(factor) and factor > 0):
            raise ValueError(f"scale_by_group: factor of {name!r} = {factor!r}; expected > 0")

    def init(params):
        return optax.EmptyState()

    def update(updates, state, params=None):
        names = tuple(k for k in scales if getattr(updates, k) is not None)
        if names:
            updates = eqx.tree_at(lambda u: tuple(getattr(u, k) for k in names), updates,
                                  tuple(getattr(updates, k) * scales[k] for k in names))
        return updates, state

    return optax.GradientTransformation(init, update)


def default_optimizer(learning_rate: float, switch_scale: float = 0.1):
    """Adam, with the steps of the switching time's logit scaled by ``switch_scale``.

    Adam moves every parameter by about ``learning_rate`` per step whatever its
    gradient. For the log-gains that is a relative change of the gain; for the logit
    ``s`` of ``t_s`` it is ``0.25 (t_hi - t_lo) learning_rate`` s, e.g. 0.1 s per step
    at 0.05 and a 9 s range: too coarse for a loss whose inputs jump at ``t_s``.
    """
    return optax.chain(optax.adam(learning_rate),
                       scale_by_group({"switch_logit": switch_scale}))


@eqx.filter_jit
def _apply_update(optimizer, grads, opt_state, params):
    updates, opt_state = optimizer.update(grads, opt_state, params)
    return eqx.apply_updates(params, updates), opt_state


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
            solves its LQR gains one sample at a time (``jax.lax.map``) and
            ``jax.vmap``-s the simulations (no batched LAPACK call, which jaxlib 0.10
            can deadlock on a small CPU: jaxflex/_linalg.py).
        uncertainty: how samples 1..B-1 are perturbed (:class:`Uncertainty`).
        seed: seed of the batch sampling.
        learning_rate: Adam's step size (used when no optimizer is given), in units of
            the log-gains (0.05 = about 5% per step).
        switch_lr_scale: factor on the steps of the switching time's logit in the
            default optimizer (:func:`default_optimizer`). Default 0.1.
        checkpoint_every: write a checkpoint every this many steps (and at the end).
        optimizer_name: a label of the optimizer, part of the fingerprint (give one
            when passing your own optax transformation).
    """

    stabilizer: str = "composite"
    options: SimOptions = SimOptions()
    t_switch: float = 5.0
    t_bounds: tuple[float, float] | None = None
    batch_size: int = 1
    uncertainty: Uncertainty = Uncertainty()
    seed: int = 0
    learning_rate: float = 0.05
    switch_lr_scale: float = 0.1
    checkpoint_every: int = 10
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
        if not (np.isfinite(self.switch_lr_scale) and self.switch_lr_scale > 0):
            raise ValueError(f"switch_lr_scale = {self.switch_lr_scale!r}; expected > 0")
        if not isinstance(self.checkpoint_every, (int, np.integer)) or self.checkpoint_every < 1:
            raise ValueError(
                f"checkpoint_every = {self.checkpoint_every!r}; expected an integer >= 1"
            )
        if not isinstance(self.seed, (int, np.integer)):
            raise ValueError(f"seed = {self.seed!r}; expected an integer")
        if not isinstance(self.uncertainty, Uncertainty):
            raise ValueError(f"uncertainty = {self.uncertainty!r}; expected a tuning.Uncertainty")

    @property
    def bounds(self) -> tuple[float, float]:
        if self.t_bounds is not None:
            return tuple(float(t) for t in self.t_bounds)
        tf = self.options.t_final
        return (0.05 * tf, 0.95 * tf)

    def as_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["t_bounds"] = list(self.bounds)
        return d


@dataclasses.dataclass(frozen=True)
class TuneResult:
    """The outcome of :meth:`Tuner.run`.

    Attributes:
        params: the tuned :class:`TunableParams`.
        controller: the tuned :class:`jaxflex.PaperController` (nominal robot).
        history: one dict per step (columns :data:`HISTORY_COLUMNS`).
        n_skipped: updates skipped for a non-finite loss or gradient.
        step: steps done (including those before a resume).
    """

    params: TunableParams
    controller: jf.PaperController
    history: list
    n_skipped: int
    step: int


def _leaves_json(tree):
    return [np.asarray(x).tolist() for x in jax.tree.leaves(tree)]


class Tuner:
    """Tunes one stabilizer's gains on a robot and maneuver (see the module docstring).

    Args:
        robot: the nominal robot.
        maneuver: the nominal maneuver.
        config: a :class:`TuneConfig`.
        weights: the :class:`LossWeights` (default: the documented defaults).
        optimizer: any ``optax.GradientTransformation``; default
            :func:`default_optimizer` (Adam, ``config.learning_rate``, the switching
            time's steps scaled by ``config.switch_lr_scale``).
        init: the starting gains: a :class:`TunableParams`, a
            :class:`jaxflex.PaperController`, or ``None`` for the paper's gains with
            ``t_switch = config.t_switch``.

    Raises:
        ValueError: unknown stabilizer, non-positive weights, an empty batch, sizes that
            do not fit the robot, or ``t_switch`` outside ``t_bounds``.
    """

    def __init__(self, robot: jf.Robot, maneuver: jf.Maneuver, config: TuneConfig = TuneConfig(),
                 *, weights: LossWeights | None = None,
                 optimizer: optax.GradientTransformation | None = None, init=None):
        if not isinstance(robot, jf.Robot):
            raise ValueError(f"robot = {robot!r}; expected a jaxflex.Robot")
        if not isinstance(maneuver, jf.Maneuver):
            raise ValueError(f"maneuver = {maneuver!r}; expected a jaxflex.Maneuver")
        if not isinstance(config, TuneConfig):
            raise ValueError(f"config = {config!r}; expected a tuning.TuneConfig")
        maneuver.check(robot)
        weights = LossWeights() if weights is None else weights
        if not isinstance(weights, LossWeights):
            raise ValueError(f"weights = {weights!r}; expected a tuning.LossWeights")
        weights.check(robot)
        if optimizer is None:
            optimizer = default_optimizer(config.learning_rate, config.switch_lr_scale)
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
        self.weights, self.optimizer, self.init_params = weights, optimizer, init
        self.options = config.options
        self.reset()

    # ------------------------------------------------------------ state
    def reset(self) -> None:
        """Back to the initial parameters, a fresh optimizer state and step 0."""
        self.params = self.init_params
        self.opt_state = self.optimizer.init(eqx.filter(self.params, eqx.is_inexact_array))
        self.key = jax.random.PRNGKey(self.config.seed)
        self.step_count = 0
        self.n_skipped = 0
        self.history: list[dict] = []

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
            "optimizer": [str(opt_struct),
                          [list(np.shape(x)) for x in jax.tree.leaves(self.opt_state)]],
        }
        text = json.dumps(data, sort_keys=True, default=str)
        return hashlib.sha256(text.encode()).hexdigest()

    def controller(self, params: TunableParams | None = None) -> jf.PaperController:
        """The controller of ``params`` (default: the current ones) for the nominal robot."""
        return (self.params if params is None else params).to_controller(self.robot)

    # ------------------------------------------------------------ evaluation
    def value_and_grad(self, params: TunableParams, batch: Batch):
        """``(loss, terms, grad_params, aux)`` of the batch (one compiled gradient)."""
        (loss, aux), (g_params, g_weights) = batch_value_and_grad(
            (params, self.weights), batch, self.robot, self.maneuver, self.options
        )
        terms = terms_from_weight_gradient(self.weights, g_weights)
        return loss, terms, g_params, aux

    def nominal_batch(self) -> Batch:
        """The batch on which :meth:`evaluate` scores parameters (fixed; sample 0 nominal)."""
        key = jax.random.fold_in(jax.random.PRNGKey(self.config.seed), 2**31 - 1)
        return sample_batch(key, self.robot, self.config.uncertainty, self.config.batch_size)

    def evaluate(self, params: TunableParams | None = None) -> dict:
        """Loss and weighted terms of ``params`` on :meth:`nominal_batch` (floats)."""
        params = self.params if params is None else params
        loss, terms, _, aux = self.value_and_grad(params, self.nominal_batch())
        out = {"loss": float(loss), **{k: float(v) for k, v in terms.items()}}
        out["peak_u"] = np.asarray(aux["peak_u"][0]).tolist()  # nominal sample
        out["n_failed"] = int(np.sum(np.asarray(aux["status"]) != 0))
        return out

    def loss_value(self, params: TunableParams | None = None) -> float:
        """The loss of ``params`` on :meth:`nominal_batch`, forward simulations only."""
        params = self.params if params is None else params
        loss, _ = batch_value((params, self.weights), self.nominal_batch(), self.robot,
                              self.maneuver, self.options)
        return float(loss)

    # ------------------------------------------------------------ stepping
    def step(self) -> dict:
        """One optimizer step; returns its history row.

        The row's losses and terms are those of the parameters before the update: the
        batch mean (``loss``, the terms) and the nominal sample's (``loss_nominal``);
        ``t_switch`` is after the update.
        """
        t0 = time.perf_counter()
        self.key, sub = jax.random.split(self.key)
        batch = sample_batch(sub, self.robot, self.config.uncertainty, self.config.batch_size)
        loss, terms, grads, aux = self.value_and_grad(self.params, batch)
        gnorm = float(np.sqrt(sum(np.sum(np.asarray(g) ** 2) for g in jax.tree.leaves(grads))))
        loss_f = float(loss)
        n_failed = int(np.sum(np.asarray(aux["status"]) != 0))
        finite = np.isfinite(loss_f) and np.isfinite(gnorm)
        if finite:
            self.params, self.opt_state = _apply_update(
                self.optimizer, grads, self.opt_state, self.params
            )
        else:
            self.n_skipped += 1
            logger.warning(
                "tuning step %d: non-finite %s (%d of %d samples failed); update skipped "
                "(%d skipped so far)", self.step_count + 1,
                "loss" if not np.isfinite(loss_f) else "gradient", n_failed,
                self.config.batch_size, self.n_skipped,
            )
        self.step_count += 1
        row = {"step": self.step_count, "loss": loss_f,
               "loss_nominal": float(np.asarray(aux["losses"])[0]),
               **{k: float(v) for k, v in terms.items()},
               "grad_norm": gnorm, "t_switch": float(self.params.t_switch()),
               "n_failed": n_failed, "skipped": int(not finite),
               "time_s": time.perf_counter() - t0}
        self.history.append(row)
        return row

    def save(self, directory) -> None:
        """Write a checkpoint of the current state into ``directory``."""
        save_checkpoint(
            directory, fingerprint=self.fingerprint(), step=self.step_count,
            params=self.params, opt_state=self.opt_state, key=self.key,
            n_skipped=self.n_skipped, history=self.history, config=self.config.as_dict(),
        )

    def restore(self, directory) -> None:
        """Load the checkpoint in ``directory`` (same configuration only).

        Raises:
            tuning.CheckpointError: none there, damaged, or another configuration's.
        """
        ck = load_checkpoint(directory, fingerprint=self.fingerprint(),
                             params_template=self.init_params, opt_template=self.opt_state)
        self.params, self.opt_state, self.key = ck["params"], ck["opt_state"], ck["key"]
        self.step_count, self.n_skipped = ck["step"], ck["n_skipped"]
        self.history = list(ck["history"])

    def run(self, steps: int, *, checkpoint_dir=None, resume: bool = False,
            progress: bool = False, callback: Callable[[dict], None] | None = None
            ) -> TuneResult:
        """Step until ``steps`` steps are done in all (counting those before a resume).

        Args:
            steps: the total number of steps.
            checkpoint_dir: where checkpoints go (every ``config.checkpoint_every`` steps
                and at the end); ``None``: no checkpoints.
            resume: first load the checkpoint in ``checkpoint_dir``.
            progress: show a tqdm bar with the loss.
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
        return TuneResult(params=self.params, controller=self.controller(),
                          history=list(self.history), n_skipped=self.n_skipped,
                          step=self.step_count)


def tune(robot: jf.Robot, maneuver: jf.Maneuver, steps: int, config: TuneConfig = TuneConfig(),
         **kwargs) -> TuneResult:
    """Tune and return the result: ``Tuner(robot, maneuver, config, **kwargs).run(steps)``.

    ``kwargs`` go to :class:`Tuner` (``weights``, ``optimizer``, ``init``) and to
    :meth:`Tuner.run` (``checkpoint_dir``, ``resume``, ``progress``, ``callback``).
    """
    run_keys = ("checkpoint_dir", "resume", "progress", "callback")
    run_kwargs = {k: kwargs.pop(k) for k in run_keys if k in kwargs}
    return Tuner(robot, maneuver, config, **kwargs).run(steps, **run_kwargs)
