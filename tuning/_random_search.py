"""A derivative-free baseline: (1+1) evolution strategy with the one-fifth success rule.

In the tuner's unconstrained parameter space (log-gains, logit of the switching
time), each evaluation draws ``candidate = best + sigma * N(0, I)``; a candidate with
a lower loss becomes the best one. The step ``sigma`` grows by ``exp(1/3)`` after a
success and shrinks by ``exp(-1/12)`` after a failure, which keeps the success rate
near 1/5 (Rechenberg's rule; Kern et al. 2004). One evaluation = one loss, i.e. one
batch of forward simulations and no gradient: the benchmark gives it the same number
of simulations as the gradient tuner.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np


@dataclasses.dataclass(frozen=True)
class RandomSearchResult:
    """Outcome of :func:`random_search`.

    Attributes:
        params: the best parameters found.
        loss: their loss.
        history: the best loss after each evaluation (evaluation 0 = the start).
        losses: the loss of each evaluated candidate (NaN for a failed one).
        sigma: the final step size.
    """

    params: object
    loss: float
    history: list
    losses: list
    sigma: float


def random_search(loss_fn: Callable[[object], float], params0, n_evals: int, *,
                  sigma: float = 0.3, seed: int = 0,
                  callback: Callable[[int, float, float], None] | None = None
                  ) -> RandomSearchResult:
    """Minimize ``loss_fn`` from ``params0`` with ``n_evals`` evaluations (the first is
    ``params0`` itself).

    Args:
        loss_fn: ``params -> float`` (NaN or inf counts as a failure).
        params0: a pytree of float arrays (e.g. :class:`tuning.TunableParams`).
        n_evals: evaluations in all, >= 1.
        sigma: initial step in the unconstrained space (0.3 = about 30% on each gain).
        seed: RNG seed.
        callback: called as ``callback(evaluation, candidate_loss, best_loss)``.

    Raises:
        ValueError: ``n_evals`` < 1 or ``sigma`` <= 0.
    """
    if not isinstance(n_evals, (int, np.integer)) or n_evals < 1:
        raise ValueError(f"n_evals = {n_evals!r}; expected an integer >= 1")
    if not (math.isfinite(sigma) and sigma > 0):
        raise ValueError(f"sigma = {sigma!r}; expected > 0")
    dynamic, static = eqx.partition(params0, eqx.is_inexact_array)
    leaves, treedef = jax.tree.flatten(dynamic)
    rng = np.random.default_rng(seed)
    best = [np.asarray(x, dtype=np.float64) for x in leaves]

    def as_params(arrays):
        return eqx.combine(jax.tree.unflatten(treedef, [jnp.asarray(a) for a in arrays]), static)

    best_loss = float(loss_fn(as_params(best)))
    if not math.isfinite(best_loss):
        best_loss = math.inf
    history, losses = [best_loss], [best_loss]
    if callback is not None:
        callback(0, best_loss, best_loss)
    for k in range(1, n_evals):
        cand = [b + sigma * rng.standard_normal(b.shape) for b in best]
        loss = float(loss_fn(as_params(cand)))
        losses.append(loss)
        if math.isfinite(loss) and loss < best_loss:
            best, best_loss = cand, loss
            sigma *= math.exp(1.0 / 3.0)
        else:
            sigma *= math.exp(-1.0 / 12.0)
        history.append(best_loss)
        if callback is not None:
            callback(k, loss, best_loss)
    return RandomSearchResult(params=as_params(best), loss=best_loss, history=history,
                              losses=losses, sigma=sigma)
