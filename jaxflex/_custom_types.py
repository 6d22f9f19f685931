"""Shape-annotated aliases used across jaxflex (jaxtyping strings, as in diffrax).

Dimension names: ``n`` generalized coordinates (3 + N + N n_e), ``m`` inputs
(3 + N + s), ``p`` outputs (3 + N), ``nq`` modal coordinates (N n_e), ``s`` link
actuators, ``N`` links, ``T`` save times, ``B`` batch.
"""

from typing import Any

import jax.numpy as jnp
from jaxtyping import Array as Array
from jaxtyping import ArrayLike as ArrayLike
from jaxtyping import Bool as Bool
from jaxtyping import Float as Float
from jaxtyping import Int as Int

Scalar = Float[Array, ""]
ScalarLike = Float[ArrayLike, ""]
Coordinates = Float[Array, " n"]
Velocities = Float[Array, " n"]
Inputs = Float[Array, " m"]
Outputs = Float[Array, " p"]
PyTree = Any


def f64(x) -> Array:
    """``x`` as a float64 JAX array: the converter of every float field of the modules."""
    return jnp.asarray(x, dtype=jnp.float64)


def f64_or_none(x) -> Array | None:
    """:func:`f64`, with ``None`` (an optional field left unset) kept as ``None``."""
    return None if x is None else f64(x)

