"""Batches of controllers with LQR gains: the gains one sample at a time, the
simulations vmapped.

A controller's :meth:`~jaxflex.AbstractController.prepare` solves its gains (the LQR's
Riccati equation: LAPACK calls), and the simulation then makes no LAPACK call (its
small solves are elementwise, ``jaxflex/_linalg.py``). Every batch in jaxflex
(``simulate_batch``, ``monte_carlo``, the tuner's batches and held-out sets) runs in
the two steps of :func:`gains_then_vmap`:

1. the gains, sample after sample (``jax.lax.map``, :func:`one_at_a_time`);
2. the simulations, ``vmap``-ped, each with its :class:`~jaxflex.Prepared` gains.

Why the gains are not vmapped: under ``vmap`` on the CPU, jaxlib (0.10) runs a
batched LAPACK call through its ``ParallelBatchMap``, which farms the batch out to
XLA's intra-op thread pool and blocks until it is done. When several CPU devices run
at once (``--xla_force_host_platform_device_count=2`` on a 2-core machine), every
pool thread is a device's executor blocked in that wait, and the process deadlocks
(``jax::LuDecomposition`` -> ``ParallelBatchMap`` -> ``BlockingCounter::Wait``). The
same happens on one device when a program holds two independent batched LAPACK calls
that the runtime starts at once (two vmapped ``trsm`` of a 1024-sample LQR, each
waiting for the pool the other holds). The gains are a small part of a batch's work,
so solving them in sequence costs little.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import equinox as eqx
import jax


def one_at_a_time(fn: Callable, batch: Any) -> Any:
    """``fn`` applied to each sample of ``batch`` in sequence (``jax.lax.map``).

    ``batch``'s array leaves carry the batch on axis 0; its other leaves (strings,
    callables, static fields of equinox modules) are handed to every call as they
    are. Use it for anything that solves an LQR (see the module docstring).
    """
    arrays, static = eqx.partition(batch, eqx.is_array)
    return jax.lax.map(lambda a: fn(eqx.combine(a, static)), arrays)


def gains_then_vmap(
    gains: Callable[[Any], Any],
    one: Callable[..., Any],
    batch: Any,
    *shared: Any,
    in_axes: Sequence[int | None] | None = None,
) -> Any:
    """``vmap(one)(batch, gains_of_batch, *shared)`` with the gains solved first, one
    sample at a time.

    Args:
        gains: ``gains(sample) -> g``, typically ``controller.prepare(robot, maneuver)``
            of one sample: it may make LAPACK calls.
        one: ``one(sample, g, *shared) -> out`` for one sample, typically a simulation
            of ``jaxflex.Prepared(controller, g)``: it must make no LAPACK call.
        batch: the samples, a pytree whose array leaves carry the batch on axis 0.
        *shared: further arguments of ``one``, shared by every sample unless
            ``in_axes`` says otherwise.
        in_axes: the ``vmap`` axis of each of ``shared`` (``None``: shared, ``0``:
            batched, or a pytree of them as ``jax.vmap`` takes); default all shared.

    Returns:
        ``one``'s outputs, stacked on a leading batch axis.
    """
    axes = (None,) * len(shared) if in_axes is None else tuple(in_axes)
    if len(axes) != len(shared):
        raise ValueError(f"in_axes = {in_axes!r}; expected one axis per shared argument "
                         f"({len(shared)})")
    solved = one_at_a_time(gains, batch)
    batched = eqx.if_array(0)  # non-array leaves (static fields) are not mapped
    axes = jax.tree.map(lambda a: batched if a == 0 else a, axes)
    return eqx.filter_vmap(one, in_axes=(batched, batched, *axes))(batch, solved, *shared)
