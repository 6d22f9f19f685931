"""Held-out evaluation: designs compared on Monte Carlo maneuvers the tuner never saw.

A tuned design is only worth its loss on the batches it was tuned on if it also does
better on new maneuvers. :func:`holdout` draws ``n`` samples from the same
perturbation model and keys as :func:`jaxflex.monte_carlo` (sample ``i`` of seed
``seed``), with a seed the tuner did not use, and simulates every design on the SAME
samples. Per sample it records the loss (the tuner's objective), the status, the
settling time (outputs and tips, and the tips alone), the peak tip deflection and the
peak inputs; per design the median and
the 95th percentile of each.

Each chunk of samples is one compiled program (:func:`jaxflex.gains_then_vmap`, as
the tuner's batches); every
design and every chunk reuses it, since the gains and samples are traced arguments.
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import jaxflex as jf

from ._loss import LossWeights, SimOptions, simulate_with_loss
from ._params import TunableParams

#: Equally spaced save points of the held-out simulations over the horizon: 5 ms apart
#: over 20 s, for the settling times and the peaks away from the switch.
HOLDOUT_N_SAVE = 4001
#: The stabilizer's kick after the switch rings at the closed loop's fastest modes (near
#: 190 Hz on the paper robot: a 5 ms period) and peaks within tens of ms of the switch.
#: On the 5 ms grid alone its peak reads far below the true one (the 95th percentile of
#: the paper design's input 6 over 256 maneuvers: 14.5 N m against 23.0), and a design
#: that shifts the ringing by a ms reads as a higher or lower peak than it is. The
#: held-out grid therefore adds ``HOLDOUT_KICK_POINTS`` points 0.05 ms apart after each
#: design's switch (``HOLDOUT_KICK_WINDOW`` s), where a 190 Hz peak reads within 4e-4
#: of its value.
HOLDOUT_KICK_WINDOW = 0.2
HOLDOUT_KICK_POINTS = 4000

#: Statistics reported per quantity.
PERCENTILES = (50, 95)


def check_seed(seed) -> None:
    """Raise ``ValueError`` unless ``seed`` is a Monte Carlo seed (``jax.random.key``
    takes ``0 <= seed < 2**32``)."""
    if not isinstance(seed, (int, np.integer)) or isinstance(seed, bool) or not (
        0 <= seed < 2**32
    ):
        raise ValueError(f"seed = {seed!r}; expected an integer in [0, 2**32)")


def draw_samples(robot: jf.Robot, maneuver: jf.Maneuver, indices, *, seed: int,
                 scatter: jf.Scatter | None = None) -> jf.Sample:
    """The Monte Carlo samples of ``indices`` (those of ``jaxflex.monte_carlo`` with the
    same seed and scatter), stacked along a leading axis."""
    check_seed(seed)
    scatter = jf.Scatter() if scatter is None else scatter

    def one(index):
        return scatter.sample(jax.random.fold_in(jax.random.key(seed), index), robot, maneuver)

    return jax.vmap(one)(jnp.asarray(indices))


def save_times(t_final: float, switch_times) -> np.ndarray:
    """The held-out save grid: :data:`HOLDOUT_N_SAVE` points over ``[0, t_final]`` and
    :data:`HOLDOUT_KICK_POINTS` in the :data:`HOLDOUT_KICK_WINDOW` after each switch
    time (s) of ``switch_times``, sorted."""
    grids = [np.linspace(0.0, t_final, HOLDOUT_N_SAVE)]
    h = HOLDOUT_KICK_WINDOW / HOLDOUT_KICK_POINTS
    for t_s in sorted({float(t) for t in switch_times}):
        # Half a spacing off the switch and off the 5 ms grid; a window that runs past
        # t_final repeats t_final (save times need only be non-decreasing).
        grids.append(np.clip(t_s + h * (np.arange(HOLDOUT_KICK_POINTS) + 0.5), 0.0, t_final))
    return np.sort(np.concatenate(grids))


@eqx.filter_jit
def _chunk(params: TunableParams, weights: LossWeights, samples: jf.Sample,
           options: SimOptions, ts: tuple):
    def gains(sample):
        return params.to_controller(sample.robot).prepare(sample.robot, sample.maneuver)

    def one(sample, prepared):
        controller = jf.Prepared(params.to_controller(sample.robot), prepared)
        traj, loss, _ = simulate_with_loss(controller, sample.robot, sample.maneuver, weights,
                                           options, ts=np.asarray(ts))
        metrics = jf.trajectory_metrics(sample.robot, sample.maneuver, traj)
        return {"loss": loss, "status": traj.status,
                "settling_time": metrics.settling_time,
                "tip_settling_time": metrics.tip_settling_time,
                "peak_tip": jnp.max(metrics.peak_tip_deflection),
                "peak_u": metrics.peak_input}

    return jf.gains_then_vmap(gains, one, samples)


@dataclasses.dataclass(frozen=True)
class HoldoutResult:
    """Per-sample results of :func:`holdout` for each design, and their statistics.

    Attributes:
        per_sample: ``{design: {quantity: (n,) or (n, m) array}}`` with ``loss``,
            ``status``, ``settling_time`` (s, ``inf`` if never settled),
            ``tip_settling_time`` (the tips alone, s), ``peak_tip`` (m, largest over
            the links) and ``peak_u`` (N, N m, per input).
        summary: JSON-ready ``{design: {quantity: {"p50", "p95", ...}}}`` plus the
            sample count, seed and failures.
    """

    per_sample: dict
    summary: dict


def _stat(values: np.ndarray) -> dict:
    """Percentiles as order statistics (``inverted_cdf``: a sample's own value, so a
    settling time of ``inf``, never settled, stays ``inf`` instead of turning NaN in an
    interpolation), and the fraction of finite values."""
    out = {}
    for q in PERCENTILES:
        p = np.percentile(values, q, axis=0, method="inverted_cdf")
        out[f"p{q}"] = float(p) if values.ndim == 1 else [float(x) for x in p]
    out["finite_fraction"] = float(np.mean(np.isfinite(values)))
    return out


def holdout(robot: jf.Robot, maneuver: jf.Maneuver, designs: dict, weights: LossWeights,
            options: SimOptions, *, n: int = 256, seed: int = 1,
            scatter: jf.Scatter | None = None, chunk: int = 32,
            max_steps: int | None = None, progress: bool = True) -> HoldoutResult:
    """Simulate every design on the same ``n`` held-out samples and compare them.

    Args:
        robot, maneuver: the nominal problem.
        designs: ``{name: TunableParams}``, e.g. ``{"untuned": ..., "tuned": ...}``.
        weights: the objective the loss column reports (the tuner's).
        options: how each simulation runs; its save grid is replaced by
            :func:`save_times` of every design's switch (a fine grid for the settling
            times and the peaks, the same for every design).
        n: number of held-out samples.
        seed: their Monte Carlo seed (use one the tuner did not draw from).
        scatter: the perturbation model (default ``jaxflex.Scatter()``).
        chunk: samples per compiled batch.
        max_steps: step limit of each sample and phase; default ``1000 * t_final``
            steps, at least 2,000 (the step budget of :func:`jaxflex.monte_carlo`'s
            chunks). Under ``vmap`` a chunk runs as many steps as its slowest sample, so
            one sample that grinds on would hold the whole chunk; a sample that hits
            the limit is reported (``MAX_STEPS``) and left out of the comparison.
        progress: show a tqdm bar (samples/s and ETA).

    Returns:
        A :class:`HoldoutResult`. Statistics are over the samples whose simulation
        succeeded under EVERY design (so each design is judged on the same maneuvers);
        the failures are listed with their reasons.

    Raises:
        ValueError: ``n`` or ``chunk`` < 1, a bad seed, an empty ``designs``, or designs
            of different stabilizers' shapes.
    """
    for name, value in (("n", n), ("chunk", chunk)):
        if not isinstance(value, (int, np.integer)) or value < 1:
            raise ValueError(f"{name} = {value!r}; expected an integer >= 1")
    check_seed(seed)
    if not designs:
        raise ValueError("designs is empty; expected {name: TunableParams}")
    for name, params in designs.items():
        if not isinstance(params, TunableParams):
            raise ValueError(f"designs[{name!r}] = {params!r}; expected tuning.TunableParams")
        params.check(robot)
    weights.check(robot)
    if max_steps is None:
        max_steps = min(options.max_steps, max(2000, int(1000 * options.t_final)))
    if not isinstance(max_steps, (int, np.integer)) or max_steps < 1:
        raise ValueError(f"max_steps = {max_steps!r}; expected an integer >= 1")
    options = dataclasses.replace(options, max_steps=int(max_steps))
    # One grid for every design (and one compiled program): static, as a tuple.
    ts = tuple(save_times(options.t_final,
                          [float(p.t_switch()) for p in designs.values()]).tolist())
    size = min(int(chunk), int(n))
    n_chunks = -(-int(n) // size)
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=n * len(designs), desc="held-out maneuvers", unit="maneuver",
                   dynamic_ncols=True)
    per_sample = {}
    try:
        for name, params in designs.items():
            parts = []
            for c in range(n_chunks):
                # The last chunk repeats its last index up to the chunk size (one
                # compiled shape); the repeats are dropped.
                idx = np.minimum(np.arange(c * size, (c + 1) * size), n - 1)
                samples = draw_samples(robot, maneuver, idx, seed=seed, scatter=scatter)
                out = jax.tree.map(np.asarray, _chunk(params, weights, samples, options, ts))
                keep = min(size, n - c * size)
                parts.append(jax.tree.map(lambda x, k=keep: x[:k], out))
                if bar is not None:
                    bar.update(keep)
            per_sample[name] = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    finally:
        if bar is not None:
            bar.close()
    return HoldoutResult(per_sample=per_sample,
                         summary=summarize_holdout(per_sample, n=n, seed=seed))


def summarize_holdout(per_sample: dict, *, n: int, seed: int) -> dict:
    """Median and 95th percentile of each quantity per design, over the samples that
    every design simulated successfully; the failures with their reasons."""
    ok = np.ones(n, dtype=bool)
    failures = {}
    for name, rows in per_sample.items():
        status = rows["status"]
        bad = status != jf.Status.OK
        ok &= ~bad
        failures[name] = [{"index": int(i), "reason": jf.status_message(int(status[i]))}
                          for i in np.flatnonzero(bad)]
    summary = {"n": int(n), "seed": int(seed), "n_compared": int(ok.sum()),
               "failures": failures, "designs": {}}
    for name, rows in per_sample.items():
        summary["designs"][name] = {
            k: _stat(np.asarray(v)[ok]) for k, v in rows.items() if k != "status"
        } if ok.any() else {}
    return summary
